//! The loading arm: a second xArm 6 with a vacuum cup that empties the input box onto the load
//! platform, a [`Loader`] beside the operator's. It goes through the same [`XArm`] client as the
//! sorting arm.
//!
//! Its work on one position of the box (in picking order) is two halves:
//! - **fetch**: over the position, down to its layer's pick height; the cup's proximity sensor
//!   (TI1) says whether anything lies there (`empty` when not); suction with one retry (`failed`
//!   when it is not reached twice: the cube stays for a person); up, and to the hover pose outside
//!   the load zone, where the cube waits in the cup. A fetch runs on a thread of its own (named
//!   `loading-arm-fetch`) that takes the arm along and gives it back, while the stage captures and
//!   turns and the sorting arm works.
//! - **place**, the cycle's load step: into the load zone only with the [`Interlock`]'s leave (the
//!   stage at rest on a full step, no other arm in the zone), down, the vacuum switch read before
//!   the release (a cube lost on the way is not released), up by the approach height and the
//!   proximity sensor read there (a cube stuck on the cup does not ride away: the vacuum switch
//!   reads off once the vacuum is off, whatever is on the cup), out of the zone, back at the hover
//!   pose.
//!
//! A cube in the cup is accounted for when the station stops, homes or goes on after a fault
//! ([`Loader::account_for_cup`]): back into its position when the arm can prove it (the cup held
//! it, it was released there and the cup was clear after), otherwise the operator's question.

use super::config::{LoaderConfig, ZonesConfig};
use super::input_box::{BoxShape, InputPosition, PositionOutcome, PositionState};
use super::interlock::{Interlock, Mover};
use super::robot::above;
use crate::hardware::clock::Clock;
use crate::hardware::xarm::{ArmError, XArm};
use crate::hardware::{CupAccount, LoadAttempt, LoadTiming, Loaded, Loader};
use std::collections::BTreeSet;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

fn go(arm: &mut XArm, cfg: &LoaderConfig, pose: [f32; 6]) -> Result<(), ArmError> {
    arm.move_line(pose, cfg.speed_mm_s, cfg.acc_mm_s2)?;
    arm.wait_motion(Duration::from_millis(cfg.motion_timeout_ms))
}

/// What the cup found at a position.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pick {
    Held,
    Empty,
    NotHeld,
}

/// Down onto `pose`, and the grip with one retry; ends at the approach height over it.
fn take(arm: &mut XArm, cfg: &LoaderConfig, pose: [f32; 6]) -> Result<Pick, ArmError> {
    let up = above(pose, cfg.approach_mm);
    go(arm, cfg, up)?;
    go(arm, cfg, pose)?;
    if !arm.proximity()? {
        go(arm, cfg, up)?;
        return Ok(Pick::Empty);
    }
    for attempt in 0..2 {
        match arm.grip(Duration::from_millis(cfg.grip_timeout_ms)) {
            Ok(()) => {
                go(arm, cfg, up)?;
                return Ok(Pick::Held);
            }
            Err(ArmError::Suction(_)) => {
                arm.set_vacuum(false)?;
                tracing::info!("loading arm: grip attempt {} not held", attempt + 1);
            }
            Err(e) => return Err(e),
        }
    }
    go(arm, cfg, up)?;
    Ok(Pick::NotHeld)
}

/// The fetch half: the position's cube into the cup and to the hover pose (an empty or unheld
/// position leaves the arm over it).
fn fetch(arm: &mut XArm, cfg: &LoaderConfig, p: InputPosition) -> Result<Pick, ArmError> {
    let picked = take(arm, cfg, cfg.pick_pose(p))?;
    if picked == Pick::Held {
        go(arm, cfg, cfg.hover_pose)?;
        if !arm.suction()? {
            // Lost between the box and the hover pose: it lies somewhere on that way.
            return Err(ArmError::Protocol(format!("the cube from {p} was lost on the way to the hover pose")));
        }
    }
    Ok(picked)
}

/// A fetch under way on its own thread, which holds the arm's lock until it ends.
struct Fetching {
    index: usize,
    position: InputPosition,
    handle: JoinHandle<(Result<Pick, ArmError>, Duration)>,
}

fn lock(arm: &Mutex<XArm>) -> MutexGuard<'_, XArm> {
    arm.lock().unwrap_or_else(|p| p.into_inner())
}

/// A fetch that ended: its position, what the cup found, how long it took, and when.
struct Fetched {
    index: usize,
    position: InputPosition,
    result: Result<Pick, ArmError>,
    took: Duration,
    at: Instant,
}

pub struct ArmLoader {
    /// Locked by a fetch under way for its whole length.
    arm: Arc<Mutex<XArm>>,
    cfg: LoaderConfig,
    /// Where the load zone lies around `cfg.place_pose`.
    zones: ZonesConfig,
    /// The station's clock (the vacuum's release is waited for in station time).
    clock: Arc<dyn Clock>,
    interlock: Interlock,
    box_id: String,
    shape: BoxShape,
    /// Positions (by picking index) the record accounts for.
    done: BTreeSet<usize>,
    fetching: Option<Fetching>,
    fetched: Option<Fetched>,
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
    /// Takes the connected arm; moves nothing (the station enables it and sends it to standby
    /// with [`Loader::recover`] once its record holds no emergency stop).
    pub fn new(
        arm: XArm,
        cfg: LoaderConfig,
        zones: ZonesConfig,
        interlock: Interlock,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, ArmError> {
        let shape = cfg.shape();
        let box_id = cfg.box_id.clone();
        let arm = Arc::new(Mutex::new(arm));
        Ok(Self {
            arm,
            cfg,
            zones,
            clock,
            interlock,
            box_id,
            shape,
            done: BTreeSet::new(),
            fetching: None,
            fetched: None,
        })
    }

    /// The arm, once a fetch under way has ended (waiting for it).
    fn arm(&mut self) -> MutexGuard<'_, XArm> {
        if let Some(f) = self.fetching.take() {
            let (result, took) = f.handle.join().unwrap_or_else(|_| {
                (Err(ArmError::Protocol("the fetch thread ended without a result".into())), Duration::ZERO)
            });
            self.fetched = Some(Fetched { index: f.index, position: f.position, result, took, at: Instant::now() });
        }
        lock(&self.arm)
    }

    /// The position whose cube is in the cup or being fetched.
    fn in_cup(&self) -> Option<InputPosition> {
        self.fetching.as_ref().map(|f| f.position).or(self.fetched.as_ref().map(|f| f.position))
    }

    /// The first position not accounted for, with its picking index.
    fn next(&self) -> Option<(usize, InputPosition)> {
        let i = (0..self.shape.len()).find(|i| !self.done.contains(i))?;
        Some((i, self.shape.position(i)?))
    }

    /// The held cube onto the load platform, and out of the load zone again, back at the hover pose.
    fn put_on_platform(&mut self) -> Result<Placed, LoadError> {
        let (cfg, clock) = (self.cfg.clone(), self.clock.clone());
        let up = above(cfg.place_pose, cfg.approach_mm);
        // At the hover pose (or standby) the arm is clear of the carousel.
        let interlock = self.interlock.clone();
        interlock.enter(Mover::LoadingArm)?;
        let mut guard = self.arm();
        let arm = &mut *guard;
        let inside = (|| -> Result<Placed, LoadError> {
            // From the hover pose straight down when it is the approach over the platform.
            if !arm.pose().is_ok_and(|p| super::robot::near(p, up)) {
                go(arm, &cfg, up)?;
            }
            go(arm, &cfg, cfg.place_pose)?;
            if !arm.suction()? {
                arm.set_vacuum(false)?;
                go(arm, &cfg, up)?;
                return Ok(Placed::DroppedOnTheWay);
            }
            arm.set_vacuum(false)?;
            clock.sleep(Duration::from_millis(super::robot::RELEASE_MS));
            // Lifted clear of the platform, the proximity sensor (TI1) sees only a cube that
            // stayed on the cup; the vacuum switch reads off with the vacuum off, cube or not.
            go(arm, &cfg, up)?;
            if arm.proximity()? {
                // Still on the cup: the arm stays where it is, over the platform in the zone, for
                // a person.
                return Err(LoadError::HeldAfterRelease);
            }
            Ok(Placed::OnPlatform)
        })();
        // Only a completed retreat leaves the zone: after an error the arm may still be in it.
        let placed = inside?;
        interlock.leave(Mover::LoadingArm);
        if cfg.hover_pose != up {
            go(arm, &cfg, cfg.hover_pose)?;
        }
        Ok(placed)
    }

    fn skipped(p: InputPosition, state: PositionState, note: &str) -> PositionOutcome {
        PositionOutcome { position: p, state, note: note.to_string() }
    }

    /// What an ended fetch without a cube in the cup comes to.
    fn outcome(p: InputPosition, pick: Pick) -> Option<PositionOutcome> {
        match pick {
            Pick::Held => None,
            Pick::Empty => Some(Self::skipped(p, PositionState::Empty, "the cup found nothing there")),
            Pick::NotHeld => {
                Some(Self::skipped(p, PositionState::Failed, "suction not reached twice: the cube stays for a person"))
            }
        }
    }

    /// The ended fetch's cube onto the load platform (or what the fetch found instead).
    fn place_fetched(&mut self, f: &Fetched) -> LoadAttempt {
        match &f.result {
            Err(e) => LoadAttempt::Failed(format!("loading arm: {e}")),
            Ok(pick) => match Self::outcome(f.position, *pick) {
                Some(o) => LoadAttempt::Skipped(o),
                None => {
                    let held_ms = f.at.elapsed().as_secs_f64() * 1e3;
                    let t = Instant::now();
                    match self.put_on_platform() {
                        Ok(Placed::OnPlatform) => {
                            let timing = LoadTiming {
                                fetch_ms: f.took.as_secs_f64() * 1e3,
                                held_ms,
                                place_ms: t.elapsed().as_secs_f64() * 1e3,
                            };
                            LoadAttempt::Cube(Loaded {
                                position: Some(f.position),
                                timing: Some(timing),
                                ..Default::default()
                            })
                        }
                        Ok(Placed::DroppedOnTheWay) => LoadAttempt::Skipped(Self::skipped(
                            f.position,
                            PositionState::Dropped,
                            "the suction sensor went off on the way to the platform: the cube lies between the box \
                             and the carousel",
                        )),
                        Err(e @ LoadError::HeldAfterRelease) => LoadAttempt::HeldAfterRelease(e.to_string()),
                        Err(e) => LoadAttempt::Failed(e.to_string()),
                    }
                }
            },
        }
    }

    /// The held cube from `p` back into its position: proved by the cup holding it before, and
    /// being clear after its release there.
    fn put_back(&mut self, p: InputPosition) -> Result<(), String> {
        let (cfg, clock) = (self.cfg.clone(), self.clock.clone());
        let mut guard = self.arm();
        let arm = &mut *guard;
        let err = |e: ArmError| format!("loading arm: putting the cube back into {p}: {e}");
        if !arm.suction().map_err(err)? {
            return Err(format!("loading arm: the cup no longer holds the cube from {p}"));
        }
        let pose = cfg.pick_pose(p);
        go(arm, &cfg, above(pose, cfg.approach_mm)).map_err(err)?;
        go(arm, &cfg, pose).map_err(err)?;
        arm.set_vacuum(false).map_err(err)?;
        clock.sleep(Duration::from_millis(super::robot::RELEASE_MS));
        go(arm, &cfg, above(pose, cfg.approach_mm)).map_err(err)?;
        if arm.proximity().map_err(err)? {
            return Err(format!("loading arm: the cube from {p} is still on the cup after its release there"));
        }
        Ok(())
    }
}

impl Loader for ArmLoader {
    fn set_gate(&mut self, gate: crate::hardware::MotionGate) {
        self.arm.lock().unwrap_or_else(|p| p.into_inner()).set_gate(gate);
    }
    fn load(&mut self, _platform: usize) -> LoadAttempt {
        if self.fetched.is_none() && self.fetching.is_none() {
            let Some((index, position)) = self.next() else { return LoadAttempt::Done };
            let cfg = self.cfg.clone();
            let t = Instant::now();
            let result = fetch(&mut lock(&self.arm), &cfg, position);
            self.fetched = Some(Fetched { index, position, result, took: t.elapsed(), at: Instant::now() });
        }
        drop(self.arm());
        let Some(f) = self.fetched.take() else { return LoadAttempt::Done };
        // A position the record will account for is not visited again; one in question (a failed
        // fetch or place) waits for the operator's answer.
        let attempt = self.place_fetched(&f);
        if matches!(attempt, LoadAttempt::Cube(_) | LoadAttempt::Skipped(_)) {
            self.done.insert(f.index);
        }
        attempt
    }

    fn fetch_next(&mut self) -> bool {
        if self.fetching.is_some() || self.fetched.is_some() {
            return false;
        }
        let Some((index, position)) = self.next() else { return false };
        let (arm, cfg) = (self.arm.clone(), self.cfg.clone());
        let spawned = std::thread::Builder::new().name("loading-arm-fetch".into()).spawn(move || {
            let mut arm = lock(&arm);
            let t = Instant::now();
            let r = fetch(&mut arm, &cfg, position);
            (r, t.elapsed())
        });
        match spawned {
            Ok(handle) => {
                self.fetching = Some(Fetching { index, position, handle });
                true
            }
            Err(e) => {
                // No thread: the next load fetches in the load step itself.
                tracing::warn!("loading arm: cannot start the fetch thread: {e}");
                false
            }
        }
    }

    fn fetch_skipped(&mut self) -> Option<LoadAttempt> {
        if self.fetching.as_ref().is_some_and(|f| f.handle.is_finished()) {
            drop(self.arm());
        }
        let f = self.fetched.as_ref()?;
        let o = f.result.as_ref().ok().and_then(|pick| Self::outcome(f.position, *pick))?;
        let index = f.index;
        self.fetched = None;
        self.done.insert(index);
        Some(LoadAttempt::Skipped(o))
    }

    fn account_for_cup(&mut self) -> CupAccount {
        drop(self.arm());
        let Some(f) = self.fetched.take() else { return CupAccount::Nothing };
        match f.result {
            Ok(Pick::Held) => match self.put_back(f.position) {
                Ok(()) => CupAccount::PutBack(f.position),
                Err(why) => CupAccount::Question(f.position, why),
            },
            Ok(pick) => {
                self.done.insert(f.index);
                Self::outcome(f.position, pick).map_or(CupAccount::Nothing, CupAccount::Skipped)
            }
            Err(e) => {
                // Stopped on its way: the cube is in the cup (then it goes back), or not.
                if self.arm().suction().unwrap_or(false) {
                    if let Ok(()) = self.put_back(f.position) {
                        return CupAccount::PutBack(f.position);
                    }
                }
                CupAccount::Question(f.position, format!("loading arm: its fetch from {} ended: {e}", f.position))
            }
        }
    }

    fn load_again(&mut self, _platform: usize, _tag: Option<&str>) -> Option<Loaded> {
        None // a second look is put on the platform by a person
    }

    fn clear_carousel(&mut self) {
        // A person clears the carousel; the arm waits at standby, out of the way. The zone is left
        // only when the arm's own position says it is out.
        let cfg = self.cfg.clone();
        if let Err(e) = go(&mut self.arm(), &cfg, cfg.standby_pose) {
            tracing::warn!("loading arm: cannot go to standby: {e}");
        }
        if let Err(why) = self.check_out_of_zone() {
            tracing::warn!("{why}");
        }
    }

    fn check_out_of_zone(&mut self) -> Result<(), String> {
        let (zones, place) = (self.zones.clone(), self.cfg.place_pose);
        super::robot::check_out_of_zone(&mut self.arm(), &zones, place, Mover::LoadingArm)?;
        self.interlock.leave(Mover::LoadingArm);
        Ok(())
    }

    fn input_box(&self) -> Option<(String, BoxShape)> {
        Some((self.box_id.clone(), self.shape))
    }

    fn next_position(&self) -> Option<InputPosition> {
        self.in_cup().or_else(|| self.next().map(|(_, p)| p))
    }

    fn skip(&mut self, accounted: &[InputPosition]) {
        self.done.extend(accounted.iter().filter_map(|p| self.shape.index(*p)));
    }

    fn new_box(&mut self, id: &str, shape: BoxShape) {
        drop(self.arm());
        self.cfg.set_shape(shape);
        (self.box_id, self.shape) = (id.to_string(), shape);
        self.done.clear();
        self.fetched = None;
    }

    fn emergency_connection(&self) -> Option<Result<XArm, ArmError>> {
        Some(lock(&self.arm).second_connection())
    }

    fn recover(&mut self, speed_fraction: f64) -> Result<(), String> {
        let mut cfg = self.cfg.clone();
        let f = speed_fraction.clamp(0.01, 1.0);
        cfg.speed_mm_s *= f as f32;
        cfg.motion_timeout_ms = (cfg.motion_timeout_ms as f64 / f).ceil() as u64;
        let mut guard = self.arm();
        let arm = &mut *guard;
        let mut r = arm.clean_error().and_then(|_| arm.enable());
        if matches!(r, Err(ArmError::Io(_) | ArmError::Timeout { .. })) {
            r = arm.reconnect().and_then(|_| arm.clean_error()).and_then(|_| arm.enable());
        }
        // A cube in the cup stays held: it is accounted for next (back into its position).
        r.and_then(|_| if arm.suction()? { Ok(()) } else { arm.set_vacuum(false) })
            .and_then(|_| go(arm, &cfg, cfg.standby_pose))
            .map_err(|e| e.to_string())
    }

    fn load_reference(&mut self, _platform: usize) -> Option<LoadAttempt> {
        let cfg = self.cfg.clone();
        let r = (|| -> Result<LoadAttempt, LoadError> {
            let picked = take(&mut self.arm(), &cfg, cfg.nest_pose)?;
            match picked {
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
