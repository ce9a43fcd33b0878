//! The command line: subcommands over the library. Exit codes follow ripgrep: 0 success, 1 some
//! inputs failed, 2 usage or configuration error.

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

/// Options of a batch run.
#[derive(Debug, Clone, clap::Args, Default)]
pub struct BatchFlags {
    /// Output folder (default DIR/results).
    #[arg(long, value_name = "OUT")]
    pub out: Option<PathBuf>,
    /// Pixel scale at the face, overriding the analysis configuration.
    #[arg(long, value_name = "X")]
    pub um_per_px: Option<f64>,
    /// Classification criteria (TOML).
    #[arg(long, value_name = "FILE")]
    pub criteria: Option<PathBuf>,
    /// Analysis parameters (TOML).
    #[arg(long, value_name = "FILE")]
    pub analysis_config: Option<PathBuf>,
    /// Measurement method: subpixel (default) or paper.
    #[arg(long)]
    pub method: Option<Method>,
    /// Second look: cubes still needing reinspection count as defective.
    #[arg(long)]
    pub reinspection_pass: bool,
    /// Calibration to apply (needs camera and platform per image from manifest.csv).
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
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
    Analyze {
        /// The image file.
        file: PathBuf,
        #[arg(long)]
        um_per_px: Option<f64>,
        #[arg(long)]
        method: Option<Method>,
        /// Include the overlay geometry.
        #[arg(long)]
        overlay: bool,
    },
    /// Compare measured faces with a reference table (calipers or a simulated truth.csv).
    Compare {
        /// Reference table with cube_id, face and quantity columns (x_hole_mm, size_x_mm, …).
        #[arg(long)]
        reference: PathBuf,
        /// faces.csv of a batch run.
        #[arg(long)]
        faces: PathBuf,
        /// Plot of difference against value (default: next to faces.csv, compare.png).
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Calibration per camera × platform × orientation: acquire a campaign, fit, check drift.
    #[command(subcommand)]
    Calibrate(CalibrateCommand),
    /// Spread of repeated measurements of the same cubes over configurations, before and after correction.
    Reproducibility(ReproArgs),
    /// Run the station headless: triggers itself, prints a line per cube and a summary line.
    Run(RunArgs),
    /// Run the simulated xArm alone on 127.0.0.1 until stopped (the SDK expects reports on 30002).
    SimArm {
        #[arg(long, default_value_t = crate::hardware::xarm::SIM_CONTROL_PORT)]
        control_port: u16,
        #[arg(long, default_value_t = crate::hardware::xarm::REPORT_PORT)]
        report_port: u16,
        /// Simulated seconds per wall second for motion.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Fault to act out once: collision, estop, joint-limit, suction, drop. Repeatable.
        #[arg(long)]
        inject: Vec<String>,
    },
    /// The robot arm.
    #[command(subcommand)]
    Arm(ArmCommand),
    /// The fleet's central PostgreSQL database: create it, push a station's record, report.
    #[command(subcommand)]
    Fleet(FleetCommand),
    /// Measure the cubes a lead sent to re-measure again from their stored images (second pass);
    /// exit 1 when some are left in the queue (their images were not all stored).
    Remeasure {
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Results database (default: storage.database of the configuration).
        #[arg(long)]
        db: Option<PathBuf>,
    },
    /// Users and roles of a station database: add, list, disable, enable, change a role.
    #[command(subcommand)]
    User(UserCommand),
    /// The audit trail of a station database: verify its hash chain, export it.
    #[command(subcommand)]
    Audit(AuditCommand),
    /// From the screened inventory to detector planes: the fibre-insertion Monte Carlo and the planner.
    #[command(subcommand)]
    Assembly(AssemblyCommand),
    /// Open the operator application (the default without arguments).
    Gui {
        /// The station configuration.
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Results database (default: storage.database of the configuration).
        #[arg(long)]
        db: Option<PathBuf>,
        /// Simulation: trigger continuously from the start.
        #[arg(long)]
        auto_trigger: bool,
    },
    /// Run the simulated station in the window and save a PNG of every screen (under Xvfb when
    /// there is no display).
    Screenshots {
        #[arg(long, default_value = "screenshots")]
        out: PathBuf,
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
    },
    /// Derive hole-position cuts that fill the 48 robot categories evenly.
    Cuts {
        /// faces.csv of a batch run.
        #[arg(long = "from")]
        from: PathBuf,
        /// Criteria the other limits are taken from.
        #[arg(long)]
        criteria: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum UserCommand {
    /// Add a user with a role; the password is read from standard input (one line) and stored only
    /// as an Argon2id hash.
    Add {
        name: String,
        #[arg(long)]
        role: crate::station::record::Role,
        /// Read the password from standard input (required: it is never taken from the command line).
        #[arg(long)]
        password_stdin: bool,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// A line per user: name, role, enabled or disabled, created.
    List {
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Disable a user: they can no longer sign in.
    Disable {
        name: String,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Enable a disabled user again.
    Enable {
        name: String,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Give a user another role.
    Role {
        name: String,
        #[arg(long)]
        role: crate::station::record::Role,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub enum AuditCommand {
    /// Exit 0 when the hash chain is intact (prints the rows and the head hash), 1 naming the first
    /// row that was changed or removed.
    Verify {
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Write the trail as CSV (to standard output without --out).
    Export {
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum AssemblyCommand {
    /// Fibre lines threaded through cubes drawn from the simulated population and screened by a
    /// strategy; prints `strategy S: F of N fibre lines pass (P %), cubes used U %`.
    Mc {
        /// none, prototype (acceptable cubes only) or categories (a line from one of the 48 categories).
        #[arg(long, default_value = "none")]
        strategy: crate::assembly::mc::Strategy,
        /// Cubes in a fibre line (192 along the detector's longest axis).
        #[arg(long, default_value_t = 192)]
        fibre_cubes: usize,
        #[arg(long, default_value_t = 1000)]
        lines: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Instead: every strategy at several line lengths, as a table and an SVG chart of the pass
        /// fraction against line length.
        #[arg(long, value_name = "FILE.svg")]
        plot: Option<PathBuf>,
        /// Line lengths of the chart.
        #[arg(long, value_delimiter = ',', default_value = "12,24,48,96,144,192")]
        lengths: Vec<usize>,
        /// Leave a part of the model out (size, tails, wander) to see what it contributes. Repeatable.
        #[arg(long)]
        without: Vec<crate::assembly::mc::Without>,
    },
    /// Place the measured, non-defective cubes of an inventory into planes so that their fibre
    /// lines pass; writes placement.csv, fibres.csv, unplaced.csv, a picking list and a map per plane.
    Plan {
        /// A batch results folder (faces.csv + cubes.csv), a station database, or the central
        /// database's postgres:// URL.
        #[arg(long, value_name = "SOURCE")]
        inventory: String,
        /// Plane size in cubes, COLSxROWS (the detector: 192x182).
        #[arg(long, value_name = "COLSxROWS")]
        plane: crate::assembly::plan::PlaneShape,
        /// Number of planes (default: as many whole planes as the inventory fills).
        #[arg(long)]
        planes: Option<usize>,
        #[arg(long)]
        out: PathBuf,
        /// Password file for a postgres:// inventory (host:port:database:user:password lines).
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Criteria the Z hole is chosen with (the nominal hole position).
        #[arg(long)]
        criteria: Option<PathBuf>,
        /// Seed of the random fill the plan is compared with.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum FleetCommand {
    /// Create the central database's schema, the group roles and a login role per station; print
    /// the grants made.
    Init {
        /// An administrator's URL (postgres://USER@HOST:PORT/DATABASE); the database is created if missing.
        #[arg(long, value_name = "URL")]
        central: String,
        /// A station to create a role for. Repeatable.
        #[arg(long)]
        station: Vec<String>,
        /// host:port:database:user:password lines: the URL's password and each station role's.
        #[arg(long)]
        passfile: Option<PathBuf>,
    },
    /// Push what a station's database holds that the central one has not; exit 0 when nothing is
    /// left, 1 when the server cannot be reached.
    Sync {
        #[arg(long)]
        db: PathBuf,
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
    },
    /// A line per station (cubes, verdicts, last seen, pending) and a fleet total.
    Status {
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
    },
    /// Cubes available for assembly in each of the 48 categories across the fleet.
    Inventory {
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Also write category,cubes as CSV.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum ArmCommand {
    /// Connect, read version, state and errors, enable, move to home and back, switch the vacuum on and
    /// off reading the suction sensor; exit 0 only when every step succeeds.
    Check {
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        #[arg(long, default_value_t = 502)]
        control_port: u16,
        #[arg(long, default_value_t = crate::hardware::xarm::REPORT_PORT)]
        report_port: u16,
    },
}

/// Options of `cubeqc run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Run the simulated station (the default when config/station.toml configures no hardware).
    #[arg(long)]
    pub sim: bool,
    /// Cubes to load.
    #[arg(long, default_value_t = 20)]
    pub cubes: usize,
    /// Simulated seconds per wall second (motion and timeouts run this much faster).
    #[arg(long)]
    pub speed: Option<f64>,
    /// Results database (default: storage.database of the station configuration).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Folder for archived images (default: storage.images).
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Inject a simulated fault before a cycle: FAULT@CYCLE with FAULT one of serial, silent, stall,
    /// camera, black, db (another connection holds the database's write lock past the busy
    /// timeout), estop (the operator presses EMERGENCY STOP while the arm or the stage moves), or
    /// (with --robot) arm-collision, arm-estop, arm-suction, arm-drop. Repeatable.
    #[arg(long, value_name = "FAULT@CYCLE")]
    pub inject: Vec<String>,
    /// Seed of the simulated cubes.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Fraction of simulated cubes that do not roll between the imaging points.
    #[arg(long)]
    pub no_roll: Option<f64>,
    /// The station configuration.
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
    /// Sort with the xArm into the 48-slot box instead of the valve (simulated arm on 127.0.0.1).
    #[arg(long)]
    pub robot: bool,
    /// This station's name in the fleet (default: [station] name).
    #[arg(long)]
    pub station: Option<String>,
    /// Forward the record to this central PostgreSQL database (default: [central] url).
    #[arg(long, value_name = "URL")]
    pub central: Option<String>,
    /// Only the summary line.
    #[arg(long, short)]
    pub quiet: bool,
}

#[derive(Debug, Subcommand)]
pub enum CalibrateCommand {
    /// Render and measure a calibration campaign on the simulated station (campaign.csv in OUT).
    Acquire(AcquireArgs),
    /// Measure a campaign from images listed in DIR/manifest.csv (cube_id,face,file,camera,platform).
    Measure {
        dir: PathBuf,
        #[arg(long)]
        um_per_px: Option<f64>,
    },
    /// Fit the per-configuration correction on DIR/campaign.csv.
    Fit {
        dir: PathBuf,
        /// Reference configuration CAMERA,PLATFORM,ORIENTATION.
        #[arg(long, default_value = "1,1,0")]
        reference: crate::calibration::ConfigKey,
        /// The calibration file to write.
        #[arg(long)]
        out: PathBuf,
        /// Cube of known dimensions for the absolute stage (default: the campaign's ref* cube).
        #[arg(long)]
        reference_cube: Option<String>,
        /// The reference cube's certified values (cube_id,face,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm,
        /// each face in orientation 0, e.g. from a coordinate-measuring machine) instead of a
        /// simulated truth; recorded in the calibration file with the file's SHA-256.
        #[arg(long, value_name = "FILE")]
        reference_values: Option<PathBuf>,
        /// Station name recorded in the file.
        #[arg(long)]
        station: Option<String>,
        #[arg(long, default_value_t = 6)]
        cameras: usize,
        #[arg(long, default_value_t = 8)]
        platforms: usize,
        /// Fewest points per configuration and quantity.
        #[arg(long, default_value_t = 8)]
        min_points: usize,
        /// Largest acceptable fit residual (µm).
        #[arg(long, default_value_t = 5.0)]
        max_residual_um: f64,
    },
    /// Compare a fresh measurement of the reference cube with the calibration: is recalibration due?
    Check {
        #[arg(long)]
        calibration: PathBuf,
        /// campaign.csv with rows of the reference cube.
        #[arg(long)]
        campaign: PathBuf,
        /// The certified values the calibration was fitted with (checked against its SHA-256).
        #[arg(long, value_name = "FILE")]
        reference_values: Option<PathBuf>,
        /// Largest acceptable deviation (µm).
        #[arg(long, default_value_t = 3.0)]
        tolerance_um: f64,
        /// Drift log to append to (CSV, for the control chart).
        #[arg(long)]
        log: Option<PathBuf>,
    },
}

#[derive(Debug, clap::Args)]
pub struct AcquireArgs {
    /// Calibration cubes (the first is the reference cube of known size).
    #[arg(long, default_value_t = 16)]
    pub cubes: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the cubes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seed of the simulated station (its systematics).
    #[arg(long, default_value_t = 1)]
    pub station_seed: u64,
    /// Cameras to use (default all six), e.g. 1,2.
    #[arg(long, value_delimiter = ',')]
    pub cameras: Option<Vec<usize>>,
    /// Platforms to use (default all eight).
    #[arg(long, value_delimiter = ',')]
    pub platforms: Option<Vec<usize>>,
    /// Measure each face in this many random configurations instead of all.
    #[arg(long)]
    pub configs_per_face: Option<usize>,
    /// Also write the images and a manifest.
    #[arg(long)]
    pub images: bool,
    /// Simulation parameters (TOML); systematics are always on in a campaign.
    #[arg(long, default_value = "config/sim.toml")]
    pub config: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct ReproArgs {
    #[arg(long)]
    pub calibration: PathBuf,
    /// A measured campaign (campaign.csv); without it one is simulated.
    #[arg(long)]
    pub campaign: Option<PathBuf>,
    /// Simulated test cubes (not the calibration cubes).
    #[arg(long, default_value_t = 16)]
    pub cubes: usize,
    /// Configurations per face.
    #[arg(long, default_value_t = 24)]
    pub configs: usize,
    #[arg(long, default_value_t = 1001)]
    pub seed: u64,
    #[arg(long, default_value_t = 1)]
    pub station_seed: u64,
    /// Folder for the table and the histogram (default: current folder).
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    #[arg(long, default_value = "config/sim.toml")]
    pub config: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Number of cubes.
    #[arg(long, default_value_t = 10)]
    pub cubes: usize,
    /// Seed of every random draw; the same seed gives the same bytes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Pixel scale at the face (default from the configuration: 15 µm/px).
    #[arg(long)]
    pub um_per_px: Option<f64>,
    /// Store JPEG images of this quality (1‥100) as MJPEG cameras give, instead of PNG.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg: Option<u8>,
    /// Apply the station's systematics (lighting rim, per-camera and per-platform misalignment).
    #[arg(long)]
    pub systematics: bool,
    /// Simulation parameters (TOML).
    #[arg(long, default_value = "config/sim.toml")]
    pub config: PathBuf,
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
    init_tracing();
    let result = match (cli.command, cli.batch) {
        (Some(_), Some(_)) => Err(anyhow::anyhow!("--batch cannot be combined with a subcommand")),
        (None, Some(dir)) => run_batch(dir, cli.batch_flags),
        (Some(Command::Batch { dir, flags }), None) => run_batch(dir, flags),
        (Some(Command::Simulate(args)), None) => run_simulate(args),
        (Some(Command::Analyze { file, um_per_px, method, overlay }), None) => {
            run_analyze(file, um_per_px, method, overlay)
        }
        (Some(Command::Compare { reference, faces, plot }), None) => run_compare(reference, faces, plot),
        (Some(Command::Cuts { from, criteria }), None) => run_cuts(from, criteria),
        (Some(Command::Run(args)), None) => run_station(args),
        (Some(Command::SimArm { control_port, report_port, speed, inject }), None) => {
            run_sim_arm(control_port, report_port, speed, &inject)
        }
        (Some(Command::Fleet(f)), None) => run_fleet(f),
        (Some(Command::Assembly(a)), None) => run_assembly(a),
        (Some(Command::User(u)), None) => run_user(u),
        (Some(Command::Remeasure { config, db }), None) => run_remeasure(&config, db),
        (Some(Command::Audit(a)), None) => run_audit(a),
        (Some(Command::Arm(ArmCommand::Check { host, control_port, report_port })), None) => {
            run_arm_check(&host, control_port, report_port)
        }
        (Some(Command::Gui { config, db, auto_trigger }), None) => run_gui(&config, db, auto_trigger),
        (Some(Command::Screenshots { out, config }), None) => run_screenshots(out, &config),
        (Some(Command::Calibrate(c)), None) => run_calibrate(c),
        (Some(Command::Reproducibility(a)), None) => run_reproducibility(a),
        (None, None) if cli.batch_flags.is_set() => {
            Err(anyhow::anyhow!("batch options (--out, --criteria, …) need --batch DIR"))
        }
        (None, None) => run_gui(std::path::Path::new("config/station.toml"), None, false),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("cubeqc: error: {e:#}");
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

fn run_simulate(args: SimulateArgs) -> anyhow::Result<ExitCode> {
    let mut cfg = load_sim_config(&args.config)?;
    if let Some(s) = args.um_per_px {
        cfg.camera.um_per_px = s;
    }
    if args.systematics {
        cfg.systematics.enabled = true;
    }
    cfg.validate("command line")?;
    let opts = SimulateOptions { cubes: args.cubes, seed: args.seed, out: args.out.clone(), jpeg_quality: args.jpeg };
    let bar = progress_bar((args.cubes * 6) as u64, "rendering");
    let started = std::time::Instant::now();
    let summary =
        simulate(&opts, &cfg, &|| bar.inc(1)).with_context(|| format!("simulating into {}", args.out.display()))?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {} cubes ({} faces, {} with protrusions, {} with dust) to {} in {:.1} s at {} µm/px{}{}",
        summary.cubes,
        summary.faces,
        summary.faces_with_bumps,
        summary.faces_with_dust,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        cfg.camera.um_per_px,
        if cfg.systematics.enabled { ", with station systematics" } else { "" },
        args.jpeg.map(|q| format!(", JPEG quality {q}")).unwrap_or_default(),
    );
    Ok(ExitCode::SUCCESS)
}

fn run_sim_arm(control_port: u16, report_port: u16, speed: f64, inject: &[String]) -> anyhow::Result<ExitCode> {
    use crate::sim::arm::{ArmFault, SimArm};
    let faults =
        inject.iter().map(|s| s.parse::<ArmFault>()).collect::<Result<Vec<_>, _>>().map_err(|e| anyhow::anyhow!(e))?;
    let arm = SimArm::start(control_port, report_port, speed, std::sync::Arc::new(|_| true))
        .with_context(|| format!("cannot listen on 127.0.0.1:{control_port} and :{report_port}"))?;
    for f in faults {
        arm.inject(f);
    }
    println!(
        "simulated xArm 6 on 127.0.0.1:{} (reports on {}); a cube is always under the cup",
        arm.control_port, arm.report_port
    );
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}

fn run_arm_check(host: &str, control_port: u16, report_port: u16) -> anyhow::Result<ExitCode> {
    use crate::hardware::xarm::XArm;
    let mut arm = match XArm::connect(host, control_port, Some(report_port), std::time::Duration::from_secs(2)) {
        Ok(a) => a,
        Err(e) => {
            println!("FAIL  connect {host}:{control_port}: {e}");
            return Ok(ExitCode::from(1));
        }
    };
    println!("ok    connect: {host}:{control_port}, version {}", arm.version);
    let mut ok = true;
    for (step, r) in crate::station::robot::check(&mut arm) {
        match r {
            Ok(s) => println!("ok    {step}: {s}"),
            Err(e) => {
                ok = false;
                println!("FAIL  {step}: {e}");
            }
        }
    }
    Ok(ExitCode::from(if ok { 0 } else { 1 }))
}

fn station_config(path: &std::path::Path) -> anyhow::Result<crate::station::StationConfig> {
    const DEFAULT: &str = "config/station.toml";
    let explicit = (path != std::path::Path::new(DEFAULT)).then_some(path);
    load_or_default(explicit, DEFAULT, crate::station::StationConfig::load)
}

fn run_station(a: RunArgs) -> anyhow::Result<ExitCode> {
    use crate::sim::runner;
    let mut cfg = station_config(&a.config)?;
    if a.sim {
        cfg.simulate = true;
    }
    if !cfg.simulate {
        anyhow::bail!("headless runs drive the simulated station (--sim); hardware runs are operated from the window");
    }
    if let Some(s) = a.speed {
        anyhow::ensure!(s > 0.0 && s.is_finite(), "--speed must be a positive factor, not {s}");
        cfg.sim.speed = s;
    }
    if let Some(s) = a.seed {
        cfg.sim.seed = s;
    }
    if let Some(f) = a.no_roll {
        anyhow::ensure!((0.0..=1.0).contains(&f), "--no-roll is a fraction 0..1, not {f}");
        cfg.sim.no_roll_fraction = f;
    }
    if let Some(i) = a.images {
        cfg.storage.images = i;
    }
    if a.robot {
        cfg.robot.enabled = true;
    }
    let inject = a
        .inject
        .iter()
        .map(|s| runner::parse_run_injection(s))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("--inject {e}"))?;
    if let Some(s) = a.station {
        cfg.station.name = s;
    }
    crate::fleet::check_station_name(&cfg.station.name)?;
    if let Some(u) = a.central {
        cfg.central.url = u;
    }
    let central = if cfg.central.url.is_empty() {
        None
    } else {
        let passfile = (!cfg.central.passfile.as_os_str().is_empty()).then_some(cfg.central.passfile.as_path());
        Some(crate::fleet::Central::parse(&cfg.central.url, passfile)?)
    };
    let db = a.db.unwrap_or_else(|| cfg.storage.database.clone());
    let opts = runner::RunOptions { cubes: a.cubes, db, inject, verbose: !a.quiet, central };
    let report = runner::run(&cfg, &opts)?;
    for m in &report.misplaced {
        eprintln!("misplaced: {m}");
    }
    if report.truth_total > 0 {
        eprintln!(
            "verdicts agree with the simulated truth for {}/{} cubes; {} did not roll (station found {}: {})",
            report.truth_agree,
            report.truth_total,
            report.no_roll_truth.len(),
            report.no_roll_flagged,
            report.no_roll_detected.join(" ")
        );
    }
    if !report.timings.is_empty() {
        let mean = |f: fn(&crate::station::CycleTiming) -> f64| {
            report.timings.iter().map(f).sum::<f64>() / report.timings.len() as f64
        };
        eprintln!(
            "{} cycles in {:.1} s wall at ×{} speed: mean cycle {:.0} ms, trigger to motion {:.0} ms, capture {:.0} ms, capture to verdict {:.0} ms, move {:.0} ms",
            report.timings.len(),
            report.wall_s,
            cfg.sim.speed,
            mean(|t| t.cycle_ms),
            mean(|t| t.trigger_to_motion_ms),
            mean(|t| t.capture_ms),
            mean(|t| t.capture_to_verdict_ms),
            mean(|t| t.move_ms)
        );
    }
    if cfg.robot.enabled {
        let picked: usize = report.slots.iter().sum();
        let used = report.slots.iter().filter(|n| **n > 0).count();
        eprintln!(
            "robot: {picked} cubes placed into {used} of 48 slots; {} rejected into the defective box ({:.1} %)",
            report.counts.in_box[2],
            100.0 * report.counts.in_box[2] as f64 / report.counts.cubes.max(1) as f64
        );
    }
    if let Some(c) = &report.central {
        let why = c.last_error.as_deref().map(|e| format!(" (last error: {e})")).unwrap_or_default();
        println!(
            "central: {} rows sent, {} pending (at most {} during the run){why}",
            c.rows_sent, c.pending, c.max_pending
        );
    }
    println!("{}", report.line());
    Ok(ExitCode::from(if report.unaccounted() == 0 { 0 } else { 1 }))
}

fn run_gui(config: &std::path::Path, db: Option<PathBuf>, auto_trigger: bool) -> anyhow::Result<ExitCode> {
    let mut opts = crate::gui::AppOptions::from_config_file(config)?;
    if let Some(db) = db {
        opts.db = db;
    }
    if opts.config.simulate {
        eprintln!("cubeqc {}: no hardware configured, running the simulated station.", crate::VERSION);
    }
    crate::gui::run_native_with(opts, None, auto_trigger)?;
    Ok(ExitCode::SUCCESS)
}

fn run_screenshots(out: PathBuf, config: &std::path::Path) -> anyhow::Result<ExitCode> {
    if std::env::var_os("DISPLAY").is_none() {
        // No display: run again inside a virtual one.
        let exe = std::env::current_exe()?;
        let status = std::process::Command::new("xvfb-run")
            .args(["-a", "-s", "-screen 0 1600x1000x24"])
            .arg(exe)
            .arg("screenshots")
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(config)
            .status()
            .context("xvfb-run (package xvfb, installed by setup.sh)")?;
        return Ok(ExitCode::from(status.code().unwrap_or(2).clamp(0, 255) as u8));
    }
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut opts = crate::gui::AppOptions::from_config_file(config)?;
    anyhow::ensure!(opts.config.simulate, "screenshots are taken on the simulated station");
    let db = std::env::temp_dir().join(format!("cubeqc-screenshots-{}.sqlite", std::process::id()));
    opts.db = db.clone();
    opts.config.sim.speed = opts.config.sim.speed.max(4.0);
    opts.config.storage.images = std::env::temp_dir().join(format!("cubeqc-screenshots-{}", std::process::id()));
    opts.config.storage.save_all_images = true;
    crate::gui::run_native(opts, Some(out.clone()))?;
    for ext in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{ext}", db.display()));
    }
    let shots = ["live", "reinspection", "history", "calibration", "settings", "audit"];
    let missing: Vec<&str> = shots.iter().copied().filter(|s| !out.join(format!("{s}.png")).is_file()).collect();
    anyhow::ensure!(missing.is_empty(), "screenshots not written: {}", missing.join(", "));
    Ok(ExitCode::SUCCESS)
}

impl BatchFlags {
    fn is_set(&self) -> bool {
        self.out.is_some()
            || self.um_per_px.is_some()
            || self.criteria.is_some()
            || self.analysis_config.is_some()
            || self.method.is_some()
            || self.reinspection_pass
            || self.jobs.is_some()
            || self.calibration.is_some()
    }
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

fn analysis_config(flags: &BatchFlags) -> anyhow::Result<AnalysisConfig> {
    let mut cfg = load_or_default(flags.analysis_config.as_deref(), "config/analysis.toml", AnalysisConfig::load)?;
    if let Some(s) = flags.um_per_px {
        anyhow::ensure!((0.5..=100.0).contains(&s), "--um-per-px {s}: must lie in 0.5–100");
        cfg.um_per_px = s;
    }
    if let Some(m) = flags.method {
        cfg.method = m;
    }
    Ok(cfg)
}

fn run_batch(dir: PathBuf, flags: BatchFlags) -> anyhow::Result<ExitCode> {
    let analysis = analysis_config(&flags)?;
    let criteria = load_or_default(flags.criteria.as_deref(), "config/criteria.toml", Criteria::load)?;
    let jobs = flags.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    anyhow::ensure!(jobs >= 1, "--jobs must be at least 1");
    anyhow::ensure!(dir.is_dir(), "{}: not a folder", dir.display());
    let out = flags.out.clone().unwrap_or_else(|| dir.join("results"));
    let calibration = match &flags.calibration {
        Some(p) => Some(crate::calibration::Calibration::load(p, None)?),
        None => None,
    };
    let opts = BatchOptions {
        dir: dir.clone(),
        out,
        analysis,
        criteria,
        reinspection_pass: flags.reinspection_pass,
        jobs,
        calibration,
    };
    let bar = progress_bar(0, "analysing");
    let summary = crate::batch::run(&opts, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })
    .with_context(|| format!("batch {}", dir.display()))?;
    bar.finish_and_clear();
    eprintln!("{}", summary.paragraph());
    Ok(ExitCode::from(summary.exit_code()))
}

fn run_analyze(
    file: PathBuf,
    um_per_px: Option<f64>,
    method: Option<Method>,
    overlay: bool,
) -> anyhow::Result<ExitCode> {
    let cfg = analysis_config(&BatchFlags { um_per_px, method, ..Default::default() })?;
    let frame = match crate::codec::read_gray(&file) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("cubeqc: {}: {e}", file.display());
            return Ok(ExitCode::from(1));
        }
    };
    match crate::analysis::analyze_face(&frame, &cfg) {
        Ok(mut m) => {
            if !overlay {
                m.overlay = Default::default();
            }
            println!("{}", serde_json::to_string_pretty(&m)?);
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("cubeqc: {}: {e}", file.display());
            Ok(ExitCode::from(1))
        }
    }
}

fn run_compare(reference: PathBuf, faces: PathBuf, plot: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    let stats = crate::compare::compare(&reference, &faces)?;
    print!("{}", crate::compare::table(&stats));
    let plot = plot.unwrap_or_else(|| faces.with_file_name("compare.png"));
    crate::compare::plot(&stats, &plot)?;
    eprintln!("plot: {}", plot.display());
    Ok(ExitCode::SUCCESS)
}

fn run_remeasure(config: &std::path::Path, db: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    use crate::station::StationConfig;
    let cfg = crate::config::load_or_default(config, StationConfig::load)?;
    let analysis = crate::config::load_or_default(&cfg.analysis.analysis, AnalysisConfig::load)?;
    let criteria = crate::config::load_or_default(&cfg.analysis.criteria, Criteria::load)?;
    let calibration = if cfg.analysis.calibration.as_os_str().is_empty() {
        None
    } else {
        Some(crate::calibration::Calibration::load(&cfg.analysis.calibration, Some((6, cfg.platforms)))?)
    };
    let db = crate::station::db::Database::open(&db.unwrap_or(cfg.storage.database.clone()))?;
    let report = crate::station::second_pass::measure_queue(&db, &analysis, &criteria, calibration.as_ref())?;
    for (label, verdict) in &report.measured {
        println!("{label}: {verdict}");
    }
    for (label, why) in &report.left {
        println!("{label}: left in the queue: {why}");
    }
    println!("{}", report.line());
    Ok(ExitCode::from(u8::from(!report.left.is_empty())))
}

fn run_user(cmd: UserCommand) -> anyhow::Result<ExitCode> {
    use crate::station::access::{self, Actor};
    use crate::station::db::Database;
    let by = Actor::command_line();
    match cmd {
        UserCommand::Add { name, role, password_stdin, db } => {
            if !password_stdin {
                anyhow::bail!("give the password on standard input with --password-stdin (never on the command line)");
            }
            if name.is_empty() || name.len() > 64 || !name.chars().all(|c| c.is_alphanumeric() || "._-".contains(c)) {
                anyhow::bail!("user name {name:?}: use letters, digits, '.', '_' and '-' (at most 64)");
            }
            let mut line = String::new();
            std::io::stdin().read_line(&mut line).context("reading the password from standard input")?;
            let password = line.trim_end_matches(['\r', '\n']);
            let phc = access::hash_password(password)?;
            let mut d = Database::open(&db)?;
            d.add_user(&by, &name, role, &phc)?;
            println!("user {name} added as {role}");
        }
        UserCommand::List { db } => {
            for (name, role, disabled, created) in Database::open_read_only(&db)?.users()? {
                println!("{name}  {role}  {}  created {created}", if disabled { "disabled" } else { "enabled" });
            }
        }
        UserCommand::Disable { name, db } => {
            Database::open(&db)?.set_user_disabled(&by, &name, true)?;
            println!("user {name} disabled");
        }
        UserCommand::Enable { name, db } => {
            Database::open(&db)?.set_user_disabled(&by, &name, false)?;
            println!("user {name} enabled");
        }
        UserCommand::Role { name, role, db } => {
            Database::open(&db)?.set_user_role(&by, &name, role)?;
            println!("user {name} is now {role}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn run_audit(cmd: AuditCommand) -> anyhow::Result<ExitCode> {
    use crate::station::access;
    use crate::station::db::Database;
    match cmd {
        AuditCommand::Verify { db } => {
            let rows = Database::open_read_only(&db)?.audit_rows()?;
            match access::verify_chain(&rows) {
                Ok((n, head)) => {
                    println!("audit trail intact: {n} rows, head {head}");
                    Ok(ExitCode::SUCCESS)
                }
                Err(b) => {
                    println!("{b}");
                    Ok(ExitCode::from(1))
                }
            }
        }
        AuditCommand::Export { db, out } => {
            let rows = Database::open_read_only(&db)?.audit_rows()?;
            let mut w = csv::Writer::from_writer(Vec::new());
            for r in &rows {
                w.serialize(r)?;
            }
            let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?;
            match out {
                Some(path) => {
                    crate::config::write_atomic(&path, &bytes)
                        .with_context(|| format!("writing {}", path.display()))?;
                    println!("{} audit rows written to {}", rows.len(), path.display());
                }
                None => {
                    use std::io::Write;
                    std::io::stdout().write_all(&bytes)?;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn run_assembly(cmd: AssemblyCommand) -> anyhow::Result<ExitCode> {
    use crate::assembly::{inventory, mc, output, plan, FibreModel};
    let model = FibreModel::default();
    match cmd {
        AssemblyCommand::Mc { strategy, fibre_cubes, lines, seed, plot, lengths, without } => {
            let criteria = Criteria::default();
            let pop = crate::sim::config::PopulationConfig::paper_with_tails();
            if lines == 0 || fibre_cubes < 2 {
                anyhow::bail!("--lines must be at least 1 and --fibre-cubes at least 2");
            }
            if let Some(path) = plot {
                if lengths.iter().any(|&l| l < 2) {
                    anyhow::bail!("--lengths: every line needs at least 2 cubes");
                }
                let rows = mc::sweep(&lengths, lines, seed, &model, &criteria, &pop);
                println!("cubes  {}", mc::Strategy::ALL.map(|s| format!("{s:>12}")).join(""));
                for (len, reps) in &rows {
                    let cells: Vec<String> = reps.iter().map(|r| format!("{:>10.1} %", r.pass_percent())).collect();
                    println!("{len:>5}  {}", cells.join(" "));
                }
                if let Some((_, reps)) = rows.last() {
                    for r in reps {
                        println!("{}", r.line());
                    }
                }
                mc::sweep_chart(&rows, &path)?;
                println!("chart: {}", path.display());
                return Ok(ExitCode::SUCCESS);
            }
            let report =
                mc::run(&mc::McOptions { strategy, fibre_cubes, lines, seed, without }, &model, &criteria, &pop);
            println!("{}", report.line());
            Ok(ExitCode::SUCCESS)
        }
        AssemblyCommand::Plan { inventory: source, plane, planes, out, passfile, criteria, seed } => {
            let criteria = load_or_default(criteria.as_deref(), "config/criteria.toml", Criteria::load)?;
            let src = inventory::Source::parse(&source)?;
            let inv = inventory::load(&src, passfile.as_deref(), &criteria)?;
            let k = plan::planes_for(inv.cubes.len(), plane, planes)?;
            let p = plan::plan(&inv.cubes, plane, k, model.cube_nominal_mm)?;
            let lines = plan::check(&p, &inv.cubes, &model);
            let random = plan::random_fill(&p, seed);
            let random_lines = plan::check(&random, &inv.cubes, &model);
            output::write_plan(&out, &p, &inv.cubes, &lines, &inv.unplaced)?;
            print!("{}", output::summary(&p, &lines, &random_lines));
            let refused = inv.unplaced.len();
            if refused + p.left_out.len() > 0 {
                println!(
                    "not placed: {refused} cubes the planner cannot use, {} not needed (reasons in {})",
                    p.left_out.len(),
                    out.join("unplaced.csv").display()
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn run_cuts(from: PathBuf, criteria: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    let criteria = load_or_default(criteria.as_deref(), "config/criteria.toml", Criteria::load)?;
    let rows: Vec<FaceRow> = csv::Reader::from_path(&from)
        .with_context(|| format!("reading {}", from.display()))?
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("reading {}", from.display()))?;
    let cubes = crate::batch::records_by_cube(&rows);
    let report = crate::classify::derive_cuts(&cubes, &criteria);
    print!("{}", report.text());
    Ok(ExitCode::SUCCESS)
}

/// The simulated station of a campaign (systematics always on) and the analysis at its pixel scale.
fn campaign_config(path: &std::path::Path) -> anyhow::Result<(SimConfig, AnalysisConfig)> {
    let mut sim = load_sim_config(path)?;
    sim.systematics.enabled = true;
    let analysis = analysis_config(&BatchFlags { um_per_px: Some(sim.camera.um_per_px), ..Default::default() })?;
    Ok((sim, analysis))
}

fn run_calibrate(cmd: CalibrateCommand) -> anyhow::Result<ExitCode> {
    use crate::calibration::{self as cal, campaign};
    match cmd {
        CalibrateCommand::Acquire(a) => {
            let (sim, analysis) = campaign_config(&a.config)?;
            let opts = campaign::AcquireOptions {
                cubes: a.cubes,
                seed: a.seed,
                station_seed: a.station_seed,
                cameras: a.cameras.unwrap_or_else(|| (1..=crate::sim::CAMERAS).collect()),
                platforms: a.platforms.unwrap_or_else(|| (1..=crate::sim::PLATFORMS).collect()),
                configs_per_face: a.configs_per_face,
                images_dir: a.images.then(|| a.out.clone()),
            };
            std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
            let per_face = opts.configs_per_face.unwrap_or(opts.cameras.len() * opts.platforms.len() * 4);
            let bar = progress_bar((a.cubes * 6 * per_face) as u64, "acquiring");
            let rows = campaign::acquire(&opts, &sim, &analysis, &|| bar.inc(1))?;
            bar.finish_and_clear();
            campaign::write_rows(&a.out.join("campaign.csv"), &rows)?;
            if a.images {
                let manifest: Vec<crate::sim::dataset::ManifestRow> = rows
                    .iter()
                    .map(|r| crate::sim::dataset::ManifestRow {
                        cube_id: r.cube_id.clone(),
                        face: r.face,
                        file: r.file.clone(),
                        camera: r.camera,
                        platform: r.platform,
                        orientation: r.placed_orientation.unwrap_or(0),
                    })
                    .collect();
                crate::sim::dataset::write_csv(&a.out.join("manifest.csv"), &manifest)?;
            }
            let failed = rows.iter().filter(|r| r.status != "ok").count();
            eprintln!(
                "campaign of {} images ({} cubes × 6 faces × {} configurations) on {}: {} measured, {} failed; {}",
                rows.len(),
                a.cubes,
                per_face,
                campaign::station_name(a.station_seed),
                rows.len() - failed,
                failed,
                a.out.join("campaign.csv").display()
            );
            Ok(ExitCode::from(u8::from(failed > 0)))
        }
        CalibrateCommand::Measure { dir, um_per_px } => {
            let analysis = analysis_config(&BatchFlags { um_per_px, ..Default::default() })?;
            let rows = campaign::measure_images(&dir, &analysis, &|| {})?;
            campaign::write_rows(&dir.join("campaign.csv"), &rows)?;
            let failed = rows.iter().filter(|r| r.status != "ok").count();
            eprintln!(
                "{} images measured, {} failed: {}",
                rows.len() - failed,
                failed,
                dir.join("campaign.csv").display()
            );
            Ok(ExitCode::from(u8::from(failed > 0)))
        }
        CalibrateCommand::Fit {
            dir,
            reference,
            out,
            reference_cube,
            reference_values,
            station,
            cameras,
            platforms,
            min_points,
            max_residual_um,
        } => {
            let path = if dir.is_dir() { dir.join("campaign.csv") } else { dir.clone() };
            let rows = campaign::read_rows(&path)?;
            let reference_values = reference_values.as_deref().map(cal::load_reference_values).transpose()?;
            let reference_cube = reference_cube
                .or_else(|| reference_values.as_ref().map(|v| v.cube_id.clone()))
                .or_else(|| rows.iter().find(|r| r.cube_id.starts_with("ref")).map(|r| r.cube_id.clone()));
            let opts = cal::FitOptions {
                reference,
                station: station.unwrap_or_else(|| "station".into()),
                cameras,
                platforms,
                min_points,
                max_residual_um,
                max_slope_dev: 0.05,
                reference_cube,
                reference_values,
            };
            let c = cal::fit(&rows, &opts)?;
            c.save(&out)?;
            for p in &c.problems {
                eprintln!(
                    "not kept: camera {}, platform {}, orientation {}: {}",
                    p.camera, p.platform, p.orientation, p.reason
                );
            }
            let residuals: Vec<f64> = c.configs.iter().flat_map(|k| k.fits().map(|f| f.residual_um)).collect();
            let worst = residuals.iter().copied().fold(0.0, f64::max);
            eprintln!(
                "{} of {} configurations calibrated ({} not kept), worst fit residual {:.2} µm; on the campaign: hole-position sd {:.1} µm before, {:.1} µm after; {}",
                c.configs.len(),
                cameras * platforms * 4,
                c.problems.len(),
                worst,
                c.calibration.spread_before_um,
                c.calibration.spread_after_um,
                out.display()
            );
            Ok(ExitCode::from(u8::from(!c.problems.is_empty())))
        }
        CalibrateCommand::Check { calibration, campaign: path, tolerance_um, log, reference_values } => {
            let c = cal::Calibration::load(&calibration, None)?;
            if let Some(f) = reference_values {
                let v = cal::load_reference_values(&f)?;
                let recorded = c.reference_cube.as_ref().and_then(|r| r.values_sha256.clone());
                anyhow::ensure!(
                    recorded.as_deref() == Some(v.sha256.as_str()),
                    "{}: these reference values are not the ones {} was fitted with (SHA-256 {} vs {})",
                    f.display(),
                    calibration.display(),
                    v.sha256,
                    recorded.unwrap_or_else(|| "none recorded".into())
                );
            }
            let rows = campaign::read_rows(&path)?;
            let report = cal::drift_check(&c, &rows, tolerance_um)?;
            println!("{}", report.text());
            if let Some(log) = log {
                cal::append_drift_log(&log, &calibration, &report)?;
            }
            Ok(ExitCode::from(u8::from(report.recalibrate)))
        }
    }
}

fn run_reproducibility(a: ReproArgs) -> anyhow::Result<ExitCode> {
    use crate::calibration::{self as cal, campaign};
    let c = cal::Calibration::load(&a.calibration, None)?;
    let rows = match &a.campaign {
        Some(p) => campaign::read_rows(p)?,
        None => {
            let (sim, analysis) = campaign_config(&a.config)?;
            let opts = campaign::AcquireOptions {
                cubes: a.cubes,
                seed: a.seed,
                station_seed: a.station_seed,
                cameras: (1..=c.calibration.cameras).collect(),
                platforms: (1..=c.calibration.platforms).collect(),
                configs_per_face: Some(a.configs),
                images_dir: None,
            };
            let bar = progress_bar((a.cubes * 6 * a.configs) as u64, "measuring");
            let rows = campaign::acquire(&opts, &sim, &analysis, &|| bar.inc(1))?;
            bar.finish_and_clear();
            rows
        }
    };
    let r = cal::reproducibility(&rows, &c);
    std::fs::create_dir_all(&a.out)?;
    let table = a.out.join("reproducibility.csv");
    let mut w = csv::Writer::from_path(&table)?;
    w.write_record(["cube_id", "face", "sd_before_um", "sd_after_um"])?;
    for (cube, face, b, af) in &r.per_face {
        w.write_record([cube.clone(), face.to_string(), format!("{b:.2}"), format!("{af:.2}")])?;
    }
    w.flush()?;
    let png = a.out.join("reproducibility.png");
    let before: Vec<f64> = r.per_face.iter().map(|p| p.2).collect();
    let after: Vec<f64> = r.per_face.iter().map(|p| p.3).collect();
    crate::plot::histograms(
        &format!("hole-position sd per face over configurations ({} faces)", r.per_face.len()),
        "sd [µm]",
        &[("before correction", &before), ("after correction", &after)],
        png.as_path(),
    )?;
    if let (Some(raw), Some(corr)) = (r.raw_rms_um, r.corrected_rms_um) {
        println!("against truth: hole positions {:.1} µm RMS raw, {:.2} µm corrected; sizes {:.1} µm raw, {:.2} µm corrected", raw[0], corr[0], raw[1], corr[1]);
    }
    println!("table: {}, histogram: {}", table.display(), png.display());
    println!(
        "hole-position sd: before {:.1} um, after {:.1} um ({} cubes, {} configurations)",
        r.mean_before_um, r.mean_after_um, r.cubes, r.configurations
    );
    Ok(ExitCode::SUCCESS)
}

fn run_fleet(f: FleetCommand) -> anyhow::Result<ExitCode> {
    use crate::fleet::{Central, Forwarder};
    match f {
        FleetCommand::Init { central, station, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let grants = crate::fleet::init(&c, &station, passfile.as_deref())?;
            println!("central database {} ready: schema, roles cubeqc_station and cubeqc_reader", c.shown);
            for g in grants {
                println!("{};", g.split_whitespace().collect::<Vec<_>>().join(" "));
            }
            Ok(ExitCode::SUCCESS)
        }
        FleetCommand::Sync { db, central, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let local = crate::station::db::Database::open_read_only(&db)?;
            let station = local.station_name()?.ok_or_else(|| {
                anyhow::anyhow!("{}: no station has run on this database yet: nothing to push", db.display())
            })?;
            drop(local);
            let mut fw = Forwarder::new(&station, &db, c)?;
            match fw.sync(None) {
                Ok(rows) => {
                    println!("station {station}: {rows} rows pushed, 0 pending");
                    Ok(ExitCode::SUCCESS)
                }
                Err(e @ (crate::fleet::FleetError::Server { .. } | crate::fleet::FleetError::WrongRole { .. })) => {
                    let pending = fw.pending().unwrap_or(0);
                    eprintln!("cubeqc: {e}");
                    println!("station {station}: {pending} rows pending");
                    Ok(ExitCode::from(1))
                }
                Err(e) => Err(e.into()),
            }
        }
        FleetCommand::Status { central, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let rows = crate::fleet::fleet_status(&c)?;
            for s in &rows {
                println!(
                    "station {}: {} cubes, {} acceptable, {} reinspect, {} defective, last seen {}, pending {}",
                    s.name, s.cubes, s.acceptable, s.reinspect, s.defective, s.last_seen, s.pending
                );
            }
            println!("fleet: {} stations, {} cubes", rows.len(), rows.iter().map(|s| s.cubes).sum::<i64>());
            Ok(ExitCode::SUCCESS)
        }
        FleetCommand::Inventory { central, passfile, out } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let inv = crate::fleet::fleet_inventory(&c)?;
            let mut csv = String::from("category,cubes\n");
            for (i, n) in inv.iter().enumerate() {
                println!("category {:2}: {n}", i + 1);
                csv.push_str(&format!("{},{n}\n", i + 1));
            }
            println!("inventory: {} cubes in 48 categories", inv.iter().sum::<i64>());
            if let Some(p) = out {
                crate::config::write_atomic(&p, csv.as_bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
