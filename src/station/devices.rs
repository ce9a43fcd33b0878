//! Building the station's devices from its configuration: real ones (serial board, OpenCV
//! cameras, manual loading) or the simulated station.

use super::config::StationConfig;
use crate::config::load_or_default;
use crate::hardware::camera::OpenCvCamera;
use crate::hardware::clock::{Clock, ScaledClock, SystemClock};
use crate::hardware::serial::SerialBoard;
use crate::hardware::{Board, Camera, Loader, ManualLoader};
use crate::sim::station::{SimBoard, SimCamera, SimFaults, SimLoader, World};
use crate::sim::SimConfig;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum DeviceError {
    #[error("station board: {0}")]
    Board(#[from] crate::hardware::BoardError),
    #[error("{0}")]
    Camera(#[from] crate::hardware::CameraError),
    #[error("{0}")]
    Config(#[from] crate::config::ConfigError),
    #[error("robot arm: {0}")]
    Arm(#[from] crate::hardware::xarm::ArmError),
    #[error("simulated robot arm: {0}")]
    SimArm(std::io::Error),
}

/// Everything the controller owns.
pub struct Devices {
    pub board: Box<dyn Board>,
    pub cameras: Vec<Box<dyn Camera>>,
    pub loader: Box<dyn Loader>,
    pub clock: Arc<dyn Clock>,
    /// Armed simulated faults (simulated station only).
    pub faults: Option<Arc<SimFaults>>,
    /// The simulated world, for checking where cubes physically went.
    pub world: Option<Arc<Mutex<World>>>,
    /// The robot arm (robot mode) and, on the simulated station, the simulated arm it talks to.
    pub arm: Option<crate::hardware::xarm::XArm>,
    pub sim_arm: Option<crate::sim::arm::SimArm>,
    pub mode: &'static str,
}

/// Options of a simulated station beyond its configuration file.
#[derive(Clone, Debug, Default)]
pub struct SimOptions {
    /// Stop loading after this many cubes.
    pub cubes: Option<usize>,
}

pub fn open(cfg: &StationConfig, sim: &SimOptions) -> Result<Devices, DeviceError> {
    if cfg.simulate {
        return open_simulated(cfg, sim);
    }
    let timeout = Duration::from_millis(cfg.cameras.timeout_ms);
    let board: Box<dyn Board> = Box::new(SerialBoard::open(&cfg.board.port, cfg.board.baud, 1.0)?);
    let arm = if cfg.robot.enabled {
        let r = &cfg.robot;
        Some(crate::hardware::xarm::XArm::connect(
            &r.host,
            r.control_port,
            Some(r.report_port),
            Duration::from_secs(3),
        )?)
    } else {
        None
    };
    let mut cameras: Vec<Box<dyn Camera>> = Vec::new();
    for (i, src) in cfg.cameras.sources.iter().enumerate() {
        cameras.push(Box::new(OpenCvCamera::open(i + 1, src, timeout)?));
    }
    Ok(Devices {
        board,
        cameras,
        loader: Box::new(ManualLoader),
        clock: Arc::new(SystemClock::new()),
        faults: None,
        world: None,
        arm,
        sim_arm: None,
        mode: "hardware",
    })
}

fn open_simulated(cfg: &StationConfig, sim: &SimOptions) -> Result<Devices, DeviceError> {
    let world_cfg = load_or_default(&cfg.sim.world, SimConfig::load)?;
    let mut world = World::new(world_cfg, cfg.sim.seed, cfg.sim.station_seed, cfg.valve_geometry());
    world.no_roll_fraction = cfg.sim.no_roll_fraction;
    if cfg.robot.enabled {
        world.robot = Some(cfg.robot.clone());
    }
    world.limit = sim.cubes.unwrap_or(usize::MAX);
    let world = Arc::new(Mutex::new(world));
    let faults = Arc::new(SimFaults::default());
    let speed = cfg.sim.speed;
    let board = SimBoard::start(world.clone(), faults.clone(), speed, cfg.sim.move_ms)?;
    let timeout = Duration::from_millis(cfg.cameras.timeout_ms).div_f64(speed.max(1.0));
    let mut cameras: Vec<Box<dyn Camera>> = Vec::new();
    for (i, src) in cfg.cameras.sources.iter().enumerate() {
        if src.is_sim() {
            cameras.push(Box::new(SimCamera { camera: i + 1, world: world.clone(), faults: faults.clone(), timeout }));
        } else {
            cameras.push(Box::new(OpenCvCamera::open(i + 1, src, timeout)?));
        }
    }
    let criteria = load_or_default(&cfg.analysis.criteria, crate::classify::Criteria::load)?;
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
    Ok(Devices {
        board: Box::new(board),
        cameras,
        loader: Box::new(SimLoader { world: world.clone(), criteria }),
        clock: Arc::new(ScaledClock::new(speed)),
        faults: Some(faults),
        world: Some(world),
        arm,
        sim_arm,
        mode: "simulated",
    })
}
