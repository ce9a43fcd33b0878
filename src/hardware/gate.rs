//! The one gate every motion command passes: the stage's MOVE and HOME, the sorting valve, either
//! arm's enable, motion, manual mode and vacuum. The board and the arms hold clones of the
//! station's gate and ask it before they send such a command, whatever path the command comes
//! from (the controller, `arm teach`, `lens capture`, `calibrate capture`, `board check`, the arm
//! check), so that one state decides for all of them.
//!
//! An emergency stop is left in three acts (ISO 13850 §4.1.4, IEC 60204-1 §9.2.5.4: resetting a
//! stop shall not by itself start the machine):
//!
//! | state | what passes |
//! |---|---|
//! | [`GateState::Latched`] | nothing that moves |
//! | [`GateState::ResetPending`] (reset, not recovered) | only the recovery's own motions, while [`MotionGate::recovering`] holds |
//! | [`GateState::Clear`] | everything |
//!
//! The gate counts what passed: `motion since start: N commands` of `cubeqc status` is that count.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Where the station stands with respect to an emergency stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum GateState {
    /// No stop holds: motion passes.
    Clear,
    /// A stop holds (or the record says it does): nothing moves until a reset.
    Latched,
    /// Reset, recovery not yet done: only the recovery moves.
    ResetPending,
}

impl GateState {
    /// Its word in the stop socket's `STATUS` answer (`gate: latched`).
    pub fn as_str(self) -> &'static str {
        match self {
            GateState::Clear => "clear",
            GateState::Latched => "latched",
            GateState::ResetPending => "reset-pending",
        }
    }

    pub fn parse(word: &str) -> Option<Self> {
        [GateState::Clear, GateState::Latched, GateState::ResetPending].into_iter().find(|g| g.as_str() == word)
    }
}

/// Why the gate refused a command.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum GateRefusal {
    #[error("{what} refused: an emergency stop is latched (reset it first: cubeqc reset --db DATABASE)")]
    Latched { what: String },
    #[error("{what} refused: the stop was reset but the station is not recovered (cubeqc recover --db DATABASE)")]
    NotRecovered { what: String },
}

#[derive(Debug)]
struct Inner {
    state: Mutex<(GateState, bool)>,
    passed: AtomicU64,
}

/// A handle on the station's gate; clones share it.
#[derive(Clone, Debug)]
pub struct MotionGate(Arc<Inner>);

impl Default for MotionGate {
    fn default() -> Self {
        Self::new(GateState::Clear)
    }
}

impl MotionGate {
    pub fn new(state: GateState) -> Self {
        Self(Arc::new(Inner { state: Mutex::new((state, false)), passed: AtomicU64::new(0) }))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, (GateState, bool)> {
        self.0.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A stop: nothing passes from now on, a recovery in progress included.
    pub fn latch(&self) {
        *self.lock() = (GateState::Latched, false);
    }

    /// A person reset the stop: the recovery may move, nothing else.
    pub fn reset(&self) {
        let mut g = self.lock();
        if g.0 == GateState::Latched {
            *g = (GateState::ResetPending, false);
        }
    }

    /// The recovery's motions, while the returned guard lives (None: not reset, or latched again).
    pub fn recovering(&self) -> Option<Recovery<'_>> {
        let mut g = self.lock();
        match g.0 {
            GateState::ResetPending => {
                g.1 = true;
                Some(Recovery { gate: self, done: false })
            }
            GateState::Clear => Some(Recovery { gate: self, done: true }),
            GateState::Latched => None,
        }
    }

    /// Motion passes again (a recovery completed, or a station whose record holds no stop).
    pub fn clear(&self) {
        *self.lock() = (GateState::Clear, false);
    }

    pub fn state(&self) -> GateState {
        self.lock().0
    }

    pub fn is_latched(&self) -> bool {
        self.state() == GateState::Latched
    }

    /// Asks to send `what` (a command that can move something): counted when it passes.
    pub fn pass(&self, what: &str) -> Result<(), GateRefusal> {
        let g = self.lock();
        match *g {
            (GateState::Clear, _) | (GateState::ResetPending, true) => {
                self.0.passed.fetch_add(1, Ordering::SeqCst);
                Ok(())
            }
            (GateState::Latched, _) => Err(GateRefusal::Latched { what: what.to_string() }),
            (GateState::ResetPending, false) => Err(GateRefusal::NotRecovered { what: what.to_string() }),
        }
    }

    /// Motion commands that passed since this gate was made.
    pub fn passed(&self) -> u64 {
        self.0.passed.load(Ordering::SeqCst)
    }
}

/// The recovery in progress; dropped without [`Recovery::complete`] it leaves the gate reset but
/// not recovered.
pub struct Recovery<'a> {
    gate: &'a MotionGate,
    done: bool,
}

impl Recovery<'_> {
    /// Every recovery motion succeeded: the gate clears (unless a stop latched it meanwhile).
    pub fn complete(mut self) {
        let mut g = self.gate.lock();
        if g.0 == GateState::ResetPending && g.1 {
            *g = (GateState::Clear, false);
        }
        self.done = true;
    }
}

impl Drop for Recovery<'_> {
    fn drop(&mut self) {
        if !self.done {
            let mut g = self.gate.lock();
            if g.0 == GateState::ResetPending {
                g.1 = false;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_acts_leave_a_stop() {
        let g = MotionGate::default();
        g.pass("MOVE 0").unwrap();
        g.latch();
        assert!(matches!(g.pass("MOVE 0"), Err(GateRefusal::Latched { .. })));
        assert!(g.recovering().is_none(), "a recovery before the reset");
        g.reset();
        assert!(matches!(g.pass("HOME"), Err(GateRefusal::NotRecovered { .. })));
        {
            let r = g.recovering().unwrap();
            g.pass("HOME").unwrap();
            drop(r); // failed part way
        }
        assert!(matches!(g.pass("HOME"), Err(GateRefusal::NotRecovered { .. })));
        let r = g.recovering().unwrap();
        g.pass("HOME").unwrap();
        // A stop during the recovery wins.
        g.latch();
        assert!(matches!(g.pass("HOME"), Err(GateRefusal::Latched { .. })));
        r.complete();
        assert_eq!(g.state(), GateState::Latched);
        g.reset();
        let r = g.recovering().unwrap();
        r.complete();
        assert_eq!(g.state(), GateState::Clear);
        // MOVE 0, HOME, HOME: the refused ones are not counted.
        assert_eq!(g.passed(), 3);
    }
}
