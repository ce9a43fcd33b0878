//! Calibration campaigns: every face of a set of cubes imaged in many configurations. In simulation
//! the campaign is rendered with the station's systematics and measured on the spot; with a real
//! station it is a folder of images with a manifest naming each image's configuration.

use super::{CalibrationError, CampaignRow};
use crate::analysis::{analyze_face, AnalysisConfig, FaceMeasurement};
use crate::sim::dataset::write_image;
use crate::sim::{
    mix_seed, render_face, scene_for, CubeSpec, ExposureSeeds, FaceTruth, RenderOptions, SimConfig, StationSystematics,
    View,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// What to acquire in simulation.
#[derive(Clone, Debug)]
pub struct AcquireOptions {
    pub cubes: usize,
    /// Seed of the cube population (calibration and test cubes differ by seed).
    pub seed: u64,
    /// Seed of the station: its systematics. The same station must be used for fit and use.
    pub station_seed: u64,
    pub cameras: Vec<usize>,
    pub platforms: Vec<usize>,
    /// Measure each face in this many configurations drawn at random; all when `None`.
    pub configs_per_face: Option<usize>,
    /// Also write the images (JPEG at the camera's quality, or PNG) and a manifest into `out`.
    pub images_dir: Option<PathBuf>,
    /// The cameras' lens files: each face is measured through its camera's.
    pub lenses: crate::lens::Lenses,
}

/// The name of a simulated station.
pub fn station_name(station_seed: u64) -> String {
    format!("simulated station {station_seed}")
}

pub use crate::sim::cube::{campaign_cube_id, reference_cube};

fn row_of(
    cube_id: &str,
    face: u8,
    view: View,
    file: String,
    truth: Option<&FaceTruth>,
    m: &Result<FaceMeasurement, String>,
) -> CampaignRow {
    let (status, reason, q, orientation) = match m {
        Ok(m) => (
            "ok".to_string(),
            String::new(),
            Some([m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm]),
            Some(m.orientation),
        ),
        Err(e) => ("error".to_string(), e.clone(), None, None),
    };
    CampaignRow {
        cube_id: cube_id.to_string(),
        face,
        camera: view.camera,
        platform: view.platform,
        placed_orientation: Some(view.orientation),
        orientation,
        status,
        reason,
        x_hole_mm: q.map(|q| q[0]),
        y_hole_mm: q.map(|q| q[1]),
        size_x_mm: q.map(|q| q[2]),
        size_y_mm: q.map(|q| q[3]),
        true_x_hole_mm: truth.map(|t| t.x_hole_mm),
        true_y_hole_mm: truth.map(|t| t.y_hole_mm),
        true_size_x_mm: truth.map(|t| t.size_x_mm),
        true_size_y_mm: truth.map(|t| t.size_y_mm),
        file,
    }
}

/// Renders and measures a campaign; `progress` is called once per image.
pub fn acquire(
    opts: &AcquireOptions,
    sim: &SimConfig,
    analysis: &AnalysisConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<CampaignRow>, CalibrationError> {
    let systematics = StationSystematics::draw(sim, opts.station_seed);
    let analysis = analysis.through_lenses(&opts.lenses);
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[opts.seed, 0xCA1]));
    let mut jobs = Vec::new();
    let mut all_views = Vec::new();
    for &camera in &opts.cameras {
        for &platform in &opts.platforms {
            for orientation in 0..4u8 {
                all_views.push(View { camera, platform, orientation });
            }
        }
    }
    for i in 0..opts.cubes {
        let id = campaign_cube_id(opts.seed, i);
        let cube = CubeSpec::sample(id.clone(), &sim.population, &sim.defects, &mut rng);
        // Calibration cubes are chosen clean: no protrusions.
        let cube = CubeSpec { bumps: vec![], ..cube };
        for face in 1..=6u8 {
            let mut views = all_views.clone();
            if let Some(n) = opts.configs_per_face {
                views.shuffle(&mut rng);
                views.truncate(n);
            }
            for view in views {
                jobs.push((cube.clone(), face, view, i));
            }
        }
    }
    if let Some(dir) = &opts.images_dir {
        std::fs::create_dir_all(dir)
            .map_err(|source| CalibrationError::Write { path: dir.display().to_string(), source })?;
    }
    let mut rows = Vec::with_capacity(jobs.len());
    for chunk in jobs.chunks(64) {
        let part: Vec<Result<CampaignRow, CalibrationError>> = chunk
            .par_iter()
            .map(|(cube, face, view, i)| {
                let k = [
                    opts.seed,
                    *i as u64,
                    *face as u64,
                    view.camera as u64,
                    view.platform as u64,
                    view.orientation as u64,
                ];
                let mut frng = ChaCha8Rng::seed_from_u64(mix_seed(&k));
                let seeds = ExposureSeeds {
                    texture: mix_seed(&[opts.seed, *i as u64, *face as u64, 3]),
                    noise: mix_seed(&[mix_seed(&k), 4]),
                };
                let mut scene = scene_for(cube, *face, *view, sim, &systematics, seeds, &mut frng);
                scene.dust.clear();
                let frame = render_face(&scene, &sim.camera, RenderOptions::default());
                let frame = if sim.camera.jpeg_quality > 0 {
                    crate::sim::dataset::jpeg_round_trip(&frame, sim.camera.jpeg_quality)
                } else {
                    frame
                };
                let mut file = String::new();
                if let Some(dir) = &opts.images_dir {
                    let ext = if sim.camera.jpeg_quality > 0 { "jpg" } else { "png" };
                    file = format!(
                        "{}/face{}_c{}_p{}_o{}.{ext}",
                        cube.id, face, view.camera, view.platform, view.orientation
                    );
                    let path = dir.join(&file);
                    if let Some(parent) = path.parent() {
                        std::fs::create_dir_all(parent)
                            .map_err(|source| CalibrationError::Write { path: parent.display().to_string(), source })?;
                    }
                    write_image(&frame, &path, (sim.camera.jpeg_quality > 0).then_some(sim.camera.jpeg_quality))
                        .map_err(|e| CalibrationError::Invalid {
                            path: path.display().to_string(),
                            message: e.to_string(),
                        })?;
                }
                let m = analyze_face(&frame, &analysis[view.camera.min(6)]).map_err(|e| e.to_string());
                progress();
                Ok(row_of(&cube.id, *face, *view, file, Some(&FaceTruth::of(&scene)), &m))
            })
            .collect();
        for r in part {
            rows.push(r?);
        }
    }
    Ok(rows)
}

/// Measures a campaign from images: `manifest.csv` in `dir` lists `cube_id,face,file,camera,platform`
/// (and optionally `orientation`, the placement) for every image.
pub fn measure_images(
    dir: &Path,
    analysis: &AnalysisConfig,
    lenses: &crate::lens::Lenses,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<CampaignRow>, CalibrationError> {
    // Each camera's analysis through its lens (index 0 unused).
    let analysis = analysis.through_lenses(lenses);
    #[derive(serde::Deserialize)]
    struct Row {
        cube_id: String,
        face: u8,
        file: String,
        camera: usize,
        platform: usize,
        #[serde(default)]
        orientation: Option<u8>,
    }
    let path = dir.join("manifest.csv");
    let invalid = |message: String| CalibrationError::Invalid { path: path.display().to_string(), message };
    let mut reader = csv::Reader::from_path(&path).map_err(|e| invalid(e.to_string()))?;
    let rows: Vec<Row> = reader.deserialize().collect::<Result<_, _>>().map_err(|e| invalid(e.to_string()))?;
    Ok(rows
        .par_iter()
        .map(|r| {
            let input = crate::batch::FaceInput {
                face: r.face,
                path: dir.join(&r.file),
                file: r.file.clone(),
                placement: Default::default(),
                problem: None,
            };
            let m = crate::batch::analyze_file(&input, &analysis[r.camera.min(6)]);
            progress();
            let view = View { camera: r.camera, platform: r.platform, orientation: r.orientation.unwrap_or(0) };
            let mut row = row_of(&r.cube_id, r.face, view, r.file.clone(), None, &m);
            row.placed_orientation = r.orientation;
            row
        })
        .collect())
}

/// Writes campaign rows as CSV.
pub fn write_rows(path: &Path, rows: &[CampaignRow]) -> Result<(), CalibrationError> {
    let err = |e: csv::Error| CalibrationError::Invalid { path: path.display().to_string(), message: e.to_string() };
    let mut w = csv::Writer::from_path(path).map_err(err)?;
    for r in rows {
        w.serialize(r).map_err(err)?;
    }
    w.flush().map_err(|source| CalibrationError::Write { path: path.display().to_string(), source })
}

/// Reads campaign rows from CSV.
pub fn read_rows(path: &Path) -> Result<Vec<CampaignRow>, CalibrationError> {
    let err = |e: csv::Error| CalibrationError::Invalid { path: path.display().to_string(), message: e.to_string() };
    let mut r = csv::Reader::from_path(path).map_err(err)?;
    r.deserialize().collect::<Result<_, _>>().map_err(err)
}
