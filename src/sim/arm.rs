//! The simulated xArm 6: a server on 127.0.0.1 speaking the controller's private protocol on a
//! control port and streaming rich reports (587-byte frames, 10 Hz) on a report port, with a motion
//! model (moves take time; the state is 1 while moving, then 2), the vacuum gripper (the suction
//! sensor TI0 comes on 100 ms of arm time after TO0 = 1, TO1 = 0 when a cube is under the cup) and injectable
//! faults. The official Python SDK connects to it (see `tests/sdk/`).

use crate::hardware::xarm::protocol::{self, reg, state, Report, Response};
use std::collections::HashSet;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub use crate::hardware::xarm::HOME_POSE;
pub use crate::station::hooks::ArmFault;

/// Whether a cube is under the cup at a pose (the station's world answers; standalone: always).
pub type Presence = Arc<dyn Fn([f32; 6]) -> bool + Send + Sync>;

/// The spaces over the carousel that the simulated arms and the stage share: the load zone and the
/// pick zone, or one zone when the station's geometry makes them overlap. An arm that moves into its
/// zone while another arm is in that zone collides (error 31), and so does an arm the stage turns
/// under: a broken interlock fails loudly instead of passing.
#[derive(Default)]
pub struct SharedZone {
    arms: Mutex<Vec<Occupancy>>,
    collisions: std::sync::atomic::AtomicU64,
    /// The stage is turning (from the move's start to its end).
    turning: AtomicBool,
    /// The speed (mm/s) each arm's linear moves were commanded at, as the controller received
    /// them: (arm, speed), the last [`SPEEDS_KEPT`].
    line_speeds: Mutex<std::collections::VecDeque<(usize, f32)>>,
}

/// Linear-move speeds kept by a [`SharedZone`].
const SPEEDS_KEPT: usize = 4096;

#[derive(Clone, Copy)]
struct Occupancy {
    /// The zone this arm works in.
    zone: usize,
    /// In the zone where the current (or last) move started and where it ends.
    from_in: bool,
    to_in: bool,
    /// When that move ends.
    until: Instant,
    /// The stage turned under it: its next command finds it stopped with error 31.
    hit: bool,
}

impl Occupancy {
    fn inside(&self, now: Instant) -> bool {
        if now < self.until {
            self.from_in || self.to_in
        } else {
            self.to_in
        }
    }
}

impl SharedZone {
    fn register(&self, zone: usize) -> usize {
        let mut a = lock(&self.arms);
        a.push(Occupancy { zone, from_in: false, to_in: false, until: Instant::now(), hit: false });
        a.len() - 1
    }

    /// Collisions so far (arm against arm, or stage against arm).
    pub fn collisions(&self) -> u64 {
        self.collisions.load(Ordering::SeqCst)
    }

    /// Whether arm `k` (0: the first to join, the sorting arm; 1: the loading arm) is in the zone.
    pub fn arm_inside(&self, k: usize) -> bool {
        lock(&self.arms).get(k).is_some_and(|o| o.inside(Instant::now()))
    }

    fn record_line_speed(&self, k: usize, speed_mm_s: f32) {
        let mut l = lock(&self.line_speeds);
        if l.len() >= SPEEDS_KEPT {
            l.pop_front();
        }
        l.push_back((k, speed_mm_s));
    }

    /// The speeds (mm/s) arm `k`'s linear moves were commanded at, oldest first (the last few
    /// thousand of all arms).
    pub fn line_speeds(&self, k: usize) -> Vec<f32> {
        lock(&self.line_speeds).iter().filter(|(a, _)| *a == k).map(|(_, v)| *v).collect()
    }

    /// Whether arm `k`'s last move is still under way.
    pub fn arm_moving(&self, k: usize) -> bool {
        lock(&self.arms).get(k).is_some_and(|o| Instant::now() < o.until)
    }

    /// Whether any arm is in the zone now.
    pub fn occupied(&self) -> bool {
        let now = Instant::now();
        lock(&self.arms).iter().any(|o| o.inside(now))
    }

    /// Whether the stage is turning now.
    pub fn stage_turning(&self) -> bool {
        self.turning.load(Ordering::SeqCst)
    }

    /// The stage's move ended.
    pub fn stage_stopped(&self) {
        self.turning.store(false, Ordering::SeqCst);
    }

    /// The stage starts to turn: every arm in the zone is hit.
    pub fn stage_turns(&self) {
        self.turning.store(true, Ordering::SeqCst);
        let now = Instant::now();
        let mut hit = 0;
        for o in lock(&self.arms).iter_mut().filter(|o| o.inside(now)) {
            o.hit = true;
            hit += 1;
        }
        self.collisions.fetch_add(hit, Ordering::SeqCst);
    }

    /// Arm `k` moves from `from_in` to `to_in` until `until`; false (a collision) when this move is
    /// in the zone while another arm is in it too, or while the stage turns (the zone is watched
    /// for the whole turn, not only at its start).
    fn moves(&self, k: usize, from_in: bool, to_in: bool, until: Instant) -> bool {
        let now = Instant::now();
        let mut a = lock(&self.arms);
        let zone = a.get(k).map(|o| o.zone);
        let other = a.iter().enumerate().any(|(i, o)| i != k && Some(o.zone) == zone && o.inside(now));
        if (from_in || to_in) && (other || self.turning.load(Ordering::SeqCst)) {
            self.collisions.fetch_add(1, Ordering::SeqCst);
            return false;
        }
        if let Some(o) = a.get_mut(k) {
            *o = Occupancy { from_in, to_in, until, ..*o };
        }
        true
    }

    fn take_hit(&self, k: usize) -> bool {
        lock(&self.arms).get_mut(k).is_some_and(|o| std::mem::take(&mut o.hit))
    }

    /// Arm `k` stopped where it is (an error ended its move).
    fn halted(&self, k: usize, inside: bool) {
        if let Some(o) = lock(&self.arms).get_mut(k) {
            *o = Occupancy { from_in: inside, to_in: inside, until: Instant::now(), ..*o };
        }
    }
}

/// An arm's place in the shared zone: the zone, its index there, and which of its poses lie in it.
#[derive(Clone)]
struct ZoneLink {
    zone: Arc<SharedZone>,
    index: usize,
    inside: Presence,
}

struct Motion {
    from: [f32; 6],
    to: [f32; 6],
    joints_from: [f32; 7],
    joints_to: [f32; 7],
    start: Instant,
    duration: Duration,
}

struct ArmState {
    state: u8,
    mode: u8,
    enabled: bool,
    error: u8,
    warn: u8,
    pose: [f32; 6],
    joints: [f32; 7],
    motion: Option<Motion>,
    to0: bool,
    to1: bool,
    sensor_on_at: Option<Instant>,
    faults: HashSet<ArmFault>,
    /// Grips still to fail (a cube the cup cannot hold).
    suction_fails: u32,
    /// A cube stuck on the cup after its release (a jam): it rides with the cup, seen by the
    /// proximity sensor; the vacuum switch reads off.
    stuck: bool,
    moves: u64,
    hooks: Option<Hooks>,
    /// The cup's proximity sensor (TI1): something under the cup, held or not.
    proximity: Option<Presence>,
    /// The arm's emergency-stop input is cut (by the safety relay): it cannot be enabled.
    estop_cut: bool,
    zone: Option<ZoneLink>,
}

/// Called (with the tool pose) when the suction sensor comes on and when suction stops holding.
#[derive(Clone)]
pub struct Hooks {
    pub gripped: Arc<dyn Fn([f32; 6]) + Send + Sync>,
    pub released: Arc<dyn Fn([f32; 6]) + Send + Sync>,
}

impl ArmState {
    fn tick(&mut self, now: Instant) {
        if let Some(m) = &self.motion {
            let f = (now.duration_since(m.start).as_secs_f32() / m.duration.as_secs_f32().max(1e-6)).min(1.0);
            for i in 0..6 {
                self.pose[i] = m.from[i] + (m.to[i] - m.from[i]) * f;
            }
            for i in 0..7 {
                self.joints[i] = m.joints_from[i] + (m.joints_to[i] - m.joints_from[i]) * f;
            }
            if f >= 1.0 {
                self.pose = m.to;
                self.joints = m.joints_to;
                self.motion = None;
                if self.state == state::MOVING {
                    self.state = state::READY;
                }
            }
        }
    }

    fn status(&self) -> u8 {
        let mut s = 0;
        if self.error != 0 {
            s |= protocol::STATUS_ERROR;
        }
        if self.warn != 0 {
            s |= protocol::STATUS_WARNING;
        }
        if !self.enabled || self.state >= state::STOPPED {
            s |= protocol::STATUS_NOT_READY;
        }
        s
    }

    fn report(&self) -> Report {
        Report {
            state: self.state,
            mode: self.mode,
            cmdnum: u16::from(self.motion.is_some()),
            joints_rad: self.joints,
            pose: self.pose,
            motors_enabled: if self.enabled { 0x3F } else { 0 },
            error: self.error,
            warn: self.warn,
        }
    }

    fn fail(&mut self, code: u8) {
        self.error = code;
        self.state = state::STOPPED;
        self.motion = None;
    }
}

/// How long the simulated arm brakes after a stop (simulated time).
const STOP_TIME: Duration = Duration::from_millis(120);

/// Joint angles (rad) that follow a tool pose: not the xArm's kinematics, but every joint moves
/// when the tool does, so that joint readings show motion as a real arm's do.
fn joints_of(pose: [f32; 6]) -> [f32; 7] {
    let r = (pose[0].powi(2) + pose[1].powi(2)).sqrt();
    [pose[1].atan2(pose[0]), (pose[2] - 112.0) / 400.0, (r - 207.0) / 400.0, pose[3], pose[4], pose[5], 0.0]
}

/// A running simulated arm.
pub struct SimArm {
    pub control_port: u16,
    pub report_port: u16,
    state: Arc<Mutex<ArmState>>,
    stop: Arc<AtomicBool>,
    drop_all: Arc<AtomicBool>,
    /// Simulated seconds per wall second for motion.
    pub speed: f64,
}

use super::lock;

impl SimArm {
    /// Starts the arm on 127.0.0.1 (port 0 picks a free port).
    pub fn start(control_port: u16, report_port: u16, speed: f64, presence: Presence) -> std::io::Result<Self> {
        let control = TcpListener::bind(("127.0.0.1", control_port))?;
        let report = TcpListener::bind(("127.0.0.1", report_port))?;
        let (control_port, report_port) = (control.local_addr()?.port(), report.local_addr()?.port());
        let st = Arc::new(Mutex::new(ArmState {
            state: state::STOPPED,
            mode: 0,
            enabled: false,
            error: 0,
            warn: 0,
            pose: HOME_POSE,
            joints: [0.0; 7],
            motion: None,
            to0: false,
            to1: false,
            sensor_on_at: None,
            faults: HashSet::new(),
            suction_fails: 0,
            stuck: false,
            moves: 0,
            hooks: None,
            proximity: None,
            estop_cut: false,
            zone: None,
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let drop_all = Arc::new(AtomicBool::new(false));
        control.set_nonblocking(true)?;
        report.set_nonblocking(true)?;
        let speed = if speed > 0.0 { speed } else { 1.0 };
        {
            let (st, stop, drop_all) = (st.clone(), stop.clone(), drop_all.clone());
            std::thread::Builder::new().name("sim-arm-control".into()).spawn(move || {
                accept_loop(control, &stop, |s| {
                    let (st, stop, drop_all, presence) = (st.clone(), stop.clone(), drop_all.clone(), presence.clone());
                    let _ = std::thread::Builder::new()
                        .name("sim-arm-session".into())
                        .spawn(move || serve_control(s, st, stop, drop_all, presence, speed));
                })
            })?;
        }
        {
            let (st, stop, drop_all) = (st.clone(), stop.clone(), drop_all.clone());
            std::thread::Builder::new().name("sim-arm-report".into()).spawn(move || {
                accept_loop(report, &stop, |s| {
                    let (st, stop, drop_all) = (st.clone(), stop.clone(), drop_all.clone());
                    let _ = std::thread::Builder::new()
                        .name("sim-arm-reporter".into())
                        .spawn(move || serve_report(s, st, stop, drop_all));
                })
            })?;
        }
        Ok(Self { control_port, report_port, state: st, stop, drop_all, speed })
    }

    /// Tells the world when a cube is gripped and released.
    pub fn set_hooks(&self, hooks: Hooks) {
        lock(&self.state).hooks = Some(hooks);
    }

    pub fn inject(&self, f: ArmFault) {
        let mut a = lock(&self.state);
        match f {
            // A condition, not a one-shot fault: the relay's contact on the arm's E-stop input.
            ArmFault::EstopCut => a.estop_cut = true,
            ArmFault::EstopRestored => a.estop_cut = false,
            f => {
                a.faults.insert(f);
            }
        }
    }

    /// A person takes off what stayed stuck on the cup.
    pub fn clear_cup(&self) {
        let mut a = lock(&self.state);
        if a.stuck {
            a.stuck = false;
            a.sensor_on_at = None;
        }
    }

    /// The next `n` grips do not reach suction (a cube the cup cannot hold).
    pub fn fail_suction(&self, n: u32) {
        lock(&self.state).suction_fails += n;
    }

    /// The cup's proximity sensor answers from the world.
    pub fn set_proximity(&self, p: Presence) {
        lock(&self.state).proximity = Some(p);
    }

    /// Joins zone `which` of the spaces shared with the other arm and the stage (arms of the same
    /// `which` share one zone); `inside` says which poses lie in it.
    pub fn join_zone(&self, zone: Arc<SharedZone>, which: usize, inside: Presence) {
        let index = zone.register(which);
        lock(&self.state).zone = Some(ZoneLink { zone, index, inside });
    }

    /// Where the tool is now.
    pub fn pose(&self) -> [f32; 6] {
        let mut s = lock(&self.state);
        s.tick(Instant::now());
        s.pose
    }

    pub fn suction_on(&self) -> bool {
        let s = lock(&self.state);
        s.to0 && !s.to1
    }

    pub fn moves(&self) -> u64 {
        lock(&self.state).moves
    }

    pub fn error(&self) -> u8 {
        lock(&self.state).error
    }
}

impl Drop for SimArm {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        self.drop_all.store(true, Ordering::SeqCst);
    }
}

fn accept_loop(l: TcpListener, stop: &AtomicBool, mut on: impl FnMut(TcpStream)) {
    while !stop.load(Ordering::SeqCst) {
        match l.accept() {
            Ok((s, _)) => {
                let _ = s.set_nonblocking(false);
                let _ = s.set_nodelay(true);
                on(s)
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
}

fn serve_report(mut s: TcpStream, st: Arc<Mutex<ArmState>>, stop: Arc<AtomicBool>, drop_all: Arc<AtomicBool>) {
    while !stop.load(Ordering::SeqCst) && !drop_all.load(Ordering::SeqCst) {
        let frame = {
            let mut a = lock(&st);
            a.tick(Instant::now());
            protocol::encode_report(&a.report())
        };
        if s.write_all(&frame).is_err() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn f32_at(p: &[u8], i: usize) -> f32 {
    p.get(4 * i..4 * i + 4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).unwrap_or(0.0)
}

fn serve_control(
    mut s: TcpStream,
    st: Arc<Mutex<ArmState>>,
    stop: Arc<AtomicBool>,
    drop_all: Arc<AtomicBool>,
    presence: Presence,
    speed: f64,
) {
    let _ = s.set_read_timeout(Some(Duration::from_millis(50)));
    let mut buf = Vec::new();
    let mut chunk = [0u8; 2048];
    loop {
        if stop.load(Ordering::SeqCst) || drop_all.load(Ordering::SeqCst) {
            return;
        }
        match s.read(&mut chunk) {
            Ok(0) => return,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => return,
        }
        loop {
            let n = match protocol::frame_len(&buf) {
                Ok(Some(n)) => n,
                Ok(None) => break,
                Err(_) => {
                    buf.clear();
                    break;
                }
            };
            let frame: Vec<u8> = buf.drain(..n).collect();
            let Ok(req) = protocol::decode_request(&frame) else { continue };
            if req.protocol == 1 {
                continue; // client heartbeat
            }
            {
                let mut a = lock(&st);
                if a.faults.remove(&ArmFault::Drop) {
                    drop(a);
                    drop_all.store(true, Ordering::SeqCst);
                    std::thread::sleep(Duration::from_millis(150));
                    drop_all.store(false, Ordering::SeqCst);
                    return;
                }
            }
            let (status, params) = handle(&st, req.register, &req.params, &presence, speed);
            let reply = Response {
                transaction: req.transaction,
                protocol: req.protocol,
                register: req.register,
                status,
                params,
            };
            if s.write_all(&protocol::encode_response(&reply)).is_err() {
                return;
            }
        }
    }
}

fn handle(st: &Mutex<ArmState>, register: u8, p: &[u8], presence: &Presence, speed: f64) -> (u8, Vec<u8>) {
    let now = Instant::now();
    let mut a = lock(st);
    a.tick(now);
    let params: Vec<u8> = match register {
        reg::GET_VERSION => {
            let mut v = b"6,6,XI1300,AC1300,v2.5.0".to_vec();
            v.resize(40, 0);
            v
        }
        reg::MOTION_EN => {
            let on = p.get(1).copied().unwrap_or(0) == 1;
            if on && a.estop_cut {
                // Its emergency-stop input is cut: the controller stays in error 1.
                a.fail(1);
                a.enabled = false;
                return (a.status(), vec![]);
            }
            a.enabled = on;
            a.motion = None;
            if !on {
                a.state = state::STOPPED;
            }
            vec![]
        }
        reg::SET_STATE => {
            match p.first().copied().unwrap_or(0) {
                0 if a.enabled && a.error == 0 => {
                    a.state = if a.motion.is_some() { state::MOVING } else { state::READY }
                }
                3 => a.state = state::PAUSED,
                4 | 6 => {
                    // The state says stopped at once; the arm itself decelerates over its stop
                    // time (the controller brakes along the path), so readings taken during it
                    // differ and only two that agree show it still.
                    a.state = state::STOPPED;
                    if let Some(m) = a.motion.take() {
                        let left = m.duration.saturating_sub(now.duration_since(m.start));
                        let brake = STOP_TIME.div_f64(speed.max(1e-3)).min(left);
                        if !brake.is_zero() {
                            // Half the remaining speed's worth of path over the braking time.
                            let f = (brake.as_secs_f32() / 2.0) / left.as_secs_f32().max(1e-6);
                            let (pose, joints) = (a.pose, a.joints);
                            let mut to = pose;
                            let mut joints_to = joints;
                            for i in 0..6 {
                                to[i] += (m.to[i] - pose[i]) * f;
                            }
                            for i in 0..7 {
                                joints_to[i] += (m.joints_to[i] - joints[i]) * f;
                            }
                            a.motion = Some(Motion {
                                from: pose,
                                to,
                                joints_from: joints,
                                joints_to,
                                start: now,
                                duration: brake,
                            });
                        }
                    }
                }
                _ => {}
            }
            vec![]
        }
        reg::GET_STATE => vec![a.state],
        reg::GET_CMDNUM => u16::from(a.motion.is_some()).to_be_bytes().to_vec(),
        reg::GET_ERROR => vec![a.error, a.warn],
        reg::CLEAN_ERR => {
            if a.error != 0 {
                a.error = 0;
                a.enabled = false;
                a.state = state::STOPPED;
            }
            vec![]
        }
        reg::CLEAN_WAR => {
            a.warn = 0;
            vec![]
        }
        reg::SET_MODE => {
            a.mode = p.first().copied().unwrap_or(0);
            a.state = state::CONFIG_CHANGED;
            vec![]
        }
        reg::MOVE_LINE | reg::MOVE_JOINT | reg::MOVE_HOME => {
            if !a.enabled || a.state >= state::STOPPED || a.error != 0 {
                let s = a.status() | protocol::STATUS_NOT_READY;
                return (s, vec![0, 0]);
            }
            a.moves += 1;
            let hit = a.zone.as_ref().is_some_and(|z| z.zone.take_hit(z.index));
            if hit {
                // The stage turned under it.
                a.fail(31);
            } else if a.faults.remove(&ArmFault::EmergencyStop) {
                a.fail(1);
            } else if a.faults.remove(&ArmFault::Collision) {
                // It starts, hits something and stops.
                a.fail(31);
            } else if register == reg::MOVE_JOINT && a.faults.remove(&ArmFault::JointLimit) {
                a.fail(23);
            } else {
                if a.sensor_on_at.is_some() && !a.stuck && a.faults.remove(&ArmFault::LoseGrip) {
                    // The cube falls off the cup as the move starts.
                    a.sensor_on_at = None;
                    if let Some(h) = &a.hooks {
                        (h.released)(a.pose);
                    }
                }
                let from = a.pose;
                let (to, joints_to, secs) = match register {
                    reg::MOVE_LINE => {
                        let mut to = from;
                        for (i, t) in to.iter_mut().enumerate() {
                            let v = f32_at(p, i);
                            if v.is_finite() {
                                *t = v;
                            }
                        }
                        let v = f32_at(p, 6).max(1.0);
                        if let Some(z) = &a.zone {
                            z.zone.record_line_speed(z.index, f32_at(p, 6));
                        }
                        let d =
                            ((to[0] - from[0]).powi(2) + (to[1] - from[1]).powi(2) + (to[2] - from[2]).powi(2)).sqrt();
                        (to, joints_of(to), (d / v) as f64)
                    }
                    reg::MOVE_JOINT => {
                        let mut j = [0.0f32; 7];
                        for (i, v) in j.iter_mut().enumerate() {
                            *v = f32_at(p, i);
                        }
                        let v = f32_at(p, 7).max(0.01);
                        let d = j.iter().zip(a.joints.iter()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
                        (from, j, (d / v) as f64)
                    }
                    _ => (HOME_POSE, [0.0; 7], 1.0),
                };
                let duration = Duration::from_secs_f64((secs.clamp(0.05, 20.0)) / speed);
                let clear = match &a.zone {
                    Some(z) => z.zone.moves(z.index, (z.inside)(from), (z.inside)(to), now + duration),
                    None => true,
                };
                if clear {
                    a.motion = Some(Motion { from, to, joints_from: a.joints, joints_to, start: now, duration });
                    a.state = state::MOVING;
                } else {
                    // It moves into the other arm.
                    a.fail(31);
                    if let Some(z) = &a.zone {
                        z.zone.halted(z.index, (z.inside)(from));
                    }
                }
            }
            vec![0, 0]
        }
        reg::GET_TCP_POSE => protocol::f32s_le(&a.pose),
        reg::GET_JOINT_POS => protocol::f32s_le(&a.joints),
        reg::TGPIO_W16B => {
            let addr = u16::from_be_bytes([p.get(1).copied().unwrap_or(0), p.get(2).copied().unwrap_or(0)]) & 0x0FFF;
            if addr == protocol::TOOL_DIGITAL_OUT {
                let word = p.get(3..7).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).unwrap_or(0.0) as u16;
                let was_sucking = a.to0 && !a.to1;
                let (mask, level) = ((word >> 8) as u8, word as u8);
                if mask & 0x01 != 0 {
                    a.to0 = level & 0x01 != 0;
                }
                if mask & 0x02 != 0 {
                    a.to1 = level & 0x02 != 0;
                }
                let sucking = a.to0 && !a.to1;
                // The sensor is decided when suction starts and holds until it stops.
                if sucking && !was_sucking {
                    let counted = a.suction_fails > 0;
                    if counted {
                        a.suction_fails -= 1;
                    }
                    let fail = a.faults.remove(&ArmFault::SuctionFail) || counted;
                    if a.stuck {
                        // The cube stuck on the cup is held again.
                        a.stuck = false;
                    } else {
                        let delay = Duration::from_millis(100).div_f64(speed.max(1e-3));
                        a.sensor_on_at = (!fail && presence(a.pose)).then(|| now + delay);
                        if a.sensor_on_at.is_some() {
                            if let Some(h) = &a.hooks {
                                (h.gripped)(a.pose);
                            }
                        }
                    }
                } else if !sucking && was_sucking && a.sensor_on_at.is_some() && a.faults.remove(&ArmFault::Jam) {
                    // The slot does not take it: it stays on the cup.
                    a.stuck = true;
                } else if !sucking && !a.stuck && a.sensor_on_at.take().is_some() {
                    if let Some(h) = &a.hooks {
                        (h.released)(a.pose);
                    }
                }
            }
            vec![]
        }
        reg::TGPIO_R16B => {
            let addr = u16::from_be_bytes([p.get(1).copied().unwrap_or(0), p.get(2).copied().unwrap_or(0)]) & 0x0FFF;
            let v: i32 = match addr {
                protocol::TOOL_DIGITAL_IN => {
                    // The vacuum switch (TI0) measures the cup's vacuum: with the vacuum off it
                    // reads off, whatever is on the cup. The proximity sensor (TI1) sees what is
                    // under the cup, a cube stuck on it included.
                    let sucking = a.to0 && !a.to1;
                    let on_cup = a.sensor_on_at.is_some_and(|t| now >= t);
                    let held = sucking && on_cup;
                    let near = on_cup || a.proximity.as_ref().is_some_and(|p| p(a.pose));
                    i32::from(held) | (i32::from(near) << 1)
                }
                protocol::TOOL_DIGITAL_OUT_READBACK => i32::from(a.to0) | (i32::from(a.to1) << 1),
                _ => 0,
            };
            v.to_be_bytes().to_vec()
        }
        reg::SET_FEEDBACK_TYPE | 253 => vec![],
        _ => {
            a.warn = 13;
            vec![]
        }
    };
    (a.status(), params)
}
