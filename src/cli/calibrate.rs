//! `calibrate acquire|measure|fit|check` and `reproducibility`.

use super::*;

#[derive(Debug, Subcommand)]
pub enum CalibrateCommand {
    /// Render and measure a calibration campaign on the simulated station (campaign.csv in OUT).
    Acquire(AcquireArgs),
    /// The calibration campaign on the station: says which cube to load on which platform and how
    /// it is turned, moves the stage, captures both imaging points and writes the images and
    /// DIR/manifest.csv for `calibrate measure` (on the simulated station, the simulation loads).
    Capture(CaptureArgs),
    /// Measure a campaign from images listed in DIR/manifest.csv (cube_id,face,file,camera,platform).
    Measure {
        dir: PathBuf,
        #[arg(long)]
        um_per_px: Option<f64>,
        /// Lens file to measure through, for every camera (`--lens FILE`) or one (`--lens 3=FILE`).
        #[arg(long, value_name = "[CAMERA=]FILE")]
        lens: Vec<String>,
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
pub struct CaptureArgs {
    /// The folder to write (one folder per cube, manifest.csv).
    #[arg(long)]
    pub out: PathBuf,
    /// The calibration cubes' ids, the reference cube first (at least 3).
    #[arg(long, value_delimiter = ',', default_value = "ref1,cal02,cal03,cal04,cal05,cal06,cal07,cal08")]
    pub cubes: Vec<String>,
    /// Loads: 32 see every camera × platform × orientation once, 96 every face in each.
    #[arg(long, default_value_t = 96)]
    pub loads: usize,
    #[arg(long, default_value = "config/station.toml")]
    pub config: PathBuf,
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
    /// Distorting lenses on the simulated cameras (`[lens]` of the configuration).
    #[arg(long)]
    pub lenses: bool,
    /// Lens file to measure through, for every camera (`--lens FILE`) or one (`--lens 3=FILE`).
    #[arg(long, value_name = "[CAMERA=]FILE")]
    pub lens: Vec<String>,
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
    /// Distorting lenses on the simulated cameras (`[lens]` of the configuration).
    #[arg(long)]
    pub lenses: bool,
    /// Lens file to measure through, for every camera (`--lens FILE`) or one (`--lens 3=FILE`).
    #[arg(long, value_name = "[CAMERA=]FILE")]
    pub lens: Vec<String>,
    #[arg(long, default_value = "config/sim.toml")]
    pub config: PathBuf,
}

/// The simulated station of a campaign (systematics always on) and the analysis at its pixel scale.
pub(super) fn campaign_config(path: &std::path::Path, lenses: bool) -> anyhow::Result<(SimConfig, AnalysisConfig)> {
    let mut sim = load_sim_config(path)?;
    sim.systematics.enabled = true;
    sim.lens.enabled |= lenses;
    let analysis = analysis_config(&BatchFlags { um_per_px: Some(sim.camera.um_per_px), ..Default::default() })?;
    Ok((sim, analysis))
}

pub(super) fn run_calibrate(cmd: CalibrateCommand) -> anyhow::Result<ExitCode> {
    use crate::calibration::{self as cal, campaign};
    match cmd {
        CalibrateCommand::Acquire(a) => {
            let (sim, analysis) = campaign_config(&a.config, a.lenses)?;
            let opts = campaign::AcquireOptions {
                lenses: crate::lens::Lenses::from_args(&a.lens)?,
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
        CalibrateCommand::Capture(a) => capture(a),
        CalibrateCommand::Measure { dir, um_per_px, lens } => {
            let analysis = analysis_config(&BatchFlags { um_per_px, lens: lens.clone(), ..Default::default() })?;
            let lenses = crate::lens::Lenses::from_args(&lens)?;
            let rows = campaign::measure_images(&dir, &analysis, &lenses, &|| {})?;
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

pub(super) fn run_reproducibility(a: ReproArgs) -> anyhow::Result<ExitCode> {
    use crate::calibration::{self as cal, campaign};
    let c = cal::Calibration::load(&a.calibration, None)?;
    let rows = match &a.campaign {
        Some(p) => campaign::read_rows(p)?,
        None => {
            let (sim, analysis) = campaign_config(&a.config, a.lenses)?;
            let opts = campaign::AcquireOptions {
                lenses: crate::lens::Lenses::from_args(&a.lens)?,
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

/// `calibrate capture`: the campaign on the station's own board and cameras.
fn capture(a: CaptureArgs) -> anyhow::Result<ExitCode> {
    use crate::calibration::plan::{plan, Load};
    use crate::station::geometry::{CAMERAS, LOAD_POSITION, POINT1_POSITION, POINT2_POSITION};
    let cfg = crate::config::load_or_default(&a.config, crate::station::StationConfig::load)?;
    if a.cubes.len() < 3 || a.cubes.iter().any(|c| c.is_empty() || c.contains(['/', ',', '.'])) {
        anyhow::bail!("--cubes: at least 3 calibration cubes, by ids without '/', ',' or '.'");
    }
    if a.loads == 0 {
        anyhow::bail!("--loads 0: a campaign takes at least one load (32 see every configuration once)");
    }
    let plan = plan(&a.cubes, a.loads, crate::station::geometry::PLATFORMS);
    let sim = crate::sim::station::SimOptions { cubes: Some(0), db: None };
    // Hardware through the station's own opening; the simulated station also gives its world,
    // where the simulated person lays each cube.
    let (mut dev, world) = if cfg.simulate {
        crate::sim::station::open_devices(&cfg, &sim)?
    } else {
        (crate::station::devices::open(&cfg)?, None)
    };
    crate::station::devices::release_for_tool(&mut dev, &cfg.storage.database)?;
    let clock = dev.clock.clone();
    println!("calibration campaign: {} loads of {} cubes on the {} station", plan.len(), a.cubes.len(), dev.mode);
    // The stage from its index, the valve at its rest box (the cubes fall there after point 2).
    let inputs = dev.board.inputs()?;
    if !inputs.at_index {
        dev.board.home(cfg.board.home_timeout_ms)?;
    }
    dev.board.set_servo(cfg.rest_deg())?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut manifest = csv::Writer::from_writer(Vec::new());
    manifest.write_record(["cube_id", "face", "file", "camera", "platform", "orientation"])?;
    // What stands on each platform (index 0‥7): the load and its platform.
    let mut on: [Option<(Load, usize)>; 8] = Default::default();
    let mut carousel = crate::station::Carousel::default();
    let mut reference: Option<crate::sim::cube::CubeSpec> = None;
    let (mut images, mut next) = (0usize, 0usize);
    let stdin = std::io::stdin();
    loop {
        let at = |c: &crate::station::Carousel, position: usize| c.platform_at(position);
        // Load the next cube, when there is one.
        if let Some(load) = plan.get(next) {
            let platform = at(&carousel, LOAD_POSITION);
            let text = load.instruction(plan.len(), platform);
            match &world {
                Some(w) => {
                    let views = std::array::from_fn(|f| {
                        let face = f as u8 + 1;
                        let camera = (1..=CAMERAS).find(|&c| load.face_seen_by(c) == face).unwrap_or(1);
                        crate::sim::View { camera, platform, orientation: load.orientation }
                    });
                    let spec = w.lock().unwrap_or_else(|p| p.into_inner()).place_calibration_cube(
                        platform,
                        &load.cube_id,
                        views,
                    );
                    if load.cube_id == a.cubes[0] && reference.is_none() {
                        reference = Some(spec);
                    }
                    println!("{text}");
                }
                None => {
                    eprint!("{text}; then press Enter ");
                    let mut line = String::new();
                    if stdin.read_line(&mut line).map(|n| n == 0).unwrap_or(true) {
                        anyhow::bail!(
                            "the input ended at load {}: the campaign stops; the images so far are in {}",
                            next + 1,
                            a.out.display()
                        );
                    }
                }
            }
            on[platform - 1] = Some((load.clone(), platform));
            next += 1;
        }
        // Capture both imaging points (after the stage's last stop).
        let ready_at = clock.elapsed();
        for camera in 1..=CAMERAS {
            let position = if camera <= 3 { POINT1_POSITION } else { POINT2_POSITION };
            let platform = at(&carousel, position);
            let Some((load, _)) = &on[platform - 1] else { continue };
            let shot = dev.cameras[camera - 1].capture(ready_at)?;
            let face = load.face_seen_by(camera);
            let file = format!("{}/load{:03}-cam{camera}.png", load.cube_id, load.index + 1);
            let path = a.out.join(&file);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
            }
            crate::frame::write_image(&shot.frame, &path, None)
                .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", path.display()))?;
            manifest.write_record([
                load.cube_id.clone(),
                face.to_string(),
                file,
                camera.to_string(),
                platform.to_string(),
                load.orientation.to_string(),
            ])?;
            images += 1;
        }
        if next >= plan.len() && on.iter().all(Option::is_none) {
            break;
        }
        // One 45° turn: the cube at point 2 falls into the rest box.
        dev.board.move_op(cfg.board.step_op, cfg.board.move_timeout_ms)?;
        carousel.advance();
        let dropped = at(&carousel, crate::station::geometry::DROP_POSITION);
        on[dropped - 1] = None;
        if next >= plan.len() && on.iter().all(Option::is_none) {
            break;
        }
    }
    let bytes = manifest.into_inner().map_err(|e| anyhow::anyhow!("manifest.csv: {e}"))?;
    let path = a.out.join("manifest.csv");
    std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    if let Some(spec) = reference {
        // What a coordinate-measuring machine certifies of the simulated reference cube.
        let mut w = csv::Writer::from_writer(Vec::new());
        w.write_record(["cube_id", "face", "x_hole_mm", "y_hole_mm", "size_x_mm", "size_y_mm"])?;
        for face in 1..=6u8 {
            let l = spec.face_in_orientation(face, 0);
            let v = [l.x_hole_mm(), l.y_hole_mm(), l.size_x_mm, l.size_y_mm].map(|v| format!("{v:.6}"));
            w.write_record([
                spec.id.clone(),
                face.to_string(),
                v[0].clone(),
                v[1].clone(),
                v[2].clone(),
                v[3].clone(),
            ])?;
        }
        let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("reference-values.csv: {e}"))?;
        std::fs::write(a.out.join("reference-values.csv"), bytes)?;
    }
    println!("calibrate capture: {images} images of {} loads in {} (manifest.csv)", plan.len(), a.out.display());
    Ok(ExitCode::SUCCESS)
}
