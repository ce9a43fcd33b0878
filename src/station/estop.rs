//! EMERGENCY STOP. [`EmergencyStop::press`] acts from the thread that calls it (the window's, the
//! runner's), never through the controller's command queue, which may be busy with a cycle: it
//! raises the board's abort flag (a move being awaited gets the firmware's STOP within one 20 ms
//! poll, and no new move starts), sends the arm the controller's emergency stop (state 4) on a
//! connection of its own and waits until the arm reports it stopped; then it tells the controller,
//! which faults the station with the stage position unknown. The cube in the gripper and those on
//! the carousel are then accounted for as after any arm fault.

use super::Command;
use crate::hardware::xarm::XArm;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// What an emergency stop did.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EstopReport {
    /// The board's abort flag is raised: a move in progress is stopped, none starts.
    pub board_stopped: bool,
    /// Time from the press to the arm reporting itself stopped (robot mode).
    pub arm_stopped_ms: Option<f64>,
    /// Why the arm could not be confirmed stopped (its connection is down, …).
    pub arm_error: Option<String>,
    /// The same for the loading arm (unattended station).
    pub loader_stopped_ms: Option<f64>,
    pub loader_error: Option<String>,
    /// Time from the press until everything above was done.
    pub total_ms: f64,
}

impl EstopReport {
    /// `emergency stop: board stopped, arm stopped in N ms`.
    pub fn line(&self) -> String {
        let board = if self.board_stopped { "board stopped" } else { "board not reached" };
        let loader = match (&self.loader_stopped_ms, &self.loader_error) {
            (Some(ms), _) => format!(", loading arm stopped in {ms:.2} ms"),
            (None, Some(e)) => format!(", loading arm NOT confirmed stopped: {e}"),
            (None, None) => String::new(),
        };
        match (&self.arm_stopped_ms, &self.arm_error) {
            (Some(ms), _) => format!("emergency stop: {board}, arm stopped in {ms:.2} ms{loader}"),
            (None, Some(e)) => format!("emergency stop: {board}, arm NOT confirmed stopped: {e}{loader}"),
            (None, None) => format!("emergency stop: {board} (no arm){loader}"),
        }
    }
}

/// A handle that any thread may hold and press.
#[derive(Clone)]
pub struct EmergencyStop {
    pub(super) board_abort: Arc<AtomicBool>,
    pub(super) arm: Option<Arc<Mutex<XArm>>>,
    /// The loading arm's own emergency-stop connection (unattended station).
    pub(super) loader_arm: Option<Arc<Mutex<XArm>>>,
    pub(super) commands: Sender<Command>,
}

/// Stops one arm on its emergency connection (connecting again when the link was lost); the time
/// from `t0` to its confirmation, or why it could not be confirmed.
fn stop_arm(arm: &Mutex<XArm>, t0: Instant) -> (Option<f64>, Option<String>) {
    let mut a = arm.lock().unwrap_or_else(|p| p.into_inner());
    let mut r = a.stop_now();
    if matches!(r, Err(crate::hardware::xarm::ArmError::Io(_) | crate::hardware::xarm::ArmError::Timeout { .. })) {
        // Its connection was lost (a dropped link): connect again and stop.
        r = a.reconnect().and_then(|_| a.stop_now());
    }
    match r {
        Ok(_) => (Some(t0.elapsed().as_secs_f64() * 1000.0), None),
        Err(e) => (None, Some(e.to_string())),
    }
}

impl EmergencyStop {
    pub fn press(&self) -> EstopReport {
        let t0 = Instant::now();
        self.board_abort.store(true, Ordering::SeqCst);
        let (arm_stopped_ms, arm_error) = self.arm.as_deref().map(|a| stop_arm(a, t0)).unwrap_or_default();
        let (loader_stopped_ms, loader_error) = self.loader_arm.as_deref().map(|a| stop_arm(a, t0)).unwrap_or_default();
        let report = EstopReport {
            board_stopped: true,
            arm_stopped_ms,
            arm_error,
            loader_stopped_ms,
            loader_error,
            total_ms: t0.elapsed().as_secs_f64() * 1000.0,
        };
        let _ = self.commands.send(Command::EmergencyStop(report.clone()));
        report
    }
}
