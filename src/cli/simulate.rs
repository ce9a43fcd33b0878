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
    /// Distorting lenses on the cameras (`[lens]` of the configuration), drawn from the station seed.
    #[arg(long)]
    pub lenses: bool,
    /// The station whose lenses and systematics these are (default: --seed), so that plate images
    /// and faces of one station share its lenses.
    #[arg(long)]
    pub station_seed: Option<u64>,
    /// Where the face centre lies from the frame centre, mm (x right, y down): `--face-offset-mm 2,0`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub face_offset_mm: Option<Vec<f64>>,
    /// Render a chessboard calibration plate instead of cubes: `--count` images of camera
    /// `--camera`'s view, with `targets.csv` (the input of `cubeqc lens fit`).
    #[arg(long)]
    pub plate: bool,
    /// The camera (1‥6) of the plate images.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=6))]
    pub camera: u8,
    /// Number of plate images.
    #[arg(long, default_value_t = 12)]
    pub count: usize,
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
    if args.lenses {
        cfg.lens.enabled = true;
    }
    if let Some(s) = args.station_seed {
        cfg.lens.station_seed = Some(s);
    }
    if let Some(o) = &args.face_offset_mm {
        anyhow::ensure!(o.len() == 2, "--face-offset-mm takes X,Y in mm (e.g. 2,0), not {} values", o.len());
        cfg.camera.face_offset_mm = [o[0], o[1]];
    }
    cfg.validate("command line")?;
    if args.plate {
        let started = std::time::Instant::now();
        let set = crate::sim::plate::simulate_plates(&cfg, args.camera as usize, args.count, args.seed, &args.out)
            .with_context(|| format!("simulating plate images into {}", args.out.display()))?;
        eprintln!(
            "wrote {} plate images of camera {} ({} mm squares{}) and targets.csv to {} in {:.1} s",
            set.images,
            args.camera,
            set.square_mm,
            if cfg.lens.enabled {
                format!(
                    ", lens with {:.2} % at the corner",
                    set.lens.corner_distortion_pct(cfg.camera.width_px, cfg.camera.height_px)
                )
            } else {
                ", ideal lens".to_string()
            },
            args.out.display(),
            started.elapsed().as_secs_f64()
        );
        return Ok(ExitCode::SUCCESS);
    }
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
        match (cfg.systematics.enabled, cfg.lens.enabled) {
            (true, true) => ", with station systematics and lenses",
            (true, false) => ", with station systematics",
            (false, true) => ", with lenses",
            (false, false) => "",
        },
        args.jpeg.map(|q| format!(", JPEG quality {q}")).unwrap_or_default(),
    );
    Ok(ExitCode::SUCCESS)
}
