//! The simulated station board: `cubeqc-simboard` (the firmware in simavr behind a
//! pseudo-terminal), spoken to by the real [`SerialBoard`], its motor-driver and servo reports
//! turned into carousel motion.

use super::*;
use crate::hardware::clock::{Clock as _, FollowedClock};

/// Where to find the simulated board's executable: `$CUBEQC_SIMBOARD`, next to this executable, or
/// in the firmware crate's build folder.
pub fn simboard_path() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("CUBEQC_SIMBOARD") {
        return Some(PathBuf::from(p));
    }
    let mut candidates = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            candidates.push(dir.join("cubeqc-simboard"));
            if let Some(up) = dir.parent() {
                candidates.push(up.join("cubeqc-simboard"));
            }
        }
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/firmware/simtest/target");
    candidates.push(root.join("release/cubeqc-simboard"));
    candidates.push(root.join("debug/cubeqc-simboard"));
    candidates.into_iter().find(|p| p.is_file())
}

pub(super) struct BridgeState {
    /// Moves the driver completed (MOVED lines).
    moves: u64,
    ptys: Vec<String>,
    /// stdin commands the simulated board has acted on (`DONE <command>` lines).
    done: Vec<String>,
    exited: bool,
}

/// The simulated board: firmware in simavr behind a pseudo-terminal, spoken to by [`SerialBoard`].
pub struct SimBoard {
    inner: SerialBoard,
    child: Child,
    stdin: ChildStdin,
    state: Arc<(Mutex<BridgeState>, Condvar)>,
    faults: Arc<SimFaults>,
    unplugged: bool,
    silenced: bool,
    speed: f64,
    /// The station's clock: the simulated board's own time.
    clock: Arc<FollowedClock>,
    /// The space over the carousel the simulated arms share: the stage turning hits an arm in it.
    zone: Option<Arc<crate::sim::arm::SharedZone>>,
}

impl SimBoard {
    /// Starts the simulated board; `move_ms` are the driver's move times per operation (board time),
    /// `op_steps` its steps (ASG pulses) per operation.
    pub fn start(
        world: Arc<Mutex<World>>,
        faults: Arc<SimFaults>,
        speed: f64,
        move_ms: [u64; 4],
        op_steps: [u64; 4],
    ) -> Result<Self, BoardError> {
        let missing = || {
            BoardError::Io(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "the simulated board (cubeqc-simboard) is not built: run `bash setup.sh` or \
                 `cargo build --release --manifest-path assets/firmware/simtest/Cargo.toml`, or set CUBEQC_SIMBOARD",
            ))
        };
        let path = simboard_path().ok_or_else(missing)?;
        let list = |v: &[u64; 4]| v.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(",");
        let mut child = Command::new(&path)
            .args(["--speed", &speed.to_string(), "--move-ms", &list(&move_ms), "--op-steps", &list(&op_steps)])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| BoardError::Io(std::io::Error::other(format!("{}: {e}", path.display()))))?;
        let stdin = child.stdin.take().ok_or_else(missing)?;
        let stdout = child.stdout.take().ok_or_else(missing)?;
        let state = Arc::new((
            Mutex::new(BridgeState { moves: 0, ptys: Vec::new(), done: Vec::new(), exited: false }),
            Condvar::new(),
        ));
        // The simulated board reports its time every 20 ms of board time.
        let clock = Arc::new(FollowedClock::new(speed, Duration::from_millis(20)));
        let (tx, rx) = mpsc::channel::<String>();
        let (st, ck) = (state.clone(), clock.clone());
        let zone = lock(&world).zone.clone();
        // The driver's time per step (board time), to date each move's start from its end.
        let step_time = Duration::from_millis(move_ms[0]).div_f64(op_steps[0].max(1) as f64);
        std::thread::Builder::new()
            .name("simboard-events".into())
            .spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    let mut w = line.split(' ');
                    let num = |s: Option<&str>| s.and_then(|s| s.parse::<u64>().ok()).unwrap_or(0);
                    match w.next() {
                        Some("T") => {
                            ck.advance_to(Duration::from_millis(num(w.next())));
                            continue;
                        }
                        Some("PTY") => {
                            let p = w.next().unwrap_or_default().to_string();
                            lock(&st.0).ptys.push(p.clone());
                            let _ = tx.send(p);
                        }
                        Some("MOVED") => {
                            let op = num(w.next()) as usize;
                            let steps = num(w.next());
                            let took = Duration::from_millis(move_ms.get(op).copied().unwrap_or(move_ms[0]));
                            let mut wd = lock(&world);
                            wd.turned(steps, true);
                            wd.rested(ck.elapsed(), took, steps);
                            drop(wd);
                            lock(&st.0).moves += 1;
                        }
                        Some("HOMED") => {
                            let steps = num(w.next());
                            let mut wd = lock(&world);
                            wd.turned(steps, true);
                            wd.rested(ck.elapsed(), step_time.mul_f64(steps as f64), steps);
                        }
                        Some("STOPPED") => {
                            let _op = w.next();
                            let steps = num(w.next());
                            let mut wd = lock(&world);
                            wd.turned(steps, false);
                            wd.rested(ck.elapsed(), step_time.mul_f64(steps as f64), steps);
                        }
                        Some("LED") => {
                            let on = w.next() == Some("1");
                            let at = Duration::from_micros(num(w.next()));
                            lock(&world).indicator.switch(at, on);
                        }
                        Some("SERVO") => {
                            if let Some(us) = w.next().and_then(|s| s.parse().ok()) {
                                lock(&world).servo_pulse_us = us;
                            }
                        }
                        Some("DONE") => lock(&st.0).done.push(w.collect::<Vec<_>>().join(" ")),
                        _ => {}
                    }
                    st.1.notify_all();
                }
                lock(&st.0).exited = true;
                st.1.notify_all();
            })
            .map_err(BoardError::Io)?;
        let pty = rx.recv_timeout(Duration::from_secs(20)).map_err(|_| {
            BoardError::Io(std::io::Error::other("the simulated board did not open its pseudo-terminal"))
        })?;
        let inner = SerialBoard::open(&pty, 115_200, clock.clone())?;
        Ok(Self { inner, child, stdin, state, faults, unplugged: false, silenced: false, speed, clock, zone })
    }

    /// The simulated board's clock, which the simulated station's clock follows.
    pub fn clock(&self) -> Arc<FollowedClock> {
        self.clock.clone()
    }

    /// Gives the simulated board a stdin command and waits until it reports having acted on it
    /// (so a fault is in place before the next command, whatever the machine's load).
    pub fn tell(&mut self, cmd: &str) {
        let _ = writeln!(self.stdin, "{cmd}");
        let _ = self.stdin.flush();
        self.wait_for(|s| s.done.iter().any(|d| d == cmd));
        lock(&self.state.0).done.retain(|d| d != cmd);
    }

    /// Waits until `f` holds for the bridge's state (or the simulated board exited).
    fn wait_for(&self, f: impl Fn(&BridgeState) -> bool) {
        let (m, cv) = &*self.state;
        let mut g = lock(m);
        while !f(&g) && !g.exited {
            g = cv.wait_timeout(g, Duration::from_millis(50)).map(|r| r.0).unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Arms the faults that act on the next move.
    fn arm_move_faults(&mut self) {
        if self.faults.take(Injection::Serial) {
            self.tell("unplug");
            self.unplugged = true;
        }
        if self.faults.take(Injection::Stall) {
            self.tell("stall");
        }
        if self.faults.take(Injection::MoveLost) {
            self.tell("lose");
        }
        // An arm still over the carousel is hit as the stage starts to turn.
        if let Some(z) = &self.zone {
            z.stage_turns();
        }
    }
}

impl Board for SimBoard {
    fn version(&mut self) -> Result<String, BoardError> {
        self.inner.version().map(|v| format!("{v} (simulated in simavr, ×{} time)", self.speed))
    }

    fn move_op(&mut self, op: u8, timeout_ms: u64) -> Result<crate::hardware::MoveDone, BoardError> {
        self.arm_move_faults();
        let before = lock(&self.state.0).moves;
        let r = self.inner.move_op(op, timeout_ms);
        if let Some(z) = &self.zone {
            z.stage_stopped();
        }
        if r.is_ok() {
            // The driver's MOVED line (and so the world's turn) comes before the firmware's reply.
            self.wait_for(|s| s.moves > before);
        }
        r
    }

    fn home(&mut self, timeout_ms: u64) -> Result<crate::hardware::MoveDone, BoardError> {
        if let Some(z) = &self.zone {
            z.stage_turns();
        }
        let r = self.inner.home(timeout_ms);
        if let Some(z) = &self.zone {
            z.stage_stopped();
        }
        r
    }

    fn set_servo(&mut self, angle_deg: u32) -> Result<(), BoardError> {
        if self.faults.take(Injection::Silent) {
            self.tell("silent");
            self.silenced = true;
        }
        self.inner.set_servo(angle_deg)
    }

    fn set_indicator(&mut self, on: bool) -> Result<(), BoardError> {
        self.inner.set_indicator(on)
    }

    fn inputs(&mut self) -> Result<Inputs, BoardError> {
        self.inner.inputs()
    }

    fn stop(&mut self) -> Result<crate::hardware::StopDone, BoardError> {
        self.inner.stop()
    }

    fn reconnect(&mut self) -> Result<String, BoardError> {
        if self.unplugged {
            // The operator plugs the cable back in: a new pseudo-terminal appears.
            let known = lock(&self.state.0).ptys.len();
            self.tell("replug");
            self.wait_for(|s| s.ptys.len() > known);
            if let Some(p) = lock(&self.state.0).ptys.last().cloned() {
                self.inner.set_path(&p);
            }
            self.unplugged = false;
        }
        if self.silenced {
            // The operator resets the board.
            self.tell("talk");
            self.silenced = false;
        }
        self.inner.reconnect().map(|v| format!("{v} (simulated)"))
    }

    fn silent_for(&self) -> Option<Duration> {
        self.inner.silent_for()
    }

    fn stopper(&self) -> crate::hardware::BoardStopper {
        self.inner.stopper()
    }

    fn gate(&self) -> crate::hardware::MotionGate {
        self.inner.gate()
    }

    fn set_gate(&mut self, gate: crate::hardware::MotionGate) {
        self.inner.set_gate(gate)
    }

    fn reset(&mut self) -> Result<String, BoardError> {
        self.inner.reset()
    }

    fn watch_chain(&mut self, listener: std::sync::mpsc::Sender<bool>) {
        self.inner.watch_chain(listener)
    }
}

impl SimBoard {
    /// The emergency-stop chain opens (true: a mushroom button pressed) or closes again.
    pub fn set_chain(&mut self, open: bool) {
        self.tell(if open { "chain-open" } else { "chain-close" });
    }
}

impl Drop for SimBoard {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.stdin.flush();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
