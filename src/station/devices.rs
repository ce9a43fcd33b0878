//! Building the station's devices from its configuration: real ones (serial board, OpenCV
//! cameras, manual loading) or the simulated station.

use super::config::StationConfig;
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
        mode: "hardware",
    })
}

fn open_simulated(cfg: &StationConfig, sim: &SimOptions) -> Result<Devices, DeviceError> {
    let world_cfg = if cfg.sim.world.is_file() { SimConfig::load(&cfg.sim.world)? } else { SimConfig::default() };
    let mut world = World::new(world_cfg, cfg.sim.seed, cfg.sim.station_seed, cfg.valve_geometry());
    world.no_roll_fraction = cfg.sim.no_roll_fraction;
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
    let criteria = if cfg.analysis.criteria.is_file() {
        crate::classify::Criteria::load(&cfg.analysis.criteria)?
    } else {
        crate::classify::Criteria::default()
    };
    Ok(Devices {
        board: Box::new(board),
        cameras,
        loader: Box::new(SimLoader { world: world.clone(), criteria }),
        clock: Arc::new(ScaledClock::new(speed)),
        faults: Some(faults),
        world: Some(world),
        mode: "simulated",
    })
}
