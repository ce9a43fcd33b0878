//! Faults and the way back: a fault stops the cycle, acknowledgement retries it or clears the
//! carousel, Home takes every cube off, EMERGENCY STOP, a configuration reloaded between cycles,
//! and the end of the run.

use super::*;

impl Controller {
    pub(super) fn fault(&mut self, kind: FaultKind, text: &str, state_known: bool) {
        if kind == FaultKind::EmergencyStop {
            self.latch_found(text);
        }
        if let Err(e) = self.db.fault(Some(self.run), self.cycle + 1, kind, text, state_known) {
            // A database that refuses writes cannot record its own fault; the clients are told.
            tracing::warn!("cannot record the {kind} fault: {e}");
        }
        if let Some(s) = self.dev.sim.as_ref() {
            s.fault_raised(kind);
        }
        self.mode = Mode::Faulted { kind, text: text.into(), state_known };
        tracing::info!("cycle {}: {kind} fault: {text}", self.cycle + 1);
        self.send(Event::Fault { cycle: self.cycle + 1, kind, text: text.into(), state_known });
        self.send_counts();
        self.notify_fault(kind, text);
    }

    /// Raises a fault and ends the step.
    pub(super) fn stop(&mut self, kind: FaultKind, text: &str, state_known: bool) -> Stop {
        self.fault(kind, text, state_known);
        Stop
    }

    pub(super) fn db_stop(&mut self, e: DbError, state_known: bool) -> Stop {
        self.stop(FaultKind::Database, &e.to_string(), state_known)
    }

    /// Before an emergency stop is let go: the stop chain is closed again and each arm's own
    /// position says it is out of its zone over the carousel. The reason otherwise.
    pub(super) fn safe_to_release(&mut self) -> Result<(), String> {
        let inputs = self
            .dev
            .board
            .inputs()
            .map_err(|e| format!("the board cannot say whether the stop chain is closed: {e}"))?;
        if inputs.chain_open {
            return Err(
                "the emergency-stop chain is still open: release the button, reset the safety relay, then acknowledge"
                    .into(),
            );
        }
        if let Some(arm) = self.dev.arm.as_mut() {
            use crate::station::interlock::Mover;
            crate::station::robot::check_out_of_zone(
                arm,
                &self.cfg.zones,
                self.cfg.robot.pick_pose,
                Mover::SortingArm,
            )?;
            self.dev.interlock.leave(Mover::SortingArm);
        }
        if self.dev.loader.input_box().is_some() {
            self.dev.loader.check_out_of_zone()?;
        }
        Ok(())
    }

    /// A saved configuration: the live keys (and the analysis files, read again) are taken on
    /// between cycles; the keys that need a restart are named. Nothing changes when a file the new
    /// configuration names does not load.
    pub(super) fn reload(&mut self, new: StationConfig) {
        let changes = match crate::config::changes(&self.cfg, &new) {
            Ok(c) => c,
            Err(e) => return self.send(Event::Refused { why: format!("reload: {e}") }),
        };
        let (analysis, criteria, calibration) = match load_analysis_files(&new.analysis) {
            Ok(files) => files,
            Err(e) => return self.send(Event::Refused { why: format!("reload refused, nothing changed: {e}") }),
        };
        // The box in the station now must hold the new criteria's categories.
        let slots = match self.cfg.robot.slot_layout(&criteria.categories) {
            Ok(l) => l,
            Err(e) => return self.send(Event::Refused { why: format!("reload refused, nothing changed: {e}") }),
        };
        // One slot never holds cubes of two definitions: new categories need an empty box.
        let new_id = criteria.identity();
        if criteria.categories != self.criteria.categories {
            let held = match self.db.box_contents() {
                Ok(b) => b,
                Err(e) => return self.send(Event::Refused { why: format!("reload refused, nothing changed: {e}") }),
            };
            if held.cubes > 0 {
                return self.send(Event::Refused {
                    why: format!(
                        "reload refused, nothing changed: the categories change (criteria {} with {} categories → {} with {}) \
                         but the sorting box holds {} cubes in {} slots: replace or empty the box first",
                        self.criteria_id.fingerprint,
                        self.criteria_id.categories,
                        new_id.fingerprint,
                        new_id.categories,
                        held.cubes,
                        held.slots
                    ),
                });
            }
        }
        if new_id != self.criteria_id {
            if let Err(e) = self.db.record_criteria(self.run, &new_id, "reload") {
                return self.send(Event::Refused { why: format!("reload refused, nothing changed: {e}") });
            }
        }
        let (applied, restart): (Vec<String>, Vec<String>) =
            changes.into_iter().map(|c| c.key).partition(|k| StationConfig::is_live_key(k));
        self.cfg.apply_live(&new);
        (self.analysis, self.criteria, self.calibration, self.slots) = (analysis, criteria, calibration, slots);
        self.criteria_id = new_id;
        let text = format!(
            "configuration reloaded: analysis files read again{}{}",
            if applied.is_empty() { String::new() } else { format!("; applied {}", applied.join(", ")) },
            if restart.is_empty() { String::new() } else { format!("; a restart takes on {}", restart.join(", ")) }
        );
        self.log("reload", &text);
        self.send(Event::Reloaded { applied, restart });
    }

    pub(super) fn acknowledge(&mut self) {
        let Mode::Faulted { kind, state_known, .. } = self.mode.clone() else {
            return;
        };
        if kind == FaultKind::EmergencyStop || self.gate.state() != crate::hardware::GateState::Clear {
            return self.refuse(&format!(
                "an emergency stop is not acknowledged: Reset releases it (moves nothing), then Recover moves: {}",
                self.recovery_plan()
            ));
        }
        if kind == FaultKind::Camera {
            self.watch_cameras();
            if !self.cameras.gone.is_empty() {
                let list: Vec<String> = self.cameras.gone.iter().map(usize::to_string).collect();
                return self.refuse(&format!(
                    "camera {} still gone: plug it in again; the station reopens it when it is back",
                    list.join(", ")
                ));
            }
        }
        if kind == FaultKind::Arm {
            if let Some(arm) = self.dev.arm.as_mut() {
                let mut r = crate::station::robot::prepare(arm, &self.cfg.robot);
                if matches!(
                    r,
                    Err(crate::hardware::xarm::ArmError::Io(_) | crate::hardware::xarm::ArmError::Timeout { .. })
                ) {
                    // The connection was lost: connect again.
                    r = arm.reconnect().and_then(|_| crate::station::robot::prepare(arm, &self.cfg.robot));
                }
                if let Err(e) = r {
                    return self.fault(FaultKind::Arm, &format!("still in error: {e}"), state_known);
                }
            }
        }
        if matches!(kind, FaultKind::Loader | FaultKind::LoaderHeldCube | FaultKind::Interlock) {
            if let Err(e) = self.dev.loader.recover(1.0) {
                return self.fault(FaultKind::Loader, &format!("still in error: {e}"), state_known);
            }
        }
        if matches!(kind, FaultKind::Board | FaultKind::Move | FaultKind::PositionLost) {
            match self.dev.board.reconnect() {
                Ok(v) => self.board_version = v,
                Err(e) => return self.fault(FaultKind::Board, &format!("still not answering: {e}"), state_known),
            }
            // A board that restarted (unplugged, its own watchdog) comes up latched; the record
            // holds no stop, and a person acknowledged the board's fault: its latch is reset.
            match self.dev.board.inputs() {
                Ok(i) if i.latch.is_some() => match self.dev.board.reset() {
                    Ok(was) => self.log("stop", &format!("board stop latch reset at acknowledgement (it was {was})")),
                    Err(e) => {
                        return self.fault(FaultKind::EmergencyStop, &format!("the board kept its latch: {e}"), false)
                    }
                },
                Ok(_) => {}
                Err(e) => return self.fault(FaultKind::Board, &format!("still not answering: {e}"), state_known),
            }
        }
        if matches!(kind, FaultKind::Interlock) || !state_known {
            // Each arm leaves the zone over the carousel only when its own position says so.
            if let Err(why) = self.safe_to_release() {
                return self.fault(kind, &format!("not acknowledged: {why}"), state_known);
            }
        }
        // A cube the loading arm fetched ahead goes back into its position (or is asked about).
        (self.sorting.at_hover, self.sorting.place_ended) = (false, None);
        if !self.account_for_cup() {
            return;
        }
        self.after_acknowledge(kind, state_known);
    }

    /// The end of an acknowledgement (or a recovery): the cubes sorted while the record could not
    /// say so, the faults acknowledged, the station ready, and homed when its position is unknown.
    /// False when a fault stopped it before it was ready.
    pub(super) fn after_acknowledge(&mut self, kind: FaultKind, state_known: bool) -> bool {
        let pending = std::mem::take(&mut self.unsorted);
        for (i, (id, label, destination)) in pending.iter().enumerate() {
            let r = match destination {
                Destination::Slot(c) => self.db.sort_into_slot(*id, *c),
                Destination::Box(_) => self.db.mark_sorted(*id),
            };
            match r {
                Ok(()) => self.send(Event::CubeSorted { label: label.clone(), destination: *destination }),
                Err(e) => {
                    self.unsorted.extend(pending[i..].iter().cloned());
                    self.fault(FaultKind::Database, &e.to_string(), state_known);
                    return false;
                }
            }
        }
        if let Err(e) = self.db.acknowledge_faults(Some(self.run)) {
            self.fault(FaultKind::Database, &e.to_string(), state_known);
            return false;
        }
        self.log("acknowledge", &format!("{kind} fault acknowledged"));
        // A cube seen on a platform the station did not load was taken off by the person who
        // acknowledged; the platform stays unloaded until imaging point 1 shows it empty.
        for platform in std::mem::take(&mut self.load.stray_seen) {
            if let Some(s) = self.dev.sim.as_ref() {
                s.stray_taken_off(platform);
            }
        }
        self.mode = Mode::Ready;
        if let Some((_, position)) = self.load.question.clone() {
            self.send(Event::LoaderCubeQuestion { position });
        }
        if !state_known {
            self.home(&format!("on the carousel when the {kind} fault left the stage position unknown: reinspect"));
        }
        self.send_counts();
        true
    }

    /// Clears the carousel (every cube flagged for reinspection) and homes the stage to its
    /// platform index: the carousel model then starts again from the index (platform 1 at the
    /// load position), never from a guess. Each cube is flagged in the database before the
    /// operator is told to take it off; a database error leaves the rest on the carousel and
    /// faults the station.
    pub(super) fn home(&mut self, note: &str) {
        self.take_off_reference();
        if let Some((id, label)) = self.sorting.arm_cube.clone().filter(|(id, _)| *id != 0) {
            let n = "in the arm's gripper (or dropped) at an arm fault: the operator took it for reinspection";
            if let Err(e) = self.db.flag(id, n) {
                return self.fault(FaultKind::Database, &e.to_string(), false);
            }
            self.sorting.arm_cube = None;
            self.sorting.arm_slot = None;
            self.send(Event::CubeFlagged { label, note: n.to_string() });
            // Not flagged again below.
            self.carousel.clear_where(|o| o.cube.db_id == id);
        }
        let ids: Vec<(i64, String)> = self.carousel.occupants().map(|o| (o.cube.db_id, o.cube.label.clone())).collect();
        for (id, label) in ids {
            if let Err(e) = self.db.flag(id, note) {
                return self.fault(FaultKind::Database, &e.to_string(), false);
            }
            self.carousel.clear_where(|o| o.cube.db_id == id);
            self.send(Event::CubeFlagged { label, note: note.to_string() });
        }
        if !self.account_for_cup() {
            return;
        }
        self.dev.loader.clear_carousel();
        if let Some(s) = self.dev.sim.as_ref() {
            s.carousel_cleared();
        }
        if let Some(arm) = self.dev.arm.as_mut() {
            if let Err(e) = arm.set_vacuum(false) {
                return self.fault(FaultKind::Arm, &format!("switching the vacuum off: {e}"), true);
            }
        }
        if let Err((kind, why)) = self.wait_ready() {
            let text = if kind == FaultKind::Move { format!("before homing: {why}") } else { why };
            return self.fault(kind, &text, false);
        }
        if let Err(e) = self.home_stage() {
            return self.fault(FaultKind::Move, &format!("homing the stage to its index: {e}"), false);
        }
        if let Err(e) = self.dev.board.set_servo(self.rest_deg()) {
            return self.fault(FaultKind::Board, &e.to_string(), true);
        }
        self.log("home", "carousel cleared, stage at its index (platform 1 at the load position)");
    }

    /// The driver's return to the platform index, under the interlock; the carousel model and
    /// the move count start again from it.
    pub(super) fn home_stage(&mut self) -> Result<(), String> {
        use crate::station::interlock::Phase;
        // At its index already (the sensor says so): the driver's return has nothing to seek.
        if self.dev.board.inputs().map_err(|e| e.to_string())?.at_index {
            self.cameras.ready_at = self.dev.clock.elapsed();
            self.carousel.set_at_index();
            self.sorting.half_done = false;
            self.dev.interlock.end_turn(Phase::FullStep);
            tracing::info!("stage at its index: not homed again");
            return Ok(());
        }
        self.dev.interlock.begin_turn().map_err(|e| e.to_string())?;
        let r = self.dev.board.home(self.cfg.board.home_timeout_ms);
        self.dev.interlock.end_turn(if r.is_ok() { Phase::FullStep } else { Phase::Unknown });
        let m = r.map_err(|e| e.to_string())?;
        self.cameras.ready_at = self.dev.clock.elapsed();
        self.carousel.set_at_index();
        self.sorting.half_done = false;
        tracing::info!("stage homed: {} steps to the index", m.steps);
        Ok(())
    }

    /// Waits (up to 10 s of station time) for the driver's READY without ALARM; otherwise the
    /// fault kind and why.
    pub(super) fn wait_ready(&mut self) -> Result<(), (FaultKind, String)> {
        let deadline = self.dev.clock.elapsed() + Duration::from_secs(10);
        loop {
            match self.dev.board.inputs() {
                Ok(i) if i.ready && !i.alarm => return Ok(()),
                Ok(_) if self.dev.clock.elapsed() < deadline => self.dev.clock.sleep(Duration::from_millis(20)),
                Ok(i) => {
                    let why = if i.alarm { "the driver signals ALARM" } else { "the driver is not READY" };
                    return Err((FaultKind::Move, why.to_string()));
                }
                Err(e) => return Err((FaultKind::Board, e.to_string())),
            }
        }
    }

    pub(super) fn finish(&mut self) {
        self.wait_for_notifications();
        // A fault raised here is in the record; the run ends all the same.
        self.account_for_cup();
        self.take_off_reference();
        let note = "on the carousel when the run was stopped: reinspect";
        let ids: Vec<(i64, String)> = self.carousel.occupants().map(|o| (o.cube.db_id, o.cube.label.clone())).collect();
        let mut left_on = 0;
        for (id, label) in ids {
            match self.db.flag(id, note) {
                Ok(()) => self.send(Event::CubeFlagged { label, note: note.into() }),
                Err(e) => {
                    // Stays `on_carousel`/`classified`: the next station on this database flags it.
                    left_on += 1;
                    self.send(Event::Log { text: format!("{label}: cannot flag it at the end of the run: {e}") });
                }
            }
        }
        if self.carousel.occupied() > 0 {
            self.dev.loader.clear_carousel();
            if let Some(s) = self.dev.sim.as_ref() {
                s.carousel_cleared();
            }
        }
        self.carousel.clear();
        let ended = if left_on == 0 { self.db.end_run(self.run).err() } else { None };
        if let Some(e) = ended {
            self.send(Event::Log { text: format!("cannot end run {}: {e}", self.run) });
        }
        self.mode = Mode::Stopped;
        let counts = match self.db.counts(Some(self.run)) {
            Ok(c) => Some(c),
            Err(e) => {
                self.send(Event::Log { text: format!("cannot count run {}: {e}", self.run) });
                None
            }
        };
        self.send(Event::Stopped { run: self.run, counts });
    }

    /// The reference cube, when it is on the carousel or in the sorting arm, is taken off and put
    /// back into its nest by the operator (it has no row to flag). True when it was there.
    pub(super) fn take_off_reference(&mut self) -> bool {
        let held = self.sorting.arm_cube.as_ref().is_some_and(|(id, _)| *id == 0);
        let on = !self.carousel.clear_where(|o| o.cube.reference).is_empty();
        if held || on {
            self.log("reference", "the reference cube was taken off: put it back into its nest");
        }
        held || on
    }
}
