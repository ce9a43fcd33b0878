//! The command line: subcommands over the library. Exit codes follow ripgrep: 0 success, 1 some
//! inputs failed, 2 usage or configuration error; and [`EXIT_CANNOT_RUN`] for a service whose
//! configuration cannot run.

mod assembly;
mod batch;
mod board;
mod calibrate;
mod cameras;
mod fleet;
mod gui;
mod input;
mod latency;
mod lens;
mod plate;
mod run;
mod service;
mod simulate;
mod users;

pub use assembly::AssemblyCommand;
pub use batch::{AnalyzeArgs, BatchFlags, CompareArgs, CutsArgs};
pub use calibrate::{AcquireArgs, CalibrateCommand, ReproArgs};
pub use cameras::CamerasCommand;
pub use fleet::FleetCommand;
pub use gui::{GuiArgs, ScreenshotArgs};
pub use input::InputCommand;
pub use lens::LensCommand;
pub use run::{ArmCommand, RemeasureArgs, RunArgs, SimArmArgs};
pub use service::ServiceArgs;
pub use simulate::SimulateArgs;
pub use users::{AuditCommand, UserCommand};

use assembly::run_assembly;
use batch::{analysis_config, run_analyze, run_batch, run_compare, run_cuts};
use calibrate::{run_calibrate, run_reproducibility};
use fleet::run_fleet;
use gui::{run_gui, run_screenshots};
use input::run_input;
use run::{run_arm_check, run_remeasure, run_sim_arm, run_station};
use service::run_service;
use simulate::run_simulate;
use users::{run_audit, run_user};

use crate::analysis::{AnalysisConfig, Method};
use crate::batch::{BatchOptions, FaceRow};
use crate::classify::Criteria;
use crate::sim::dataset::{simulate, SimulateOptions};
use crate::sim::SimConfig;
use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "cubeqc", version, about = "Dimensional screening of plastic scintillator cubes", long_about = None)]
pub struct Cli {
    /// Analyse a folder in the batch input layout headless (the same as `cubeqc batch DIR`).
    #[arg(long, value_name = "DIR")]
    pub batch: Option<PathBuf>,
    #[command(flatten)]
    pub batch_flags: BatchFlags,
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render a simulated data set with known truth in the batch input layout.
    Simulate(SimulateArgs),
    /// Analyse and classify a folder in the batch input layout (faces.csv, cubes.csv, summary.json).
    Batch {
        /// The batch folder.
        dir: PathBuf,
        #[command(flatten)]
        flags: BatchFlags,
    },
    /// Measure one face image and print the measurement as JSON.
    Analyze(AnalyzeArgs),
    /// Compare measured faces with a reference table (calipers or a simulated truth.csv).
    Compare(CompareArgs),
    /// Calibration per camera × platform × orientation: acquire a campaign, fit, check drift.
    #[command(subcommand)]
    Calibrate(CalibrateCommand),
    /// The six cameras: list the video nodes, check the configured cameras (identity, mode,
    /// controls, bandwidth, a frame), identify one by covering its lens, focus one.
    #[command(subcommand)]
    Cameras(CamerasCommand),
    /// The cameras' lenses: fit a lens model from chessboard plate images (`lens fit DIR --out FILE`).
    #[command(subcommand)]
    Lens(LensCommand),
    /// The station board: prove a flashed board answers (`board check`, `board check --sim`).
    #[command(subcommand)]
    Board(board::BoardCommand),
    /// The chessboard plate for `lens fit`: print it at true scale (`plate print --out plate.svg|pdf`).
    #[command(subcommand)]
    Plate(plate::PlateCommand),
    /// Spread of repeated measurements of the same cubes over configurations, before and after correction.
    Reproducibility(ReproArgs),
    /// Run the station headless: triggers itself, prints a line per cube and a summary line.
    Run(RunArgs),
    /// The station as a service (systemd): the unattended station in automatic mode until the
    /// input box is done, or a station loaded by hand one cycle per `cubeqc trigger`; SIGTERM
    /// finishes the carousel and exits 0.
    Service(ServiceArgs),
    /// One cycle of the headless service owning a database (`cubeqc trigger --db PATH`): a
    /// valve-only or sorting-arm-only station loaded by hand; prints what the cycle did.
    Trigger(service::TriggerArgs),
    /// EMERGENCY STOP of the service owning a database (`cubeqc estop --db PATH`): prints what
    /// each mover confirmed; exit 1 when one did not confirm.
    Estop(service::EstopArgs),
    /// The station service's state (`cubeqc status --db PATH`): the emergency stop (latched,
    /// reset, none), the mode, and the motion commands since the service started.
    Status(service::StopActArgs),
    /// Reset the service's emergency stop (a lead; the chain closed): releases the latch, moves
    /// nothing.
    Reset(service::StopActArgs),
    /// Recover after a reset emergency stop: prints what will move, moves it at
    /// `[stop] recovery_speed_fraction`, returns when done.
    Recover(service::StopActArgs),
    /// Start the recovered service again (automatic mode on an unattended station).
    Start(service::StopActArgs),
    /// Run the simulated xArm alone on 127.0.0.1 until stopped (the SDK expects reports on 30002).
    SimArm(SimArmArgs),
    /// The robot arm.
    #[command(subcommand)]
    Arm(ArmCommand),
    /// The fleet's central PostgreSQL database: create it, push a station's record, report.
    #[command(subcommand)]
    Fleet(FleetCommand),
    /// Measure the cubes a lead sent to re-measure again from their stored images (second pass);
    /// exit 1 when some are left in the queue (their images were not all stored).
    Remeasure(RemeasureArgs),
    /// Users and roles of a station database: add, list, disable, enable, change a role.
    #[command(subcommand)]
    User(UserCommand),
    /// The unattended station's input box: what became of its positions.
    #[command(subcommand)]
    Input(InputCommand),
    /// The audit trail of a station database: verify its hash chain, export it.
    #[command(subcommand)]
    Audit(AuditCommand),
    /// From the screened inventory to detector planes: the fibre-insertion Monte Carlo and the planner.
    #[command(subcommand)]
    Assembly(AssemblyCommand),
    /// Open the operator application (the default without arguments).
    Gui(GuiArgs),
    /// Run the simulated station in the window and save a PNG of every screen (under Xvfb when
    /// there is no display).
    Screenshots(ScreenshotArgs),
    /// Derive hole-position cuts that fill the robot categories evenly (`--groups N` per face axis).
    Cuts(CutsArgs),
}

/// `cubeqc service`'s configuration cannot run (EX_CONFIG of sysexits.h): the unit's
/// `RestartPreventExitStatus` keeps systemd from restarting it until the file is fixed.
pub const EXIT_CANNOT_RUN: u8 = 78;

/// Commands that only read and print: a closed stdout (`cubeqc … | head -1`) ends them as it ends
/// any Unix tool. Commands that run a station, a window, a server or talk over sockets are left
/// out: a peer that closes a socket or pipe must be an error they handle, never a signal that
/// kills a station with cubes on its carousel.
fn prints_only(command: &Option<Command>, batch: bool) -> bool {
    match command {
        None => batch,
        // `calibrate capture` moves the stage: not among them.
        Some(Command::Calibrate(CalibrateCommand::Capture(_))) => false,
        Some(c) => matches!(
            c,
            Command::Batch { .. }
                | Command::Simulate(_)
                | Command::Analyze(_)
                | Command::Compare(_)
                | Command::Calibrate(_)
                | Command::Lens(_)
                | Command::Cameras(_)
                | Command::Reproducibility(_)
                | Command::Input(_)
                | Command::Audit(_)
                | Command::User(_)
                | Command::Assembly(_)
                | Command::Cuts(_)
        ),
    }
}

/// The default action of SIGPIPE (Rust's runtime ignores it, so that every `println!` to a
/// closed pipe would panic instead): the process ends with the signal, status 141 in a shell.
fn closed_pipe_ends_quietly() {
    // SAFETY: called before any other thread exists; SIG_DFL is a valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Runs the command line and maps errors to exit codes.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // clap prints help/version to stdout with code 0 and usage errors to stderr with code 2.
            let _ = e.print();
            return ExitCode::from(e.exit_code().clamp(0, 255) as u8);
        }
    };
    // Before any thread starts (the environment is read by OpenCV on its first decode).
    crate::codec::set_opencv_limit();
    if prints_only(&cli.command, cli.batch.is_some()) {
        closed_pipe_ends_quietly();
    }
    init_tracing();
    let result = match (cli.command, cli.batch) {
        (Some(_), Some(_)) => Err(anyhow::anyhow!("--batch cannot be combined with a subcommand")),
        (None, Some(dir)) => run_batch(dir, cli.batch_flags),
        (Some(Command::Batch { dir, flags }), None) => run_batch(dir, flags),
        (Some(Command::Simulate(args)), None) => run_simulate(args),
        (Some(Command::Analyze(a)), None) => run_analyze(a),
        (Some(Command::Compare(a)), None) => run_compare(a),
        (Some(Command::Cuts(a)), None) => run_cuts(a),
        (Some(Command::Run(args)), None) => run_station(args),
        (Some(Command::Service(a)), None) => run_service(a),
        (Some(Command::Estop(a)), None) => service::run_estop(a),
        (Some(Command::Trigger(a)), None) => service::run_trigger(a),
        (Some(Command::Status(a)), None) => service::run_status(a),
        (Some(Command::Reset(a)), None) => service::run_stop_act(crate::station::stop_socket::Act::Reset, a),
        (Some(Command::Recover(a)), None) => service::run_stop_act(crate::station::stop_socket::Act::Recover, a),
        (Some(Command::Start(a)), None) => service::run_stop_act(crate::station::stop_socket::Act::Start, a),
        (Some(Command::SimArm(a)), None) => run_sim_arm(a),
        (Some(Command::Fleet(f)), None) => run_fleet(f),
        (Some(Command::Assembly(a)), None) => run_assembly(a),
        (Some(Command::User(u)), None) => run_user(u),
        (Some(Command::Remeasure(a)), None) => run_remeasure(a),
        (Some(Command::Audit(a)), None) => run_audit(a),
        (Some(Command::Input(c)), None) => run_input(c),
        (Some(Command::Arm(ArmCommand::Teach { name, config, no_manual })), None) => {
            run::run_arm_teach(&name, &config, no_manual)
        }
        (Some(Command::Arm(ArmCommand::Check { host, control_port, report_port })), None) => {
            run_arm_check(&host, control_port, report_port)
        }
        (Some(Command::Gui(a)), None) => run_gui(a),
        (Some(Command::Screenshots(a)), None) => run_screenshots(a),
        (Some(Command::Calibrate(c)), None) => run_calibrate(c),
        (Some(Command::Lens(c)), None) => lens::run_lens(c),
        (Some(Command::Plate(c)), None) => plate::run_plate(c),
        (Some(Command::Board(c)), None) => board::run_board(c),
        (Some(Command::Cameras(c)), None) => cameras::run_cameras(c),
        (Some(Command::Reproducibility(a)), None) => run_reproducibility(a),
        (None, None) if cli.batch_flags.is_set() => {
            Err(anyhow::anyhow!("batch options (--out, --criteria, …) need --batch DIR"))
        }
        (None, None) => {
            run_gui(GuiArgs { config: "config/station.toml".into(), db: None, images: None, auto_trigger: false })
        }
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("cubeqc: error: {}", crate::error_text(e.chain()));
            ExitCode::from(2)
        }
    }
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("CUBEQC_LOG").unwrap_or_else(|_| "warn".into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// Loads the simulation configuration; a missing default file means built-in defaults.
fn load_sim_config(path: &std::path::Path) -> anyhow::Result<SimConfig> {
    const DEFAULT: &str = "config/sim.toml";
    let explicit = (path != std::path::Path::new(DEFAULT)).then_some(path);
    load_or_default(explicit, DEFAULT, SimConfig::load)
}

fn progress_bar(len: u64, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({per_sec}, {eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

fn station_config(path: &std::path::Path) -> anyhow::Result<crate::station::StationConfig> {
    const DEFAULT: &str = "config/station.toml";
    let explicit = (path != std::path::Path::new(DEFAULT)).then_some(path);
    load_or_default(explicit, DEFAULT, crate::station::StationConfig::load)
}

fn load_or_default<T: Default>(
    path: Option<&std::path::Path>,
    default_path: &str,
    load: impl Fn(&std::path::Path) -> Result<T, crate::config::ConfigError>,
) -> anyhow::Result<T> {
    match path {
        Some(p) => Ok(load(p)?),
        None => Ok(crate::config::load_or_default(std::path::Path::new(default_path), load)?),
    }
}
