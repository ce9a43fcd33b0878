//! Building the station's devices on hardware from its configuration (serial board, OpenCV
//! cameras, manual loading, the xArm). The simulated station builds the same [`Devices`] in
//! `sim::station::open_devices`; the station never imports the simulation.

use super::config::StationConfig;
use super::hooks::SimulationHooks;
use super::interlock::Interlock;
use super::loading::ArmLoader;
use crate::hardware::clock::{Clock, SystemClock};
use crate::hardware::serial::SerialBoard;
use crate::hardware::xarm::XArm;
use crate::hardware::{Board, Camera, Loader, ManualLoader};
use std::sync::Arc;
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
    #[error("loading arm: {0}")]
    LoaderArm(crate::hardware::xarm::ArmError),
    #[error("simulated robot arm: {0}")]
    SimArm(std::io::Error),
    #[error("{0}")]
    Simulation(String),
    #[error(transparent)]
    SlotBox(#[from] crate::station::geometry::BoxTooSmall),
    #[error("{record}: {line}: nothing moves until the stop is reset and recovered (`cubeqc reset --db {record}`, or the window's Reset stop)")]
    StopHolds { record: String, line: String },
    #[error(transparent)]
    Record(#[from] crate::station::db::DbError),
}

/// Everything the controller owns.
pub struct Devices {
    pub board: Box<dyn Board>,
    pub cameras: Vec<Box<dyn Camera>>,
    pub loader: Box<dyn Loader>,
    pub clock: Arc<dyn Clock>,
    /// The robot arm (robot mode).
    pub arm: Option<crate::hardware::xarm::XArm>,
    /// Fault injection and truth (simulated station only).
    pub sim: Option<Box<dyn SimulationHooks>>,
    /// The zone over the carousel that the stage and the arms share.
    pub interlock: Interlock,
    pub mode: &'static str,
}

impl Devices {
    /// One motion gate for every mover: the board's, shared with both arms.
    pub fn share_gate(&mut self) -> crate::hardware::MotionGate {
        let gate = self.board.gate();
        if let Some(arm) = self.arm.as_mut() {
            arm.set_gate(gate.clone());
        }
        self.loader.set_gate(gate.clone());
        gate
    }
}

/// For a tool that moves the station outside its controller (`calibrate capture`): the station's
/// record decides as it does for the station itself. A stop that holds there refuses the tool;
/// otherwise the board's own power-up latch is reset (refused while the chain is open).
pub fn release_for_tool(dev: &mut Devices, record: &std::path::Path) -> Result<(), DeviceError> {
    if record.is_file() {
        let status = crate::station::db::Database::open_read_only(record)?.stop_status()?;
        if !status.is_none() {
            return Err(DeviceError::StopHolds { record: record.display().to_string(), line: status.line() });
        }
    }
    dev.board.reset()?;
    Ok(())
}

/// The motion gate as the station's record has it, for a tool that opens a mover of its own (`arm
/// teach`): latched while the record's last stop is not reset, reset-pending until it is recovered.
pub fn gate_from_record(record: &std::path::Path) -> Result<crate::hardware::MotionGate, DeviceError> {
    use crate::station::db::StopStatus;
    let gate = crate::hardware::MotionGate::default();
    if record.is_file() {
        match crate::station::db::Database::open_read_only(record)?.stop_status()? {
            StopStatus::None => {}
            StopStatus::Latched(_) => gate.latch(),
            StopStatus::ResetNotRecovered(_) => {
                gate.latch();
                gate.reset();
            }
        }
    }
    Ok(gate)
}

/// The opened cameras in order, or the first refusal.
pub fn take_cameras(opened: Vec<super::cameras::Opened>) -> Result<Vec<Box<dyn Camera>>, DeviceError> {
    opened.into_iter().map(|o| o.result.map_err(DeviceError::Camera)).collect()
}

/// What opens the simulated station's devices. The simulation implements it and a front end
/// hands it in; the station's own code never names the simulation.
pub trait Simulator {
    fn open_simulated(&self, cfg: &StationConfig) -> Result<Devices, DeviceError>;
}

/// The station's devices: the hardware the configuration names, or, with `simulate = true`, the
/// simulated station of `simulator`.
pub fn open_station(cfg: &StationConfig, simulator: Option<&dyn Simulator>) -> Result<Devices, DeviceError> {
    match (cfg.simulate, simulator) {
        (false, _) => open(cfg),
        (true, Some(s)) => s.open_simulated(cfg),
        (true, None) => Err(DeviceError::Simulation(
            "the configuration asks for the simulated station (simulate = true), which this command does not run"
                .into(),
        )),
    }
}

/// Opens the hardware the configuration names.
pub fn open(cfg: &StationConfig) -> Result<Devices, DeviceError> {
    if cfg.simulate {
        return Err(DeviceError::Simulation(
            "the configuration asks for the simulated station (simulate = true): open it through open_station".into(),
        ));
    }
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let board: Box<dyn Board> = Box::new(SerialBoard::open(&cfg.board.port, cfg.board.baud, clock.clone())?);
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
    if let Some(i) = cfg.cameras.sources.iter().position(|s| s.is_sim()) {
        return Err(DeviceError::Simulation(format!(
            "cameras.sources[{i}] is `sim`: a station on hardware names each camera's device (/dev/v4l/by-path/…)"
        )));
    }
    let cameras = take_cameras(super::cameras::open_cameras(&cfg.cameras, clock.clone(), None))?;
    let interlock = Interlock::new(cfg.zones.separate);
    let loader: Box<dyn Loader> = if cfg.loader.enabled {
        let l = &cfg.loader;
        let arm = XArm::connect(&l.host, l.control_port, Some(l.report_port), Duration::from_secs(3))
            .map_err(DeviceError::LoaderArm)?;
        Box::new(
            ArmLoader::new(arm, l.clone(), cfg.zones.clone(), interlock.clone(), clock.clone())
                .map_err(DeviceError::LoaderArm)?,
        )
    } else {
        Box::new(ManualLoader)
    };
    Ok(Devices { board, cameras, interlock, loader, clock, arm, sim: None, mode: "hardware" })
}
