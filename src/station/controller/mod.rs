//! The controller thread. It alone touches the devices and the database; everything else talks to
//! it through [`Command`]s and [`Event`]s (and presses [`EmergencyStop`], which acts from the
//! pressing thread). See the module documentation of [`crate::station`] for the cycle.
//!
//! A cycle is a chain of named steps ([`Controller::cycle`]): load → capture → classify the cube
//! at point 2 → turn (and analyse point 1 meanwhile) → robot half-turn with pick and place →
//! account for the cube that dropped. A step that fails raises a fault and returns [`Stop`]; every
//! database error on the way a cube is accounted for is such a fault, never a silently wrong count.

mod automatic;
mod faults;
mod load;
mod measure;
mod reference;
mod sorting;
mod stop;

use load::LoadState;
pub use measure::{analyse_frame, PREVIEW_SIDE_PX};
use sorting::SortingState;

use super::{Command, CycleParts, CycleTiming, Event, Mode};
use crate::analysis::{analyze_face, AnalysisConfig};
use crate::batch::{apply_calibration, Placement};
use crate::calibration::Calibration;
use crate::classify::{classify, Criteria, FaceRecord, Reason, Verdict};
use crate::config::load_or_default;
use crate::frame::Frame;
use crate::station::carousel::{cube_label, did_not_roll, Carousel, CubeRef, FaceResult, Occupant};
use crate::station::carousel::{LOAD_POSITION, POINT1_POSITION, POINT2_POSITION};
use crate::station::config::StationConfig;
use crate::station::db::{Classification, Database, DbError, FaceRow};
use crate::station::devices::Devices;
use crate::station::estop::{EmergencyStop, EstopReport};
use crate::station::geometry::station_face;
use crate::station::hooks::Truths;
use crate::station::lease::Lease;
use crate::station::record::{plan_destination, Destination, Detour, FaultKind};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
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
    Lease(#[from] crate::station::lease::LeaseError),
    #[error("robot arm: cannot open the emergency-stop connection: {0}")]
    Arm(#[from] crate::hardware::xarm::ArmError),
    #[error("loading arm: cannot open the emergency-stop connection: {0}")]
    LoaderArm(crate::hardware::xarm::ArmError),
    #[error("cannot start the controller thread: {0}")]
    Thread(std::io::Error),
    #[error(transparent)]
    SlotBox(#[from] crate::station::geometry::BoxTooSmall),
    #[error(transparent)]
    Lens(#[from] crate::lens::LensError),
    #[error("{0} (cameras.require_calibrated_settings)")]
    CameraSettings(String),
}

/// Differences between the cameras' settings and those the calibration was taken with, one text
/// each (none without a calibration; a camera the calibration records nothing for counts only
/// when `strict`).
pub fn settings_against_calibration(
    settings: &[crate::hardware::camera::streamed::CameraSettings],
    calibration: Option<&Calibration>,
    calibration_path: &Path,
    strict: bool,
) -> Vec<String> {
    let Some(cal) = calibration else { return Vec::new() };
    let mut out = Vec::new();
    for s in settings {
        match cal.camera_settings.get(&s.camera.to_string()) {
            Some(h) if *h == s.hash => {}
            Some(h) => out.push(format!(
                "camera {}: settings {} differ from those its calibration was taken with ({h}, {})",
                s.camera,
                s.hash,
                calibration_path.display()
            )),
            None if strict => out.push(format!(
                "camera {}: {} records no settings for it (stamp them with `cubeqc cameras check --stamp {}`)",
                s.camera,
                calibration_path.display(),
                calibration_path.display()
            )),
            None => {}
        }
    }
    out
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
    let slots = cfg.robot.slot_layout(&criteria.categories)?;
    let lease = Lease::acquire(db_path)?;
    let mut db = Database::open_with_timeout(db_path, Duration::from_millis(cfg.storage.busy_timeout_ms))?;
    // One gate for every mover; it holds until the record says no stop does (`run`).
    let gate = devices.share_gate();
    let held = db.stop_status()?;
    let stop_line = held.line();
    let stop_id = match held {
        crate::station::db::StopStatus::None => None,
        crate::station::db::StopStatus::Latched(r) => {
            gate.latch();
            Some(r.id)
        }
        crate::station::db::StopStatus::ResetNotRecovered(r) => {
            gate.latch();
            gate.reset();
            Some(r.id)
        }
    };
    db.claim_station(&cfg.station.name)?;
    let recovered = db.recover(&lease)?;
    // The record keeps the configuration the run used, its secrets left out.
    let config_json = serde_json::to_string(&cfg.for_record()).unwrap_or_default();
    let run = db.start_run(devices.mode, &config_json, &lease.owner.to_string())?;
    let criteria_id = criteria.identity();
    db.record_criteria(run, &criteria_id, "start")?;
    tracing::info!("run {run}: criteria {} ({} categories)", criteria_id.fingerprint, criteria_id.categories);
    // The settings travel with the numbers: each camera's identity, backend, mode and controls.
    let settings: Vec<_> = devices.cameras.iter_mut().filter_map(|c| c.settings()).collect();
    db.record_run_cameras(run, &settings)?;
    for s in &settings {
        tracing::info!("run {run}: camera {} settings {} ({}, {})", s.camera, s.hash, s.backend, s.mode);
    }
    let strict = cfg.cameras.require_calibrated_settings;
    let differ = settings_against_calibration(&settings, calibration.as_ref(), &cfg.analysis.calibration, strict);
    if strict && !differ.is_empty() {
        db.end_run(run)?;
        return Err(StationError::CameraSettings(differ.join("; ")));
    }
    for d in &differ {
        tracing::warn!("{d}");
        db.event(Some(run), 0, "camera settings", d)?;
    }
    // What commissioning stamped per camera: its levels, focus band, view and latency.
    let mut unstamped = Vec::new();
    for s in &settings {
        let stamp = calibration.as_ref().and_then(|c| c.camera_stamps.get(&s.camera.to_string())).cloned();
        match stamp {
            Some(st) if !st.is_empty() => {
                if let Some(c) = devices.cameras.get_mut(s.camera - 1) {
                    c.set_stamp(st);
                }
            }
            _ => unstamped.push(format!(
                "camera {}: nothing stamped: run cubeqc cameras check --stamp {}",
                s.camera,
                cfg.analysis.calibration.display()
            )),
        }
    }
    if strict && !unstamped.is_empty() {
        db.end_run(run)?;
        return Err(StationError::CameraSettings(unstamped.join("; ")));
    }
    for u in &unstamped {
        tracing::warn!("{u}");
        db.event(Some(run), 0, "camera settings", u)?;
    }
    // A loader with an input box resumes at the first position the record does not account for;
    // a position left being picked waits for a lead's answer.
    let mut load = LoadState::default();
    if let Some((id, shape)) = devices.loader.input_box() {
        db.use_input_box(&id, shape)?;
        let rows = db.input_positions(&id)?;
        let accounted: Vec<_> = rows.iter().filter(|r| r.state.is_final()).map(|r| r.position).collect();
        devices.loader.skip(&accounted);
        load.question = rows.iter().find(|r| !r.state.is_final()).map(|r| (id.clone(), r.position));
    }
    let notifier =
        crate::station::notify::Notifier::new(&cfg.notify.command, Duration::from_millis(cfg.notify.timeout_ms));
    let (cmd_tx, cmd_rx) = mpsc::channel();
    let (ev_tx, ev_rx) = mpsc::channel();
    let ev_tx = EventSender { tx: ev_tx, waker };
    if !recovered.is_empty() {
        ev_tx.send(Event::Recovered { labels: recovered });
    }
    let arm_stop = match devices.arm.as_ref() {
        Some(a) => Some(Arc::new(Mutex::new(a.second_connection()?))),
        None => None,
    };
    let loader_stop = match devices.loader.emergency_connection() {
        Some(c) => Some(Arc::new(Mutex::new(c.map_err(StationError::LoaderArm)?))),
        None => None,
    };
    // The stop writes itself into the record on a connection of its own.
    let stop_record = Database::open_with_timeout(db_path, Duration::from_millis(cfg.storage.busy_timeout_ms))?;
    let estop = EmergencyStop {
        record: Some(Arc::new(Mutex::new(stop_record))),
        board: devices.board.stopper(),
        op_steps: cfg.board.op_steps,
        within: Duration::from_millis(cfg.board.stop_confirm_ms),
        arm: arm_stop,
        loader_arm: loader_stop,
        commands: cmd_tx.clone(),
    };
    // The stop chain opening (a mushroom button, the safety relay) presses EMERGENCY STOP for
    // the arms and the record; the board has already stopped the driver by itself.
    let (chain_tx, chain_rx) = mpsc::channel::<bool>();
    devices.board.watch_chain(chain_tx);
    let chain_estop = estop.clone();
    std::thread::Builder::new()
        .name("stop-chain".into())
        .spawn(move || {
            while let Ok(open) = chain_rx.recv() {
                if open {
                    tracing::warn!("the emergency-stop chain opened: {}", chain_estop.press().line());
                }
            }
        })
        .map_err(StationError::Thread)?;
    let controller = Controller {
        cfg,
        analysis,
        criteria,
        criteria_id,
        calibration,
        slots,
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
        load,
        sorting: SortingState::default(),
        acknowledged: 0,
        cameras: CameraState::default(),
        parts: CycleParts::default(),
        auto: AutoState::default(),
        notifier,
        gate,
        stop_id,
        stop_line,
    };
    let thread = std::thread::Builder::new()
        .name("station-controller".into())
        .spawn(move || controller.run(cmd_rx))
        .map_err(StationError::Thread)?;
    Ok(Station { commands: cmd_tx, events: ev_rx, estop, thread: Some(thread) })
}

/// The analysis parameters, the criteria and the calibration (none when its path is empty) the
/// configuration names.
/// The analysis file, and through it each camera's analysis with its lens file (if any).
pub fn camera_analyses(files: &crate::station::config::AnalysisFiles) -> Result<CameraAnalyses, StationError> {
    let base = load_or_default(&files.analysis, AnalysisConfig::load)?;
    let mut lenses = crate::lens::Lenses::default();
    for (i, p) in files.lenses.iter().enumerate().filter(|(_, p)| !p.as_os_str().is_empty()) {
        lenses.cameras.insert(i + 1, crate::lens::LensInUse::load(p)?);
    }
    Ok(base.through_lenses(&lenses))
}

pub fn load_analysis_files(
    files: &crate::station::config::AnalysisFiles,
) -> Result<(CameraAnalyses, Criteria, Option<Calibration>), StationError> {
    let analysis = camera_analyses(files)?;
    let criteria = load_or_default(&files.criteria, Criteria::load)?;
    let calibration = if files.calibration.as_os_str().is_empty() {
        None
    } else {
        Some(Calibration::load(&files.calibration, Some((6, 8)))?)
    };
    Ok((analysis, criteria, calibration))
}

/// The analysis of each camera's faces, through its lens: index 1‥6 by camera (0: no camera,
/// the analysis file alone).
pub type CameraAnalyses = Vec<AnalysisConfig>;

/// Automatic mode: the station cycles by itself while it is ready.
#[derive(Default)]
struct AutoState {
    on: bool,
    /// Stop automatic was asked: no more loading, the carousel is finished first.
    finishing: bool,
}

/// A step raised a fault; the cycle ends there.
struct Stop;

type Step<T> = Result<T, Stop>;

struct Controller {
    cfg: StationConfig,
    analysis: CameraAnalyses,
    criteria: Criteria,
    /// The criteria's fingerprint and text, written with every classification.
    criteria_id: crate::classify::CriteriaIdentity,
    calibration: Option<Calibration>,
    /// How the criteria's categories lie in the robot's slot box.
    slots: crate::station::geometry::SlotLayout,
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
    /// What the next load puts on the platform.
    load: LoadState,
    /// Where cubes go after point 2: the sorting arm's part of the cycle.
    sorting: SortingState,
    /// Automatic mode.
    auto: AutoState,
    /// Calls someone when the unattended station stops.
    notifier: crate::station::notify::Notifier,
    /// AcknowledgeFault commands processed.
    acknowledged: u64,
    /// The cameras' side of the cycle.
    cameras: CameraState,
    /// The cycle in progress split into work and waits.
    parts: CycleParts,
    /// The motion gate every mover passes (shared with the board and both arms).
    gate: crate::hardware::MotionGate,
    /// The record's row of the stop that holds (latched, or reset and not recovered).
    stop_id: Option<i64>,
    /// The record's stop line (`stop: …`), read again whenever the controller changes `stops`.
    stop_line: String,
}

/// What the controller keeps of its cameras between cycles.
#[derive(Clone, Debug, Default)]
pub(super) struct CameraState {
    /// Station time of the stage's last READY: frames exposed before it (plus the settle time)
    /// are not measured.
    pub(super) ready_at: Duration,
    /// The last capture's frame information, by camera.
    pub(super) infos: [Option<crate::hardware::FrameInfo>; 7],
    /// Cycles since the cameras' controls were last read back.
    pub(super) cycles_since_check: u64,
    /// Cameras that answered ENODEV or EIO, watched for at their by-path link until they are back.
    pub(super) gone: std::collections::BTreeSet<usize>,
}

/// The fault a failed move raises.
pub(super) fn move_fault(e: &crate::hardware::BoardError) -> FaultKind {
    use crate::hardware::BoardError as E;
    match e {
        E::PositionLost { .. } => FaultKind::PositionLost,
        E::Latched { .. } | E::Gate(_) | E::Refused { code: 12, .. } => FaultKind::EmergencyStop,
        E::Refused { code: 4 | 6 | 7 | 8 | 10, .. } => FaultKind::Move,
        _ => FaultKind::Board,
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

impl Controller {
    fn send(&self, e: Event) {
        self.events.send(e);
    }

    /// A command refused: its reason on screen and in the record.
    fn refuse(&self, why: &str) {
        if let Err(e) = self.db.event(Some(self.run), self.dev.clock.elapsed().as_millis() as u64, "refused", why) {
            tracing::warn!("cannot record a refusal: {e}");
        }
        self.send(Event::Refused { why: why.to_string() });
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
            second_pass_next: self.load.second_pass_next.as_ref().map(|s| s.label.clone()),
        });
        self.send_stop_view();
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
        // The record decides whether anything may move: a stop that holds there holds here.
        let may_move = !matches!(self.mode, Mode::Faulted { .. }) && self.start_from_record();
        if may_move {
            if let Err(e) = self.dev.board.set_servo(self.rest_deg()) {
                self.fault(FaultKind::Board, &e.to_string(), true);
            }
        }
        // Where the stage stands is read, never assumed: off its index, it is homed first.
        if may_move && !matches!(self.mode, Mode::Faulted { .. }) {
            match self.dev.board.inputs() {
                Ok(i) if i.at_index => {}
                Ok(_) => match self.home_stage() {
                    Ok(()) => self.log("home", "the stage was off its index at start: homed"),
                    Err(e) => self.fault(FaultKind::Move, &format!("homing the stage to its index: {e}"), false),
                },
                Err(e) => self.fault(FaultKind::Board, &e.to_string(), false),
            }
        }
        if let Some(arm) = self.dev.arm.as_mut().filter(|_| may_move) {
            match crate::station::robot::prepare(arm, &self.cfg.robot) {
                Ok(()) => {
                    let v = arm.version.clone();
                    self.log("arm", &format!("arm ready: {v}"));
                }
                Err(e) => self.fault(FaultKind::Arm, &e.to_string(), true),
            }
        }
        if may_move && self.dev.loader.input_box().is_some() {
            if let Err(e) = self.dev.loader.recover(1.0) {
                self.fault(FaultKind::Loader, &e, true);
            }
        }
        self.status();
        self.send_counts();
        self.send_input_counts();
        if self.dev.arm.is_some() {
            self.send_blocked_slots();
        }
        if let Some((_, position)) = self.load.question.clone() {
            self.send(Event::LoaderCubeQuestion { position });
        }
        while let Some(cmd) = self.next_command(&rx) {
            match cmd {
                Command::TriggerBy { unix, by } if self.mode == Mode::Ready => {
                    self.log("trigger", &format!("trigger by Unix user {unix}, acting as {by}"));
                    self.cycle(true)
                }
                Command::TriggerBy { .. } => self.next_trigger_refused(),
                Command::Trigger { load } => match &self.mode {
                    Mode::Ready => self.cycle(load),
                    _ => self.next_trigger_refused(),
                },
                Command::Pause if self.mode == Mode::Ready => self.mode = Mode::Paused,
                Command::Resume if self.mode == Mode::Paused => self.mode = Mode::Ready,
                Command::Pause | Command::Resume => {}
                Command::AcknowledgeFault => {
                    self.acknowledged += 1;
                    self.acknowledge()
                }
                Command::EmergencyStop(report, id, how) => self.emergency_stopped(report, id, how),
                Command::ResetStop { by, unix } => {
                    self.acknowledged += 1;
                    self.reset_stop(&by, unix.as_deref())
                }
                Command::Recover { by, unix } => {
                    self.acknowledged += 1;
                    self.recover(&by, unix.as_deref())
                }
                Command::Home => match &self.mode {
                    _ if self.dev.board.latched() => self.refuse("Home refused: an emergency stop is latched"),
                    Mode::Ready | Mode::Paused => self.home("taken off the carousel at a Home command: reinspect"),
                    Mode::Faulted { kind, .. } => {
                        self.refuse(&format!("Home refused: {kind} fault: acknowledge it first"))
                    }
                    m => self.refuse(&format!("Home refused: not idle ({m:?})")),
                },
                Command::CheckArm => match (&self.mode, self.dev.arm.as_mut()) {
                    (Mode::Ready | Mode::Paused, Some(arm)) => {
                        for (step, result) in crate::station::robot::check(arm) {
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
                            "sorting box",
                            &format!("{n} cubes in the slots"),
                            "empty",
                        )
                    });
                    match r {
                        Ok(()) => {
                            self.sorting.box_full_for = None;
                            self.log("box_replaced", "an empty sorting box was put in: slot counts reset")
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
                Command::Automatic(on) => self.set_automatic(on),
                Command::LoaderCubeWas(answer, by) => self.loader_cube_was(answer, &by),
                Command::ReplaceInputBox { id, shape, by } => self.replace_input_box(&id, shape, &by),
                Command::ClearSlot { slot, by } => self.clear_slot(slot, &by),
                Command::EmptyBox { verdict, by } => match self.db.empty_box(&by, verdict) {
                    Ok(()) => self.log("box_emptied", &format!("the {verdict} box was emptied ({})", by.name)),
                    Err(e) => self.fault(FaultKind::Database, &e.to_string(), true),
                },
                Command::Stop => break,
            }
            self.status();
        }
        self.finish();
    }

    fn rest_deg(&self) -> u32 {
        self.cfg.rest_deg()
    }

    /// One cycle; on a fault the mode becomes Faulted and the cycle can be triggered again after
    /// acknowledgement (what was done is not redone: the loaded cube stays loaded).
    /// A trigger while the station is not ready: why not.
    fn next_trigger_refused(&mut self) {
        let why = match &self.mode {
            Mode::Paused => "paused: resume first".to_string(),
            Mode::Faulted { kind, .. } => format!("{kind} fault: acknowledge it first"),
            m => format!("not ready ({m:?})"),
        };
        self.send(Event::Refused { why });
    }

    fn cycle(&mut self, load: bool) {
        if self.dev.board.latched() {
            return self.refuse("an emergency stop is latched: acknowledge it first");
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

    /// The light limits of the faces from the configuration and the calibration's levels.
    pub(super) fn light_limits(&self) -> measure::LightLimits {
        let mut reference = [None; 7];
        if let Some(cal) = &self.calibration {
            for (k, v) in &cal.camera_levels {
                if let Ok(c) = k.parse::<usize>() {
                    if (1..=6).contains(&c) {
                        reference[c] = Some(*v);
                    }
                }
            }
        }
        measure::LightLimits {
            max_clipped: self.cfg.cameras.max_clipped_fraction,
            band: self.cfg.cameras.level_band,
            reference,
        }
    }

    /// At the run's first cycle, with both imaging points empty: each camera's view against every
    /// view stamped at commissioning. A camera that sees another position's view better than its
    /// own is plugged into another's cable: a `camera settings` fault before anything is measured.
    fn check_views(&mut self) -> Step<()> {
        if self.carousel.at(POINT1_POSITION).is_some() || self.carousel.at(POINT2_POSITION).is_some() {
            return Ok(());
        }
        let Some(cal) = self.calibration.as_ref() else { return Ok(()) };
        let stored: std::collections::BTreeMap<usize, Vec<u8>> =
            cal.camera_stamps.iter().filter_map(|(k, s)| Some((k.parse::<usize>().ok()?, s.view_bytes()?))).collect();
        if stored.is_empty() {
            return Ok(());
        }
        let mut why = None;
        for (i, cam) in self.dev.cameras.iter_mut().enumerate() {
            match cam.view() {
                Ok(Some(v)) => {
                    if let Some(w) = crate::hardware::camera::still::swapped_view(i + 1, &v, &stored) {
                        why = Some(format!("camera {}: {w}", i + 1));
                        break;
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    why = Some(e.to_string());
                    break;
                }
            }
        }
        match why {
            Some(w) => Err(self.stop(FaultKind::CameraSettings, &w, true)),
            None => Ok(()),
        }
    }

    /// The cameras' controls read back at the run's first cycle and every
    /// `cameras.check_every_cycles`: a change is a `camera settings` fault before anything is
    /// measured with it.
    fn check_camera_settings(&mut self) -> Step<()> {
        let every = self.cfg.cameras.check_every_cycles;
        let since = self.cameras.cycles_since_check;
        if since != 0 && (every == 0 || since < every) {
            self.cameras.cycles_since_check += 1;
            return Ok(());
        }
        if since == 0 {
            self.check_views()?;
        }
        let failed = self.dev.cameras.iter_mut().find_map(|c| c.verify_settings().err());
        if let Some(e) = failed {
            let kind = if let crate::hardware::CameraError::Gone { camera, .. } = &e {
                self.cameras.gone.insert(*camera);
                FaultKind::Camera
            } else {
                FaultKind::CameraSettings
            };
            return Err(self.stop(kind, &e.to_string(), true));
        }
        self.cameras.cycles_since_check = 1;
        Ok(())
    }

    fn cycle_steps(&mut self, load: bool, t0: Instant) -> Step<CycleTiming> {
        self.parts = CycleParts::default();
        self.check_camera_settings()?;
        if load {
            self.load_cube()?;
            // The loading arm fetches the next cube while this one is measured.
            self.fetch_ahead();
        }
        let t_loaded = Instant::now();
        self.parts.stage_waits_for_loader_ms = (ms(t_loaded - t0) - self.parts.place_ms).max(0.0);
        let (frames, truths) = self.capture()?;
        let t_captured = Instant::now();
        self.poll_fetch()?;
        let point2 = self.classify_point2(&frames, &truths)?;
        let t_motion = Instant::now();
        let robot_mode = self.dev.arm.is_some();
        let op = if robot_mode { self.cfg.board.half_step_op } else { self.cfg.board.step_op };
        if let Err(e) = self.dev.interlock.begin_turn() {
            return Err(self.stop(FaultKind::Interlock, &e.to_string(), true));
        }
        let moved = self.turn_and_analyse_point1(op, &frames, &truths, point2.archive);
        let t_moved = Instant::now();
        if let Err(e) = moved {
            return Err(self.stop(move_fault(&e), &format!("during the move: {e}"), false));
        }
        self.poll_fetch()?;
        let placed = if robot_mode {
            self.sorting.half_done = true;
            self.robot_half(point2.pick)?
        } else {
            None
        };
        let t_robot = Instant::now();
        self.account_for_drop(placed)?;
        self.poll_fetch()?;
        Ok(CycleTiming {
            parts: self.parts,
            load_ms: ms(t_loaded - t0),
            robot_ms: ms(t_robot - t_moved),
            trigger_to_motion_ms: ms(t_motion - t0),
            capture_ms: ms(t_captured - t_loaded),
            capture_to_verdict_ms: ms(t_motion - t_captured),
            move_ms: ms(t_moved - t_motion),
            cycle_ms: ms(t0.elapsed()),
        })
    }
}
