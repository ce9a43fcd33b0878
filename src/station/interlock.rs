//! The interlock of the space over the carousel, which the stage and both arms share: an arm
//! enters it only while the stage is at rest and no other arm is in it, and the stage turns only
//! while it is empty. The controller and the arms' sequences ask it before every move into the
//! zone and every turn; a refusal is a fault, never a collision.

use std::fmt;
use std::sync::{Arc, Mutex};

/// Who moves in the zone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mover {
    /// The arm that sorts cubes into the slots (robot mode).
    SortingArm,
    /// The arm that loads cubes from the input box (unattended station).
    LoadingArm,
}

impl fmt::Display for Mover {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mover::SortingArm => "the sorting arm",
            Mover::LoadingArm => "the loading arm",
        })
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum InterlockError {
    #[error("interlock: {wants} may not enter the zone over the carousel while {holder} is in it")]
    Occupied { wants: Mover, holder: Mover },
    #[error("interlock: {0} may not enter the zone over the carousel while the stage turns")]
    Turning(Mover),
    #[error("interlock: the stage may not turn while {0} is over the carousel")]
    ArmInZone(Mover),
}

#[derive(Debug, Default)]
struct ZoneState {
    occupant: Option<Mover>,
    turning: bool,
}

/// The shared zone's state; clones share it.
#[derive(Clone, Debug, Default)]
pub struct Interlock {
    state: Arc<Mutex<ZoneState>>,
}

impl Interlock {
    fn with<T>(&self, f: impl FnOnce(&mut ZoneState) -> T) -> T {
        let mut g = self.state.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut g)
    }

    /// `who` moves into the zone.
    pub fn enter(&self, who: Mover) -> Result<(), InterlockError> {
        self.with(|z| match (z.occupant, z.turning) {
            (_, true) => Err(InterlockError::Turning(who)),
            (Some(holder), _) if holder != who => Err(InterlockError::Occupied { wants: who, holder }),
            _ => {
                z.occupant = Some(who);
                Ok(())
            }
        })
    }

    /// `who` has left the zone (a no-op when it was not in it).
    pub fn leave(&self, who: Mover) {
        self.with(|z| {
            if z.occupant == Some(who) {
                z.occupant = None;
            }
        })
    }

    /// The stage is about to turn.
    pub fn begin_turn(&self) -> Result<(), InterlockError> {
        self.with(|z| match z.occupant {
            Some(a) => Err(InterlockError::ArmInZone(a)),
            None => {
                z.turning = true;
                Ok(())
            }
        })
    }

    pub fn end_turn(&self) {
        self.with(|z| z.turning = false)
    }

    /// Who is in the zone now.
    pub fn occupant(&self) -> Option<Mover> {
        self.with(|z| z.occupant)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_mover_at_a_time() {
        let z = Interlock::default();
        z.enter(Mover::LoadingArm).unwrap();
        z.enter(Mover::LoadingArm).unwrap(); // moving within the zone
        assert_eq!(
            z.enter(Mover::SortingArm),
            Err(InterlockError::Occupied { wants: Mover::SortingArm, holder: Mover::LoadingArm })
        );
        assert_eq!(z.begin_turn(), Err(InterlockError::ArmInZone(Mover::LoadingArm)));
        z.leave(Mover::SortingArm); // not in it: nothing changes
        assert_eq!(z.occupant(), Some(Mover::LoadingArm));
        z.leave(Mover::LoadingArm);
        z.begin_turn().unwrap();
        assert_eq!(z.enter(Mover::SortingArm), Err(InterlockError::Turning(Mover::SortingArm)));
        z.end_turn();
        z.enter(Mover::SortingArm).unwrap();
        let e = z.begin_turn().unwrap_err().to_string();
        assert_eq!(e, "interlock: the stage may not turn while the sorting arm is over the carousel");
    }
}
