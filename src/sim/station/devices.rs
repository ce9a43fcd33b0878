//! The simulated station's devices: the board in simavr, the cameras rendering the world, the
//! arms on 127.0.0.1, the loader.

use super::board::SimBoard;
use super::scene::WorldScene;
use super::{input, lock, SharedWorld, SimCamera, SimFaults, SimHooks, SimLoader, SimOptions, World};
use crate::config::load_or_default;
use crate::hardware::{Camera, Loader};
use crate::sim::fake_camera::FakeOpener;
use crate::sim::SimConfig;
use crate::station::devices::{DeviceError, Devices};
use crate::station::StationConfig;
use std::sync::{Arc, Mutex};
use std::time::Duration;

impl crate::station::devices::Simulator for SimOptions {
    fn open_simulated(&self, cfg: &StationConfig) -> Result<Devices, DeviceError> {
        open_devices(cfg, self).map(|(d, _)| d)
    }
}

pub fn sim_zone(cfg: &StationConfig, who: crate::station::interlock::Mover) -> usize {
    match who {
        crate::station::interlock::Mover::LoadingArm => 0,
        crate::station::interlock::Mover::SortingArm => usize::from(!cfg.zones.overlap()),
    }
}

/// The population index of the reference cube of the unattended station's nest.
pub const REFERENCE_INDEX: usize = 2_000_000;

/// The station's devices: the simulated station when the configuration says `simulate = true`,
/// otherwise the hardware (`station::devices::open`). The world comes back for checks of where
/// the cubes physically went.
pub fn open_devices(cfg: &StationConfig, sim: &SimOptions) -> Result<(Devices, Option<SharedWorld>), DeviceError> {
    if !cfg.simulate {
        return crate::station::devices::open(cfg).map(|d| (d, None));
    }
    let world_cfg = load_or_default(&cfg.sim.world, SimConfig::load)?;
    let mut world = World::new(world_cfg, cfg.sim.seed, cfg.sim.station_seed, cfg.valve_geometry());
    world.no_roll_fraction = cfg.sim.no_roll_fraction;
    world.drift_ppm_per_1000_cubes = cfg.sim.drift_ppm_per_1000_cubes;
    let criteria = load_or_default(&cfg.analysis.criteria, crate::classify::Criteria::load)?;
    if cfg.robot.enabled {
        world.robot = Some(cfg.robot.clone());
        world.slot_layout = cfg.robot.slot_layout(&criteria.categories)?;
    }
    world.limit = sim.cubes.unwrap_or(usize::MAX);
    let world = Arc::new(Mutex::new(world));
    let faults = Arc::new(SimFaults::default());
    let speed = cfg.sim.speed;
    let zone = Arc::new(crate::sim::arm::SharedZone::default());
    lock(&world).zone = Some(zone.clone());
    lock(&world).steps_per_half_step = cfg.board.op_steps[1];
    let board = SimBoard::start(world.clone(), faults.clone(), speed, cfg.sim.move_ms, cfg.board.op_steps)?;
    let clock = board.clock();
    let timeout = Duration::from_millis(cfg.cameras.timeout_ms).div_f64(speed.max(1.0));
    // Devices, files and fake devices are opened by the station's own camera code; the
    // simulation adds its fakes (rendering this world on the board's clock) and the `sim` renders.
    let mut fakes = FakeOpener::new(Arc::new(WorldScene(world.clone())), clock.clone());
    fakes.truth = lock(&world).fake_truth.clone();
    let mut opened = crate::station::cameras::open_cameras(&cfg.cameras, clock.clone(), Some(&fakes)).into_iter();
    let mut cameras: Vec<Box<dyn Camera>> = Vec::new();
    for (i, src) in cfg.cameras.sources.iter().enumerate() {
        if src.is_sim() {
            cameras.push(Box::new(SimCamera { camera: i + 1, world: world.clone(), faults: faults.clone(), timeout }));
        } else if let Some(o) = opened.next() {
            cameras.push(o.result?);
        }
    }
    let (arm, sim_arm) = if cfg.robot.enabled {
        let w = world.clone();
        let presence: crate::sim::arm::Presence =
            Arc::new(move |pose| w.lock().map(|w| w.cube_under(pose)).unwrap_or(false));
        let sim = crate::sim::arm::SimArm::start(0, 0, speed, presence).map_err(DeviceError::SimArm)?;
        let (w1, w2) = (world.clone(), world.clone());
        sim.set_hooks(crate::sim::arm::Hooks {
            gripped: Arc::new(move |_| {
                if let Ok(mut w) = w1.lock() {
                    w.gripped();
                }
            }),
            released: Arc::new(move |pose| {
                if let Ok(mut w) = w2.lock() {
                    w.released(pose);
                }
            }),
        });
        let (pick_pose, zones) = (cfg.robot.pick_pose, cfg.zones.clone());
        let which = sim_zone(cfg, crate::station::interlock::Mover::SortingArm);
        sim.join_zone(zone.clone(), which, Arc::new(move |p| zones.contains(p, pick_pose)));
        let client = crate::hardware::xarm::XArm::connect(
            "127.0.0.1",
            sim.control_port,
            Some(sim.report_port),
            Duration::from_secs(3),
        )?;
        (Some(client), Some(sim))
    } else {
        (None, None)
    };
    let interlock = crate::station::interlock::Interlock::new(cfg.zones.separate);
    let (loader, loader_arm): (Box<dyn Loader>, _) = if cfg.loader.enabled {
        let (l, arm) = input::start_loading_arm(cfg, &world, &zone, &interlock, sim.db.as_deref(), clock.clone())?;
        (l, Some(arm))
    } else {
        (Box::new(SimLoader { world: world.clone(), criteria: criteria.clone() }), None)
    };
    let hooks = SimHooks {
        faults,
        world: world.clone(),
        arm: sim_arm,
        loader_arm,
        criteria,
        db: sim.db.clone(),
        db_lock_hold: Duration::from_secs(120),
        db_locker: Mutex::new(None),
    };
    let devices = Devices {
        board: Box::new(board),
        cameras,
        interlock,
        loader,
        clock,
        arm,
        sim: Some(Box::new(hooks)),
        mode: "simulated",
    };
    Ok((devices, Some(world)))
}
