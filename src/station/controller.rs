//! The controller thread. It alone touches the devices and the database; everything else talks to
//! it through [`Command`]s and [`Event`]s. See the module documentation of [`crate::station`] for
//! the cycle.

use super::carousel::{cube_label, did_not_roll, Carousel, CubeRef, FaceResult, Slot};
use super::carousel::{LOAD_POSITION, POINT1_POSITION, POINT2_POSITION};
use super::config::StationConfig;
use super::db::{Classification, Database, DbError, FaceRow};
use super::devices::Devices;
use super::{Command, CycleTiming, Event, Mode};
use crate::analysis::{analyze_face, AnalysisConfig};
use crate::batch::{apply_calibration, Placement};
use crate::calibration::Calibration;
use crate::classify::{classify, Criteria, FaceRecord, Reason, Verdict};
use crate::config::load_or_default;
use crate::frame::Frame;
use crate::sim::station::{station_face, FaultKind};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::Arc;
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
    #[error("cannot start the controller thread: {0}")]
    Thread(std::io::Error),
}

/// A running station: its command and event channels and its thread.
pub struct Station {
    pub commands: Sender<Command>,
    pub events: Receiver<Event>,
    estop: Arc<AtomicBool>,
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

    /// Stops a move in progress at once (the board is told STOP while the controller waits for the
    /// move) and faults the station with the stage position unknown.
    pub fn emergency_stop(&self) {
        self.estop.store(true, Ordering::SeqCst);
        let _ = self.commands.send(Command::EmergencyStop);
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

/// Opens the database (recovering what a crashed run left), starts a run and the controller thread.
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
    let analysis = load_or_default(&cfg.analysis.analysis, AnalysisConfig::load)?;
    let criteria = load_or_default(&cfg.analysis.criteria, Criteria::load)?;
    let calibration = if cfg.analysis.calibration.as_os_str().is_empty() {
        None
    } else {
        Some(Calibration::load(&cfg.analysis.calibration, Some((6, 8)))?)
    };
    let mut db = Database::open(db_path)?;
    let recovered = db.recover()?;
    let config_json = serde_json::to_string(&cfg).unwrap_or_default();
    let run = db.start_run(devices.mode, &config_json)?;
    let (cmd_tx, cmd_rx) = mpsc::channel();
    let (ev_tx, ev_rx) = mpsc::channel();
    let ev_tx = EventSender { tx: ev_tx, waker };
    if !recovered.is_empty() {
        ev_tx.send(Event::Recovered { labels: recovered });
    }
    let estop = Arc::new(AtomicBool::new(false));
    devices.board.set_abort(estop.clone());
    let controller = Controller {
        cfg,
        analysis,
        criteria,
        calibration,
        dev: devices,
        db,
        events: ev_tx,
        run,
        seq: 0,
        cycle: 0,
        carousel: Carousel::default(),
        mode: Mode::Ready,
        board_version: String::new(),
        unsorted: Vec::new(),
        pending_load: None,
        estop: estop.clone(),
        half_done: false,
        arm_cube: None,
        arm_slot: None,
    };
    let thread = std::thread::Builder::new()
        .name("station-controller".into())
        .spawn(move || controller.run(cmd_rx))
        .map_err(StationError::Thread)?;
    Ok(Station { commands: cmd_tx, events: ev_rx, estop, thread: Some(thread) })
}

struct Controller {
    cfg: StationConfig,
    analysis: AnalysisConfig,
    criteria: Criteria,
    calibration: Option<Calibration>,
    dev: Devices,
    db: Database,
    events: EventSender,
    run: i64,
    seq: u64,
    cycle: u64,
    carousel: Carousel,
    mode: Mode,
    board_version: String,
    /// Cubes that dropped while the database could not record it.
    unsorted: Vec<(i64, String, String)>,
    pending_load: Option<crate::hardware::Loaded>,
    estop: Arc<AtomicBool>,
    /// Robot mode: the stage stands at the pick position, half way through its turn.
    half_done: bool,
    /// Robot mode: the cube the arm is picking or holding, and its slot.
    arm_cube: Option<(i64, String)>,
    arm_slot: Option<u8>,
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

/// A cube's frames to save: its database id, label and frames by camera.
type Archive = (i64, String, Vec<(usize, Arc<Frame>)>);

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

impl Controller {
    fn send(&self, e: Event) {
        self.events.send(e);
    }

    fn log(&self, kind: &str, text: &str) {
        let _ = self.db.event(Some(self.run), self.dev.clock.elapsed().as_millis() as u64, kind, text);
        self.send(Event::Log { text: text.to_string() });
    }

    fn status(&self) {
        self.send(Event::Status {
            mode: self.mode.clone(),
            run: self.run,
            cycle: self.cycle,
            board: self.board_version.clone(),
            carousel: self.carousel.labels_by_position(),
        });
    }

    fn run(mut self, rx: Receiver<Command>) {
        match self.dev.board.version() {
            Ok(v) => {
                self.board_version = v;
                let text = format!("run {} started: board {}", self.run, self.board_version);
                self.log("start", &text);
            }
            Err(e) => self.fault("board", &e.to_string(), true),
        }
        if let Err(e) = self.dev.board.set_servo(self.rest_deg()) {
            if !matches!(self.mode, Mode::Faulted { .. }) {
                self.fault("board", &e.to_string(), true);
            }
        }
        if let Some(arm) = self.dev.arm.as_mut() {
            match super::robot::prepare(arm, &self.cfg.robot) {
                Ok(()) => {
                    let v = arm.version.clone();
                    self.log("arm", &format!("arm ready: {v}"));
                }
                Err(e) => self.fault("arm", &e.to_string(), true),
            }
        }
        self.status();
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
                Command::AcknowledgeFault => self.acknowledge(),
                Command::EmergencyStop => {
                    // A move in progress was already stopped through the shared flag.
                    let _ = self.dev.board.stop();
                    self.estop.store(false, Ordering::SeqCst);
                    if !matches!(self.mode, Mode::Faulted { .. }) {
                        self.fault("emergency stop", "the operator pressed EMERGENCY STOP", false);
                    }
                }
                Command::Home => {
                    self.home("taken off the carousel at a Home command: reinspect");
                }
                Command::InjectArm(f) => match &self.dev.sim_arm {
                    Some(a) => {
                        a.inject(f);
                        self.log("inject", &format!("simulated arm fault armed: {f:?}"));
                    }
                    None => self
                        .send(Event::Refused { why: "no simulated arm (robot mode on the simulated station)".into() }),
                },
                Command::CheckArm => match (&self.mode, self.dev.arm.as_mut()) {
                    (Mode::Ready | Mode::Paused, Some(arm)) => {
                        for (step, result) in super::robot::check(arm) {
                            self.send(Event::ArmCheck { step, result });
                        }
                    }
                    (_, None) => self.send(Event::Refused { why: "no arm: robot mode is off".into() }),
                    (m, _) => self.send(Event::Refused { why: format!("the arm check needs an idle station ({m:?})") }),
                },
                Command::HeldCubeWas(where_) => self.held_cube_was(where_),
                Command::ReplaceBox => match self.db.reset_slots() {
                    Ok(()) => self.log("box_replaced", "an empty 48-slot sorting box was put in: slot counts reset"),
                    Err(e) => self.fault("database", &e.to_string(), true),
                },
                Command::Inject(k) => match &self.dev.faults {
                    Some(f) => {
                        f.arm(k);
                        self.log("inject", &format!("simulated fault armed: {}", k.name()));
                    }
                    None => {
                        self.send(Event::Refused { why: "fault injection exists on the simulated station only".into() })
                    }
                },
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

    fn fault(&mut self, kind: &str, text: &str, state_known: bool) {
        let _ = self.db.fault(Some(self.run), self.cycle + 1, kind, text, state_known);
        self.mode = Mode::Faulted { kind: kind.into(), text: text.into(), state_known };
        tracing::info!("cycle {}: {kind} fault: {text}", self.cycle + 1);
        self.send(Event::Fault { cycle: self.cycle + 1, kind: kind.into(), text: text.into(), state_known });
    }

    fn faults_armed(&self, k: FaultKind) -> bool {
        self.dev.faults.as_ref().is_some_and(|f| f.take(k))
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

        // Load.
        if load && self.carousel.at(LOAD_POSITION).is_none() {
            let platform = self.carousel.platform_at(LOAD_POSITION);
            // A cube loaded in a cycle whose database write failed is still on the platform.
            let loaded = self.pending_load.take().or_else(|| self.dev.loader.load(platform));
            if let Some(l) = loaded {
                let seq = self.seq + 1;
                let label = cube_label(self.run, seq);
                let truth = l.truth.map(|v| v.as_str());
                match self.db.insert_cube(self.run, seq, &label, platform, l.tag.as_deref(), truth) {
                    Ok(db_id) => {
                        self.seq = seq;
                        let cube =
                            CubeRef { db_id, run: self.run, seq, label, platform, tag: l.tag.clone(), truth: l.truth };
                        let slot = Slot { cube, point1: Vec::new(), frames: Vec::new() };
                        if !self.carousel.put(LOAD_POSITION, slot) {
                            return self.fault("carousel", "load platform already occupied", true);
                        }
                    }
                    Err(e) => {
                        self.pending_load = Some(l);
                        return self.fault("database", &e.to_string(), true);
                    }
                }
            }
        }

        // Capture at both imaging points at once.
        let p1 = self.carousel.at(POINT1_POSITION).map(|s| s.cube.platform);
        let p2 = self.carousel.at(POINT2_POSITION).map(|s| s.cube.platform);
        let mut frames: Vec<(usize, Arc<Frame>)> = Vec::new();
        if p1.is_some() || p2.is_some() {
            let want = |camera: usize| if camera <= 3 { p1.is_some() } else { p2.is_some() };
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
                        let kind =
                            if matches!(e, crate::hardware::CameraError::Black { .. }) { "black" } else { "camera" };
                        return self.fault(kind, &e.to_string(), true);
                    }
                }
            }
            self.send(Event::FramesCaptured { cycle: self.cycle + 1, frames: frames.clone(), previews });
        }
        let truths: [Option<[f64; 5]>; 7] =
            self.dev.world.as_ref().and_then(|w| w.lock().ok().map(|w| w.last_truth)).unwrap_or([None; 7]);
        let t_captured = Instant::now();

        // The cube at point 2: analyse, classify, commit, set the valve.
        let mut archive: Option<Archive> = None;
        let mut pick_plan: Option<(i64, String, u8)> = None;
        if let Some(slot) = self.carousel.at(POINT2_POSITION).cloned() {
            let platform = slot.cube.platform;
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
                    label: slot.cube.label.clone(),
                    face: Box::new(f.clone()),
                });
            }
            let no_roll = did_not_roll(&slot.point1, &p2_faces, self.cfg.analysis.same_face_um / 1000.0);
            let faces: Vec<&FaceResult> = if no_roll {
                slot.point1.iter().collect()
            } else {
                slot.point1.iter().chain(p2_faces.iter()).collect()
            };
            let records: Vec<FaceRecord> = faces
                .iter()
                .map(|f| FaceRecord { face: f.face, camera: Some(f.camera), result: f.result.clone() })
                .collect();
            let mut result = classify(&slot.cube.label, &records, &self.criteria, false);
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
            // Robot mode: the arm takes cubes with a category that are not defective; the rest drop
            // into the defective box.
            let robot_mode = self.dev.arm.is_some();
            let pick =
                if robot_mode { result.category.filter(|_| verdict != Verdict::Defective && !no_roll) } else { None };
            let box_name = if robot_mode {
                pick.map(|c| format!("slot {c}")).unwrap_or_else(|| "defective".into())
            } else {
                verdict.as_str().to_string()
            };
            if let Some(c) = pick {
                let n = self.db.slot_count(c).unwrap_or(0);
                if n >= self.cfg.robot.slot_capacity {
                    return self.fault(
                        "box full",
                        &format!("slot {c} holds {n} cubes and is full: put in an empty sorting box (Replace box), then acknowledge"),
                        true,
                    );
                }
            }
            pick_plan = pick.map(|c| (slot.cube.db_id, slot.cube.label.clone(), c));
            let keep_images = verdict != Verdict::Acceptable || self.cfg.storage.save_all_images;
            let all_frames: Vec<(usize, Arc<Frame>)> =
                slot.frames.iter().cloned().chain(frames.iter().filter(|(c, _)| *c >= 4).cloned()).collect();
            let rows: Vec<FaceRow> = slot
                .point1
                .iter()
                .chain(p2_faces.iter())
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
                .collect();
            let reasons: Vec<String> = result.reasons.iter().map(|r| r.text.clone()).collect();
            let cls = Classification {
                verdict: box_name.clone(),
                reasons: reasons.join("; "),
                category: result.category,
                z_face: result.z_face,
                no_roll,
                box_name: box_name.clone(),
            };
            if self.faults_armed(FaultKind::Database) {
                let _ = self.db.set_read_only(true);
            }
            if let Err(e) = self.db.commit_classification(slot.cube.db_id, &rows, &cls) {
                return self.fault("database", &e.to_string(), true);
            }
            self.send(Event::CubeClassified {
                label: slot.cube.label.clone(),
                result: Box::new(result),
                no_roll,
                box_name: box_name.clone(),
                truth: slot.cube.truth,
            });
            let valve_deg = if robot_mode { self.cfg.valve.defective_deg } else { self.cfg.valve_deg(verdict) };
            if let Err(e) = self.dev.board.set_servo(valve_deg) {
                return self.fault("board", &e.to_string(), true);
            }
            if keep_images {
                archive = Some((slot.cube.db_id, slot.cube.label.clone(), all_frames));
            }
        }
        let t_motion = Instant::now();

        // Turn the stage (robot mode: half way, to the pick position); meanwhile analyse point 1 and
        // archive images.
        let robot_mode = self.dev.arm.is_some();
        let op = if robot_mode { self.cfg.board.half_step_op } else { self.cfg.board.step_op };
        let timeout_ms = self.cfg.board.move_timeout_ms;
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
        let t_moved = Instant::now();
        if let Some((id, saved)) = saved {
            for (camera, r) in saved {
                match r {
                    Ok(path) => {
                        let _ = self.db.set_face_image(id, camera, &path);
                    }
                    Err(e) => self.log("image", &e),
                }
            }
        }
        if let Some(slot) = self.carousel.at(POINT1_POSITION) {
            let label = slot.cube.label.clone();
            for f in &p1_faces {
                self.send(Event::FaceAnalysed {
                    cycle: self.cycle + 1,
                    label: label.clone(),
                    face: Box::new(f.clone()),
                });
            }
        }
        if let Some(slot) = self.carousel.at_mut(POINT1_POSITION) {
            slot.point1 = p1_faces;
            slot.frames = frames.iter().filter(|(c, _)| *c <= 3).cloned().collect();
        }
        match moved {
            Err(e) => {
                let kind = match e {
                    crate::hardware::BoardError::Refused { code: 4, .. } => "move",
                    _ => "board",
                };
                return self.fault(kind, &format!("during the move: {e}"), false);
            }
            Ok(_) => {
                let mut placed: Option<(i64, String, u8)> = None;
                if robot_mode {
                    self.half_done = true;
                    match self.robot_half(pick_plan, timeout_ms) {
                        Ok(p) => placed = p,
                        Err(()) => return,
                    }
                }
                if let Some(dropped) = self.carousel.advance() {
                    if let Some((id, label, cat)) = placed.filter(|(id, _, _)| *id == dropped.cube.db_id) {
                        match self.db.sort_into_slot(id, cat) {
                            Ok(()) => self.send(Event::CubeSorted { label, box_name: format!("slot {cat}") }),
                            Err(e) => return self.fault("database", &e.to_string(), true),
                        }
                    } else {
                        let box_name = self
                            .db
                            .cubes_box(dropped.cube.db_id)
                            .ok()
                            .flatten()
                            .unwrap_or_else(|| self.cfg.valve.rest.clone());
                        match self.db.mark_sorted(dropped.cube.db_id) {
                            Ok(()) => self.send(Event::CubeSorted { label: dropped.cube.label.clone(), box_name }),
                            Err(e) => {
                                self.unsorted.push((dropped.cube.db_id, dropped.cube.label.clone(), box_name));
                                return self.fault("database", &e.to_string(), true);
                            }
                        }
                    }
                }
            }
        }
        let timing = CycleTiming {
            trigger_to_motion_ms: ms(t_motion - t0),
            capture_ms: ms(t_captured - t0),
            capture_to_verdict_ms: ms(t_motion - t_captured),
            move_ms: ms(t_moved - t_motion),
            cycle_ms: ms(t0.elapsed()),
        };
        self.mode = Mode::Ready;
        self.cycle += 1;
        self.send(Event::CycleDone { cycle: self.cycle, timing });
    }

    /// Robot mode, the stage at the pick position: pick the planned cube, then turn the second
    /// half while the arm places it. Returns the cube placed (id, label, slot), or Err(()) after
    /// raising a fault.
    fn robot_half(
        &mut self,
        plan: Option<(i64, String, u8)>,
        timeout_ms: u64,
    ) -> Result<Option<(i64, String, u8)>, ()> {
        let r = self.cfg.robot.clone();
        let mut held = None;
        if let Some((id, label, cat)) = plan {
            let Some(arm) = self.dev.arm.as_mut() else { return Ok(None) };
            self.arm_cube = Some((id, label.clone()));
            self.arm_slot = Some(cat);
            match super::robot::pick(arm, &r) {
                Ok(true) => held = Some((id, label, cat)),
                Ok(false) => {
                    self.arm_cube = None;
                    self.arm_slot = None;
                    let note = "not picked: suction not reached in two attempts; dropped into the defective box";
                    let _ = self.db.set_box(id, "defective", note);
                    self.log("pick", &format!("{label}: {note}"));
                }
                Err(e) => {
                    // The question first, so that a client answers it before acknowledging the fault.
                    self.send(Event::HeldCubeQuestion { label: label.clone(), slot: cat });
                    self.fault("arm", &format!("picking {label}: {e}"), false);
                    return Err(());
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
            self.fault("move", &format!("during the second half of the turn: {e}"), false);
            return Err(());
        }
        self.half_done = false;
        if let Some(Err(e)) = placed {
            // The stage turned; the cube is in the gripper, in its slot or fell: the operator decides.
            let _ = self.carousel.advance();
            let (label, cat) = held.as_ref().map(|h| (h.1.clone(), h.2)).unwrap_or_default();
            self.send(Event::HeldCubeQuestion { label: label.clone(), slot: cat });
            self.fault("arm", &format!("placing {label} into slot {cat}: {e}; where is the cube?"), false);
            return Err(());
        }
        self.arm_cube = None;
        self.arm_slot = None;
        Ok(held)
    }

    /// The operator says where the cube the arm was handling ended up.
    fn held_cube_was(&mut self, where_: super::HeldCube) {
        let Some((id, label)) = self.arm_cube.take() else { return };
        let slot = self.arm_slot.take();
        let _ = self.carousel.clear_where(|s| s.cube.db_id == id);
        match (where_, slot) {
            (super::HeldCube::InSlot, Some(cat)) => match self.db.sort_into_slot(id, cat) {
                Ok(()) => self.send(Event::CubeSorted { label, box_name: format!("slot {cat}") }),
                Err(e) => self.fault("database", &e.to_string(), true),
            },
            _ => {
                let n = "the arm faulted while handling it; the operator took it out for reinspection";
                let _ = self.db.flag(id, n);
                self.send(Event::CubeFlagged { label, note: n.into() });
            }
        }
    }

    fn acknowledge(&mut self) {
        let Mode::Faulted { kind, state_known, .. } = self.mode.clone() else {
            return;
        };
        if kind == "database" {
            if let Err(e) = self.db.set_read_only(false) {
                return self.fault("database", &e.to_string(), state_known);
            }
        }
        if kind == "arm" {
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
                    return self.fault("arm", &format!("still in error: {e}"), state_known);
                }
            }
        }
        if matches!(kind.as_str(), "board" | "move") {
            match self.dev.board.reconnect() {
                Ok(v) => self.board_version = v,
                Err(e) => return self.fault("board", &format!("still not answering: {e}"), state_known),
            }
        }
        let pending = std::mem::take(&mut self.unsorted);
        for (id, label, box_name) in pending {
            match self.db.mark_sorted(id) {
                Ok(()) => self.send(Event::CubeSorted { label, box_name }),
                Err(e) => {
                    self.unsorted.push((id, label, box_name));
                    return self.fault("database", &e.to_string(), state_known);
                }
            }
        }
        let _ = self.db.acknowledge_faults(Some(self.run));
        self.log("acknowledge", &format!("{kind} fault acknowledged"));
        self.mode = Mode::Ready;
        if !state_known {
            self.home(&format!("on the carousel when a {kind} fault left the stage position unknown: reinspect"));
        }
    }

    /// Clears the carousel (every cube flagged for reinspection) and waits for the driver's READY.
    fn home(&mut self, note: &str) {
        let _ = self.dev.board.stop();
        if let Some((id, label)) = self.arm_cube.take() {
            let n = "in the arm's gripper (or dropped) at an arm fault: the operator took it for reinspection";
            let _ = self.db.flag(id, n);
            self.send(Event::CubeFlagged { label, note: n.to_string() });
            // Not flagged again below.
            self.carousel.clear_where(|s| s.cube.db_id == id);
        }
        for slot in self.carousel.clear() {
            let _ = self.db.flag(slot.cube.db_id, note);
            self.send(Event::CubeFlagged { label: slot.cube.label, note: note.to_string() });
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
                Err(e) => return self.fault("move", &format!("finishing the half turn: {e}"), false),
            }
        }
        if let Some(arm) = self.dev.arm.as_mut() {
            let _ = arm.set_vacuum(false);
        }
        if let Err((kind, why)) = self.wait_ready() {
            let text = if kind == "move" { format!("after homing: {why}") } else { why };
            return self.fault(kind, &text, true);
        }
        let _ = self.dev.board.set_servo(self.rest_deg());
        self.log("home", "carousel cleared, driver ready");
    }

    /// Waits (up to 10 s of station time) for the driver's READY without ALARM; otherwise the
    /// fault kind and why.
    fn wait_ready(&mut self) -> Result<(), (&'static str, String)> {
        let deadline = Instant::now() + self.dev.clock.to_wall(Duration::from_secs(10)) + Duration::from_secs(1);
        loop {
            match self.dev.board.inputs() {
                Ok(i) if i.ready && !i.alarm => return Ok(()),
                Ok(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
                Ok(i) => {
                    let why = if i.alarm { "the driver signals ALARM" } else { "the driver is not READY" };
                    return Err(("move", why.to_string()));
                }
                Err(e) => return Err(("board", e.to_string())),
            }
        }
    }

    fn finish(&mut self) {
        let left = self.carousel.clear();
        if !left.is_empty() {
            for slot in left {
                let note = "on the carousel when the run was stopped: reinspect";
                let _ = self.db.flag(slot.cube.db_id, note);
                self.send(Event::CubeFlagged { label: slot.cube.label, note: note.into() });
            }
            self.dev.loader.clear_carousel();
        }
        let _ = self.db.end_run(self.run);
        self.mode = Mode::Stopped;
        let counts = self.db.counts(self.run).unwrap_or_default();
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
            let r = crate::sim::dataset::write_image(f, &path, None)
                .map(|_| path.display().to_string())
                .map_err(|e| e.to_string());
            (*camera, r)
        })
        .collect()
}
