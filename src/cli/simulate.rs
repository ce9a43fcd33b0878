//! `simulate`: a rendered data set with known truth.

use super::*;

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

pub(super) fn run_simulate(args: SimulateArgs) -> anyhow::Result<ExitCode> {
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
