//! The station: one controller thread (`station-controller`) owns the devices, takes [`Command`]s
//! and sends [`Event`]s over channels. The GUI and the headless runner (`sim::runner`) are its clients.
//!
//! A cycle (one Trigger): load a cube on the platform at the load position (the operator did it, or
//! the simulated operator does) → capture at both imaging points at once → analyse the three
//! point-2 faces, classify the cube at point 2 with its point-1 faces of the cycle before, commit
//! its result → set the valve → start the 45° move → analyse the point-1 faces and archive images
//! while the stage turns → the cube at point 2 reaches the drop and falls into the box the valve
//! points at. The valve is set before the move starts because the dropping cube leaves during the
//! move; only its three point-2 faces stand between the trigger and the motion command.

pub mod access;
pub mod board_check;
pub mod cameras;
pub mod carousel;
pub mod config;
pub mod controller;
pub mod db;
pub mod devices;
pub mod estop;
pub mod geometry;
pub mod hooks;
pub mod input_box;
pub mod interlock;
pub mod lease;
pub mod loading;
pub mod local_socket;
pub mod notify;
pub mod record;
pub mod robot;
pub mod second_pass;
pub mod stop_socket;
pub mod teach;
pub mod trigger_socket;

pub use carousel::{Carousel, CubeRef, FaceResult, Occupant};
pub use config::StationConfig;
pub use controller::{spawn, spawn_with_waker, Station};
pub use estop::{EmergencyStop, EstopReport, StopView};
pub use record::{CubeState, Decision, Destination, Detour, FaultKind, RunStatus};

use crate::classify::{CubeResult, Verdict};
use crate::frame::Frame;
use hooks::Injection;
use std::sync::Arc;

/// What clients ask of the controller.
#[derive(Clone, Debug, PartialEq)]
pub enum Command {
    /// Run one cycle; `load` puts a cube on the load platform first (when it is empty).
    Trigger {
        load: bool,
    },
    /// [`Command::Trigger`] from another process (`cubeqc trigger`): who asked goes into the
    /// record with the cycle — the Unix login the kernel named and the station user it acts as.
    TriggerBy {
        unix: String,
        by: String,
    },
    /// Refuse triggers until Resume.
    Pause,
    Resume,
    /// The operator fixed the cause of a fault: reconnect, re-establish the stage, carry on.
    AcknowledgeFault,
    /// Take every cube off the carousel for reinspection and check the driver is ready.
    Home,
    /// Arm a simulated fault (simulated station only; arm faults in robot mode only).
    Inject(Injection),
    /// A lead put in an empty sorting box: every slot count back to zero (audited).
    ReplaceBox {
        by: access::Actor,
    },
    /// Robot mode, idle: read the arm's version, state and errors, move home and back, switch the
    /// vacuum on and off; each step comes back as an `ArmCheck` event.
    CheckArm,
    /// After an arm fault: where a lead found the cube the arm was handling (audited).
    HeldCubeWas(HeldCube, access::Actor),
    /// The operator pressed EMERGENCY STOP: [`EmergencyStop::press`] already stopped the board's
    /// move and the arm from the pressing thread and wrote the stop into the record (its row id,
    /// None when that write failed); the controller faults the station.
    EmergencyStop(EstopReport, Option<i64>, record::StopSource),
    /// The first act of leaving an emergency stop: releases the latch (board and record) when the
    /// stop chain is closed and the STOP input released; moves nothing.
    ResetStop {
        by: access::Actor,
        /// The Unix login of the process that asked (recorded beside `by`).
        unix: Option<String>,
    },
    /// The second act: the recovery motions, one mover at a time at
    /// `[stop] recovery_speed_fraction`, under the interlock.
    Recover {
        by: access::Actor,
        /// The Unix login of the process that asked (recorded beside `by`).
        unix: Option<String>,
    },
    /// The next cube loaded is queued cube `label`, put back from the reinspection bin for its
    /// second look: measured as a second pass, and its result linked to the queue row. None goes
    /// back to loading new cubes.
    SecondPassNext {
        label: Option<String>,
    },
    /// The configuration was saved: take on what can change while running (see
    /// [`StationConfig::LIVE_KEYS`]), read the analysis files again, name what needs a restart.
    Reload(Box<StationConfig>),
    /// Automatic mode (the unattended station): the station runs cycle after cycle by itself
    /// while it is ready. Off: no more cubes are loaded, the cubes on the carousel are finished,
    /// then it waits (Trigger works again).
    Automatic(bool),
    /// Where a lead found the cube the loading arm was taking when it stopped (audited).
    LoaderCubeWas(LoaderCube, access::Actor),
    /// A lead put in a new input box (audited).
    ReplaceInputBox {
        id: String,
        shape: input_box::BoxShape,
        by: access::Actor,
    },
    /// Someone emptied the reinspection or defective box under the stage (audited).
    EmptyBox {
        verdict: Verdict,
        by: access::Actor,
    },
    /// A lead cleared a slot that was blocked after a jam (audited).
    ClearSlot {
        slot: u8,
        by: access::Actor,
    },
    /// End the run and the controller thread.
    Stop,
}

/// Where the cube the loading arm was taking ended up, as the operator found it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LoaderCube {
    /// Back in its position in the input box: the position is to go again.
    BackInBox,
    /// Anywhere else: taken out for a person; the position is `failed`.
    Removed,
}

/// Where the cube in the gripper ended up after an arm fault, as the operator saw it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeldCube {
    /// It lies in the slot of its category.
    InSlot,
    /// Anywhere else (gripper, floor, stage): taken out for reinspection.
    Removed,
}

/// The controller's mode.
#[derive(Clone, Debug, PartialEq)]
pub enum Mode {
    Ready,
    Busy,
    Paused,
    /// Stopped by a fault; `state_known` is false when the stage may have moved.
    Faulted {
        kind: FaultKind,
        text: String,
        state_known: bool,
    },
    Stopped,
}

/// Timings of one cycle, wall milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct CycleTiming {
    /// Trigger to the motion command (load, capture, point-2 analysis, commit, valve).
    pub trigger_to_motion_ms: f64,
    pub capture_ms: f64,
    /// End of capture to the dropping cube's verdict committed.
    pub capture_to_verdict_ms: f64,
    pub move_ms: f64,
    pub cycle_ms: f64,
    /// Putting the cube on the load platform (the loading arm's pick and place).
    pub load_ms: f64,
    /// Robot mode: the pick at the pick position and the second half-turn with the place.
    pub robot_ms: f64,
    /// The parts of the cycle, each arm's work and the waits (wall milliseconds; zero when a
    /// part did not happen in this cycle).
    pub parts: CycleParts,
}

/// One cycle's steps split into work and waiting, wall milliseconds. The stage's chain is load →
/// capture → classify → first turn → pick → second turn; the loading arm's fetch and the sorting
/// arm's place run beside it.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct CycleParts {
    /// The loading arm: the fetch of the cube placed this cycle (beside the previous cycle's
    /// steps), its wait at the hover pose for the stage, and the place.
    pub fetch_ms: f64,
    pub fetch_held_ms: f64,
    pub place_ms: f64,
    /// The load step beyond the place: the stage waiting for the loading arm's fetch.
    pub stage_waits_for_loader_ms: f64,
    /// The first half-turn's move, and the sorting arm's move to the hover pose beside it.
    pub turn1_ms: f64,
    pub hover_ms: f64,
    /// The first-turn step beyond the move: the stage waiting for the point-1 analysis, the
    /// images or the sorting arm's hover.
    pub turn1_wait_ms: f64,
    /// The sorting arm's pick from the hover pose (the stage at rest half way).
    pub pick_ms: f64,
    /// The second half-turn's move, and the sorting arm's place beside it.
    pub turn2_ms: f64,
    pub sort_place_ms: f64,
    /// The second-turn step beyond the move: the stage waiting for the sorting arm's place.
    pub stage_waits_for_place_ms: f64,
}

/// What the controller reports.
#[derive(Clone, Debug)]
pub enum Event {
    Status {
        mode: Mode,
        run: i64,
        cycle: u64,
        board: String,
        carousel: Vec<Option<String>>,
        /// AcknowledgeFault commands processed so far (a client that acknowledges knows which
        /// status answers its acknowledgement).
        acknowledged: u64,
        /// The queued cube the next trigger loads for its second look.
        second_pass_next: Option<String>,
    },
    FramesCaptured {
        cycle: u64,
        frames: Vec<(usize, Arc<Frame>)>,
        previews: Vec<(usize, Arc<crate::frame::Preview>)>,
    },
    FaceAnalysed {
        cycle: u64,
        label: String,
        face: Box<FaceResult>,
    },
    CubeClassified {
        label: String,
        result: Box<CubeResult>,
        no_roll: bool,
        /// Where it is sent, and why when that is not what the verdict alone gives.
        destination: Destination,
        detour: Option<Detour>,
        truth: Option<Verdict>,
    },
    CubeSorted {
        label: String,
        destination: Destination,
    },
    /// The stage starts to turn (the first turn of the cycle).
    StageTurning {
        cycle: u64,
    },
    /// Robot mode: the arm starts to pick the cube at the pick position.
    ArmMoving {
        cycle: u64,
        label: String,
    },
    /// The run's counts from the database, after every cycle and fault.
    Counts(db::RunCounts),
    /// EMERGENCY STOP was pressed and acted on.
    EmergencyStopped(EstopReport),
    /// Where the station stands with respect to an emergency stop (after every change).
    Stop(StopView),
    CubeFlagged {
        label: String,
        note: String,
    },
    CycleDone {
        cycle: u64,
        timing: CycleTiming,
    },
    Fault {
        cycle: u64,
        kind: FaultKind,
        text: String,
        state_known: bool,
    },
    Recovered {
        labels: Vec<String>,
    },
    Refused {
        why: String,
    },
    Log {
        text: String,
    },
    /// One step of an arm check: name, and what it read or why it failed.
    ArmCheck {
        step: String,
        result: Result<String, String>,
    },
    /// An arm fault left a cube unaccounted: the operator is asked where it is.
    HeldCubeQuestion {
        label: String,
        slot: u8,
    },
    /// A reload was done: the keys taken on, and the changed keys that wait for a restart.
    Reloaded {
        applied: Vec<String>,
        restart: Vec<String>,
    },
    /// The input box in use and its counts, after every position the loading arm passes.
    InputBox {
        id: String,
        shape: input_box::BoxShape,
        counts: input_box::BoxCounts,
        /// Every position's state in picking order (None: to go).
        states: Vec<Option<record::PositionState>>,
    },
    /// The slots blocked after a jam, and why (after every change).
    BlockedSlots(Vec<(u8, String)>),
    /// The loading arm stopped while taking the cube at `position`: where is it?
    LoaderCubeQuestion {
        position: input_box::InputPosition,
    },
    /// Automatic mode on or off (and, when it ended by itself, why).
    Automatic {
        on: bool,
        why: Option<String>,
    },
    /// The unattended station stopped (fault, input box done, recalibration due, a full box) and
    /// called someone (or was not configured to).
    Notified {
        kind: String,
        message: String,
        outcome: String,
    },
    /// The run ended; its counts (None when the database could not count them: see the log).
    Stopped {
        run: i64,
        counts: Option<db::RunCounts>,
    },
}
