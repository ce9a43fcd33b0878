//! Automatic mode, the unattended station's way of running: cycle after cycle by itself while the
//! station is ready, until the input box is done (then the carousel is finished) or a lead stops it;
//! a fault holds it until acknowledged, and every stop calls someone (`[notify]`).

use super::*;
use crate::station::notify::{NoticeCounts, StopNotice};
use std::sync::mpsc::{RecvTimeoutError, TryRecvError};

impl Controller {
    /// The next command; in automatic mode, while the station can cycle, a cycle runs whenever no
    /// command is waiting. None when the clients are gone.
    pub(super) fn next_command(&mut self, rx: &Receiver<Command>) -> Option<Command> {
        loop {
            self.record_notifications();
            if self.auto_can_cycle() {
                match rx.try_recv() {
                    Ok(c) => return Some(c),
                    Err(TryRecvError::Disconnected) => return None,
                    Err(TryRecvError::Empty) => {
                        self.auto_cycle();
                        self.status();
                        continue;
                    }
                }
            }
            if !self.cameras.gone.is_empty() {
                // A camera is gone: it is looked for at its by-path link while commands wait.
                match rx.recv_timeout(Duration::from_millis(200)) {
                    Ok(c) => return Some(c),
                    Err(RecvTimeoutError::Timeout) => {
                        self.watch_cameras();
                        continue;
                    }
                    Err(RecvTimeoutError::Disconnected) => return None,
                }
            }
            if self.notifier.pending > 0 {
                match rx.recv_timeout(Duration::from_millis(100)) {
                    Ok(c) => return Some(c),
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => return None,
                }
            }
            return rx.recv().ok();
        }
    }

    fn auto_can_cycle(&self) -> bool {
        // A latched emergency stop waits for its own command (the press sends it), not a cycle.
        self.auto.on && self.mode == Mode::Ready && self.load.question.is_none() && !self.dev.board.latched()
    }

    pub(super) fn set_automatic(&mut self, on: bool) {
        match (on, self.auto.on) {
            (true, _) => {
                if self.dev.board.latched() {
                    return self.refuse("Start automatic refused: an emergency stop is latched");
                }
                if let Mode::Faulted { kind, .. } = &self.mode {
                    return self.refuse(&format!("Start automatic refused: {kind} fault: acknowledge it first"));
                }
                if self.dev.loader.input_box().is_none() {
                    return self.send(Event::Refused { why: "automatic mode needs the loading arm ([loader])".into() });
                }
                self.auto = AutoState { on: true, finishing: false };
                self.log("automatic", "automatic mode on");
                self.send(Event::Automatic { on: true, why: None });
            }
            (false, true) => {
                self.auto.finishing = true;
                self.log("automatic", "stop automatic: no more loading; finishing the cubes on the carousel");
            }
            (false, false) => {}
        }
    }

    /// One automatic cycle, or the end of automatic mode when there is nothing left to do.
    fn auto_cycle(&mut self) {
        // A platform a cube was dropped over counts until imaging point 1 has shown it empty.
        let empty = self.carousel.occupants().next().is_none() && self.load.suspect.is_empty();
        let done = self.load.box_done || self.auto.finishing;
        if done && empty {
            let finishing = self.auto.finishing;
            if let Some(why) = self.load.recalibration_due.take() {
                // The carousel is finished: stop until someone recalibrates, and call them.
                self.log("automatic", "automatic mode off: recalibration due");
                self.fault(FaultKind::RecalibrationDue, &why, true);
                self.auto = AutoState::default();
                self.send(Event::Automatic { on: false, why: Some(FaultKind::RecalibrationDue.as_str().into()) });
                return;
            }
            let why = if finishing { "stopped by the operator" } else { "input box done" };
            self.auto = AutoState::default();
            self.log("automatic", &format!("automatic mode off: {why}"));
            self.send(Event::Automatic { on: false, why: Some(why.into()) });
            if !finishing {
                let text = self.input_line().unwrap_or_else(|| "nothing left to load".into());
                self.notify_stop(why, &text);
            }
            return;
        }
        self.cycle(!done);
    }

    /// `input box B: …` for the box in use.
    pub(super) fn input_line(&self) -> Option<String> {
        let (b, shape) = self.dev.loader.input_box()?;
        self.db.input_counts(&b, shape).ok().map(|c| c.line(&b))
    }

    /// The unattended station stopped: call someone. Only in automatic mode (an attended station
    /// has its operator).
    pub(super) fn notify_stop(&mut self, kind: &str, message: &str) {
        let counts = self.db.counts(Some(self.run)).unwrap_or_default();
        let input_to_go =
            self.dev.loader.input_box().and_then(|(b, shape)| self.db.input_counts(&b, shape).ok()).map(|c| c.to_go);
        let notice = StopNotice {
            station: self.cfg.station.name.clone(),
            time: crate::station::db::now_utc(),
            kind: kind.to_string(),
            message: message.to_string(),
            counts: NoticeCounts {
                cubes: counts.cubes,
                acceptable: counts.acceptable,
                reinspect: counts.reinspect,
                defective: counts.defective,
                unaccounted: counts.unaccounted,
                input_to_go,
            },
        };
        self.log("stop", &format!("{kind}: {message}"));
        if !self.notifier.notify(notice) {
            self.send(Event::Notified {
                kind: kind.into(),
                message: message.into(),
                outcome: "no notify command configured".into(),
            });
        }
    }

    /// At the end of the run: the calls still running come back (each is killed after its
    /// timeout), so that what became of them is in the record.
    pub(super) fn wait_for_notifications(&mut self) {
        let deadline = Instant::now() + Duration::from_millis(self.cfg.notify.timeout_ms) + Duration::from_secs(2);
        while self.notifier.pending > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
            self.record_notifications();
        }
    }

    /// Outcomes of notify calls that came back, into the record.
    fn record_notifications(&mut self) {
        for o in self.notifier.finished() {
            let text = format!("notify for {}: {}", o.kind, o.result);
            self.log(if o.ok { "notify" } else { "notify_failed" }, &text);
            self.send(Event::Notified { kind: o.kind, message: o.message, outcome: o.result });
        }
    }

    /// A fault while unattended stops the station until someone acknowledges it: call them.
    pub(super) fn notify_fault(&mut self, kind: FaultKind, text: &str) {
        if self.auto.on {
            self.notify_stop(kind.as_str(), text);
        }
    }

    /// A lead cleared a blocked slot (audited).
    pub(super) fn clear_slot(&mut self, slot: u8, by: &crate::station::access::Actor) {
        match self.db.clear_slot(by, slot) {
            Ok(()) => self.log("slot_cleared", &format!("slot {slot} cleared by {}", by.name)),
            Err(e) => self.send(Event::Refused { why: format!("clear slot {slot}: {e}") }),
        }
        self.send_blocked_slots();
    }

    /// The blocked slots to the clients.
    pub(super) fn send_blocked_slots(&self) {
        match self.db.blocked_slots() {
            Ok(b) => self.send(Event::BlockedSlots(b)),
            Err(e) => tracing::warn!("cannot read the blocked slots: {e}"),
        }
    }
}
