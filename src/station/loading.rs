//! The loading arm: a second xArm 6 with a vacuum cup that empties the input box onto the load
//! platform, a [`Loader`] beside the operator's. It goes through the same [`XArm`] client as the
//! sorting arm.
//!
//! One load is one position of the box, in picking order: over the position, down to its layer's
//! pick height; the cup's proximity sensor (TI1) says whether anything lies there (`empty` when
//! not); suction with one retry (`failed` when it is not reached twice: the cube stays for a
//! person); up, over the load platform — entering the zone over the carousel only with the
//! [`Interlock`]'s leave, which it gives only while the stage is at rest and the sorting arm is out
//! of it — down, release, up and out of the zone, to standby.

use super::config::LoaderConfig;
use super::input_box::{BoxShape, InputPosition, PositionOutcome, PositionState};
use super::interlock::{Interlock, Mover};
use crate::hardware::xarm::{ArmError, XArm};
use crate::hardware::{LoadAttempt, Loaded, Loader};
use std::collections::BTreeSet;
use std::time::Duration;

fn above(p: [f32; 6], dz: f32) -> [f32; 6] {
    let mut q = p;
    q[2] += dz;
    q
}

/// What the cup found at a position.
enum Pick {
    Held,
    Empty,
    NotHeld,
}

pub struct ArmLoader {
    arm: XArm,
    cfg: LoaderConfig,
    interlock: Interlock,
    box_id: String,
    shape: BoxShape,
    /// Positions (by picking index) the record accounts for.
    done: BTreeSet<usize>,
}

/// Why a load failed: the arm, or the interlock.
#[derive(Debug, thiserror::Error)]
enum LoadError {
    #[error("loading arm: {0}")]
    Arm(#[from] ArmError),
    #[error("{0}")]
    Interlock(#[from] super::interlock::InterlockError),
    #[error("loading arm: the cube is still on the cup after its release over the load platform")]
    HeldAfterRelease,
}

/// What became of a held cube taken to the platform.
enum Placed {
    OnPlatform,
    /// The suction sensor went off on the way: the cup lost it.
    DroppedOnTheWay,
}

impl ArmLoader {
    /// Takes the connected arm, enables it and sends it to standby.
    pub fn new(mut arm: XArm, cfg: LoaderConfig, interlock: Interlock) -> Result<Self, ArmError> {
        arm.clean_error()?;
        arm.enable()?;
        arm.set_vacuum(false)?;
        let shape = cfg.shape();
        let box_id = cfg.box_id.clone();
        let mut l = Self { arm, cfg, interlock, box_id, shape, done: BTreeSet::new() };
        l.go(l.cfg.standby_pose)?;
        Ok(l)
    }

    fn go(&mut self, pose: [f32; 6]) -> Result<(), ArmError> {
        self.arm.move_line(pose, self.cfg.speed_mm_s, self.cfg.acc_mm_s2)?;
        self.arm.wait_motion(Duration::from_millis(self.cfg.motion_timeout_ms))
    }

    /// Down onto `pose`, and the grip with one retry.
    fn take(&mut self, pose: [f32; 6]) -> Result<Pick, ArmError> {
        let up = above(pose, self.cfg.approach_mm);
        self.go(up)?;
        self.go(pose)?;
        if !self.arm.proximity()? {
            self.go(up)?;
            return Ok(Pick::Empty);
        }
        for attempt in 0..2 {
            match self.arm.grip(Duration::from_millis(self.cfg.grip_timeout_ms)) {
                Ok(()) => {
                    self.go(up)?;
                    return Ok(Pick::Held);
                }
                Err(ArmError::Suction(_)) => {
                    self.arm.set_vacuum(false)?;
                    tracing::info!("loading arm: grip attempt {} not held", attempt + 1);
                }
                Err(e) => return Err(e),
            }
        }
        self.go(up)?;
        Ok(Pick::NotHeld)
    }

    /// The held cube onto the load platform, and out of the zone over the carousel again. The
    /// cup is read before the release (a cube lost on the way is not released onto the platform)
    /// and after it (a cube stuck on the cup does not ride away).
    fn put_on_platform(&mut self) -> Result<Placed, LoadError> {
        let place = self.cfg.place_pose;
        let up = above(place, self.cfg.approach_mm);
        // Over the box and the approach height the arm is clear of the carousel.
        self.interlock.enter(Mover::LoadingArm)?;
        let inside = (|| -> Result<Placed, LoadError> {
            self.go(up)?;
            self.go(place)?;
            if !self.arm.suction()? {
                self.arm.set_vacuum(false)?;
                self.go(up)?;
                return Ok(Placed::DroppedOnTheWay);
            }
            self.arm.set_vacuum(false)?;
            std::thread::sleep(Duration::from_millis(50));
            if self.arm.cup_sensor()? {
                // Still on the cup: the arm stays where it is, in the zone, for a person.
                return Err(LoadError::HeldAfterRelease);
            }
            self.go(up)?;
            Ok(Placed::OnPlatform)
        })();
        // Only a completed retreat leaves the zone: after an error the arm may still be in it.
        let placed = inside?;
        self.interlock.leave(Mover::LoadingArm);
        self.go(self.cfg.standby_pose)?;
        Ok(placed)
    }

    /// The first position not accounted for, with its picking index.
    fn next(&self) -> Option<(usize, InputPosition)> {
        let i = (0..self.shape.len()).find(|i| !self.done.contains(i))?;
        Some((i, self.shape.position(i)?))
    }

    fn load_position(&mut self, i: usize, p: InputPosition) -> Result<LoadAttempt, LoadError> {
        let outcome =
            |state, note: &str| LoadAttempt::Skipped(PositionOutcome { position: p, state, note: note.to_string() });
        let r = match self.take(self.cfg.pick_pose(p))? {
            Pick::Empty => outcome(PositionState::Empty, "the cup found nothing there"),
            Pick::NotHeld => outcome(PositionState::Failed, "suction not reached twice: the cube stays for a person"),
            Pick::Held => match self.put_on_platform()? {
                Placed::OnPlatform => LoadAttempt::Cube(Loaded { position: Some(p), ..Default::default() }),
                Placed::DroppedOnTheWay => outcome(
                    PositionState::Dropped,
                    "the suction sensor went off on the way to the platform: the cube lies between the box and the \
                     carousel",
                ),
            },
        };
        self.done.insert(i);
        Ok(r)
    }
}

impl Loader for ArmLoader {
    fn load(&mut self, _platform: usize) -> LoadAttempt {
        let Some((i, p)) = self.next() else { return LoadAttempt::Done };
        self.load_position(i, p).unwrap_or_else(|e| match e {
            LoadError::HeldAfterRelease => LoadAttempt::HeldAfterRelease(e.to_string()),
            e => LoadAttempt::Failed(e.to_string()),
        })
    }

    fn load_again(&mut self, _platform: usize, _tag: Option<&str>) -> Option<Loaded> {
        None // a second look is put on the platform by a person
    }

    fn clear_carousel(&mut self) {
        // A person clears the carousel; the arm waits at standby, out of the way. The zone is left
        // only when the arm's own position says it is out.
        if let Err(e) = self.go(self.cfg.standby_pose) {
            tracing::warn!("loading arm: cannot go to standby: {e}");
        }
        if let Err(why) = self.check_out_of_zone() {
            tracing::warn!("{why}");
        }
    }

    fn check_out_of_zone(&mut self) -> Result<(), String> {
        super::robot::check_at_standby(&mut self.arm, self.cfg.standby_pose, Mover::LoadingArm)?;
        self.interlock.leave(Mover::LoadingArm);
        Ok(())
    }

    fn input_box(&self) -> Option<(String, BoxShape)> {
        Some((self.box_id.clone(), self.shape))
    }

    fn next_position(&self) -> Option<InputPosition> {
        self.next().map(|(_, p)| p)
    }

    fn skip(&mut self, accounted: &[InputPosition]) {
        self.done.extend(accounted.iter().filter_map(|p| self.shape.index(*p)));
    }

    fn new_box(&mut self, id: &str, shape: BoxShape) {
        self.cfg.set_shape(shape);
        (self.box_id, self.shape) = (id.to_string(), shape);
        self.done.clear();
    }

    fn emergency_connection(&self) -> Option<Result<XArm, ArmError>> {
        Some(self.arm.second_connection())
    }

    fn recover(&mut self) -> Result<(), String> {
        let mut r = self.arm.clean_error().and_then(|_| self.arm.enable());
        if matches!(r, Err(ArmError::Io(_) | ArmError::Timeout { .. })) {
            r = self.arm.reconnect().and_then(|_| self.arm.clean_error()).and_then(|_| self.arm.enable());
        }
        r.and_then(|_| self.arm.set_vacuum(false))
            .and_then(|_| self.go(self.cfg.standby_pose))
            .map_err(|e| e.to_string())
    }

    fn load_reference(&mut self, _platform: usize) -> Option<LoadAttempt> {
        let r = (|| -> Result<LoadAttempt, LoadError> {
            match self.take(self.cfg.nest_pose)? {
                Pick::Held => match self.put_on_platform()? {
                    Placed::OnPlatform => Ok(LoadAttempt::Cube(Loaded { reference: true, ..Default::default() })),
                    Placed::DroppedOnTheWay => {
                        Ok(LoadAttempt::Failed("loading arm: the reference cube was lost on the way".into()))
                    }
                },
                Pick::Empty => Ok(LoadAttempt::Failed("loading arm: the reference cube's nest is empty".into())),
                Pick::NotHeld => Ok(LoadAttempt::Failed("loading arm: the reference cube could not be held".into())),
            }
        })();
        Some(r.unwrap_or_else(|e| LoadAttempt::Failed(e.to_string())))
    }
}
