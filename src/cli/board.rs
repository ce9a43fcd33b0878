//! `board check`: the flashed station board, proven check by check (see [`crate::station::board_check`]).

use super::*;
use crate::hardware::clock::SystemClock;
use crate::hardware::serial::SerialBoard;
use crate::sim::station::{SimBoard, World};
use crate::station::board_check::{check, ChainHand};
use crate::station::StationConfig;
use std::io::Write as _;
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Debug, Subcommand)]
pub enum BoardCommand {
    /// Version and protocol, READY/ALARM/chain, HOME to the index, one move of each stored
    /// operation, STOP during a move, the stop chain, a servo sweep, the link's round trip: one
    /// line per check, then `board check: N of 9 passed`. Exit 0 only when all passed.
    Check {
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// The board's serial port (default: `board.port` of the configuration).
        #[arg(long)]
        port: Option<String>,
        /// Check the simulated board (the firmware in simavr): the simulation opens and closes
        /// the stop chain where an operator presses and releases a button.
        #[arg(long, conflicts_with = "port")]
        sim: bool,
        /// Simulated seconds per wall second of the simulated board (default: `sim.speed`).
        #[arg(long, requires = "sim")]
        speed: Option<f64>,
        /// Seconds to wait for the operator's press and release of an EMERGENCY STOP button
        /// (0: skip the stop-chain check).
        #[arg(long, default_value_t = 30)]
        chain_wait_s: u64,
    },
}

/// The operator's hand: asked on the terminal.
struct Operator {
    wait: Duration,
}

impl ChainHand<SerialBoard> for Operator {
    fn set(&mut self, _board: &mut SerialBoard, open: bool) -> bool {
        if self.wait.is_zero() {
            return false;
        }
        let what = if open {
            "press an EMERGENCY STOP button now"
        } else {
            "release the button and reset the safety relay now"
        };
        eprintln!("stop chain: {what} (waiting {} s)", self.wait.as_secs());
        let _ = std::io::stderr().flush();
        true
    }
    fn patience(&self) -> Duration {
        self.wait
    }
}

/// The simulation's hand: drives the simulated chain input.
struct Simulated;

impl ChainHand<SimBoard> for Simulated {
    fn set(&mut self, board: &mut SimBoard, open: bool) -> bool {
        board.set_chain(open);
        true
    }
    fn patience(&self) -> Duration {
        Duration::from_secs(10)
    }
}

pub(super) fn run_board(c: BoardCommand) -> anyhow::Result<ExitCode> {
    let BoardCommand::Check { config, port, sim, speed, chain_wait_s } = c;
    let cfg = crate::config::load_or_default(&config, StationConfig::load)?;
    if let Some(s) = speed.filter(|s| !(s.is_finite() && (0.1..=20.0).contains(s))) {
        anyhow::bail!("--speed {s}: the simulated board runs at 0.1 to 20 × wall time");
    }
    let report = if sim {
        let world =
            World::new(crate::sim::SimConfig::default(), cfg.sim.seed, cfg.sim.station_seed, cfg.valve_geometry());
        let world = Arc::new(Mutex::new(world));
        let faults = Arc::new(crate::sim::station::SimFaults::default());
        let mut board =
            SimBoard::start(world, faults, speed.unwrap_or(cfg.sim.speed), cfg.sim.move_ms, cfg.board.op_steps)
                .context("starting the simulated board")?;
        println!("board: simulated (the firmware in simavr on a pseudo-terminal)");
        check(&mut board, &cfg, &mut Simulated)
    } else {
        let port = port.unwrap_or_else(|| cfg.board.port.clone());
        let mut board = SerialBoard::open(&port, cfg.board.baud, Arc::new(SystemClock::new())).map_err(|e| {
            let hint = match e.to_string() {
                t if t.contains("ermission denied") => {
                    " (join the dialout group: `sudo usermod -aG dialout $USER`, then log in again)"
                }
                t if t.contains("No such file") => {
                    " (is the board plugged in? `ls /dev/serial/by-id/` lists the boards)"
                }
                _ => "",
            };
            anyhow::anyhow!("station board: {e}{hint}")
        })?;
        println!("board: {port}");
        check(&mut board, &cfg, &mut Operator { wait: Duration::from_secs(chain_wait_s) })
    };
    for c in &report.checks {
        println!("{:<31} {} {}", format!("{}:", c.name), if c.passed { "ok  " } else { "FAIL" }, c.detail);
    }
    println!("board check: {} of {} passed", report.passed(), report.checks.len());
    Ok(if report.all_passed() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
