//! `lens fit`: a lens calibration from chessboard plate images.

use super::*;

#[derive(Debug, Subcommand)]
pub enum LensCommand {
    /// Fit the lens model and the scale in the measurement plane to a folder of chessboard plate
    /// images and its targets.csv (file,cols,rows,square_mm); exit 1 when fewer than 3 are usable.
    Fit {
        /// The folder of plate images with targets.csv.
        dir: PathBuf,
        /// The lens file to write, e.g. calibration/lens-cam1.toml.
        #[arg(long)]
        out: PathBuf,
        /// Analysis parameters (their file limits apply to the images; `[lens]` its bounds).
        #[arg(long, default_value = "config/analysis.toml")]
        analysis: PathBuf,
        /// No lens file is written from a fit whose rms exceeds this (default: `[lens]
        /// max_rms_px`, 1.0 px).
        #[arg(long)]
        max_rms_px: Option<f64>,
    },
    /// Capture plate images from camera N of the station for `lens fit`: before each image move the
    /// plate to a new place and angle (the corners of the field too) and press Enter; each image's
    /// board is checked at once and an image that cannot serve is taken again. Writes
    /// plate-NN.png and targets.csv into DIR. With a `fake:` camera the simulation's hand moves
    /// the plate.
    Capture {
        /// The camera, 1‥6.
        #[arg(long)]
        camera: usize,
        /// Images to keep.
        #[arg(long, default_value_t = 12)]
        count: usize,
        /// The folder to write.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// The plate's squares across and down and their side (default: the plate `plate print`
        /// prints).
        #[arg(long)]
        cols: Option<usize>,
        #[arg(long)]
        rows: Option<usize>,
        #[arg(long)]
        square_mm: Option<f64>,
        /// Fake cameras only: the simulated hand puts the plate half out of the field at this
        /// placement (1 = the first), as a careless hand does.
        #[arg(long)]
        sim_miss: Option<usize>,
    },
}

pub(super) fn run_lens(c: LensCommand) -> anyhow::Result<ExitCode> {
    match c {
        LensCommand::Capture { camera, count, out, config, cols, rows, square_mm, sim_miss } => {
            capture(&config, camera, count, &out, [cols, rows], square_mm, sim_miss)
        }
        LensCommand::Fit { dir, out, analysis, max_rms_px } => {
            let cfg = load_or_default(
                (analysis != std::path::Path::new("config/analysis.toml")).then_some(analysis.as_path()),
                "config/analysis.toml",
                crate::analysis::AnalysisConfig::load,
            )?;
            let mut bounds = cfg.lens_fit.clone();
            if let Some(m) = max_rms_px {
                bounds.max_rms_px = m;
            }
            let file = match crate::lens::folder::fit_folder(&dir, &cfg.limits, &bounds, &crate::calibration::now_utc())
            {
                Ok(f) => f,
                Err(e @ crate::lens::folder::FolderError::TooFew { .. }) => {
                    eprintln!("cubeqc: {e}");
                    return Ok(ExitCode::from(1));
                }
                Err(e) => return Err(e.into()),
            };
            for r in &file.fit.refused {
                eprintln!("refused {}: {}", r.file, r.reason);
            }
            if file.fit.rms_px > bounds.max_rms_px {
                eprintln!(
                    "cubeqc: lens fit of {}: reprojection rms {:.2} px exceeds max_rms_px {:.2} px (worst corner {:.1} px in {}): no lens file written; lay the plate flat in the measurement plane and capture again",
                    dir.display(),
                    file.fit.rms_px,
                    bounds.max_rms_px,
                    file.fit.worst_px,
                    file.fit.worst_image
                );
                return Ok(ExitCode::from(1));
            }
            if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
            }
            std::fs::write(&out, file.to_toml()).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "lens: reprojection rms {:.3} px on {} images, scale {:.4} um/px, distortion at the corner {:.3} %",
                file.fit.rms_px,
                file.fit.images_used.len(),
                file.um_per_px,
                file.fit.corner_distortion_pct
            );
            let used = file.fit.images_used.len();
            let sector = file.fit.found_by_sector.len();
            println!(
                "boards: {} found by findChessboardCorners, {sector} only by findChessboardCornersSB, {} images refused",
                used - sector,
                file.fit.refused.len()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Who moves the plate between images.
enum Hand {
    /// The operator, asked on the terminal; None at the end of the input.
    Operator,
    /// The simulation's hand before a fake camera.
    Simulated { plate: Arc<crate::sim::plate::HeldPlate>, miss: Option<usize> },
}

impl Hand {
    /// Has the plate moved for placement `n` (1-based); false: the operator ended the input.
    fn place(&self, n: usize, kept: usize, count: usize) -> bool {
        match self {
            Hand::Operator => {
                eprint!("image {} of {count}: move the plate to a new place and angle, then press Enter ", kept + 1);
                let mut line = String::new();
                matches!(std::io::stdin().read_line(&mut line), Ok(n) if n > 0)
            }
            Hand::Simulated { plate, miss } => {
                plate.move_plate(*miss == Some(n));
                true
            }
        }
    }
}

use std::sync::Arc;

#[allow(clippy::too_many_arguments)]
fn capture(
    config: &std::path::Path,
    camera: usize,
    count: usize,
    out: &std::path::Path,
    size: [Option<usize>; 2],
    square_mm: Option<f64>,
    sim_miss: Option<usize>,
) -> anyhow::Result<ExitCode> {
    use crate::hardware::camera::SourceKind;
    use crate::hardware::clock::{Clock, SystemClock};
    let mut cfg = crate::config::load_or_default(config, crate::station::StationConfig::load)?;
    if !(1..=cfg.cameras.sources.len()).contains(&camera) {
        anyhow::bail!("--camera {camera}: the configuration has cameras 1‥{}", cfg.cameras.sources.len());
    }
    if !(3..=200).contains(&count) {
        anyhow::bail!("--count {count}: a lens fit takes 3 to 200 images (12 to 20 serve well)");
    }
    super::cameras::only_camera(&mut cfg, camera);
    let source = &cfg.cameras.sources[camera - 1];
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let world = crate::config::load_or_default(&cfg.sim.world, crate::sim::SimConfig::load)?;
    let (hand, plate) = match source.kind() {
        SourceKind::Sim => anyhow::bail!(
            "camera {camera}: source `sim` renders cubes, not a plate; name its device (or a fake: scenario) in [cameras]"
        ),
        SourceKind::Fake(_) => {
            let held = Arc::new(crate::sim::plate::HeldPlate::new(&world, camera, cfg.sim.station_seed, clock.clone()));
            let plate = held.plate();
            (Hand::Simulated { plate: held, miss: sim_miss }, plate)
        }
        _ => (Hand::Operator, crate::sim::plate::plate_for(&world.camera)),
    };
    let (cols, rows) = (size[0].unwrap_or(plate.0), size[1].unwrap_or(plate.1));
    let square_mm = square_mm.unwrap_or(plate.2);
    if cols < 4 || rows < 4 || !(square_mm.is_finite() && square_mm > 0.0) {
        anyhow::bail!(
            "a plate of {cols} × {rows} squares of {square_mm} mm: at least 4 × 4 squares of a positive size"
        );
    }
    let scene: Arc<dyn crate::sim::fake_camera::FakeScene> = match &hand {
        Hand::Simulated { plate, .. } => plate.clone(),
        Hand::Operator => Arc::new(crate::sim::station::still_scene(&cfg)?),
    };
    let fakes = crate::sim::fake_camera::FakeOpener::new(scene, clock.clone());
    let mut opened = crate::station::cameras::open_cameras(&cfg.cameras, clock.clone(), Some(&fakes));
    let o = opened.pop().ok_or_else(|| anyhow::anyhow!("camera {camera} was not opened"))?;
    let mut cam = o.result?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut targets = csv::Writer::from_writer(Vec::new());
    let (mut kept, mut tries) = (0usize, 0usize);
    println!("{}: a plate of {cols} × {rows} squares of {square_mm} mm", cam.describe());
    while kept < count && tries < 3 * count {
        tries += 1;
        if !hand.place(tries, kept, count) {
            break;
        }
        let shot = cam.capture(clock.elapsed())?;
        match crate::lens::folder::board_in(&shot.frame, cols - 1, rows - 1) {
            Ok((board, detector)) => {
                kept += 1;
                let file = format!("plate-{kept:02}.png");
                crate::frame::write_image(&shot.frame, &out.join(&file), None)
                    .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", out.join(&file).display()))?;
                targets.serialize(crate::lens::TargetRow { file: file.clone(), cols, rows, square_mm })?;
                println!(
                    "{file}: {} corners ({}), edges {:.1} px",
                    board.corners_px.len(),
                    detector.opencv_name(),
                    board.edge_width_px
                );
            }
            Err(why) => println!("placement {tries}: not kept, {why}"),
        }
    }
    let csv = targets.into_inner().map_err(|e| anyhow::anyhow!("targets.csv: {e}"))?;
    let path = out.join("targets.csv");
    std::fs::write(&path, csv).with_context(|| format!("writing {}", path.display()))?;
    println!("lens capture: {kept} of {count} images kept in {} ({tries} placements)", out.display());
    Ok(if kept == count { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
