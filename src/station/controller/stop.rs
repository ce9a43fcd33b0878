//! Leaving an emergency stop in three acts, each by a person and recorded with who and when:
//!
//! 1. **reset** ([`Controller::reset_stop`]): accepted only while the board reports the stop chain
//!    closed and its STOP input released; releases the firmware's latch, the record's and the
//!    gate's — and moves nothing;
//! 2. **recover** ([`Controller::recover`]): the recovery motions, one mover at a time at
//!    `[stop] recovery_speed_fraction`, under the interlock — the sorting arm to standby, the
//!    loading arm to standby, the cubes accounted for, then the stage homes;
//! 3. **start**: automatic mode or the next trigger, as after any fault.
//!
//! The latch lives in the record (`stops`): a station that opens a database whose last stop is not
//! reset stays stopped and moves nothing ([`Controller::start_from_record`]).

use super::*;
use crate::hardware::GateState;
use crate::station::access::{self, Actor};
use crate::station::db::StopStatus;
use crate::station::estop::StopView;
use crate::station::record::StopSource;

impl Controller {
    /// What Recover moves, in order, in the window's words.
    pub(super) fn recovery_plan(&self) -> String {
        let pct = (self.cfg.stop.recovery_speed_fraction * 100.0).round();
        let mut steps = Vec::new();
        if self.dev.arm.is_some() {
            steps.push(format!("the sorting arm goes to standby at {pct} % speed"));
        }
        if self.dev.loader.input_box().is_some() {
            steps.push(format!("the loading arm goes to standby at {pct} % speed"));
        }
        steps.push("the stage homes to its index".into());
        steps.join(", then ")
    }

    /// Reads the record's stop line again (after `stops` was written).
    fn refresh_stop_line(&mut self) {
        self.stop_line = match self.db.stop_status() {
            Ok(s) => s.line(),
            Err(e) => format!("stop: the record cannot say ({e})"),
        };
    }

    pub(super) fn stop_view(&self) -> StopView {
        StopView {
            gate: self.gate.state(),
            line: self.stop_line.clone(),
            recovery: self.recovery_plan(),
            motion_commands: self.gate.passed(),
        }
    }

    pub(super) fn send_stop_view(&self) {
        self.send(Event::Stop(self.stop_view()));
    }

    /// At start: the record decides. No stop holds → the board's own power-up latch is reset
    /// (recorded) and the station prepares its movers; a stop holds → it stays stopped and moves
    /// nothing. True when the station may move.
    pub(super) fn start_from_record(&mut self) -> bool {
        let status = match self.db.stop_status() {
            Ok(s) => s,
            Err(e) => {
                self.gate.latch();
                self.fault(FaultKind::Database, &format!("cannot read the stop latch from the record: {e}"), false);
                return false;
            }
        };
        match status {
            StopStatus::None => match self.dev.board.reset() {
                Ok(was) => {
                    self.log(
                        "stop",
                        &format!("board stop latch reset at start (it was {was}); the record holds no stop"),
                    );
                    true
                }
                Err(e) => {
                    // The chain is open or the STOP input pressed: that is a stop of its own.
                    let text = format!("at start the board refused to release its latch: {e}");
                    self.latch_in_record(StopSource::Board, &text);
                    self.fault(FaultKind::EmergencyStop, &format!("{text}: reset needed"), false);
                    false
                }
            },
            // The gate and the stop's row were taken from the record when the station started.
            StopStatus::Latched(_) => {
                let text = format!("{}: reset needed", status.line().trim_start_matches("stop: "));
                self.fault(FaultKind::EmergencyStop, &text, false);
                false
            }
            StopStatus::ResetNotRecovered(_) => {
                let text = format!("stopped — reset; press Recover to move: {}", self.recovery_plan());
                self.fault(FaultKind::EmergencyStop, &text, false);
                false
            }
        }
    }

    /// Writes a stop the station found (not pressed through [`EmergencyStop`]) into the record.
    fn latch_in_record(&mut self, how: StopSource, text: &str) {
        self.gate.latch();
        match self.db.record_stop(how, None, text) {
            Ok(id) => self.stop_id = Some(id),
            Err(e) => tracing::warn!("cannot record the stop: {e}"),
        }
        self.refresh_stop_line();
    }

    pub(super) fn emergency_stopped(&mut self, report: EstopReport, id: Option<i64>, how: StopSource) {
        // Every mover was already commanded by the press, and the gate latched.
        let text = report.line();
        self.gate.latch();
        match id {
            Some(id) => {
                // Written by the press, on its own connection.
                self.stop_id = Some(id);
                self.refresh_stop_line();
            }
            None => self.latch_in_record(how, &text),
        }
        self.log("emergency_stop", &text);
        self.send(Event::EmergencyStopped(report));
        if self.auto.on {
            // Nothing resumes by itself: `start` after the recovery.
            self.auto = AutoState::default();
            self.log("automatic", "automatic mode off: emergency stop (start it again after the recovery)");
            self.send(Event::Automatic { on: false, why: Some(FaultKind::EmergencyStop.as_str().into()) });
        }
        // Whatever fault the stop caused in the cycle in progress, the station now stands in an
        // emergency stop with the stage position unknown.
        self.fault(FaultKind::EmergencyStop, &text, false);
        self.send_stop_view();
    }

    /// A fault of kind emergency stop that no press reported (the board's own latch answered a
    /// move): the gate latches and the record holds it too.
    pub(super) fn latch_found(&mut self, text: &str) {
        if self.gate.state() == GateState::Clear {
            self.latch_in_record(StopSource::Board, text);
        }
    }

    fn may_reset(&self, by: &Actor, act: &str) -> Result<(), String> {
        access::require(by, self.cfg.stop.reset_role(), act).map_err(|e| e.to_string())
    }

    /// The first act: releases the latch when the chain is closed and the STOP input released.
    /// Moves nothing.
    pub(super) fn reset_stop(&mut self, by: &Actor, unix: Option<&str>) {
        if let Err(why) = self.may_reset(by, "resetting an emergency stop") {
            return self.refuse(&format!("reset refused: {why}"));
        }
        match self.gate.state() {
            GateState::Clear => return self.refuse("reset refused: no emergency stop holds"),
            GateState::ResetPending => {
                return self.refuse(&format!(
                    "reset refused: the stop is reset already; recover next ({})",
                    self.recovery_plan()
                ))
            }
            GateState::Latched => {}
        }
        let inputs = match self.dev.board.inputs() {
            Ok(i) => Ok(i),
            // A board that restarted or was unplugged: opening it again moves nothing.
            Err(_) => self.dev.board.reconnect().and_then(|v| {
                self.board_version = v;
                self.dev.board.inputs()
            }),
        };
        let inputs = match inputs {
            Ok(i) => i,
            Err(e) => {
                return self
                    .refuse(&format!("reset refused: the board cannot say whether the stop chain is closed: {e}"))
            }
        };
        if inputs.chain_open {
            return self.refuse(
                "reset refused: the emergency-stop chain is open: release the button and reset the safety relay first",
            );
        }
        if inputs.stop_input_pressed {
            return self.refuse("reset refused: the board's STOP input is pressed: release the stop button first");
        }
        if let Err(e) = self.dev.board.reset() {
            return self.refuse(&format!("reset refused: the board kept its latch: {e}"));
        }
        let Some(id) = self.stop_id else {
            return self.refuse("reset refused: the record holds no stop to reset");
        };
        if let Err(e) = self.db.reset_stop(id, by, unix) {
            // The record still says latched: so does the board again.
            let _ = self.dev.board.stop();
            return self.refuse(&format!("reset refused, the stop holds: {e}"));
        }
        self.gate.reset();
        self.refresh_stop_line();
        let plan = self.recovery_plan();
        self.log("reset", &format!("emergency stop reset by {}: nothing moved; Recover moves: {plan}", by.name));
        if let Mode::Faulted { kind, state_known, .. } = self.mode.clone() {
            self.mode =
                Mode::Faulted { kind, text: format!("stopped — reset; press Recover to move: {plan}"), state_known };
        }
        self.send_stop_view();
    }

    /// The second act: the recovery motions, one mover at a time at the reduced speed. A mover
    /// that fails leaves the stop reset and the station stopped with its error; Recover again.
    pub(super) fn recover(&mut self, by: &Actor, unix: Option<&str>) {
        if let Err(why) = self.may_reset(by, "recovering after an emergency stop") {
            return self.refuse(&format!("recover refused: {why}"));
        }
        match self.gate.state() {
            GateState::Clear => return self.refuse("recover refused: no emergency stop holds"),
            GateState::Latched => {
                return self.refuse("recover refused: the emergency stop is not reset: reset it first (cubeqc reset)")
            }
            GateState::ResetPending => {}
        }
        let gate = self.gate.clone();
        let Some(guard) = gate.recovering() else {
            return self.refuse("recover refused: the emergency stop latched again: reset it first");
        };
        let plan = self.recovery_plan();
        self.log("recover", &format!("recovery by {}: {plan}", by.name));
        let fraction = self.cfg.stop.recovery_speed_fraction;
        let stopped = |c: &mut Self, what: &str, e: String| {
            let text = format!("recovery stopped: {what}: {e}; the stop stays reset: recover again once it is fixed");
            c.fault(FaultKind::EmergencyStop, &text, false);
        };
        if let Some(arm) = self.dev.arm.as_mut() {
            let slow = crate::station::robot::slowed(&self.cfg.robot, fraction);
            let mut r = crate::station::robot::prepare(arm, &slow);
            if matches!(
                r,
                Err(crate::hardware::xarm::ArmError::Io(_) | crate::hardware::xarm::ArmError::Timeout { .. })
            ) {
                r = arm.reconnect().and_then(|_| crate::station::robot::prepare(arm, &slow));
            }
            if let Err(e) = r {
                return stopped(self, "sorting arm", e.to_string());
            }
        }
        if let Err(e) = self.dev.loader.recover(fraction) {
            return stopped(self, "loading arm", e);
        }
        if let Err(why) = self.safe_to_release() {
            return stopped(self, "before the stage homes", why);
        }
        (self.sorting.at_hover, self.sorting.place_ended) = (false, None);
        if !self.account_for_cup() {
            return;
        }
        if !self.after_acknowledge(FaultKind::EmergencyStop, false) {
            return;
        }
        if let Mode::Faulted { .. } = self.mode {
            // Homing failed: the fault says why; the stop stays reset.
            return;
        }
        guard.complete();
        if let Some(id) = self.stop_id.take() {
            if let Err(e) = self.db.recovered_stop(id, by, unix) {
                tracing::warn!("cannot record the recovery: {e}");
            }
            self.refresh_stop_line();
        }
        self.log("recover", &format!("recovered by {}: the station is ready (start it again)", by.name));
        self.send_stop_view();
    }
}
