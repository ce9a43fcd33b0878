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
pub mod serial;
pub mod xarm;

pub use board::{BoardError, Inputs, MoveDone, StopDone};
pub use camera::{CameraError, CameraSource, FrameInfo, Shot};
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
    /// STOP on the driver's input; confirmed once the driver has stopped.
    fn stop(&mut self) -> Result<StopDone, BoardError>;
    /// Reopens the connection after a fault (cable pulled, board reset) and checks the version.
    fn reconnect(&mut self) -> Result<String, BoardError>;
    /// Station time since the board was last heard (any line, heartbeats included).
    fn silent_for(&self) -> Option<Duration>;
    /// EMERGENCY STOP's handle: STOP from another thread, and the latch it sets.
    fn stopper(&self) -> BoardStopper;
    /// The latch set by the stopper is released (a lead acknowledged the emergency stop).
    fn release_latch(&mut self);
    fn latched(&self) -> bool;
    /// The stop chain's openings (true) and closings go to `listener`.
    fn watch_chain(&mut self, listener: std::sync::mpsc::Sender<bool>);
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
    /// A connection of its own for EMERGENCY STOP, when the loader is an arm.
    fn emergency_connection(&self) -> Option<Result<crate::hardware::xarm::XArm, crate::hardware::xarm::ArmError>> {
        None
    }
    /// Whether the loading arm's own position says it is out of the carousel zone (then the
    /// interlock lets the zone go); Err with the reason otherwise. A loader without an arm is.
    fn check_out_of_zone(&mut self) -> Result<(), String> {
        Ok(())
    }
    /// After a fault: clear the loader's error and make it ready again.
    fn recover(&mut self) -> Result<(), String> {
        Ok(())
    }
    /// Puts the reference cube from its nest on `platform` (None: this loader cannot).
    fn load_reference(&mut self, _platform: usize) -> Option<LoadAttempt> {
        None
    }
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
