//! The controller thread. It alone touches the devices and the database; everything else talks to
//! it through [`Command`]s and [`Event`]s (and presses [`EmergencyStop`], which acts from the
//! pressing thread). See the module documentation of [`crate::station`] for the cycle.
//!
//! A cycle is a chain of named steps ([`Controller::cycle`]): load → capture → classify the cube
//! at point 2 → turn (and analyse point 1 meanwhile) → robot half-turn with pick and place →
//! account for the cube that dropped. A step that fails raises a fault and returns [`Stop`]; every
//! database error on the way a cube is accounted for is such a fault, never a silently wrong count.

use super::carousel::{cube_label, did_not_roll, Carousel, CubeRef, FaceResult, Occupant};
use super::carousel::{LOAD_POSITION, POINT1_POSITION, POINT2_POSITION};
use super::config::StationConfig;
use super::db::{Classification, Database, DbError, FaceRow};
use super::devices::Devices;
use super::estop::{EmergencyStop, EstopReport};
use super::geometry::station_face;
use super::hooks::Truths;
use super::lease::Lease;
use super::record::{plan_destination, Destination, Detour, FaultKind};
use super::{Command, CycleTiming, Event, Mode};
use crate::analysis::{analyze_face, AnalysisConfig};
use crate::batch::{apply_calibration, Placement};
use crate::calibration::Calibration;
use crate::classify::{classify, Criteria, FaceRecord, Reason, Verdict};
use crate::config::load_or_default;
use crate::frame::Frame;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum StationError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Calibration(#[from] crate::calibration::CalibrationError),
    #[error(transparent)]
    Db(#[from] DbError),
    #[error(transparent)]
    Lease(#[from] super::lease::LeaseError),
    #[error("robot arm: cannot open the emergency-stop connection: {0}")]
    Arm(#[from] crate::hardware::xarm::ArmError),
    #[error("cannot start the controller thread: {0}")]
    Thread(std::io::Error),
}

/// A running station: its command and event channels and its thread.
pub struct Station {
    pub commands: Sender<Command>,
    pub events: Receiver<Event>,
    estop: EmergencyStop,
    thread: Option<JoinHandle<()>>,
}

/// Called after every event (a GUI passes its repaint request).
pub type Waker = Box<dyn Fn() + Send>;

/// Sends events and wakes the client.
struct EventSender {
    tx: Sender<Event>,
    waker: Option<Waker>,
}

impl EventSender {
    fn send(&self, e: Event) {
        let _ = self.tx.send(e);
        if let Some(w) = &self.waker {
            w();
        }
    }
}

impl Station {
    pub fn send(&self, c: Command) {
        let _ = self.commands.send(c);
    }

    /// EMERGENCY STOP from the calling thread: stops the board's move and the arm at once, then
    /// faults the station (see [`EmergencyStop`]).
    pub fn emergency_stop(&self) -> EstopReport {
        self.estop.press()
    }

    /// A handle for pressing EMERGENCY STOP from another thread.
    pub fn emergency_stop_handle(&self) -> EmergencyStop {
        self.estop.clone()
    }

    /// Waits for the controller thread to end (after Stop).
    pub fn join(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Station {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            let _ = self.commands.send(Command::Stop);
            let _ = t.join();
        }
    }
}

/// Takes the database's lease, opens it (recovering what a crashed run left), starts a run and the
/// controller thread.
pub fn spawn(cfg: StationConfig, devices: Devices, db_path: &Path) -> Result<Station, StationError> {
    spawn_with_waker(cfg, devices, db_path, None)
}

/// As [`spawn`], with a function called after every event.
pub fn spawn_with_waker(
    cfg: StationConfig,
    mut devices: Devices,
    db_path: &Path,
    waker: Option<Waker>,
) -> Result<Station, StationError> {
    let (analysis, criteria, calibration) = load_analysis_files(&cfg.analysis)?;
    let lease = Lease::acquire(db_path)?;
    let mut db = Database::open_with_timeout(db_path, Duration::from_millis(cfg.storage.busy_timeout_ms))?;
    db.claim_station(&cfg.station.name)?;
    let recovered = db.recover(&lease)?;
    let config_json = serde_json::to_string(&cfg).unwrap_or_default();
    let run = db.start_run(devices.mode, &config_json, &lease.owner.to_string())?;
    let (cmd_tx, cmd_rx) = mpsc::channel();
    let (ev_tx, ev_rx) = mpsc::channel();
    let ev_tx = EventSender { tx: ev_tx, waker };
    if !recovered.is_empty() {
        ev_tx.send(Event::Recovered { labels: recovered });
    }
    let board_abort = Arc::new(AtomicBool::new(false));
    devices.board.set_abort(board_abort.clone());
    let arm_stop = match devices.arm.as_ref() {
        Some(a) => Some(Arc::new(Mutex::new(a.second_connection()?))),
        None => None,
    };
    let estop = EmergencyStop { board_abort: board_abort.clone(), arm: arm_stop, commands: cmd_tx.clone() };
    let controller = Controller {
        cfg,
        analysis,
        criteria,
        calibration,
        dev: devices,
        db,
        _lease: lease,
        events: ev_tx,
        run,
        seq: 0,
        cycle: 0,
        carousel: Carousel::default(),
        mode: Mode::Ready,
        board_version: String::new(),
        unsorted: Vec::new(),
        pending_load: None,
        second_pass_next: None,
        estop: board_abort,
        half_done: false,
        arm_cube: None,
        arm_slot: None,
        box_full_for: None,
        acknowledged: 0,
    };
    let thread = std::thread::Builder::new()
        .name("station-controller".into())
        .spawn(move || controller.run(cmd_rx))
        .map_err(StationError::Thread)?;
    Ok(Station { commands: cmd_tx, events: ev_rx, estop, thread: Some(thread) })
}

/// The analysis parameters, the criteria and the calibration (none when its path is empty) the
/// configuration names.
pub fn load_analysis_files(
    files: &super::config::AnalysisFiles,
) -> Result<(AnalysisConfig, Criteria, Option<Calibration>), StationError> {
    let analysis = load_or_default(&files.analysis, AnalysisConfig::load)?;
    let criteria = load_or_default(&files.criteria, Criteria::load)?;
    let calibration = if files.calibration.as_os_str().is_empty() {
        None
    } else {
        Some(Calibration::load(&files.calibration, Some((6, 8)))?)
    };
    Ok((analysis, criteria, calibration))
}

/// A step raised a fault; the cycle ends there.
struct Stop;

type Step<T> = Result<T, Stop>;

/// The cube at point 2 once classified: what the turn and the drop need.
struct Point2 {
    archive: Option<Archive>,
    /// Robot mode: the cube the arm is to pick and its slot.
    pick: Option<(i64, String, u8)>,
}

struct Controller {
    cfg: StationConfig,
    analysis: AnalysisConfig,
    criteria: Criteria,
    calibration: Option<Calibration>,
    dev: Devices,
    db: Database,
    /// Held for the controller's life: no other station writes this database.
    _lease: Lease,
    events: EventSender,
    run: i64,
    seq: u64,
    cycle: u64,
    carousel: Carousel,
    mode: Mode,
    board_version: String,
    /// Cubes that reached their destination while the database could not record it.
    unsorted: Vec<(i64, String, Destination)>,
    /// With the second-pass queue row it answers, if any.
    pending_load: Option<(crate::hardware::Loaded, Option<i64>)>,
    /// The queued cube the next load puts back for its second look.
    second_pass_next: Option<SecondPassLoad>,
    /// The board's abort flag, raised by EMERGENCY STOP.
    estop: Arc<AtomicBool>,
    /// Robot mode: the stage stands at the pick position, half way through its turn.
    half_done: bool,
    /// Robot mode: the cube the arm is picking or holding, and its slot.
    arm_cube: Option<(i64, String)>,
    arm_slot: Option<u8>,
    /// The cube whose slot was full at the last try (a second try sends it to the defective box).
    box_full_for: Option<i64>,
    /// AcknowledgeFault commands processed.
    acknowledged: u64,
}

/// A queued cube the operator puts back on the load platform for its second look.
struct SecondPassLoad {
    queue_id: i64,
    label: String,
    /// What the loader said of it the first time.
    tag: Option<String>,
}

/// Analyses one frame and applies the calibration of its configuration.
pub fn analyse_frame(
    frame: &Frame,
    camera: usize,
    platform: usize,
    cfg: &AnalysisConfig,
    calibration: Option<&Calibration>,
) -> FaceResult {
    let face = station_face(camera);
    match analyze_face(frame, cfg) {
        Ok(mut m) => {
            let (result, raw_mm, status) = match calibration {
                None => (Ok(m), None, "ok".to_string()),
                Some(cal) => {
                    let placement =
                        Placement { camera: Some(camera), platform: Some(platform), orientation: Some(m.orientation) };
                    match apply_calibration(&mut m, placement, cal) {
                        Ok(raw) => (Ok(m), Some(raw), "ok".to_string()),
                        Err(e) => (Err(e), None, "not_calibrated".to_string()),
                    }
                }
            };
            FaceResult { face, camera, platform, result, raw_mm, status, truth_mm: None }
        }
        Err(e) => FaceResult {
            face,
            camera,
            platform,
            result: Err(e.to_string()),
            raw_mm: None,
            status: e.kind().into(),
            truth_mm: None,
        },
    }
}

/// Longer side of the previews sent with captured frames.
pub const PREVIEW_SIDE_PX: usize = 480;

/// One camera's capture: the frame and its preview, or the error.
type Shot = (usize, Result<(Frame, crate::frame::Preview), crate::hardware::CameraError>);

/// The frames of one capture, by camera.
type Frames = Vec<(usize, Arc<Frame>)>;

/// A cube's frames to save: its database id, label and frames by camera.
type Archive = (i64, String, Vec<(usize, Arc<Frame>)>);

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

/// The database rows of a cube's analysed faces.
fn face_rows<'a>(faces: impl Iterator<Item = &'a FaceResult>) -> Vec<FaceRow> {
    faces
        .map(|f| {
            let m = f.result.as_ref().ok();
            FaceRow {
                face: f.face,
                camera: f.camera,
                platform: f.platform,
                orientation: m.map(|m| m.orientation),
                status: f.status.clone(),
                reason: f.result.as_ref().err().cloned().unwrap_or_default(),
                values_mm: m.map(|m| [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm]),
                raw_mm: f.raw_mm,
                p_bump: m.map(|m| m.p_bump),
                hole_d_mm: m.map(|m| m.hole_d_mm),
                tilt_rad: m.map(|m| m.tilt_rad),
                image: None,
            }
        })
        .collect()
}

impl Controller {
    fn send(&self, e: Event) {
        self.events.send(e);
    }

    /// An event for the record and the clients. Events are the station's log, not its accounting:
    /// a failed write is reported but does not stop the station.
    fn log(&self, kind: &str, text: &str) {
        if let Err(e) = self.db.event(Some(self.run), self.dev.clock.elapsed().as_millis() as u64, kind, text) {
            tracing::warn!("cannot record event {kind}: {e}");
        }
        self.send(Event::Log { text: text.to_string() });
    }

    fn status(&self) {
        self.send(Event::Status {
            mode: self.mode.clone(),
            run: self.run,
            cycle: self.cycle,
            board: self.board_version.clone(),
            carousel: self.carousel.labels_by_position(),
            acknowledged: self.acknowledged,
            second_pass_next: self.second_pass_next.as_ref().map(|s| s.label.clone()),
        });
    }

    fn send_counts(&self) {
        match self.db.counts(Some(self.run)) {
            Ok(c) => self.send(Event::Counts(c)),
            Err(e) => tracing::warn!("cannot count the run's cubes: {e}"),
        }
    }

    fn run(mut self, rx: Receiver<Command>) {
        match self.dev.board.version() {
            Ok(v) => {
                self.board_version = v;
                let text = format!("run {} started: board {}", self.run, self.board_version);
                self.log("start", &text);
            }
            Err(e) => self.fault(FaultKind::Board, &e.to_string(), true),
        }
        if let Err(e) = self.dev.board.set_servo(self.rest_deg()) {
            if !matches!(self.mode, Mode::Faulted { .. }) {
                self.fault(FaultKind::Board, &e.to_string(), true);
            }
        }
        if let Some(arm) = self.dev.arm.as_mut() {
            match super::robot::prepare(arm, &self.cfg.robot) {
                Ok(()) => {
                    let v = arm.version.clone();
                    self.log("arm", &format!("arm ready: {v}"));
                }
                Err(e) => self.fault(FaultKind::Arm, &e.to_string(), true),
            }
        }
        self.status();
        self.send_counts();
        while let Ok(cmd) = rx.recv() {
            match cmd {
                Command::Trigger { load } => match &self.mode {
                    Mode::Ready => self.cycle(load),
                    Mode::Paused => self.send(Event::Refused { why: "paused: resume first".into() }),
                    Mode::Faulted { kind, .. } => {
                        self.send(Event::Refused { why: format!("{kind} fault: acknowledge it first") })
                    }
                    m => self.send(Event::Refused { why: format!("not ready ({m:?})") }),
                },
                Command::Pause if self.mode == Mode::Ready => self.mode = Mode::Paused,
                Command::Resume if self.mode == Mode::Paused => self.mode = Mode::Ready,
                Command::Pause | Command::Resume => {}
                Command::AcknowledgeFault => {
                    self.acknowledged += 1;
                    self.acknowledge()
                }
                Command::EmergencyStop(report) => self.emergency_stopped(report),
                Command::Home => {
                    self.home("taken off the carousel at a Home command: reinspect");
                }
                Command::CheckArm => match (&self.mode, self.dev.arm.as_mut()) {
                    (Mode::Ready | Mode::Paused, Some(arm)) => {
                        for (step, result) in super::robot::check(arm) {
                            self.send(Event::ArmCheck { step, result });
                        }
                    }
                    (_, None) => self.send(Event::Refused { why: "no arm: robot mode is off".into() }),
                    (m, _) => self.send(Event::Refused { why: format!("the arm check needs an idle station ({m:?})") }),
                },
                Command::HeldCubeWas(where_, by) => self.held_cube_was(where_, &by),
                Command::ReplaceBox { by } => {
                    let before = self.db.slot_counts().map(|c| c.iter().sum::<u32>());
                    let r = before.and_then(|n| {
                        self.db.reset_slots()?;
                        self.db.audit(
                            &by,
                            crate::station::record::AuditAction::BoxReplaced,
                            "48-slot box",
                            &format!("{n} cubes in the slots"),
                            "empty",
                        )
                    });
                    match r {
                        Ok(()) => {
                            self.box_full_for = None;
                            self.log("box_replaced", "an empty 48-slot sorting box was put in: slot counts reset")
                        }
                        Err(e) => self.fault(FaultKind::Database, &e.to_string(), true),
                    }
                }
                Command::Inject(k) => match self.dev.sim.as_ref().map(|s| s.inject(k)) {
                    Some(Ok(())) => self.log("inject", &format!("simulated fault armed: {k}")),
                    Some(Err(why)) => self.send(Event::Refused { why }),
                    None => {
                        self.send(Event::Refused { why: "fault injection exists on the simulated station only".into() })
                    }
                },
                Command::SecondPassNext { label } => self.second_pass_next(label),
                Command::Reload(new) => self.reload(*new),
                Command::Stop => break,
            }
            self.status();
        }
        self.finish();
    }

    fn rest_deg(&self) -> u32 {
        match self.cfg.valve.rest.as_str() {
            "acceptable" => self.cfg.valve.acceptable_deg,
            "defective" => self.cfg.valve.defective_deg,
            _ => self.cfg.valve.reinspect_deg,
        }
    }

    fn fault(&mut self, kind: FaultKind, text: &str, state_known: bool) {
        if let Err(e) = self.db.fault(Some(self.run), self.cycle + 1, kind, text, state_known) {
            // A database that refuses writes cannot record its own fault; the clients are told.
            tracing::warn!("cannot record the {kind} fault: {e}");
        }
        self.mode = Mode::Faulted { kind, text: text.into(), state_known };
        tracing::info!("cycle {}: {kind} fault: {text}", self.cycle + 1);
        self.send(Event::Fault { cycle: self.cycle + 1, kind, text: text.into(), state_known });
        self.send_counts();
    }

    /// Raises a fault and ends the step.
    fn stop(&mut self, kind: FaultKind, text: &str, state_known: bool) -> Stop {
        self.fault(kind, text, state_known);
        Stop
    }

    fn db_stop(&mut self, e: DbError, state_known: bool) -> Stop {
        self.stop(FaultKind::Database, &e.to_string(), state_known)
    }

    fn emergency_stopped(&mut self, report: EstopReport) {
        // A move in progress was already stopped through the abort flag, the arm by the press.
        let board = self.dev.board.stop();
        self.estop.store(false, Ordering::SeqCst);
        let mut text = format!("the operator pressed EMERGENCY STOP: {}", report.line());
        if let Err(e) = board {
            text.push_str(&format!("; the board did not confirm STOP: {e}"));
        }
        self.log("emergency_stop", &text);
        self.send(Event::EmergencyStopped(report));
        // Whatever fault the stop caused in the cycle in progress, the station now stands in an
        // emergency stop with the stage position unknown.
        self.fault(FaultKind::EmergencyStop, &text, false);
    }

    /// One cycle; on a fault the mode becomes Faulted and the cycle can be triggered again after
    /// acknowledgement (what was done is not redone: the loaded cube stays loaded).
    fn cycle(&mut self, load: bool) {
        if self.estop.load(Ordering::SeqCst) {
            return;
        }
        self.mode = Mode::Busy;
        // `cycle` counts completed cycles; events of this one carry the next number, also when it
        // is triggered again after a fault.
        let t0 = Instant::now();
        let Ok(timing) = self.cycle_steps(load, t0) else { return };
        self.mode = Mode::Ready;
        self.cycle += 1;
        self.send(Event::CycleDone { cycle: self.cycle, timing });
        self.send_counts();
    }

    fn cycle_steps(&mut self, load: bool, t0: Instant) -> Step<CycleTiming> {
        if load {
            self.load_cube()?;
        }
        let (frames, truths) = self.capture()?;
        let t_captured = Instant::now();
        let point2 = self.classify_point2(&frames, &truths)?;
        let t_motion = Instant::now();
        let robot_mode = self.dev.arm.is_some();
        let op = if robot_mode { self.cfg.board.half_step_op } else { self.cfg.board.step_op };
        let moved = self.turn_and_analyse_point1(op, &frames, &truths, point2.archive);
        let t_moved = Instant::now();
        if let Err(e) = moved {
            let kind = match e {
                crate::hardware::BoardError::Refused { code: 4, .. } => FaultKind::Move,
                _ => FaultKind::Board,
            };
            return Err(self.stop(kind, &format!("during the move: {e}"), false));
        }
        let placed = if robot_mode {
            self.half_done = true;
            self.robot_half(point2.pick)?
        } else {
            None
        };
        self.account_for_drop(placed)?;
        Ok(CycleTiming {
            trigger_to_motion_ms: ms(t_motion - t0),
            capture_ms: ms(t_captured - t0),
            capture_to_verdict_ms: ms(t_motion - t_captured),
            move_ms: ms(t_moved - t_motion),
            cycle_ms: ms(t0.elapsed()),
        })
    }

    /// A saved configuration: the live keys (and the analysis files, read again) are taken on
    /// between cycles; the keys that need a restart are named. Nothing changes when a file the new
    /// configuration names does not load.
    fn reload(&mut self, new: StationConfig) {
        let changes = match crate::config::changes(&self.cfg, &new) {
            Ok(c) => c,
            Err(e) => return self.send(Event::Refused { why: format!("reload: {e}") }),
        };
        let (analysis, criteria, calibration) = match load_analysis_files(&new.analysis) {
            Ok(files) => files,
            Err(e) => return self.send(Event::Refused { why: format!("reload refused, nothing changed: {e}") }),
        };
        let (applied, restart): (Vec<String>, Vec<String>) =
            changes.into_iter().map(|c| c.key).partition(|k| StationConfig::is_live_key(k));
        self.cfg.apply_live(&new);
        (self.analysis, self.criteria, self.calibration) = (analysis, criteria, calibration);
        let text = format!(
            "configuration reloaded: analysis files read again{}{}",
            if applied.is_empty() { String::new() } else { format!("; applied {}", applied.join(", ")) },
            if restart.is_empty() { String::new() } else { format!("; a restart takes on {}", restart.join(", ")) }
        );
        self.log("reload", &text);
        self.send(Event::Reloaded { applied, restart });
    }

    /// Arms (or, with None, disarms) the second look of a queued cube at the next load.
    fn second_pass_next(&mut self, label: Option<String>) {
        let Some(label) = label else {
            if let Some(s) = self.second_pass_next.take() {
                self.log("second_pass", &format!("{}: no longer loaded at the next trigger", s.label));
            }
            return;
        };
        match self.db.waiting_second_look(&label) {
            Ok(Some((queue_id, tag))) => {
                self.log(
                    "second_pass",
                    &format!("{label}: put it on the load platform; the next trigger measures it again"),
                );
                self.second_pass_next = Some(SecondPassLoad { queue_id, label, tag });
            }
            Ok(None) => self.send(Event::Refused { why: format!("{label} is not waiting in the second-pass queue") }),
            Err(e) => self.send(Event::Refused { why: format!("cannot read the second-pass queue: {e}") }),
        }
    }

    /// Step 1: a cube onto the platform at the load position (when it is empty), recorded at once.
    fn load_cube(&mut self) -> Step<()> {
        if self.carousel.at(LOAD_POSITION).is_some() {
            return Ok(());
        }
        let platform = self.carousel.platform_at(LOAD_POSITION);
        // A cube loaded in a cycle whose database write failed is still on the platform.
        let (l, remeasures) = match self.pending_load.take() {
            Some(pending) => pending,
            None => match self.second_pass_next.take() {
                Some(s) => match self.dev.loader.load_again(platform, s.tag.as_deref()) {
                    Some(l) => {
                        self.log("second_pass", &format!("{} loaded again for its second look", s.label));
                        (l, Some(s.queue_id))
                    }
                    None => {
                        let text =
                            format!("{}: the loader cannot put it back; it stays in the second-pass queue", s.label);
                        self.send(Event::Refused { why: text });
                        return Ok(());
                    }
                },
                None => match self.dev.loader.load(platform) {
                    Some(l) => (l, None),
                    None => return Ok(()),
                },
            },
        };
        let seq = self.seq + 1;
        let label = cube_label(self.run, seq);
        match self.db.insert_cube(self.run, seq, &label, platform, l.tag.as_deref(), l.truth) {
            Ok(db_id) => {
                self.seq = seq;
                let cube = CubeRef {
                    db_id,
                    run: self.run,
                    seq,
                    label,
                    platform,
                    tag: l.tag.clone(),
                    truth: l.truth,
                    remeasures,
                };
                let occupant = Occupant { cube, point1: Vec::new(), frames: Vec::new(), planned: None };
                if !self.carousel.put(LOAD_POSITION, occupant) {
                    return Err(self.stop(FaultKind::Carousel, "load platform already occupied", true));
                }
                Ok(())
            }
            Err(e) => {
                self.pending_load = Some((l, remeasures));
                Err(self.db_stop(e, true))
            }
        }
    }

    /// Step 2: both imaging points at once (only the cameras whose point has a cube).
    fn capture(&mut self) -> Step<(Frames, Truths)> {
        let p1 = self.carousel.at(POINT1_POSITION).is_some();
        let p2 = self.carousel.at(POINT2_POSITION).is_some();
        let mut frames: Vec<(usize, Arc<Frame>)> = Vec::new();
        if p1 || p2 {
            let want = |camera: usize| if camera <= 3 { p1 } else { p2 };
            let shots: Vec<Shot> = std::thread::scope(|s| {
                let handles: Vec<_> = self
                    .dev
                    .cameras
                    .iter_mut()
                    .enumerate()
                    .filter(|(i, _)| want(i + 1))
                    .map(|(i, cam)| {
                        (
                            i + 1,
                            s.spawn(move || {
                                cam.capture().map(|f| {
                                    let p = f.preview(PREVIEW_SIDE_PX);
                                    (f, p)
                                })
                            }),
                        )
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|(c, h)| {
                        let r = h.join().unwrap_or_else(|_| {
                            Err(crate::hardware::CameraError::Failed {
                                camera: c,
                                source_name: String::new(),
                                message: "capture thread panicked".into(),
                            })
                        });
                        (c, r)
                    })
                    .collect()
            });
            let mut previews = Vec::new();
            for (camera, r) in shots {
                match r {
                    Ok((f, p)) => {
                        frames.push((camera, Arc::new(f)));
                        previews.push((camera, Arc::new(p)));
                    }
                    Err(e) => {
                        let kind = if matches!(e, crate::hardware::CameraError::Black { .. }) {
                            FaultKind::BlackFrame
                        } else {
                            FaultKind::Camera
                        };
                        return Err(self.stop(kind, &e.to_string(), true));
                    }
                }
            }
            self.send(Event::FramesCaptured { cycle: self.cycle + 1, frames: frames.clone(), previews });
        }
        let truths = self.dev.sim.as_ref().map(|s| s.last_truths()).unwrap_or([None; 7]);
        Ok((frames, truths))
    }

    /// Step 3: the cube at point 2 — analyse its three faces, classify it with its point-1 faces,
    /// plan its destination, commit, set the valve. Only this stands between capture and motion.
    fn classify_point2(&mut self, frames: &[(usize, Arc<Frame>)], truths: &Truths) -> Step<Point2> {
        let Some(occ) = self.carousel.at(POINT2_POSITION).cloned() else {
            return Ok(Point2 { archive: None, pick: None });
        };
        let platform = occ.cube.platform;
        let p2_faces: Vec<FaceResult> = frames
            .par_iter()
            .filter(|(c, _)| *c >= 4)
            .map(|(c, f)| {
                let mut r = analyse_frame(f, *c, platform, &self.analysis, self.calibration.as_ref());
                r.truth_mm = truths[*c];
                r
            })
            .collect();
        for f in &p2_faces {
            self.send(Event::FaceAnalysed {
                cycle: self.cycle + 1,
                label: occ.cube.label.clone(),
                face: Box::new(f.clone()),
            });
        }
        let no_roll = did_not_roll(&occ.point1, &p2_faces, self.cfg.analysis.same_face_um / 1000.0);
        let faces: Vec<&FaceResult> =
            if no_roll { occ.point1.iter().collect() } else { occ.point1.iter().chain(p2_faces.iter()).collect() };
        let records: Vec<FaceRecord> = faces
            .iter()
            .map(|f| FaceRecord { face: f.face, camera: Some(f.camera), result: f.result.clone() })
            .collect();
        let mut result = classify(&occ.cube.label, &records, &self.criteria, occ.cube.remeasures.is_some());
        if no_roll {
            result.reasons.retain(|r| r.key != "missing_face");
            result.reasons.push(Reason {
                verdict: Verdict::Reinspect,
                key: "no_roll".into(),
                text: "did not roll between the imaging points: point 2 saw faces 1–3 again".into(),
            });
            result.verdict = result.verdict.max(Verdict::Reinspect);
            result.category = None;
        }
        let verdict = result.verdict;
        let robot_mode = self.dev.arm.is_some();
        let (mut destination, mut detour) = plan_destination(verdict, result.category, no_roll, robot_mode);
        if let Destination::Slot(c) = destination {
            let n = match self.db.slot_count(c) {
                Ok(n) => n,
                Err(e) => return Err(self.db_stop(e, true)),
            };
            if n >= self.cfg.robot.slot_capacity {
                if self.box_full_for != Some(occ.cube.db_id) {
                    self.box_full_for = Some(occ.cube.db_id);
                    let text = format!(
                        "slot {c} holds {n} cubes and is full: put in an empty sorting box (Replace box), then acknowledge"
                    );
                    return Err(self.stop(FaultKind::BoxFull, &text, true));
                }
                // Acknowledged without a new box: this cube is not picked.
                (destination, detour) = (Destination::Box(Verdict::Defective), Some(Detour::SlotFull));
            }
        }
        self.box_full_for = None;
        let pick = destination.slot_number().map(|c| (occ.cube.db_id, occ.cube.label.clone(), c));
        let keep_images = verdict != Verdict::Acceptable || self.cfg.storage.save_all_images;
        let all_frames: Vec<(usize, Arc<Frame>)> =
            occ.frames.iter().cloned().chain(frames.iter().filter(|(c, _)| *c >= 4).cloned()).collect();
        let rows = face_rows(occ.point1.iter().chain(p2_faces.iter()));
        let reasons: Vec<String> = result.reasons.iter().map(|r| r.text.clone()).collect();
        let cls = Classification {
            verdict,
            reasons: reasons.join("; "),
            category: result.category,
            z_face: result.z_face,
            no_roll,
            destination,
            detour,
            remeasures: occ.cube.remeasures,
        };
        if let Err(e) = self.db.commit_classification(occ.cube.db_id, &rows, &cls) {
            return Err(self.db_stop(e, true));
        }
        if let Some(o) = self.carousel.at_mut(POINT2_POSITION) {
            o.planned = Some(destination);
        }
        self.send(Event::CubeClassified {
            label: occ.cube.label.clone(),
            result: Box::new(result),
            no_roll,
            destination,
            detour,
            truth: occ.cube.truth,
        });
        // Robot mode: the valve catches what the arm does not take, in the defective box.
        let valve_deg = match destination {
            Destination::Box(v) => self.cfg.valve_deg(v),
            Destination::Slot(_) => self.cfg.valve_deg(Verdict::Defective),
        };
        if let Err(e) = self.dev.board.set_servo(valve_deg) {
            return Err(self.stop(FaultKind::Board, &e.to_string(), true));
        }
        let archive = keep_images.then(|| (occ.cube.db_id, occ.cube.label.clone(), all_frames));
        Ok(Point2 { archive, pick })
    }

    /// Step 4: turn the stage (robot mode: half way, to the pick position); meanwhile analyse
    /// point 1 and archive images. Returns the move's result.
    fn turn_and_analyse_point1(
        &mut self,
        op: u8,
        frames: &[(usize, Arc<Frame>)],
        truths: &Truths,
        archive: Option<Archive>,
    ) -> Result<u64, crate::hardware::BoardError> {
        let timeout_ms = self.cfg.board.move_timeout_ms;
        let p1 = self.carousel.at(POINT1_POSITION).map(|o| o.cube.platform);
        let p1_platform = p1.unwrap_or(0);
        let (board, analysis, calibration) = (&mut self.dev.board, &self.analysis, self.calibration.as_ref());
        let images_root = self.cfg.storage.images.join(format!("run-{}", self.run));
        let (moved, p1_faces, saved) = std::thread::scope(|s| {
            let mover = s.spawn(move || board.move_op(op, timeout_ms));
            let p1_faces: Vec<FaceResult> = frames
                .par_iter()
                .filter(|(c, _)| *c <= 3 && p1.is_some())
                .map(|(c, f)| {
                    let mut r = analyse_frame(f, *c, p1_platform, analysis, calibration);
                    r.truth_mm = truths[*c];
                    r
                })
                .collect();
            let saved = archive.as_ref().map(|(id, label, fr)| (*id, save_images(&images_root, label, fr)));
            let moved = mover
                .join()
                .unwrap_or_else(|_| Err(crate::hardware::BoardError::Malformed("the move thread panicked".into())));
            (moved, p1_faces, saved)
        });
        if let Some((id, saved)) = saved {
            for (camera, r) in saved {
                let r = r.and_then(|path| self.db.set_face_image(id, camera, &path).map_err(|e| e.to_string()));
                if let Err(e) = r {
                    self.log("image", &e);
                }
            }
        }
        if let Some(o) = self.carousel.at(POINT1_POSITION) {
            let label = o.cube.label.clone();
            for f in &p1_faces {
                self.send(Event::FaceAnalysed {
                    cycle: self.cycle + 1,
                    label: label.clone(),
                    face: Box::new(f.clone()),
                });
            }
        }
        if let Some(o) = self.carousel.at_mut(POINT1_POSITION) {
            o.point1 = p1_faces;
            o.frames = frames.iter().filter(|(c, _)| *c <= 3).cloned().collect();
        }
        moved
    }

    /// Step 5 (robot mode), the stage at the pick position: pick the planned cube, then turn the
    /// second half while the arm places it. Returns the cube placed (id, label, slot).
    fn robot_half(&mut self, plan: Option<(i64, String, u8)>) -> Step<Option<(i64, String, u8)>> {
        let r = self.cfg.robot.clone();
        let timeout_ms = self.cfg.board.move_timeout_ms;
        let mut held = None;
        if let Some((id, label, cat)) = plan {
            let Some(arm) = self.dev.arm.as_mut() else { return Ok(None) };
            self.arm_cube = Some((id, label.clone()));
            self.arm_slot = Some(cat);
            self.events.send(Event::ArmMoving { cycle: self.cycle + 1, label: label.clone() });
            match super::robot::pick(arm, &r) {
                Ok(true) => held = Some((id, label, cat)),
                Ok(false) => {
                    self.arm_cube = None;
                    self.arm_slot = None;
                    let to = Destination::Box(Verdict::Defective);
                    let note = "not picked: suction not reached in two attempts; dropped into the defective box";
                    if let Err(e) = self.db.set_destination(id, to, Detour::SuctionNotReached, note) {
                        // The cube is still on the platform at the pick position.
                        return Err(self.db_stop(e, false));
                    }
                    if let Some(o) = self.carousel.at_mut(POINT2_POSITION) {
                        o.planned = Some(to);
                    }
                    self.log("pick", &format!("{label}: {note}"));
                }
                Err(e) => {
                    // The question first, so that a client answers it before acknowledging the fault.
                    self.send(Event::HeldCubeQuestion { label: label.clone(), slot: cat });
                    return Err(self.stop(FaultKind::Arm, &format!("picking {label}: {e}"), false));
                }
            }
        }
        let half_op = self.cfg.board.half_step_op;
        let (board, arm) = (&mut self.dev.board, self.dev.arm.as_mut());
        let (moved, placed) = std::thread::scope(|s| {
            let mover = s.spawn(move || board.move_op(half_op, timeout_ms));
            let placed = match (&held, arm) {
                (Some((_, _, cat)), Some(arm)) => Some(super::robot::place(arm, &r, *cat)),
                _ => None,
            };
            let moved = mover
                .join()
                .unwrap_or_else(|_| Err(crate::hardware::BoardError::Malformed("the move thread panicked".into())));
            (moved, placed)
        });
        if let Err(e) = moved {
            return Err(self.stop(FaultKind::Move, &format!("during the second half of the turn: {e}"), false));
        }
        self.half_done = false;
        if let Some(Err(e)) = placed {
            // The stage turned; the cube is in the gripper, in its slot or fell: the operator decides.
            let _ = self.carousel.advance();
            let (label, cat) = held.as_ref().map(|h| (h.1.clone(), h.2)).unwrap_or_default();
            self.send(Event::HeldCubeQuestion { label: label.clone(), slot: cat });
            let text = format!("placing {label} into slot {cat}: {e}; where is the cube?");
            return Err(self.stop(FaultKind::Arm, &text, false));
        }
        self.arm_cube = None;
        self.arm_slot = None;
        Ok(held)
    }

    /// Step 6: the stage completed its turn; the cube that reached the drop is in its destination
    /// (robot mode: the one the arm placed is in its slot).
    fn account_for_drop(&mut self, placed: Option<(i64, String, u8)>) -> Step<()> {
        let Some(dropped) = self.carousel.advance() else { return Ok(()) };
        let (id, label) = (dropped.cube.db_id, dropped.cube.label.clone());
        if let Some((_, _, cat)) = placed.filter(|(pid, _, _)| *pid == id) {
            return match self.db.sort_into_slot(id, cat) {
                Ok(()) => {
                    let destination = Destination::Slot(cat);
                    self.send(Event::CubeSorted { label, destination });
                    Ok(())
                }
                Err(e) => {
                    self.unsorted.push((id, label, Destination::Slot(cat)));
                    Err(self.db_stop(e, true))
                }
            };
        }
        // A cube dropping without a committed verdict (it never reached point 2 classified) would be
        // a controller error; it goes to reinspection, which is what the valve's rest position is.
        let destination = dropped.planned.unwrap_or(Destination::Box(Verdict::Reinspect));
        match self.db.mark_sorted(id) {
            Ok(()) => {
                self.send(Event::CubeSorted { label, destination });
                Ok(())
            }
            Err(e) => {
                self.unsorted.push((id, label, destination));
                Err(self.db_stop(e, true))
            }
        }
    }

    /// The operator says where the cube the arm was handling ended up.
    fn held_cube_was(&mut self, where_: super::HeldCube, by: &super::access::Actor) {
        let Some((id, label)) = self.arm_cube.clone() else { return };
        let slot = self.arm_slot;
        let r = match (where_, slot) {
            (super::HeldCube::InSlot, Some(cat)) => self
                .db
                .sort_into_slot(id, cat)
                .map(|()| Event::CubeSorted { label: label.clone(), destination: Destination::Slot(cat) }),
            _ => {
                let n = "the arm faulted while handling it; the operator took it out for reinspection";
                self.db.flag(id, n).map(|()| Event::CubeFlagged { label: label.clone(), note: n.into() })
            }
        };
        let r = r.and_then(|ev| {
            let after = match &ev {
                Event::CubeSorted { destination, .. } => format!("in {destination}"),
                _ => "taken out for reinspection".to_string(),
            };
            self.db
                .audit(
                    by,
                    crate::station::record::AuditAction::FaultAcknowledged,
                    &label,
                    "held by the arm at a fault",
                    &after,
                )
                .map(|()| ev)
        });
        match r {
            Ok(ev) => {
                self.arm_cube = None;
                self.arm_slot = None;
                let _ = self.carousel.clear_where(|o| o.cube.db_id == id);
                self.send(ev);
            }
            // The question stays open: answered again after the database is back.
            Err(e) => self.fault(FaultKind::Database, &e.to_string(), false),
        }
    }

    fn acknowledge(&mut self) {
        let Mode::Faulted { kind, state_known, .. } = self.mode.clone() else {
            return;
        };
        if matches!(kind, FaultKind::Arm | FaultKind::EmergencyStop) {
            if let Some(arm) = self.dev.arm.as_mut() {
                let mut r = super::robot::prepare(arm, &self.cfg.robot);
                if matches!(
                    r,
                    Err(crate::hardware::xarm::ArmError::Io(_) | crate::hardware::xarm::ArmError::Timeout { .. })
                ) {
                    // The connection was lost: connect again.
                    r = arm.reconnect().and_then(|_| super::robot::prepare(arm, &self.cfg.robot));
                }
                if let Err(e) = r {
                    return self.fault(FaultKind::Arm, &format!("still in error: {e}"), state_known);
                }
            }
        }
        if matches!(kind, FaultKind::Board | FaultKind::Move | FaultKind::EmergencyStop) {
            match self.dev.board.reconnect() {
                Ok(v) => self.board_version = v,
                Err(e) => return self.fault(FaultKind::Board, &format!("still not answering: {e}"), state_known),
            }
        }
        let pending = std::mem::take(&mut self.unsorted);
        for (i, (id, label, destination)) in pending.iter().enumerate() {
            let r = match destination {
                Destination::Slot(c) => self.db.sort_into_slot(*id, *c),
                Destination::Box(_) => self.db.mark_sorted(*id),
            };
            match r {
                Ok(()) => self.send(Event::CubeSorted { label: label.clone(), destination: *destination }),
                Err(e) => {
                    self.unsorted.extend(pending[i..].iter().cloned());
                    return self.fault(FaultKind::Database, &e.to_string(), state_known);
                }
            }
        }
        if let Err(e) = self.db.acknowledge_faults(Some(self.run)) {
            return self.fault(FaultKind::Database, &e.to_string(), state_known);
        }
        self.log("acknowledge", &format!("{kind} fault acknowledged"));
        self.mode = Mode::Ready;
        if !state_known {
            self.home(&format!("on the carousel when the {kind} fault left the stage position unknown: reinspect"));
        }
        self.send_counts();
    }

    /// Clears the carousel (every cube flagged for reinspection) and waits for the driver's READY.
    /// Each cube is flagged in the database before the operator is told to take it off; a database
    /// error leaves the rest on the carousel and faults the station.
    fn home(&mut self, note: &str) {
        if let Err(e) = self.dev.board.stop() {
            tracing::info!("STOP before homing: {e}");
        }
        if let Some((id, label)) = self.arm_cube.clone() {
            let n = "in the arm's gripper (or dropped) at an arm fault: the operator took it for reinspection";
            if let Err(e) = self.db.flag(id, n) {
                return self.fault(FaultKind::Database, &e.to_string(), false);
            }
            self.arm_cube = None;
            self.arm_slot = None;
            self.send(Event::CubeFlagged { label, note: n.to_string() });
            // Not flagged again below.
            self.carousel.clear_where(|o| o.cube.db_id == id);
        }
        let ids: Vec<(i64, String)> = self.carousel.occupants().map(|o| (o.cube.db_id, o.cube.label.clone())).collect();
        for (id, label) in ids {
            if let Err(e) = self.db.flag(id, note) {
                return self.fault(FaultKind::Database, &e.to_string(), false);
            }
            self.carousel.clear_where(|o| o.cube.db_id == id);
            self.send(Event::CubeFlagged { label, note: note.to_string() });
        }
        self.dev.loader.clear_carousel();
        if self.half_done {
            // Robot mode, stopped at the pick position: finish the turn with the carousel empty.
            let _ = self.wait_ready();
            match self.dev.board.move_op(self.cfg.board.half_step_op, self.cfg.board.move_timeout_ms) {
                Ok(_) => {
                    self.half_done = false;
                    let _ = self.carousel.advance();
                }
                Err(e) => return self.fault(FaultKind::Move, &format!("finishing the half turn: {e}"), false),
            }
        }
        if let Some(arm) = self.dev.arm.as_mut() {
            if let Err(e) = arm.set_vacuum(false) {
                return self.fault(FaultKind::Arm, &format!("switching the vacuum off: {e}"), true);
            }
        }
        if let Err((kind, why)) = self.wait_ready() {
            let text = if kind == FaultKind::Move { format!("after homing: {why}") } else { why };
            return self.fault(kind, &text, true);
        }
        if let Err(e) = self.dev.board.set_servo(self.rest_deg()) {
            return self.fault(FaultKind::Board, &e.to_string(), true);
        }
        self.log("home", "carousel cleared, driver ready");
    }

    /// Waits (up to 10 s of station time) for the driver's READY without ALARM; otherwise the
    /// fault kind and why.
    fn wait_ready(&mut self) -> Result<(), (FaultKind, String)> {
        let deadline = Instant::now() + self.dev.clock.to_wall(Duration::from_secs(10)) + Duration::from_secs(1);
        loop {
            match self.dev.board.inputs() {
                Ok(i) if i.ready && !i.alarm => return Ok(()),
                Ok(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
                Ok(i) => {
                    let why = if i.alarm { "the driver signals ALARM" } else { "the driver is not READY" };
                    return Err((FaultKind::Move, why.to_string()));
                }
                Err(e) => return Err((FaultKind::Board, e.to_string())),
            }
        }
    }

    fn finish(&mut self) {
        let note = "on the carousel when the run was stopped: reinspect";
        let ids: Vec<(i64, String)> = self.carousel.occupants().map(|o| (o.cube.db_id, o.cube.label.clone())).collect();
        let mut left_on = 0;
        for (id, label) in ids {
            match self.db.flag(id, note) {
                Ok(()) => self.send(Event::CubeFlagged { label, note: note.into() }),
                Err(e) => {
                    // Stays `on_carousel`/`classified`: the next station on this database flags it.
                    left_on += 1;
                    self.send(Event::Log { text: format!("{label}: cannot flag it at the end of the run: {e}") });
                }
            }
        }
        if self.carousel.occupied() > 0 {
            self.dev.loader.clear_carousel();
        }
        self.carousel.clear();
        let ended = if left_on == 0 { self.db.end_run(self.run).err() } else { None };
        if let Some(e) = ended {
            self.send(Event::Log { text: format!("cannot end run {}: {e}", self.run) });
        }
        self.mode = Mode::Stopped;
        let counts = match self.db.counts(Some(self.run)) {
            Ok(c) => Some(c),
            Err(e) => {
                self.send(Event::Log { text: format!("cannot count run {}: {e}", self.run) });
                None
            }
        };
        self.send(Event::Stopped { run: self.run, counts });
    }
}

/// Writes a cube's frames as PNG under `root/LABEL/`; returns the path per camera.
fn save_images(root: &Path, label: &str, frames: &[(usize, Arc<Frame>)]) -> Vec<(usize, Result<String, String>)> {
    let dir: PathBuf = root.join(label);
    if let Err(e) = std::fs::create_dir_all(&dir) {
        return frames.iter().map(|(c, _)| (*c, Err(format!("{}: {e}", dir.display())))).collect();
    }
    frames
        .par_iter()
        .map(|(camera, f)| {
            let path = dir.join(format!("camera{camera}-face{}.png", station_face(*camera)));
            let r = crate::frame::write_image(f, &path, None)
                .map(|_| path.display().to_string())
                .map_err(|e| e.to_string());
            (*camera, r)
        })
        .collect()
}
