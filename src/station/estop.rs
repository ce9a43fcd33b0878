//! EMERGENCY STOP. [`EmergencyStop::press`] acts from the thread that calls it (the window's, the
//! runner's, the service's stop input), never through the controller's command queue, which may be
//! busy with a cycle. It commands every mover at the same time, each on a connection and a thread
//! of its own: the board (STOP on the motor driver's stop input, and a latch that refuses every
//! later MOVE, HOME and SERVO), the sorting arm and the loading arm (the xArm controller's
//! emergency stop, state 4). It then waits, bounded, for each confirmation, and reports only what
//! was confirmed. Then it tells the controller, which faults the station with the stage position
//! unknown: the stage is homed to its index before it turns again.
//!
//! This is the software's stop (IEC 60204-1 category 1: the drives decelerate under control, then
//! their power goes). The station's emergency-stop chain (the mushroom buttons and a safety relay
//! that cuts the drives' power) works without the PC; the board watches it on an input, stops the
//! driver at once when it opens, and the station presses this same stop when the board reports it.

use super::db::Database;
use super::record::StopSource;
use super::Command;
use crate::hardware::xarm::XArm;
use crate::hardware::{BoardStopper, GateState};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What one mover's stop came to.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub enum StopPart {
    /// The mover confirmed it stopped, this long after the press (station time).
    Confirmed { ms: f64, detail: String },
    /// It could not be confirmed: why.
    NotConfirmed { why: String },
    /// The station has no such mover.
    Absent,
}

impl StopPart {
    fn text(&self, name: &str) -> Option<String> {
        match self {
            StopPart::Confirmed { ms, detail } => Some(format!("{name} stopped{detail} in {ms:.0} ms")),
            StopPart::NotConfirmed { why } => Some(format!("{name} NOT confirmed stopped: {why}")),
            StopPart::Absent => None,
        }
    }

    pub fn confirmed(&self) -> bool {
        !matches!(self, StopPart::NotConfirmed { .. })
    }
}

/// What an emergency stop did.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EstopReport {
    pub stage: StopPart,
    pub sorting_arm: StopPart,
    pub loading_arm: StopPart,
    /// Time from the press until every confirmation came or was given up (station time).
    pub total_ms: f64,
}

impl EstopReport {
    /// `emergency stop: stage stopped after S of N steps in X ms, sorting arm stopped in Y ms, …`
    pub fn line(&self) -> String {
        let parts: Vec<String> =
            [(&self.stage, "stage"), (&self.sorting_arm, "sorting arm"), (&self.loading_arm, "loading arm")]
                .into_iter()
                .filter_map(|(p, name)| p.text(name))
                .collect();
        format!("emergency stop: {}", parts.join(", "))
    }

    /// Every mover the station has confirmed it stopped.
    pub fn all_confirmed(&self) -> bool {
        self.stage.confirmed() && self.sorting_arm.confirmed() && self.loading_arm.confirmed()
    }
}

/// Where the station stands with respect to an emergency stop, for the window, `cubeqc status`
/// and the service's log.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct StopView {
    pub gate: GateState,
    /// `stop: latched since T (how)`, `stop: reset by NAME at T, recovery needed`, `stop: none`.
    pub line: String,
    /// What Recover moves, in order (`the sorting arm goes to standby at 25 % speed, then the
    /// stage homes`).
    pub recovery: String,
    /// Motion commands that passed the gate since this station started.
    pub motion_commands: u64,
}

impl StopView {
    /// The window's words for it: `stopped — reset; press Recover to move …`.
    pub fn headline(&self) -> Option<String> {
        match self.gate {
            GateState::Clear => None,
            GateState::Latched => Some(format!("{}: reset needed", self.line.trim_start_matches("stop: "))),
            GateState::ResetPending => Some(format!("stopped — reset; press Recover to move: {}", self.recovery)),
        }
    }
}

/// A handle that any thread may hold and press.
#[derive(Clone)]
pub struct EmergencyStop {
    pub(super) board: BoardStopper,
    /// The driver's steps per stored operation (for "S of N steps").
    pub(super) op_steps: [u64; 4],
    /// How long each confirmation is waited for (station time).
    pub(super) within: Duration,
    pub(super) arm: Option<Arc<Mutex<XArm>>>,
    /// The loading arm's own emergency-stop connection (unattended station).
    pub(super) loader_arm: Option<Arc<Mutex<XArm>>>,
    pub(super) commands: Sender<Command>,
    /// A connection of the stop's own to the station's record: the stop is written there before
    /// its report is given.
    pub(super) record: Option<Arc<Mutex<Database>>>,
}

/// Stops one arm on its emergency connection (connecting again when the link was lost), and waits
/// until it is still, all within `within` of station time.
fn stop_arm(arm: &Mutex<XArm>, within: Duration, clock: &dyn crate::hardware::clock::Clock) -> Result<(), String> {
    let t0 = clock.elapsed();
    let mut a = arm.lock().unwrap_or_else(|p| p.into_inner());
    let mut r = a.stop_now(within, clock);
    let left = within.saturating_sub(clock.elapsed().saturating_sub(t0));
    if matches!(r, Err(crate::hardware::xarm::ArmError::NoStopAnswer(_))) && left > Duration::from_millis(50) {
        // Its connection was lost (a dropped link): connect again and stop.
        r = a.reconnect().and_then(|_| a.stop_now(left, clock));
    }
    r.map(|_| ()).map_err(|e| e.to_string())
}

impl EmergencyStop {
    /// EMERGENCY STOP from the window's button.
    pub fn press(&self) -> EstopReport {
        self.press_from(StopSource::Button, None)
    }

    /// EMERGENCY STOP from `source` (`unix_user`: who, when the stop socket knows): every mover
    /// commanded at once, each confirmation waited for (bounded), the stop written into the record,
    /// then the controller told.
    pub fn press_from(&self, source: StopSource, unix_user: Option<&str>) -> EstopReport {
        let clock = self.board.clock().clone();
        let t0 = clock.elapsed();
        let since =
            move |c: &dyn crate::hardware::clock::Clock| (c.elapsed().saturating_sub(t0)).as_secs_f64() * 1000.0;
        let report = std::thread::scope(|s| {
            let board = s.spawn(|| {
                let (op, r) = self.board.stop(self.within);
                let ms = since(clock.as_ref());
                match r {
                    Ok(d) if d.was_moving => {
                        let detail = match op {
                            Some(Some(op)) => {
                                format!(" after {} of {} steps", d.steps, self.op_steps[(op as usize).min(3)])
                            }
                            Some(None) => format!(" after {} steps of its return to the index", d.steps),
                            None => format!(" after {} steps of a move the station no longer waited for", d.steps),
                        };
                        StopPart::Confirmed { ms, detail }
                    }
                    Ok(_) => StopPart::Confirmed { ms, detail: " at rest".into() },
                    Err(e) => StopPart::NotConfirmed { why: e.to_string() },
                }
            });
            let arm = |a: Option<Arc<Mutex<XArm>>>| {
                let clock = clock.clone();
                s.spawn(move || match a {
                    None => StopPart::Absent,
                    Some(a) => match stop_arm(&a, self.within, clock.as_ref()) {
                        Ok(()) => StopPart::Confirmed { ms: since(clock.as_ref()), detail: String::new() },
                        Err(why) => StopPart::NotConfirmed { why },
                    },
                })
            };
            let sorting = arm(self.arm.clone());
            let loading = arm(self.loader_arm.clone());
            let join = |h: std::thread::ScopedJoinHandle<'_, StopPart>| {
                h.join().unwrap_or_else(|_| StopPart::NotConfirmed { why: "its stop thread failed".into() })
            };
            EstopReport {
                stage: join(board),
                sorting_arm: join(sorting),
                loading_arm: join(loading),
                total_ms: since(clock.as_ref()),
            }
        });
        let id = self.record.as_ref().and_then(|db| {
            let db = db.lock().unwrap_or_else(|p| p.into_inner());
            db.record_stop(source, unix_user, &report.line())
                .map_err(|e| tracing::warn!("the stop could not be written into the record: {e}"))
                .ok()
        });
        let _ = self.commands.send(Command::EmergencyStop(report.clone(), id, source));
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_says_only_what_was_confirmed() {
        let r = EstopReport {
            stage: StopPart::Confirmed { ms: 41.6, detail: " after 132 of 250 steps".into() },
            sorting_arm: StopPart::NotConfirmed { why: "no reply from 127.0.0.1:502".into() },
            loading_arm: StopPart::Confirmed { ms: 12.0, detail: String::new() },
            total_ms: 1000.0,
        };
        assert_eq!(
            r.line(),
            "emergency stop: stage stopped after 132 of 250 steps in 42 ms, sorting arm NOT confirmed stopped: \
             no reply from 127.0.0.1:502, loading arm stopped in 12 ms"
        );
        assert!(!r.all_confirmed());
        let r = EstopReport { sorting_arm: StopPart::Absent, loading_arm: StopPart::Absent, ..r };
        assert_eq!(r.line(), "emergency stop: stage stopped after 132 of 250 steps in 42 ms");
        assert!(r.all_confirmed());
    }
}
