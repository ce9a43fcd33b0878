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
        (None, None) => run_default(),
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
    if !path.exists() && path == std::path::Path::new("config/sim.toml") {
        return Ok(SimConfig::default());
    }
    Ok(SimConfig::load(path)?)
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

fn run_default() -> anyhow::Result<ExitCode> {
    let out = PathBuf::from("out/demo");
    eprintln!("cubeqc {}: no hardware configured, simulated station.", crate::VERSION);
    eprintln!("Rendering one cycle of the simulated station (8 cubes, 48 faces) into {} …", out.display());
    run_simulate(SimulateArgs {
        cubes: 8,
        seed: 1,
        out,
        um_per_px: None,
        jpeg: None,
        systematics: true,
        config: PathBuf::from("config/sim.toml"),
    })
}

fn load_or_default<T: Default>(
    path: Option<&std::path::Path>,
    default_path: &str,
    load: impl Fn(&std::path::Path) -> Result<T, crate::config::ConfigError>,
) -> anyhow::Result<T> {
    match path {
        Some(p) => Ok(load(p)?),
        None if std::path::Path::new(default_path).is_file() => Ok(load(std::path::Path::new(default_path))?),
        None => Ok(T::default()),
    }
}

fn analysis_config(flags: &BatchFlags) -> anyhow::Result<AnalysisConfig> {
    let mut cfg = load_or_default(flags.analysis_config.as_deref(), "config/analysis.toml", AnalysisConfig::load)?;
    if let Some(s) = flags.um_per_px {
        anyhow::ensure!((0.5..=100.0).contains(&s), "--um-per-px {s}: must lie in 0.5‥100");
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
    let opts =
        BatchOptions { dir: dir.clone(), out, analysis, criteria, reinspection_pass: flags.reinspection_pass, jobs };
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
    let frame = crate::analysis::cv::imread(&file).with_context(|| format!("reading {}", file.display()))?;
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
