//! `batch` (and `--batch`), `analyze`, `compare` and `cuts`: image files in, measurements out.

use super::*;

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
    /// Lens file (`cubeqc lens fit`) to measure through, for every camera (`--lens FILE`) or one
    /// (`--lens 3=FILE`, by the manifest's camera); its scale replaces --um-per-px.
    #[arg(long, value_name = "[CAMERA=]FILE")]
    pub lens: Vec<String>,
}

impl BatchFlags {
    pub(super) fn is_set(&self) -> bool {
        self.out.is_some()
            || self.um_per_px.is_some()
            || self.criteria.is_some()
            || self.analysis_config.is_some()
            || self.method.is_some()
            || self.reinspection_pass
            || self.jobs.is_some()
            || self.calibration.is_some()
            || !self.lens.is_empty()
    }
}

pub(super) fn analysis_config(flags: &BatchFlags) -> anyhow::Result<AnalysisConfig> {
    let mut cfg = load_or_default(flags.analysis_config.as_deref(), "config/analysis.toml", AnalysisConfig::load)?;
    if let Some(s) = flags.um_per_px {
        anyhow::ensure!(
            flags.lens.is_empty(),
            "--um-per-px {s} and --lens: the lens file gives the scale, give one of them"
        );
        anyhow::ensure!((0.5..=100.0).contains(&s), "--um-per-px {s}: must lie in 0.5–100");
        cfg.um_per_px = s;
    }
    if let Some(m) = flags.method {
        cfg.method = m;
    }
    Ok(cfg)
}

pub(super) fn run_batch(dir: PathBuf, flags: BatchFlags) -> anyhow::Result<ExitCode> {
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
        lenses: crate::lens::Lenses::from_args(&flags.lens)?,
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

/// Options of `cubeqc analyze`.
#[derive(Debug, Clone, clap::Args)]
pub struct AnalyzeArgs {
    /// The image file.
    pub file: PathBuf,
    #[arg(long)]
    pub um_per_px: Option<f64>,
    #[arg(long)]
    pub method: Option<Method>,
    /// Include the overlay geometry.
    #[arg(long)]
    pub overlay: bool,
    /// Lens file (`cubeqc lens fit`) to measure through; its scale replaces --um-per-px.
    #[arg(long, value_name = "FILE")]
    pub lens: Option<PathBuf>,
}

pub(super) fn run_analyze(a: AnalyzeArgs) -> anyhow::Result<ExitCode> {
    let AnalyzeArgs { file, um_per_px, method, overlay, lens } = a;
    let lens: Vec<String> = lens.iter().map(|p| p.display().to_string()).collect();
    let cfg = analysis_config(&BatchFlags { um_per_px, method, lens: lens.clone(), ..Default::default() })?
        .with_lens(crate::lens::Lenses::from_args(&lens)?.all);
    let frame = match crate::codec::read_gray(&file, &cfg.limits) {
        Ok(f) => f,
        Err(e) => {
            // The message names the file.
            eprintln!("cubeqc: {e}");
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

/// Options of `cubeqc compare`.
#[derive(Debug, Clone, clap::Args)]
pub struct CompareArgs {
    /// Reference table with cube_id, face and quantity columns (x_hole_mm, size_x_mm, …).
    #[arg(long)]
    pub reference: PathBuf,
    /// faces.csv of a batch run.
    #[arg(long)]
    pub faces: PathBuf,
    /// Plot of difference against value (default: next to faces.csv, compare.png).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

pub(super) fn run_compare(a: CompareArgs) -> anyhow::Result<ExitCode> {
    let CompareArgs { reference, faces, plot } = a;
    let stats = crate::compare::compare(&reference, &faces)?;
    print!("{}", crate::compare::table(&stats));
    let plot = plot.unwrap_or_else(|| faces.with_file_name("compare.png"));
    crate::compare::plot(&stats, &plot)?;
    eprintln!("plot: {}", plot.display());
    Ok(ExitCode::SUCCESS)
}

/// Options of `cubeqc cuts`.
#[derive(Debug, Clone, clap::Args)]
pub struct CutsArgs {
    /// faces.csv of a batch run.
    #[arg(long = "from")]
    pub from: PathBuf,
    /// Criteria the other limits are taken from.
    #[arg(long)]
    pub criteria: Option<PathBuf>,
    /// Groups per face axis (u and v of the X and Y faces): 2 gives the paper's quadrants and 48
    /// categories, 3 gives 9 groups per face and 243 categories (a station's most, 255, refuses 4).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=16))]
    pub groups: u8,
}

pub(super) fn run_cuts(a: CutsArgs) -> anyhow::Result<ExitCode> {
    let CutsArgs { from, criteria, groups } = a;
    let criteria = load_or_default(criteria.as_deref(), "config/criteria.toml", Criteria::load)?;
    let rows: Vec<FaceRow> = csv::Reader::from_path(&from)
        .with_context(|| format!("reading {}", from.display()))?
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("reading {}", from.display()))?;
    let cubes = crate::batch::records_by_cube(&rows);
    let report = crate::classify::derive_cuts(&cubes, &criteria, groups as usize)?;
    print!("{}", report.text());
    Ok(ExitCode::SUCCESS)
}
