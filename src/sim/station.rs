//! The simulated station: the physical world of the carousel (which cube sits on which platform,
//! whether it rolled, which box it fell into) and the simulated devices that act on it.
//!
//! - [`SimBoard`] starts `cubeqc-simboard` (the real firmware in simavr, see
//!   `assets/firmware/simtest`), opens the slave end of its pseudo-terminal with the real
//!   [`SerialBoard`], and turns the board's motor-driver and servo events into carousel motion.
//! - [`SimCamera`] renders the face of the cube on the platform at its imaging point, with the
//!   station's systematics (the same ones the calibration in `calibration/` was fitted to).
//! - [`SimLoader`] is the simulated operator: it puts the next cube of the population on the load
//!   platform.
//! - [`SimFaults`] arms faults (cable pulled, board silent, move stalled, camera timeout or black
//!   frame) that the devices act out once; [`SimHooks`] is the simulation's side of the
//!   controller's `SimulationHooks`: it arms those, the arm's faults, and takes the results
//!   database's write lock from a connection of its own for longer than the station's busy timeout.
//! - [`open_devices`] builds the simulated station's `Devices` (or the hardware's, when the
//!   configuration asks for it).

mod board;
mod calibration;
mod devices;
mod input;
mod scene;

pub use devices::{open_devices, sim_zone, REFERENCE_INDEX};
pub use scene::{still_scene, WorldScene};

pub use board::{simboard_path, SimBoard};
pub use input::{box_cube_id, LoaderWorld, SimInputBox};

use super::cube::CubeSpec;
use super::dataset::{jpeg_round_trip, place_cube};
use super::render::{render_face, RenderOptions};
use super::{mix_seed, scene_for, ExposureSeeds, SimConfig, StationSystematics, View, PLATFORMS};
use crate::analysis::FaceMeasurement;
use crate::classify::{classify, Criteria, FaceRecord, Verdict};
use crate::frame::Frame;
use crate::hardware::serial::SerialBoard;
use crate::hardware::{Board, BoardError, Camera, CameraError, Inputs, LoadAttempt, Loader};
use crate::station::devices::DeviceError;
pub use crate::station::geometry::{
    station_face, ValveGeometry, DROP_POSITION, LOAD_POSITION, POINT1_POSITION, POINT2_POSITION,
};
use crate::station::StationConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashSet};
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use crate::station::hooks::{Injection, SimulationHooks, Truths};

/// `FAULT@CYCLE`, as given to `cubeqc run --inject`.
pub fn parse_injection(s: &str) -> Result<(Injection, u64), String> {
    let (k, c) = s.split_once('@').ok_or_else(|| format!("{s:?}: expected FAULT@CYCLE, e.g. stall@12"))?;
    Ok((k.parse()?, c.parse().map_err(|_| format!("{s:?}: the cycle must be a number"))?))
}

/// Faults armed for the simulated devices; each is taken once.
#[derive(Default)]
pub struct SimFaults {
    armed: Mutex<HashSet<Injection>>,
}

impl SimFaults {
    pub fn arm(&self, k: Injection) {
        lock(&self.armed).insert(k);
    }
    pub fn take(&self, k: Injection) -> bool {
        lock(&self.armed).remove(&k)
    }
}

use super::lock;

/// A cube on the simulated carousel.
#[derive(Clone, Debug)]
pub struct SimCube {
    /// Its place in the population (seeds its surface texture).
    pub index: usize,
    /// How often it was loaded before (0 the first time; a second look loads it again).
    pub pass: u64,
    pub spec: CubeSpec,
    /// Views of the six physical faces (`views[face - 1]`) once it rolled as it should.
    pub views: [View; 6],
    /// None until it passes from point 1 to point 2.
    pub rolled: Option<bool>,
}

/// Where a cube ended up.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Place {
    /// In a box under the valve.
    Box(String),
    /// Missed every box (valve between positions).
    Floor,
    /// Taken off the carousel by the operator after a fault.
    ClearedForReinspection,
    /// Put into a slot (1‥48) of the sorting box by the arm.
    Slot(u8),
}

/// The physical state of the simulated station.
pub struct World {
    pub cfg: SimConfig,
    pub systematics: StationSystematics,
    seed: u64,
    population: ChaCha8Rng,
    pub no_roll_fraction: f64,
    /// Cube on each platform (index 0‥7 = platform 1‥8).
    pub platforms: [Option<SimCube>; PLATFORMS],
    /// Stage position in 22.5° half-steps since start (whole ones passed).
    pub half_steps: u64,
    /// Stage position in the driver's steps (ASG pulses) since start, and the steps of one
    /// half-step: a stage stopped part way stands between platforms.
    pub stage_steps: u64,
    pub steps_per_half_step: u64,
    /// Cubes the controller said it loaded on another platform than the one the world has at the
    /// load position: (cube, controller's platform, world's platform).
    pub load_mismatches: Vec<(String, usize, usize)>,
    /// Cubes that lay on a platform when another was put onto it (never, with a correct
    /// controller): (the cube underneath, platform).
    pub double_loads: Vec<(String, usize)>,
    pub servo_pulse_us: u64,
    pub valve: ValveGeometry,
    /// Where every cube that left the carousel ended up, by simulated cube id.
    pub places: BTreeMap<String, Place>,
    /// The true geometry of the last frame each camera took (`[x_hole, y_hole, size_x, size_y,
    /// hole_d]` mm), None for an empty platform.
    pub last_truth: [Option<[f64; 5]>; 7],
    /// The cube in the arm's gripper.
    pub held: Option<SimCube>,
    /// The slot of the last release (robot mode).
    pub last_released_slot: Option<u8>,
    /// The arm's geometry (robot mode).
    pub robot: Option<crate::station::config::RobotConfig>,
    /// Where each category's slot lies in the arm's box (robot mode).
    pub slot_layout: crate::station::geometry::SlotLayout,
    /// Cubes that did not roll between the imaging points (ids).
    pub not_rolled: Vec<String>,
    loaded: usize,
    /// Every cube loaded so far, by id, as it was sampled (index, spec): what a second look puts
    /// back on the carousel.
    sampled: BTreeMap<String, (usize, CubeSpec)>,
    /// Cubes loaded again so far (seeds their new placements apart from the population's draw).
    reloads: u64,
    pub limit: usize,
    /// Exposures taken per camera (seeds each exposure's noise, tilt and dust deterministically
    /// whatever order the cameras fire in).
    exposures: [u64; 7],
    moves: u64,
    /// The unattended station: the input box, the loading arm's cup, the reference cube.
    pub loader: LoaderWorld,
    /// The space over the carousel the arms share (robot mode).
    pub zone: Option<Arc<crate::sim::arm::SharedZone>>,
    /// Every camera's scale creeps by this many parts per million per 1000 cubes put on the
    /// carousel (`cubes_on`).
    pub drift_ppm_per_1000_cubes: f64,
    pub cubes_on: u64,
    /// Station time at which the stage last came to rest (the simulated driver's own report):
    /// the truth a fake camera's frames are judged by.
    pub stopped_at: Duration,
    /// When that move began, and the driver's steps it took.
    pub moved_from: Duration,
    pub moved_steps: u64,
    /// The board's indicator LED (`cubeqc cameras latency`).
    pub indicator: scene::Indicator,
    /// The fake cameras' truth: which of their frames were exposed before a stop.
    pub fake_truth: Arc<crate::sim::fake_camera::FakeTruth>,
}

impl World {
    pub fn new(mut cfg: SimConfig, seed: u64, station_seed: u64, valve: ValveGeometry) -> Self {
        cfg.systematics.enabled = true;
        let systematics = StationSystematics::draw(&cfg, station_seed);
        Self {
            cfg,
            systematics,
            seed,
            population: population_rng(seed),
            no_roll_fraction: 0.004,
            platforms: Default::default(),
            half_steps: 0,
            stage_steps: 0,
            steps_per_half_step: 125,
            load_mismatches: Vec::new(),
            double_loads: Vec::new(),
            servo_pulse_us: 1500,
            valve,
            places: BTreeMap::new(),
            not_rolled: Vec::new(),
            held: None,
            last_released_slot: None,
            robot: None,
            slot_layout: Default::default(),
            last_truth: [None; 7],
            loaded: 0,
            sampled: BTreeMap::new(),
            reloads: 0,
            limit: usize::MAX,
            exposures: [0; 7],
            moves: 0,
            loader: LoaderWorld::default(),
            zone: None,
            drift_ppm_per_1000_cubes: 0.0,
            cubes_on: 0,
            stopped_at: Duration::ZERO,
            moved_from: Duration::ZERO,
            moved_steps: 0,
            indicator: Default::default(),
            fake_truth: Arc::default(),
        }
    }

    /// Platform (1‥8) at a carousel position (only meaningful on whole 45° steps).
    pub fn platform_at(&self, position: usize) -> usize {
        let steps = (self.half_steps / 2) as usize;
        (position + PLATFORMS * 8 - steps % PLATFORMS) % PLATFORMS + 1
    }

    pub fn cube_at(&self, position: usize) -> Option<&SimCube> {
        self.platforms[self.platform_at(position) - 1].as_ref()
    }

    /// The simulated operator puts the next cube of the population on `platform`.
    pub fn load(&mut self, platform: usize) -> Option<&SimCube> {
        if self.loaded >= self.limit {
            return None;
        }
        let index = self.loaded;
        self.loaded += 1;
        let id = sim_cube_id(index);
        let spec = CubeSpec::sample(id, &self.cfg.population, &self.cfg.defects, &mut self.population);
        let views = place_cube(platform, &mut self.population);
        self.sampled.insert(spec.id.clone(), (index, spec.clone()));
        self.put(platform, SimCube { index, pass: 0, spec, views, rolled: None })
    }

    /// The simulated operator puts cube `id` back on `platform` for its second look, in a new
    /// placement (drawn from its own sequence, so the population that follows is unchanged).
    /// A cube of an earlier run with the same seed is drawn again: the population is a function of
    /// the seed, so an id names the same cube in every such run. None for an id it never draws.
    pub fn load_again(&mut self, platform: usize, id: &str) -> Option<&SimCube> {
        let (index, spec) = match self.sampled.get(id) {
            Some(known) => known.clone(),
            None => self.draw_again(id)?,
        };
        self.reloads += 1;
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[self.seed, self.reloads, 0x5ECD]));
        let views = place_cube(platform, &mut rng);
        self.places.remove(id);
        self.put(platform, SimCube { index, pass: self.reloads, spec, views, rolled: None })
    }

    /// Cube `id` (see [`sim_cube_id`]) as the population draws it, from the start of the seed's
    /// sequence.
    fn draw_again(&self, id: &str) -> Option<(usize, CubeSpec)> {
        let index = id.strip_prefix("sim")?.parse::<usize>().ok()?.checked_sub(1)?;
        // Far beyond any run, and the draw is linear in the index.
        if index > 1_000_000 {
            return None;
        }
        let mut population = population_rng(self.seed);
        for i in 0..=index {
            let spec = CubeSpec::sample(sim_cube_id(i), &self.cfg.population, &self.cfg.defects, &mut population);
            place_cube(1, &mut population);
            if i == index {
                return Some((index, spec));
            }
        }
        None
    }

    fn put(&mut self, platform: usize, cube: SimCube) -> Option<&SimCube> {
        let slot = &mut self.platforms[(platform.max(1) - 1) % PLATFORMS];
        if let Some(old) = slot.take() {
            // Never happens with a correct controller: a second cube on an occupied platform.
            self.double_loads.push((old.spec.id.clone(), platform));
            self.places.insert(old.spec.id.clone(), Place::Floor);
        }
        *slot = Some(cube);
        self.cubes_on += 1;
        slot.as_ref()
    }

    /// The stage turned `steps` driver steps (a whole move when `complete`, or one stopped part
    /// way); every half-step it passes acts on the cubes.
    pub fn turned(&mut self, steps: u64, complete: bool) {
        if complete {
            self.moves += 1;
        }
        let per = self.steps_per_half_step.max(1);
        let before = self.stage_steps / per;
        self.stage_steps += steps;
        for _ in before..self.stage_steps / per {
            self.half_step();
        }
    }

    /// The stage came to rest at `at` after turning `steps` for `took` (station time).
    pub fn rested(&mut self, at: Duration, took: Duration, steps: u64) {
        self.stopped_at = at;
        self.moved_from = at.saturating_sub(took);
        self.moved_steps = steps;
    }

    /// The stage stands on a half-step (not stopped between two).
    pub fn aligned(&self) -> bool {
        self.stage_steps.is_multiple_of(self.steps_per_half_step.max(1))
    }

    /// The stage passed one 22.5° half-step.
    fn half_step(&mut self) {
        self.half_steps += 1;
        if !self.half_steps.is_multiple_of(2) {
            return;
        }
        // The cube that reached point 2 rolls (or not) on the way.
        let p2 = self.platform_at(POINT2_POSITION) - 1;
        if let Some(c) = self.platforms[p2].as_mut() {
            if c.rolled.is_none() {
                let rolled = rolls(self.seed, c.index, c.pass, self.no_roll_fraction);
                c.rolled = Some(rolled);
                if !rolled {
                    self.not_rolled.push(c.spec.id.clone());
                }
            }
        }
        // The cube that reached the drop falls into whatever box the valve points at.
        let drop = self.platform_at(DROP_POSITION) - 1;
        if let Some(c) = self.platforms[drop].take() {
            let place = self.valve.box_at(self.servo_pulse_us).map(Place::Box).unwrap_or(Place::Floor);
            self.places.insert(c.spec.id, place);
        }
    }

    /// Whether a cube is under the arm's cup at `pose`: at the pick position, 22.5° after point 2.
    pub fn cube_under(&self, pose: [f32; 6]) -> bool {
        let at_pick = self.robot.as_ref().is_some_and(|r| r.at_pick(pose));
        at_pick && self.half_steps % 2 == 1 && self.cube_at(POINT2_POSITION).is_some()
    }

    /// The arm's suction took the cube at the pick position.
    pub fn gripped(&mut self) {
        let p = self.platform_at(POINT2_POSITION) - 1;
        if let Some(c) = self.platforms[p].take() {
            self.held = Some(c);
            self.last_released_slot = None;
        }
    }

    /// The arm let go at `pose`: into the slot there, into the reinspection box, or onto the floor.
    pub fn released(&mut self, pose: [f32; 6]) {
        if let Some(c) = self.held.take() {
            let slot = self.robot.as_ref().and_then(|r| r.slot_at(&self.slot_layout, pose));
            self.last_released_slot = slot;
            let at = |p: [f32; 6]| (0..3).all(|i| (p[i] - pose[i]).abs() < 3.0);
            let reinspect = self.robot.as_ref().is_some_and(|r| at(r.reinspect_pose));
            if self.robot.as_ref().is_some_and(|r| at(r.nest_pose)) && c.index == REFERENCE_INDEX {
                self.loader.reference = Some(c);
                return;
            }
            let place = match slot {
                Some(n) => Place::Slot(n),
                None if reinspect => Place::Box(Verdict::Reinspect.as_str().to_string()),
                None => Place::Floor,
            };
            self.places.insert(c.spec.id, place);
        }
    }

    /// The operator, asked where the sorting arm's cube is, takes it out of the gripper (or off the
    /// floor, when it fell) for reinspection.
    pub fn operator_takes_out(&mut self, tag: &str) {
        if self.held.as_ref().is_some_and(|c| c.spec.id == tag) {
            self.held = None;
        }
        if !matches!(self.places.get(tag), Some(Place::Slot(_) | Place::Box(_))) {
            self.places.insert(tag.to_string(), Place::ClearedForReinspection);
        }
    }

    /// The operator takes every cube off the carousel (after a fault left its state unknown).
    pub fn clear_carousel(&mut self) {
        if let Some(c) = self.held.take() {
            self.places.insert(c.spec.id, Place::ClearedForReinspection);
        }
        for slot in self.platforms.iter_mut() {
            if let Some(c) = slot.take() {
                self.places.insert(c.spec.id, Place::ClearedForReinspection);
            }
        }
    }

    pub fn moves(&self) -> u64 {
        self.moves
    }

    /// What camera `camera` sees now: the cube's physical face and its view, or None (empty platform).
    fn shot(&mut self, camera: usize) -> Option<(CubeSpec, usize, u8, View, u64)> {
        let position = if camera <= 3 { POINT1_POSITION } else { POINT2_POSITION };
        let platform = self.platform_at(position);
        self.exposures[camera.min(6)] += 1;
        let exposure = mix_seed(&[camera as u64, self.exposures[camera.min(6)]]);
        let c = self.platforms[platform - 1].as_ref()?;
        let (face, mut view) = if camera <= 3 || c.rolled != Some(false) {
            let f = (1..=6u8).find(|&f| c.views[f as usize - 1].camera == camera)?;
            (f, c.views[f as usize - 1])
        } else {
            // It did not roll: the camera sees the face its partner at point 1 saw, turned.
            let f = (1..=6u8).find(|&f| c.views[f as usize - 1].camera == camera - 3)?;
            let mut v = c.views[f as usize - 1];
            v.orientation = (v.orientation + 1 + (mix_seed(&[self.seed, exposure]) % 3) as u8) % 4;
            (f, v)
        };
        view.camera = camera;
        view.platform = platform;
        Some((c.spec.clone(), c.index, face, view, exposure))
    }

    /// Renders the frame camera `camera` (1‥6) takes now.
    pub fn render(world: &Mutex<World>, camera: usize) -> Result<Frame, String> {
        let (shot, cfg, systematics, seed, visit) = {
            let mut w = lock(world);
            let shot = w.shot(camera);
            w.last_truth[camera.min(6)] = shot.as_ref().map(|(spec, _, face, view, _)| {
                let l = spec.face_in_orientation(*face, view.orientation);
                [l.x_hole_mm(), l.y_hole_mm(), l.size_x_mm, l.size_y_mm, l.hole_d_mm]
            });
            let mut cfg = w.cfg.clone();
            // The slow drift: the lens' scale creeps with the cubes the station has seen.
            cfg.camera.um_per_px /= 1.0 + w.drift_ppm_per_1000_cubes * 1e-6 * w.cubes_on as f64 / 1000.0;
            (shot, cfg, w.systematics.clone(), w.seed, w.half_steps)
        };
        let Some((spec, index, face, view, exposure)) = shot else {
            return empty_view(&cfg, camera);
        };
        // The cube lies where it was put for the whole stop: its tilt, offset and dust are drawn
        // once per visit (cube, face, camera, stage position); only the sensor noise is new with
        // every exposure, so two frames of a cube at rest agree as a camera's would.
        let mut rng =
            ChaCha8Rng::seed_from_u64(mix_seed(&[seed, index as u64, face as u64, view.camera as u64, visit, 0x5407]));
        let seeds = ExposureSeeds {
            texture: mix_seed(&[seed, index as u64, face as u64, 3]),
            noise: mix_seed(&[seed, exposure, 4]),
        };
        let scene = scene_for(&spec, face, view, &cfg, &systematics, seeds, &mut rng);
        let frame = render_face(&scene, &cfg.camera, RenderOptions::default());
        Ok(match cfg.camera.jpeg_quality {
            q @ 1..=100 => jpeg_round_trip(&frame, q),
            _ => frame,
        })
    }
}

/// What camera `camera` sees of its imaging point with no cube on it: the black platform and,
/// beyond the platform's edge, the station's frame, each camera at its own angle and distance
/// (what `cameras check` tells the cameras apart by).
fn empty_view(cfg: &SimConfig, camera: usize) -> Result<Frame, String> {
    let (wd, ht) = (cfg.camera.width_px, cfg.camera.height_px);
    let level = cfg.camera.background_level;
    let angle = (camera as f64 * 53.0).to_radians();
    let (nx, ny) = (angle.cos(), angle.sin());
    let reach = 0.08 + 0.02 * camera as f64;
    let (cx, cy) = (wd as f64 / 2.0, ht as f64 / 2.0);
    let far = level + 30.0 + 6.0 * camera as f64;
    let mut px = Vec::with_capacity(wd * ht);
    for y in 0..ht {
        for x in 0..wd {
            let d = ((x as f64 - cx) * nx + (y as f64 - cy) * ny) / wd as f64;
            px.push(if d > reach { far } else { level }.round().clamp(0.0, 255.0) as u8);
        }
    }
    Frame::gray8(wd, ht, px).map_err(|e| e.to_string())
}

/// Whether cube `index` of the population of `seed` rolls between the imaging points: one draw per
/// cube, keyed by its index (not by the order of draws, so the run's history does not matter).
/// The id of the population's cube `index` (0-based): `sim00001` for the first.
fn sim_cube_id(index: usize) -> String {
    format!("sim{:05}", index + 1)
}

/// The sequence the population of cubes is drawn from.
fn population_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix_seed(&[seed, 0x57A7]))
}

pub fn rolls(seed: u64, index: usize, pass: u64, no_roll_fraction: f64) -> bool {
    let key =
        if pass == 0 { mix_seed(&[seed, index as u64, 0x2011]) } else { mix_seed(&[seed, index as u64, pass, 0x2012]) };
    let mut rng = ChaCha8Rng::seed_from_u64(key);
    !rng.random_bool(no_roll_fraction.clamp(0.0, 1.0))
}

/// The verdict the criteria give on the true geometry of a cube, in the station's labels, as if
/// it had rolled (the batch step's truth verdict).
pub fn truth_verdict(cube: &SimCube, c: &Criteria) -> Verdict {
    let records: Vec<FaceRecord> = (1..=6u8)
        .map(|face| {
            let view = cube.views[face as usize - 1];
            let l = cube.spec.face_in_orientation(face, view.orientation);
            let bump = l.bumps.iter().map(|b| b.height_mm).fold(0.0, f64::max);
            FaceRecord {
                face: station_face(view.camera),
                camera: Some(view.camera),
                result: Ok(FaceMeasurement {
                    x_hole_mm: l.x_hole_mm(),
                    y_hole_mm: l.y_hole_mm(),
                    size_x_mm: l.size_x_mm,
                    size_y_mm: l.size_y_mm,
                    p_bump: if bump >= 0.03 { 1.0 } else { 0.0 },
                    orientation: view.orientation,
                    ..Default::default()
                }),
            }
        })
        .collect();
    classify(&cube.spec.id, &records, c, false).verdict
}

/// The simulated operator.
pub struct SimLoader {
    pub world: Arc<Mutex<World>>,
    pub criteria: Criteria,
}

impl Loader for SimLoader {
    fn load(&mut self, platform: usize) -> LoadAttempt {
        let mut w = lock(&self.world);
        // The cube goes onto the platform that physically stands at the load position.
        let here = w.platform_at(LOAD_POSITION);
        match w.load(here) {
            Some(c) if here != platform => {
                let id = c.spec.id.clone();
                w.load_mismatches.push((id.clone(), platform, here));
                LoadAttempt::Cube(crate::hardware::Loaded { tag: Some(id), ..Default::default() })
            }
            Some(c) => LoadAttempt::Cube(crate::hardware::Loaded {
                tag: Some(c.spec.id.clone()),
                truth: Some(truth_verdict(c, &self.criteria)),
                ..Default::default()
            }),
            None => LoadAttempt::Done,
        }
    }

    fn load_again(&mut self, platform: usize, tag: Option<&str>) -> Option<crate::hardware::Loaded> {
        let mut w = lock(&self.world);
        let c = w.load_again(platform, tag?)?;
        Some(crate::hardware::Loaded {
            tag: Some(c.spec.id.clone()),
            truth: Some(truth_verdict(c, &self.criteria)),
            ..Default::default()
        })
    }

    fn clear_carousel(&mut self) {
        lock(&self.world).clear_carousel();
    }
}

/// A simulated camera.
pub struct SimCamera {
    pub camera: usize,
    pub world: Arc<Mutex<World>>,
    pub faults: Arc<SimFaults>,
    /// Wall time a timed-out capture blocks (the real camera's timeout).
    pub timeout: Duration,
}

impl Camera for SimCamera {
    fn capture(&mut self, _ready_at: Duration) -> Result<crate::hardware::Shot, CameraError> {
        let name = "simulated".to_string();
        if self.camera == 2 && self.faults.take(Injection::CameraTimeout) {
            std::thread::sleep(self.timeout);
            return Err(CameraError::Timeout {
                camera: self.camera,
                source_name: name,
                timeout_ms: self.timeout.as_millis() as u64,
            });
        }
        let frame = World::render(&self.world, self.camera).map_err(|message| CameraError::Failed {
            camera: self.camera,
            source_name: name.clone(),
            message,
        })?;
        let frame = if self.camera == 5 && self.faults.take(Injection::BlackFrame) {
            Frame::gray8(frame.width(), frame.height(), vec![0; frame.width() * frame.height()]).unwrap_or(frame)
        } else {
            frame
        };
        crate::hardware::camera::check_frame(self.camera, &name, frame).map(crate::hardware::Shot::plain)
    }

    fn describe(&self) -> String {
        format!("camera {} (simulated)", self.camera)
    }
}

/// Options of a simulated station beyond its configuration file.
#[derive(Clone, Debug, Default)]
pub struct SimOptions {
    /// Stop loading after this many cubes.
    pub cubes: Option<usize>,
    /// The results database the station writes (the `db` fault takes its write lock).
    pub db: Option<PathBuf>,
}

/// The simulated world, shared by the simulated devices and the checks of a run.
pub type SharedWorld = Arc<Mutex<World>>;

/// The simulation's side of the controller's hooks.
pub struct SimHooks {
    pub faults: Arc<SimFaults>,
    pub world: Arc<Mutex<World>>,
    /// The simulated arm (robot mode); dropped with the hooks, which stops it.
    pub arm: Option<crate::sim::arm::SimArm>,
    /// The simulated loading arm (unattended station).
    pub loader_arm: Option<crate::sim::arm::SimArm>,
    /// For the true verdict of a cube the loading arm put on the carousel.
    pub criteria: Criteria,
    pub db: Option<PathBuf>,
    /// The longest the `db` fault holds the write lock (wall time) if the station never reports
    /// the database fault.
    pub db_lock_hold: Duration,
    /// The other connection holding the write lock: told to let go once the station has raised
    /// its database fault (so the fault does not depend on how fast the machine is).
    pub db_locker: Mutex<Option<std::sync::mpsc::Sender<()>>>,
}

impl SimulationHooks for SimHooks {
    fn inject(&self, fault: Injection) -> Result<(), String> {
        match fault {
            Injection::Arm(a) => match &self.arm {
                Some(arm) => {
                    arm.inject(a);
                    Ok(())
                }
                None => Err("no simulated arm (robot mode on the simulated station)".into()),
            },
            Injection::DatabaseLocked => {
                let db = self.db.clone().ok_or("no results database to lock")?;
                let release = hold_write_lock(&db, self.db_lock_hold)?;
                *lock(&self.db_locker) = Some(release);
                Ok(())
            }
            Injection::Jam => match &self.arm {
                Some(arm) => {
                    arm.inject(crate::station::hooks::ArmFault::Jam);
                    Ok(())
                }
                None => Err("no simulated sorting arm (robot mode on the simulated station)".into()),
            },
            Injection::LoaderJam | Injection::LoaderDrop => match &self.loader_arm {
                Some(arm) => {
                    arm.inject(if fault == Injection::LoaderJam {
                        crate::station::hooks::ArmFault::Jam
                    } else {
                        crate::station::hooks::ArmFault::LoseGrip
                    });
                    Ok(())
                }
                None => Err("no simulated loading arm ([loader] enabled on the simulated station)".into()),
            },
            Injection::LoaderMiss => match &self.loader_arm {
                Some(arm) => {
                    // A cube the cup cannot hold: the grip and its retry.
                    arm.fail_suction(2);
                    Ok(())
                }
                None => Err("no simulated loading arm ([loader] enabled on the simulated station)".into()),
            },
            k => {
                self.faults.arm(k);
                Ok(())
            }
        }
    }

    fn last_truths(&self) -> Truths {
        lock(&self.world).last_truth
    }

    fn stray_taken_off(&self, platform: usize) {
        let mut w = lock(&self.world);
        if let Some(c) = w.platforms[(platform.max(1) - 1) % PLATFORMS].take() {
            w.places.insert(c.spec.id, Place::ClearedForReinspection);
        }
    }

    fn carousel_cleared(&self) {
        // The person also takes off whatever stayed stuck on a cup.
        for arm in [&self.arm, &self.loader_arm].into_iter().flatten() {
            arm.clear_cup();
        }
        let mut w = lock(&self.world);
        w.clear_carousel();
        if let Some(c) = w.loader.held.take() {
            w.places.insert(c.spec.id, Place::ClearedForReinspection);
        }
    }

    fn fault_raised(&self, kind: crate::station::FaultKind) {
        if kind == crate::station::FaultKind::Database {
            if let Some(release) = lock(&self.db_locker).take() {
                let _ = release.send(());
            }
        }
    }

    fn cube_loaded(&self, platform: usize) -> Option<(String, Option<Verdict>)> {
        let mut w = lock(&self.world);
        let id = w.loader.just_loaded.take()?;
        let truth = w.platforms[(platform.max(1) - 1) % PLATFORMS]
            .as_ref()
            .filter(|c| c.spec.id == id)
            .map(|c| truth_verdict(c, &self.criteria));
        if truth.is_none() {
            // The loading arm put it on the platform at the load position: not the station's.
            let here = w.platform_at(LOAD_POSITION);
            if here != platform {
                w.load_mismatches.push((id.clone(), platform, here));
            }
        }
        Some((id, truth))
    }
}

/// Another connection (a backup tool, a careless reader) takes the database's write lock and
/// holds it on a thread of its own until told to let go through the returned sender (or the
/// sender is dropped), at most `hold`; returns once the lock is taken.
pub fn hold_write_lock(db: &std::path::Path, hold: Duration) -> Result<std::sync::mpsc::Sender<()>, String> {
    let conn = rusqlite::Connection::open(db).map_err(|e| format!("{}: {e}", db.display()))?;
    conn.busy_timeout(Duration::from_secs(10)).map_err(|e| e.to_string())?;
    conn.execute_batch("BEGIN IMMEDIATE").map_err(|e| format!("{}: cannot take the write lock: {e}", db.display()))?;
    let (release, released) = std::sync::mpsc::channel::<()>();
    std::thread::Builder::new()
        .name("sim-db-locker".into())
        .spawn(move || {
            let _ = released.recv_timeout(hold);
            let _ = conn.execute_batch("ROLLBACK");
        })
        .map_err(|e| e.to_string())?;
    Ok(release)
}

/// The simulated zone of each arm: the load zone is 0; the pick zone is 1, or the same zone when
/// the station's geometry makes the two overlap (whatever the configuration declares).
#[cfg(test)]
mod tests;
