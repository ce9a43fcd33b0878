//! The command line: subcommands over the library. Exit codes follow ripgrep: 0 success, 1 some
//! inputs failed, 2 usage or configuration error.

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
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render a simulated data set with known truth in the batch input layout.
    Simulate(SimulateArgs),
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
    let result = match cli.command {
        Some(Command::Simulate(args)) => run_simulate(args),
        None => run_default(),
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
