//! The simulated input box of the unattended station and the loading arm's part of the world: a
//! densely packed box whose every position holds a cube of the population or nothing (a
//! configured fraction is empty, and a fraction of the cubes the cup cannot hold), what the
//! loading arm's cup finds at a pose, and where the cube it lets go of lands.
//!
//! The box is a function of the seed and the box's name, as a real box is the same box after a
//! restart: a position the record accounts for as picked is physically empty when the station
//! starts again (`take_accounted`).

use super::*;
use crate::station::config::LoaderConfig;
use crate::station::input_box::{InputPosition, PositionState};

/// One position of the simulated box.
#[derive(Clone, Debug)]
enum Cell {
    Empty,
    Cube { spec: Box<CubeSpec>, index: usize, holdable: bool },
}

/// The simulated input box.
pub struct SimInputBox {
    pub cfg: LoaderConfig,
    cells: Vec<Cell>,
    seed: u64,
}

/// The id of the cube at a position of a box: `B1-L1R2C3`.
pub fn box_cube_id(box_id: &str, p: InputPosition) -> String {
    format!("{box_id}-L{}R{}C{}", p.layer + 1, p.row + 1, p.column + 1)
}

impl SimInputBox {
    /// Fills a box from the seed: each position's draws are keyed by (seed, box, position), so
    /// the box does not depend on the order anything is taken out.
    pub fn fill(cfg: &LoaderConfig, world: &SimConfig, seed: u64, empty: f64, uncatchable: f64) -> Self {
        let shape = cfg.shape();
        let box_key = cfg.box_id.bytes().fold(0xB0C5u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64));
        let cells = shape
            .positions()
            .enumerate()
            .map(|(i, p)| {
                let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[seed, box_key, i as u64]));
                if rng.random_bool(empty.clamp(0.0, 1.0)) {
                    return Cell::Empty;
                }
                let holdable = !rng.random_bool(uncatchable.clamp(0.0, 1.0));
                let spec = CubeSpec::sample(box_cube_id(&cfg.box_id, p), &world.population, &world.defects, &mut rng);
                Cell::Cube { spec: Box::new(spec), index: 1_000_000 + i, holdable }
            })
            .collect();
        Self { cfg: cfg.clone(), cells, seed }
    }

    /// What the record says was taken out before this start is gone.
    pub fn take_accounted(&mut self, rows: &[(InputPosition, PositionState)]) {
        for (p, state) in rows {
            if *state == PositionState::Picked {
                if let Some(i) = self.cfg.shape().index(*p) {
                    self.cells[i] = Cell::Empty;
                }
            }
        }
    }

    fn at(&self, pose: [f32; 6]) -> Option<usize> {
        self.cfg.position_at(pose).and_then(|p| self.cfg.shape().index(p))
    }

    /// Something lies under the cup at `pose` (the proximity sensor).
    pub fn something_at(&self, pose: [f32; 6]) -> bool {
        self.at(pose).is_some_and(|i| matches!(self.cells[i], Cell::Cube { .. }))
    }

    /// A cube the cup can hold lies under it.
    pub fn holdable_at(&self, pose: [f32; 6]) -> bool {
        self.at(pose).is_some_and(|i| matches!(self.cells[i], Cell::Cube { holdable: true, .. }))
    }

    /// Whether the position still holds its cube.
    pub fn has_cube(&self, p: InputPosition) -> bool {
        self.cfg.shape().index(p).is_some_and(|i| matches!(self.cells[i], Cell::Cube { .. }))
    }

    /// A cube let go of at `pose` over an empty position lies in it again; it is given back when
    /// the pose is over no position, or over one holding a cube.
    fn put(&mut self, pose: [f32; 6], c: SimCube) -> Option<SimCube> {
        match self.at(pose) {
            Some(i) if matches!(self.cells[i], Cell::Empty) => {
                self.cells[i] = Cell::Cube { spec: Box::new(c.spec), index: c.index, holdable: true };
                None
            }
            _ => Some(c),
        }
    }

    /// The cup takes the cube at `pose`.
    fn take(&mut self, pose: [f32; 6], platform: usize) -> Option<SimCube> {
        let i = self.at(pose)?;
        let Cell::Cube { spec, index, .. } = std::mem::replace(&mut self.cells[i], Cell::Empty) else {
            return None;
        };
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[self.seed, index as u64, 0x10AD]));
        let views = place_cube(platform, &mut rng);
        Some(SimCube { index, pass: 0, spec: *spec, views, rolled: None })
    }
}

/// The loading arm's side of the world.
#[derive(Default)]
pub struct LoaderWorld {
    pub input: Option<SimInputBox>,
    /// The cube in the loading arm's cup.
    pub held: Option<SimCube>,
    /// The reference cube, in its nest (or on its way).
    pub reference: Option<SimCube>,
    /// The cube the loading arm last put on the load platform: its id.
    pub just_loaded: Option<String>,
}

/// A cube let go of at most this high over the load platform falls onto it.
const DROP_ONTO_PLATFORM_MM: f32 = 150.0;

fn near(a: [f32; 6], b: [f32; 6]) -> bool {
    (0..3).all(|i| (a[i] - b[i]).abs() < 3.0)
}

impl World {
    /// The loading arm's cup holds what lies at `pose`: a cube of the input box, or the
    /// reference cube in its nest.
    pub fn loader_gripped(&mut self, pose: [f32; 6]) {
        let platform = self.platform_at(LOAD_POSITION);
        let Some(input) = self.loader.input.as_mut() else { return };
        if near(pose, input.cfg.nest_pose) {
            self.loader.held = self.loader.reference.take();
        } else {
            self.loader.held = input.take(pose, platform);
        }
    }

    /// The loading arm let go at `pose`: onto the load platform (put there, or dropped from over
    /// it), back into the nest or into an empty position of the box, or the floor.
    pub fn loader_released(&mut self, pose: [f32; 6]) {
        let Some(c) = self.loader.held.take() else { return };
        let Some(input) = self.loader.input.as_mut() else { return };
        let Some(mut c) = input.put(pose, c) else { return };
        let place = input.cfg.place_pose;
        let over_platform = (0..2).all(|i| (pose[i] - place[i]).abs() < 3.0) && pose[2] > place[2] + 3.0;
        if over_platform && pose[2] < place[2] + DROP_ONTO_PLATFORM_MM {
            // Let go of over the platform (the suction lost on the way down): it falls onto it,
            // where no one put it.
            c.rolled = None;
            let platform = self.platform_at(LOAD_POSITION);
            self.sampled.insert(c.spec.id.clone(), (c.index, c.spec.clone()));
            self.put(platform, c);
        } else if near(pose, place) {
            c.rolled = None; // a new trip past the imaging points
            let platform = self.platform_at(LOAD_POSITION);
            self.loader.just_loaded = Some(c.spec.id.clone());
            self.sampled.insert(c.spec.id.clone(), (c.index, c.spec.clone()));
            self.put(platform, c);
        } else if near(pose, input.cfg.nest_pose) {
            self.loader.reference = Some(c);
        } else {
            self.places.insert(c.spec.id, Place::Floor);
        }
    }

    /// What the loading arm's cup senses at `pose`: (something there, holdable).
    pub fn loader_senses(&self, pose: [f32; 6]) -> (bool, bool) {
        let Some(input) = self.loader.input.as_ref() else { return (false, false) };
        if near(pose, input.cfg.nest_pose) {
            let r = self.loader.reference.is_some();
            return (r, r);
        }
        (input.something_at(pose), input.holdable_at(pose))
    }
}

/// The simulated loading arm on 127.0.0.1 and the real client's [`ArmLoader`] on it: the input box
/// filled from the seed (less what the record at `db` says was picked), the cup's sensors answered
/// by the world, the arm in the zone over the carousel when it is over the load platform.
pub(super) fn start_loading_arm(
    cfg: &StationConfig,
    world: &SharedWorld,
    zone: &Arc<crate::sim::arm::SharedZone>,
    interlock: &crate::station::interlock::Interlock,
    db: Option<&std::path::Path>,
    clock: Arc<dyn crate::hardware::clock::Clock>,
) -> Result<(Box<dyn Loader>, crate::sim::arm::SimArm), DeviceError> {
    use crate::station::loading::ArmLoader;
    let l = &cfg.loader;
    {
        let mut w = lock(world);
        let mut input = SimInputBox::fill(
            l,
            &w.cfg,
            cfg.sim.seed,
            cfg.sim.input_empty_fraction,
            cfg.sim.input_uncatchable_fraction,
        );
        let recorded = db
            .filter(|p| p.exists())
            .and_then(|p| crate::station::db::Database::open_read_only(p).ok())
            .and_then(|d| d.input_positions(&l.box_id).ok())
            .unwrap_or_default();
        input.take_accounted(&recorded.iter().map(|r| (r.position, r.state)).collect::<Vec<_>>());
        w.loader.input = Some(input);
        // The reference cube in the nest is the calibration campaign's reference cube.
        let spec = crate::sim::cube::reference_cube(reference_seed(cfg), &w.cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[cfg.sim.seed, 0x4EF]));
        let views = nest_pose_views(&mut rng);
        w.loader.reference = Some(SimCube { index: REFERENCE_INDEX, pass: 0, spec, views, rolled: None });
    }
    let (w0, w1, w2, w3) = (world.clone(), world.clone(), world.clone(), world.clone());
    let holdable: crate::sim::arm::Presence = Arc::new(move |pose| lock(&w0).loader_senses(pose).1);
    let sim = crate::sim::arm::SimArm::start(0, 0, cfg.sim.speed, holdable).map_err(DeviceError::SimArm)?;
    sim.set_proximity(Arc::new(move |pose| lock(&w1).loader_senses(pose).0));
    sim.set_hooks(crate::sim::arm::Hooks {
        gripped: Arc::new(move |pose| lock(&w2).loader_gripped(pose)),
        released: Arc::new(move |pose| lock(&w3).loader_released(pose)),
    });
    let (place, zones) = (l.place_pose, cfg.zones.clone());
    let which = super::sim_zone(cfg, crate::station::interlock::Mover::LoadingArm);
    sim.join_zone(zone.clone(), which, Arc::new(move |p| zones.contains(p, place)));
    let client = crate::hardware::xarm::XArm::connect(
        "127.0.0.1",
        sim.control_port,
        Some(sim.report_port),
        Duration::from_secs(3),
    )
    .map_err(DeviceError::LoaderArm)?;
    let loader = ArmLoader::new(client, l.clone(), cfg.zones.clone(), interlock.clone(), clock)
        .map_err(DeviceError::LoaderArm)?;
    Ok((Box::new(loader), sim))
}

/// The campaign seed of the calibration in force (its reference cube is `ref{seed}`); 1 without one.
fn reference_seed(cfg: &StationConfig) -> u64 {
    crate::calibration::Calibration::load(&cfg.analysis.calibration, None)
        .ok()
        .and_then(|c| c.reference_cube)
        .and_then(|r| r.cube_id.strip_prefix("ref").and_then(|s| s.parse().ok()))
        .unwrap_or(1)
}

/// How the reference cube lies in its nest, and so on the platform: its die label `f` toward the
/// camera the station labels `f` (faces 1‥3 to cameras 1‥3 at point 1; after the roll 6, 5, 4 to
/// cameras 4, 5, 6), each face turned as it happened to be put in the nest.
fn nest_pose_views(rng: &mut ChaCha8Rng) -> [View; 6] {
    let mut views = [View { camera: 0, platform: 1, orientation: 0 }; 6];
    for f in 1..=3u8 {
        views[f as usize - 1] = View { camera: f as usize, platform: 1, orientation: rng.random_range(0..4) };
        let opposite = 7 - f;
        views[opposite as usize - 1] =
            View { camera: f as usize + 3, platform: 1, orientation: rng.random_range(0..4) };
    }
    views
}
