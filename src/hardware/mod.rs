//! Devices of the station behind narrow traits, each with a real implementation here and a simulated
//! one in [`crate::sim::station`] that runs through the same code paths:
//!
//! | trait | real | simulated |
//! |---|---|---|
//! | [`Board`] (stepper driver + sorting servo) | [`serial::SerialBoard`] over `serialport` | the firmware in simavr behind a pseudo-terminal, reached through the same `SerialBoard` |
//! | [`Camera`] | [`camera::streamed::StreamedCamera`] over a V4L2 node ([`camera::v4l2::V4l2Device`]); [`camera::OpenCvCamera`] for video files and image sequences | renders the cube on the platform at the camera's imaging point; `fake:` devices from a scenario file through the same `StreamedCamera` |
//! | [`Loader`] (puts a cube on the load platform) | [`ManualLoader`]: the operator did it before pressing Trigger | takes the next cube of the simulated population |
//! | [`clock::Clock`] | [`clock::SystemClock`] | [`clock::FollowedClock`] (the simulated board's own time, faster than wall time) |

pub mod board;
pub mod camera;
pub mod clock;
pub mod gate;
pub mod serial;
pub mod xarm;

pub use board::{BoardError, Inputs, MoveDone, StopDone};
pub use camera::{CameraError, CameraSource, FrameInfo, Shot};
pub use gate::{GateRefusal, GateState, MotionGate};
pub use serial::BoardStopper;

use std::time::Duration;

/// The station board: stored stepper operations, the driver's STOP and return to the platform
/// index, the stop chain and the sorting servo.
pub trait Board: Send {
    /// Firmware name and version (checks the protocol version).
    fn version(&mut self) -> Result<String, BoardError>;
    /// Runs stored operation `op` (0 = 45°, 1 = 22.5°) and waits until the driver reports READY;
    /// `timeout_ms` is the board's own limit in board time. [`BoardError::PositionLost`] when the
    /// board's count of completed moves disagrees with the station's.
    fn move_op(&mut self, op: u8, timeout_ms: u64) -> Result<MoveDone, BoardError>;
    /// The driver's return to the platform index (platform 1 at the load position); the station's
    /// move count is set from the board's.
    fn home(&mut self, timeout_ms: u64) -> Result<MoveDone, BoardError>;
    /// Turns the sorting valve.
    fn set_servo(&mut self, angle_deg: u32) -> Result<(), BoardError>;
    fn inputs(&mut self) -> Result<Inputs, BoardError>;
    /// STOP on the driver's input (latching the gate and the firmware); confirmed once the
    /// driver's READY says it has stopped.
    fn stop(&mut self) -> Result<StopDone, BoardError>;
    /// RESET: releases the firmware's stop latch, refused while the chain is open or the STOP input
    /// pressed; moves nothing. What had set the latch (`NONE`: it was not set).
    fn reset(&mut self) -> Result<String, BoardError>;
    /// Reopens the connection after a fault (cable pulled, board reset) and checks the version.
    fn reconnect(&mut self) -> Result<String, BoardError>;
    /// Station time since the board was last heard (any line, heartbeats included).
    fn silent_for(&self) -> Option<Duration>;
    /// EMERGENCY STOP's handle: STOP from another thread, and the gate it latches.
    fn stopper(&self) -> BoardStopper;
    /// The motion gate the board's MOVE, HOME and SERVO pass.
    fn gate(&self) -> MotionGate;
    /// Shares the station's gate.
    fn set_gate(&mut self, gate: MotionGate);
    /// The gate holds a stop (latched, or reset but not recovered).
    fn latched(&self) -> bool {
        self.gate().state() != GateState::Clear
    }
    /// The stop chain's openings (true) and closings go to `listener`.
    fn watch_chain(&mut self, listener: std::sync::mpsc::Sender<bool>);
    /// Switches the indicator LED in the cameras' view (`cubeqc cameras latency`).
    fn set_indicator(&mut self, on: bool) -> Result<(), BoardError>;
}

/// One camera: a fresh frame per call.
pub trait Camera: Send {
    /// A frame exposed after the stage's READY at `ready_at` (station time) and the camera's
    /// settle time.
    fn capture(&mut self, ready_at: Duration) -> Result<camera::Shot, CameraError>;
    /// Where frames come from, for messages.
    fn describe(&self) -> String;
    /// Reads the camera's controls again: a value other than the one set is
    /// [`CameraError::Settings`].
    fn verify_settings(&mut self) -> Result<(), CameraError> {
        Ok(())
    }
    /// The settings as proven (identity, backend, mode, controls, hash); None: a source without.
    fn settings(&mut self) -> Option<camera::streamed::CameraSettings> {
        None
    }
    /// What commissioning stamped for this camera (its levels, focus band, view, latency).
    fn set_stamp(&mut self, _stamp: camera::still::CameraStamp) {}
    /// A thumbnail of what the camera sees now (its empty imaging point, at a run's start);
    /// None: a source without views.
    fn view(&mut self) -> Result<Option<Vec<u8>>, CameraError> {
        Ok(None)
    }
    /// `n` consecutive buffers as they come, damaged ones left out: each one's stamp on the
    /// station clock and its mean grey (`cubeqc cameras latency`).
    fn probe(&mut self, _n: usize) -> Result<Vec<(Duration, f64)>, CameraError> {
        Err(CameraError::Failed {
            camera: 0,
            source_name: self.describe(),
            message: "gives no buffer stamps (a file or a rendered source)".into(),
        })
    }
    /// A camera that was gone ([`CameraError::Gone`]) opened again at its by-path link and
    /// proven: Ok(Some(line)) when it is back, Ok(None) while it is not (or was never gone).
    fn reconnect(&mut self) -> Result<Option<String>, CameraError> {
        Ok(None)
    }
}

/// A cube just put on the load platform.
#[derive(Clone, Debug, Default)]
pub struct Loaded {
    /// An identifier of the physical cube when the loader knows one (the simulation's cube id).
    pub tag: Option<String>,
    /// The verdict its true geometry gives (simulation only).
    pub truth: Option<crate::classify::Verdict>,
    /// Where in the input box it came from (a loading arm).
    pub position: Option<crate::station::input_box::InputPosition>,
    /// The reference cube, from its nest: measured for the drift check, never production.
    pub reference: bool,
    /// How long a loading arm took to fetch and place it (wall time).
    pub timing: Option<LoadTiming>,
}

/// A loading arm's work on one cube, in wall milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LoadTiming {
    /// From the box to the hover pose, the cup checked (none for a fetch in the load step itself).
    pub fetch_ms: f64,
    /// The fetched cube's wait at the hover pose for the stage.
    pub held_ms: f64,
    /// Into the load zone, release, cup checked, out.
    pub place_ms: f64,
}

/// What one load did.
#[derive(Clone, Debug)]
pub enum LoadAttempt {
    /// A cube is on the load platform.
    Cube(Loaded),
    /// A position of the input box gave no cube (empty, or the cup could not hold it): recorded,
    /// and the next load tries the next position.
    Skipped(crate::station::input_box::PositionOutcome),
    /// Nothing left to load.
    Done,
    /// The loader failed (the loading arm's error): a fault.
    Failed(String),
    /// The cube stayed on the cup after its release over the platform: a fault with the stage
    /// state unknown (never a silent second cube on the platform), and the operator's question.
    HeldAfterRelease(String),
}

/// Puts the next cube on the platform at the load position, and takes cubes off the carousel.
pub trait Loader: Send {
    /// Puts the next cube on `platform`.
    fn load(&mut self, platform: usize) -> LoadAttempt;
    /// The operator puts a cube back from the reinspection bin for its second look; `tag` is what
    /// the loader said of it the first time. None when that cube cannot be loaded.
    fn load_again(&mut self, platform: usize, tag: Option<&str>) -> Option<Loaded>;
    /// After a fault that left the stage position unknown: every cube is taken off the carousel
    /// for reinspection.
    fn clear_carousel(&mut self);
    /// The input box a loading arm takes cubes from: its name and shape (None: no input box).
    fn input_box(&self) -> Option<(String, crate::station::input_box::BoxShape)> {
        None
    }
    /// The position the next load takes a cube from (the controller records it as being picked
    /// first).
    fn next_position(&self) -> Option<crate::station::input_box::InputPosition> {
        None
    }
    /// Positions the record accounts for (picked, empty, failed): never visited again, so that a
    /// restarted station resumes at the first position not accounted for.
    fn skip(&mut self, _accounted: &[crate::station::input_box::InputPosition]) {}
    /// A new input box was put in: every position is to go again.
    fn new_box(&mut self, _id: &str, _shape: crate::station::input_box::BoxShape) {}
    /// Shares the station's motion gate with the loading arm (a loader without an arm has none).
    fn set_gate(&mut self, _gate: MotionGate) {}
    /// A connection of its own for EMERGENCY STOP, when the loader is an arm.
    fn emergency_connection(&self) -> Option<Result<crate::hardware::xarm::XArm, crate::hardware::xarm::ArmError>> {
        None
    }
    /// Whether the loading arm's own position says it is out of the carousel zone (then the
    /// interlock lets the zone go); Err with the reason otherwise. A loader without an arm is.
    fn check_out_of_zone(&mut self) -> Result<(), String> {
        Ok(())
    }
    /// At start and after a fault: clear the loader's error and make it ready again (a loading
    /// arm: enabled and at its standby pose, moved at `speed_fraction` of its speed).
    fn recover(&mut self, _speed_fraction: f64) -> Result<(), String> {
        Ok(())
    }
    /// Puts the reference cube from its nest on `platform` (None: this loader cannot).
    fn load_reference(&mut self, _platform: usize) -> Option<LoadAttempt> {
        None
    }
    /// Starts fetching the next position's cube in the background (a loading arm: box → cup
    /// checked → its hover pose outside the load zone), so that the next [`Loader::load`] only
    /// places it. False when this loader does not fetch ahead, or nothing is left, or a fetch is
    /// under way or held already. The controller records the position as being picked first.
    fn fetch_next(&mut self) -> bool {
        false
    }
    /// A fetch that ended without a cube in the cup (the position was empty, or the cup could not
    /// hold it): its outcome, once. A fetched cube, a fetch still under way and a fetch that failed
    /// stay for the next load.
    fn fetch_skipped(&mut self) -> Option<LoadAttempt> {
        None
    }
    /// The station is to stop, home or go on after a fault with a fetched cube in the cup (or a
    /// fetch under way): the cube goes back into its position when the arm can prove it, or a
    /// person is asked where it is.
    fn account_for_cup(&mut self) -> CupAccount {
        CupAccount::Nothing
    }
}

/// What became of the cube a loading arm had fetched ([`Loader::account_for_cup`]).
#[derive(Clone, Debug, PartialEq)]
pub enum CupAccount {
    /// The cup held nothing and no fetch was under way.
    Nothing,
    /// Back in its position, which is to go again: the cup held it, it was released there and the
    /// cup was clear after.
    PutBack(crate::station::input_box::InputPosition),
    /// The position gave no cube after all (empty, or not held).
    Skipped(crate::station::input_box::PositionOutcome),
    /// The arm cannot say where the position's cube is: a person answers, and why.
    Question(crate::station::input_box::InputPosition, String),
}

/// The operator loads by hand before pressing Trigger and clears the carousel when told to.
pub struct ManualLoader;

impl Loader for ManualLoader {
    fn load(&mut self, _platform: usize) -> LoadAttempt {
        LoadAttempt::Cube(Loaded::default())
    }
    fn load_again(&mut self, _platform: usize, tag: Option<&str>) -> Option<Loaded> {
        Some(Loaded { tag: tag.map(str::to_string), ..Default::default() })
    }
    fn clear_carousel(&mut self) {}
}
