//! The arm's part of a robot cycle: pick the cube at the pick position (one retry when suction is
//! not reached), and place it into its slot. Moves are linear, with an approach above each pose.

use super::config::RobotConfig;
use crate::hardware::xarm::{ArmError, XArm};
use std::time::Duration;

fn above(p: [f32; 6], dz: f32) -> [f32; 6] {
    let mut q = p;
    q[2] += dz;
    q
}

fn go(arm: &mut XArm, r: &RobotConfig, pose: [f32; 6]) -> Result<(), ArmError> {
    arm.move_line(pose, r.speed_mm_s, r.acc_mm_s2)?;
    arm.wait_motion(Duration::from_millis(r.motion_timeout_ms))
}

/// Picks the cube at the pick position; Ok(false) when suction was not reached twice (the cube
/// stays on the platform and drops into the defective box).
pub fn pick(arm: &mut XArm, r: &RobotConfig) -> Result<bool, ArmError> {
    go(arm, r, above(r.pick_pose, r.approach_mm))?;
    for attempt in 0..2 {
        go(arm, r, r.pick_pose)?;
        match arm.grip(Duration::from_millis(r.grip_timeout_ms)) {
            Ok(()) => {
                go(arm, r, above(r.pick_pose, r.approach_mm))?;
                return Ok(true);
            }
            Err(ArmError::Suction(_)) => {
                arm.set_vacuum(false)?;
                tracing::info!("pick attempt {}: suction not reached", attempt + 1);
            }
            Err(e) => return Err(e),
        }
    }
    go(arm, r, above(r.pick_pose, r.approach_mm))?;
    Ok(false)
}

/// Places the held cube into slot `category`, orientation kept, and returns to standby.
pub fn place(arm: &mut XArm, r: &RobotConfig, category: u8) -> Result<(), ArmError> {
    let slot = r.slot_pose(category);
    go(arm, r, above(slot, r.approach_mm))?;
    go(arm, r, slot)?;
    arm.set_vacuum(false)?;
    std::thread::sleep(Duration::from_millis(50));
    go(arm, r, above(slot, r.approach_mm))?;
    go(arm, r, r.standby_pose)
}

/// Enables the arm and sends it to standby.
pub fn prepare(arm: &mut XArm, r: &RobotConfig) -> Result<(), ArmError> {
    arm.clean_error()?;
    arm.enable()?;
    arm.set_vacuum(false)?;
    go(arm, r, r.standby_pose)
}

/// The arm check of `cubeqc arm check`, step by step.
pub fn check(arm: &mut XArm, r: &RobotConfig) -> Vec<(String, Result<String, String>)> {
    use crate::hardware::xarm::protocol;
    let mut out: Vec<(String, Result<String, String>)> = Vec::new();
    let mut step =
        |name: &str, res: Result<String, ArmError>| out.push((name.to_string(), res.map_err(|e| e.to_string())));
    step("version", Ok(arm.version.clone()));
    step("state", arm.state().map(|s| s.to_string()));
    step(
        "error/warning",
        arm.error_warn()
            .map(|(e, w)| format!("{e} ({}), {w} ({})", protocol::error_text(e), protocol::warning_text(w))),
    );
    step("enable", prepare(arm, r).map(|_| "ready, at standby".into()));
    step("move to home", go(arm, r, crate::sim::arm::HOME_POSE).map(|_| "home".into()));
    step("move back", go(arm, r, r.standby_pose).map(|_| "standby".into()));
    let on = arm.set_vacuum(true).and_then(|_| {
        std::thread::sleep(Duration::from_millis(300));
        arm.suction()
    });
    step("vacuum on", on.map(|s| format!("suction sensor {}", if s { "on" } else { "off (nothing under the cup)" })));
    step(
        "vacuum off",
        arm.set_vacuum(false)
            .and_then(|_| arm.suction())
            .map(|s| format!("suction sensor {}", if s { "on" } else { "off" })),
    );
    out
}
