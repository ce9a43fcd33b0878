//! The arm's part of a robot cycle: pick the cube at the pick position (one retry when suction is
//! not reached), and place it into its slot. Moves are linear, with an approach above each pose.

use super::config::{RobotConfig, ZonesConfig};
use super::interlock::Mover;
use crate::hardware::clock::Clock;
use crate::hardware::xarm::{ArmError, XArm};
use std::time::Duration;

/// `p` raised by `dz` (its approach pose).
pub fn above(p: [f32; 6], dz: f32) -> [f32; 6] {
    let mut q = p;
    q[2] += dz;
    q
}

/// How long the cup's vacuum takes to let go after suction stops (station time).
pub const RELEASE_MS: u64 = 50;

fn go(arm: &mut XArm, r: &RobotConfig, pose: [f32; 6]) -> Result<(), ArmError> {
    arm.move_line(pose, r.speed_mm_s, r.acc_mm_s2)?;
    arm.wait_motion(Duration::from_millis(r.motion_timeout_ms))
}

/// Where the sorting arm waits for the stage's half step: the approach height over the pick, out
/// of the pick zone.
pub fn hover_pose(r: &RobotConfig) -> [f32; 6] {
    above(r.pick_pose, r.approach_mm)
}

/// To the hover pose over the pick (during the first half-turn).
pub fn to_hover(arm: &mut XArm, r: &RobotConfig) -> Result<(), ArmError> {
    go(arm, r, hover_pose(r))
}

/// Picks the cube at the pick position, from the hover pose; Ok(false) when suction was not
/// reached twice (the cube stays on the platform and drops into the defective box).
pub fn pick(arm: &mut XArm, r: &RobotConfig) -> Result<bool, ArmError> {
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

/// Where a placed cube went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Placed {
    /// Into its slot.
    InSlot,
    /// The slot did not take it (the proximity sensor still saw it on the lifted cup):
    /// it was put into the reinspection box instead.
    Jammed,
}

/// Places the held cube into the slot of `category` at `slot` ([`RobotConfig::slot_pose`]),
/// orientation kept, and heads back for the hover pose (the move is commanded, not waited for:
/// the next [`to_hover`] waits). A cube still on the cup after the release goes into the
/// reinspection box.
pub fn place(
    arm: &mut XArm,
    r: &RobotConfig,
    clock: &dyn Clock,
    slot: [f32; 6],
    category: u8,
) -> Result<Placed, ArmError> {
    go(arm, r, above(slot, r.approach_mm))?;
    go(arm, r, slot)?;
    arm.set_vacuum(false)?;
    clock.sleep(Duration::from_millis(RELEASE_MS));
    // Lifted clear of the slot, the proximity sensor sees only what stayed on the cup (the vacuum
    // switch reads off once the vacuum is off, cube or not).
    go(arm, r, above(slot, r.approach_mm))?;
    if arm.proximity()? {
        let bin = r.reinspect_pose;
        go(arm, r, above(bin, r.approach_mm))?;
        go(arm, r, bin)?;
        // Suction on and off again: the cube is let go of over the box.
        arm.set_vacuum(true)?;
        clock.sleep(Duration::from_millis(RELEASE_MS));
        arm.set_vacuum(false)?;
        clock.sleep(Duration::from_millis(RELEASE_MS));
        go(arm, r, above(bin, r.approach_mm))?;
        if arm.proximity()? {
            return Err(ArmError::Protocol(format!(
                "the cube slot {category} did not take is still on the cup over the reinspection box"
            )));
        }
        arm.move_line(hover_pose(r), r.speed_mm_s, r.acc_mm_s2)?;
        return Ok(Placed::Jammed);
    }
    arm.move_line(hover_pose(r), r.speed_mm_s, r.acc_mm_s2)?;
    Ok(Placed::InSlot)
}

/// Puts the held cube down at `pose` (the reference cube into its nest) and heads back for the
/// hover pose, as [`place`].
pub fn place_at(arm: &mut XArm, r: &RobotConfig, clock: &dyn Clock, pose: [f32; 6]) -> Result<(), ArmError> {
    go(arm, r, above(pose, r.approach_mm))?;
    go(arm, r, pose)?;
    arm.set_vacuum(false)?;
    clock.sleep(Duration::from_millis(RELEASE_MS));
    go(arm, r, above(pose, r.approach_mm))?;
    arm.move_line(hover_pose(r), r.speed_mm_s, r.acc_mm_s2)
}

/// `r` with its speed at `fraction` (the recovery after an emergency stop), timeouts stretched.
pub fn slowed(r: &RobotConfig, fraction: f64) -> RobotConfig {
    let f = fraction.clamp(0.01, 1.0);
    let mut s = r.clone();
    s.speed_mm_s *= f as f32;
    s.motion_timeout_ms = (s.motion_timeout_ms as f64 / f).ceil() as u64;
    s
}

/// Enables the arm and sends it to standby. A cube still held on the cup (after an emergency stop
/// or an error on its way) stays held, to be taken off at standby by the person told where it is,
/// never let go of over the carousel.
pub fn prepare(arm: &mut XArm, r: &RobotConfig) -> Result<(), ArmError> {
    arm.clean_error()?;
    arm.enable()?;
    if !arm.suction()? {
        arm.set_vacuum(false)?;
    }
    go(arm, r, r.standby_pose)
}

/// The arm check of `cubeqc arm check` and the GUI, step by step: version, state and errors,
/// enable, home and back to where it stood (slowly), vacuum on and off with the suction sensor,
/// the report stream.
pub fn check(arm: &mut XArm) -> Vec<(String, Result<String, String>)> {
    use crate::hardware::xarm::protocol;
    const SPEED_MM_S: f32 = 100.0;
    const ACC_MM_S2: f32 = 1000.0;
    let slow = Duration::from_secs(30);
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
    let enabled = arm.clean_error().and_then(|_| arm.enable());
    step("enable", enabled.map(|_| "motors on, position mode, ready".into()));
    let start = arm.pose();
    step("pose", start.as_ref().map(|p| format!("{p:.1?}")).map_err(|e| ArmError::Protocol(e.to_string())));
    let home = crate::hardware::xarm::HOME_POSE;
    let r = arm.move_line(home, SPEED_MM_S, ACC_MM_S2).and_then(|_| arm.wait_motion(slow));
    step("move to home", r.map(|_| format!("{home:.1?}")));
    if let Ok(p) = start {
        let r = arm.move_line(p, SPEED_MM_S, ACC_MM_S2).and_then(|_| arm.wait_motion(slow));
        step("move back", r.map(|_| format!("{p:.1?}")));
    }
    let on = arm.set_vacuum(true).and_then(|_| {
        std::thread::sleep(Duration::from_millis(300));
        arm.suction()
    });
    step(
        "vacuum on",
        on.map(|s| format!("suction sensor {}", if s { "on (object held)" } else { "off (nothing held)" })),
    );
    let off = arm.set_vacuum(false).and_then(|_| arm.suction()).and_then(|s| {
        if s {
            Err(ArmError::Protocol("suction still on".into()))
        } else {
            Ok("suction sensor off".into())
        }
    });
    step("vacuum off", off);
    let report = match arm.report() {
        Some((r, age)) => Ok(format!("state {}, error {}, {:.0} ms old", r.state, r.error, age.as_secs_f64() * 1e3)),
        None => Err(ArmError::Protocol("no report frame received".into())),
    };
    step("report stream", report);
    out
}

/// Whether an arm's reported pose is at `target` (within 1 mm in x, y and z).
pub fn near(pose: [f32; 6], target: [f32; 6]) -> bool {
    (0..3).all(|i| (pose[i] - target[i]).abs() <= 1.0)
}

/// What "the arm's own position says it left its zone over the carousel" means: its reported pose
/// lies outside the zone ([`ZonesConfig::contains`]) around `over_platform`, its pose over the
/// zone's platform. `who` names the arm in the reason given otherwise.
pub fn check_out_of_zone(
    arm: &mut XArm,
    zones: &ZonesConfig,
    over_platform: [f32; 6],
    who: Mover,
) -> Result<(), String> {
    let pose = arm.pose().map_err(|e| format!("{who} cannot say where it is: {e}"))?;
    if zones.contains(pose, over_platform) {
        return Err(format!(
            "{who} is over the carousel (at x {:.0}, y {:.0}, z {:.0} mm): move it out of its zone, then acknowledge",
            pose[0], pose[1], pose[2]
        ));
    }
    Ok(())
}
