//! The interlock of the spaces over the carousel, which the stage and both arms share. It knows
//! two zones — the load zone over the platform at the load position (the loading arm's) and the
//! pick zone over the platform at the pick position (the sorting arm's) — or one, when the
//! configuration says they overlap (`zones.separate = false`), and the stage's phase: at rest on a
//! full step (a platform under the load position), at rest on a half step (a platform under the
//! pick position), turning, or not known (after a failed move or an emergency stop, until the
//! stage is homed).
//!
//! An arm enters its zone only while the stage is at rest in the phase that puts a platform under
//! it and no other arm is in that zone; the stage turns only while every zone is empty. The
//! controller and the arms' sequences ask it before every move into a zone and every turn; a
//! refusal is a fault, never a collision.

use std::fmt;
use std::sync::{Arc, Mutex};

/// Who moves over the carousel.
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

/// A space over the carousel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Zone {
    /// Over the platform at the load position.
    Load,
    /// Over the platform at the pick position (22.5° after imaging point 2).
    Pick,
    /// Both, when they overlap: one zone over the carousel.
    Carousel,
}

impl fmt::Display for Zone {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Zone::Load => "the load zone",
            Zone::Pick => "the pick zone",
            Zone::Carousel => "the zone over the carousel",
        })
    }
}

/// Where the stage is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// At rest on a full step: a platform at the load position and at both imaging points.
    FullStep,
    /// At rest half way: a platform at the pick position.
    HalfStep,
    Turning,
    /// Not known (a move that failed, an emergency stop): nothing enters until the stage is homed.
    Unknown,
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Phase::FullStep => "at rest on a full step",
            Phase::HalfStep => "at rest half way",
            Phase::Turning => "turning",
            Phase::Unknown => "at a position not known",
        })
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum InterlockError {
    #[error("interlock: {wants} may not enter {zone} while {holder} is in it")]
    Occupied { wants: Mover, holder: Mover, zone: Zone },
    #[error("interlock: {0} may not enter {1} while the stage turns")]
    Turning(Mover, Zone),
    #[error("interlock: {who} may not enter {zone} while the stage is {phase}: no platform under it")]
    Phase { who: Mover, zone: Zone, phase: Phase },
    #[error("interlock: the stage may not turn while {0} is in {1}")]
    ArmInZone(Mover, Zone),
}

#[derive(Debug)]
struct State {
    separate: bool,
    /// Who is in each zone: [load (or the one zone), pick].
    occupants: [Option<Mover>; 2],
    phase: Phase,
}

/// The zones' and the stage's state; clones share it.
#[derive(Clone, Debug)]
pub struct Interlock {
    state: Arc<Mutex<State>>,
}

impl Default for Interlock {
    /// One zone over the carousel, the stage at rest on a full step (at its index).
    fn default() -> Self {
        Self::new(false)
    }
}

impl Interlock {
    /// `separate`: the load zone and the pick zone lie apart (`zones.separate`).
    pub fn new(separate: bool) -> Self {
        Self { state: Arc::new(Mutex::new(State { separate, occupants: [None; 2], phase: Phase::FullStep })) }
    }

    fn with<T>(&self, f: impl FnOnce(&mut State) -> T) -> T {
        let mut g = self.state.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut g)
    }

    /// The zone `who` works in.
    pub fn zone_of(&self, who: Mover) -> Zone {
        self.with(|s| zone_of(s.separate, who))
    }

    /// `who` moves into its zone (again, when it is in it already).
    pub fn enter(&self, who: Mover) -> Result<(), InterlockError> {
        self.with(|s| {
            let zone = zone_of(s.separate, who);
            let needs = match who {
                Mover::LoadingArm => Phase::FullStep,
                Mover::SortingArm => Phase::HalfStep,
            };
            // The other arm in the zone first: that refusal names the collision it prevents.
            if let Some(holder) = s.occupants[index(zone)].filter(|h| *h != who) {
                return Err(InterlockError::Occupied { wants: who, holder, zone });
            }
            match s.phase {
                Phase::Turning => Err(InterlockError::Turning(who, zone)),
                p if p != needs => Err(InterlockError::Phase { who, zone, phase: p }),
                _ => {
                    s.occupants[index(zone)] = Some(who);
                    Ok(())
                }
            }
        })
    }

    /// `who` has left its zone (a no-op when it was not in it).
    pub fn leave(&self, who: Mover) {
        self.with(|s| {
            for o in s.occupants.iter_mut().filter(|o| **o == Some(who)) {
                *o = None;
            }
        })
    }

    /// The stage is about to turn: only with every zone empty.
    pub fn begin_turn(&self) -> Result<(), InterlockError> {
        self.with(|s| {
            for (i, o) in s.occupants.iter().enumerate() {
                if let Some(a) = o {
                    let zone = if !s.separate {
                        Zone::Carousel
                    } else if i == 0 {
                        Zone::Load
                    } else {
                        Zone::Pick
                    };
                    return Err(InterlockError::ArmInZone(*a, zone));
                }
            }
            s.phase = Phase::Turning;
            Ok(())
        })
    }

    /// The turn ended where `at` says: the phase its confirmed move reached, or
    /// [`Phase::Unknown`] when the move failed.
    pub fn end_turn(&self, at: Phase) {
        self.with(|s| s.phase = at)
    }

    pub fn phase(&self) -> Phase {
        self.with(|s| s.phase)
    }

    /// Who is in a zone now (the loading arm first).
    pub fn occupants(&self) -> Vec<(Mover, Zone)> {
        self.with(|s| {
            let mut v: Vec<(Mover, Zone)> =
                s.occupants.iter().flatten().map(|m| (*m, zone_of(s.separate, *m))).collect();
            v.sort_by_key(|(m, _)| *m != Mover::LoadingArm);
            v
        })
    }
}

fn zone_of(separate: bool, who: Mover) -> Zone {
    match (separate, who) {
        (false, _) => Zone::Carousel,
        (true, Mover::LoadingArm) => Zone::Load,
        (true, Mover::SortingArm) => Zone::Pick,
    }
}

fn index(zone: Zone) -> usize {
    match zone {
        Zone::Load | Zone::Carousel => 0,
        Zone::Pick => 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_zone_one_mover_at_a_time() {
        let z = Interlock::new(false);
        z.enter(Mover::LoadingArm).unwrap();
        z.enter(Mover::LoadingArm).unwrap(); // moving within the zone
        assert_eq!(
            z.enter(Mover::SortingArm),
            Err(InterlockError::Occupied { wants: Mover::SortingArm, holder: Mover::LoadingArm, zone: Zone::Carousel })
        );
        assert_eq!(z.begin_turn(), Err(InterlockError::ArmInZone(Mover::LoadingArm, Zone::Carousel)));
        z.leave(Mover::SortingArm); // not in it: nothing changes
        assert_eq!(z.occupants(), vec![(Mover::LoadingArm, Zone::Carousel)]);
        z.leave(Mover::LoadingArm);
        z.begin_turn().unwrap();
        assert_eq!(z.enter(Mover::SortingArm), Err(InterlockError::Turning(Mover::SortingArm, Zone::Carousel)));
        z.end_turn(Phase::HalfStep);
        z.enter(Mover::SortingArm).unwrap();
        let e = z.begin_turn().unwrap_err().to_string();
        assert_eq!(e, "interlock: the stage may not turn while the sorting arm is in the zone over the carousel");
    }

    #[test]
    fn separate_zones_let_both_arms_work_and_the_stage_waits_for_both() {
        let z = Interlock::new(true);
        z.enter(Mover::LoadingArm).unwrap();
        // The sorting arm's platform is not under it on a full step.
        assert_eq!(
            z.enter(Mover::SortingArm),
            Err(InterlockError::Phase { who: Mover::SortingArm, zone: Zone::Pick, phase: Phase::FullStep })
        );
        z.leave(Mover::LoadingArm);
        z.begin_turn().unwrap();
        z.end_turn(Phase::HalfStep);
        z.enter(Mover::SortingArm).unwrap();
        let e = z.enter(Mover::LoadingArm).unwrap_err().to_string();
        assert_eq!(
            e,
            "interlock: the loading arm may not enter the load zone while the stage is at rest half way: no \
             platform under it"
        );
        assert_eq!(z.begin_turn(), Err(InterlockError::ArmInZone(Mover::SortingArm, Zone::Pick)));
        z.leave(Mover::SortingArm);
        z.begin_turn().unwrap();
        z.end_turn(Phase::Unknown);
        // After a failed move nothing enters until the stage is homed.
        assert!(matches!(z.enter(Mover::LoadingArm), Err(InterlockError::Phase { phase: Phase::Unknown, .. })));
        z.begin_turn().unwrap();
        z.end_turn(Phase::FullStep);
        z.enter(Mover::LoadingArm).unwrap();
    }
}
