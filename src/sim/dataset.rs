//! Writes simulated data sets in the batch input layout:
//!
//! ```text
//! DIR/<cube_id>/face1.<ext> … face6.<ext>   the six face images
//! DIR/manifest.csv                          cube_id,face,file,camera,platform,orientation
//! DIR/truth.csv                             one row per face with its true values
//! DIR/cubes_truth.csv                       one row per cube: lengths and hole positions
//! ```

use super::config::SimConfig;
use super::cube::{opposite_face, CubeSpec};
use super::render::{render_face, RenderOptions};
use super::{mix_seed, scene_for, ExposureSeeds, FaceTruth, StationSystematics, View, PLATFORMS};
use crate::frame::Frame;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("cannot write {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot encode {path}: {message}")]
    Encode { path: PathBuf, message: String },
    #[error("cannot write {path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
}

/// What to simulate.
#[derive(Clone, Debug)]
pub struct SimulateOptions {
    pub cubes: usize,
    pub seed: u64,
    pub out: PathBuf,
    /// JPEG quality (1‥100) or PNG when `None`.
    pub jpeg_quality: Option<u8>,
}

/// One row of `manifest.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct ManifestRow {
    pub cube_id: String,
    pub face: u8,
    pub file: String,
    pub camera: usize,
    pub platform: usize,
    pub orientation: u8,
}

/// One row of `truth.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct TruthRow {
    pub cube_id: String,
    pub face: u8,
    pub file: String,
    pub size_x_mm: f64,
    pub size_y_mm: f64,
    pub x_hole_mm: f64,
    pub y_hole_mm: f64,
    pub hole_d_mm: f64,
    pub tilt_deg: f64,
    pub bump: f64,
    pub dust: usize,
}

/// One row of `cubes_truth.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct CubeTruthRow {
    pub cube_id: String,
    pub lx_mm: f64,
    pub ly_mm: f64,
    pub lz_mm: f64,
    pub face1_hole_mm: String,
    pub face2_hole_mm: String,
    pub face3_hole_mm: String,
    pub bumps: usize,
}

/// Summary of a written data set.
#[derive(Clone, Debug)]
pub struct SimulateSummary {
    pub cubes: usize,
    pub faces: usize,
    pub faces_with_bumps: usize,
    pub faces_with_dust: usize,
}

/// The cube id of the `i`-th cube of a data set.
pub fn cube_id(i: usize) -> String {
    format!("cube{:05}", i + 1)
}

/// The views of the six faces of a cube placed at random on `platform`: one face of each opposite
/// pair to cameras 1‥3 at imaging point 1, their opposites to cameras 4‥6 at point 2, random
/// orientations. Returns `views[face - 1]`.
pub fn place_cube<R: Rng>(platform: usize, rng: &mut R) -> [View; 6] {
    let mut point1: Vec<u8> =
        [(1u8, 6u8), (2, 5), (3, 4)].iter().map(|&(a, b)| if rng.random_bool(0.5) { a } else { b }).collect();
    point1.shuffle(rng);
    let mut views = [View { camera: 0, platform, orientation: 0 }; 6];
    for (k, &f) in point1.iter().enumerate() {
        views[f as usize - 1] = View { camera: k + 1, platform, orientation: rng.random_range(0..4) };
        views[opposite_face(f) as usize - 1] = View { camera: k + 4, platform, orientation: rng.random_range(0..4) };
    }
    views
}

/// Encodes a frame as PNG (fast compression) or JPEG.
pub fn write_image(frame: &Frame, path: &Path, jpeg_quality: Option<u8>) -> Result<(), DatasetError> {
    crate::frame::write_image(frame, path, jpeg_quality).map_err(|e| match e {
        crate::frame::WriteError::Io(source) => DatasetError::Io { path: path.to_path_buf(), source },
        crate::frame::WriteError::Encode(message) => DatasetError::Encode { path: path.to_path_buf(), message },
    })
}

/// Renders and writes a whole data set; `progress` is called once per finished face.
pub fn simulate(
    opts: &SimulateOptions,
    cfg: &SimConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<SimulateSummary, DatasetError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DatasetError::Io { path: path.clone(), source }
    };
    std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
    let systematics = StationSystematics::draw(cfg, opts.seed);
    let ext = if opts.jpeg_quality.is_some() { "jpg" } else { "png" };

    let mut manifest = Vec::new();
    let mut truth = Vec::new();
    let mut cube_rows = Vec::new();
    // Cubes are drawn sequentially (the population depends only on the seed), faces rendered in parallel.
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[opts.seed, 1]));
    let mut jobs = Vec::new();
    for i in 0..opts.cubes {
        let id = cube_id(i);
        let cube = CubeSpec::sample(id.clone(), &cfg.population, &cfg.defects, &mut rng);
        let platform = i % PLATFORMS + 1;
        let views = place_cube(platform, &mut rng);
        let dir = opts.out.join(&id);
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        for face in 1..=6u8 {
            let view = views[face as usize - 1];
            let mut face_rng = ChaCha8Rng::seed_from_u64(mix_seed(&[opts.seed, i as u64, face as u64, 2]));
            let scene = scene_for(
                &cube,
                face,
                view,
                cfg,
                &systematics,
                ExposureSeeds {
                    texture: mix_seed(&[opts.seed, i as u64, face as u64, 3]),
                    noise: mix_seed(&[opts.seed, i as u64, face as u64, 4]),
                },
                &mut face_rng,
            );
            let file = format!("{id}/face{face}.{ext}");
            let t = FaceTruth::of(&scene);
            manifest.push(ManifestRow {
                cube_id: id.clone(),
                face,
                file: file.clone(),
                camera: view.camera,
                platform: view.platform,
                orientation: view.orientation,
            });
            truth.push(TruthRow {
                cube_id: id.clone(),
                face,
                file: file.clone(),
                size_x_mm: t.size_x_mm,
                size_y_mm: t.size_y_mm,
                x_hole_mm: t.x_hole_mm,
                y_hole_mm: t.y_hole_mm,
                hole_d_mm: t.hole_d_mm,
                tilt_deg: t.tilt_deg,
                bump: t.bump_mm,
                dust: t.dust,
            });
            jobs.push((scene, opts.out.join(&file)));
        }
        let hole = |f: u8| {
            let l = cube.face(f);
            format!("{:.4};{:.4}", l.hole_centre_mm[0], l.hole_centre_mm[1])
        };
        cube_rows.push(CubeTruthRow {
            cube_id: id,
            lx_mm: cube.lengths_mm[0],
            ly_mm: cube.lengths_mm[1],
            lz_mm: cube.lengths_mm[2],
            face1_hole_mm: hole(1),
            face2_hole_mm: hole(2),
            face3_hole_mm: hole(3),
            bumps: cube.bumps.len(),
        });
        // Render in chunks so memory stays bounded for large sets.
        if jobs.len() >= 24 || i + 1 == opts.cubes {
            render_jobs(&jobs, cfg, opts.jpeg_quality, progress)?;
            jobs.clear();
        }
    }
    write_csv(&opts.out.join("manifest.csv"), &manifest)?;
    write_csv(&opts.out.join("truth.csv"), &truth)?;
    write_csv(&opts.out.join("cubes_truth.csv"), &cube_rows)?;
    Ok(SimulateSummary {
        cubes: opts.cubes,
        faces: truth.len(),
        faces_with_bumps: truth.iter().filter(|t| t.bump > 0.0).count(),
        faces_with_dust: truth.iter().filter(|t| t.dust > 0).count(),
    })
}

fn render_jobs(
    jobs: &[(super::FaceScene, PathBuf)],
    cfg: &SimConfig,
    jpeg_quality: Option<u8>,
    progress: &(dyn Fn() + Sync),
) -> Result<(), DatasetError> {
    jobs.par_iter().try_for_each(|(scene, path)| {
        let frame = render_face(scene, &cfg.camera, RenderOptions::default());
        write_image(&frame, path, jpeg_quality)?;
        progress();
        Ok(())
    })
}

/// Writes rows with a header line.
pub fn write_csv<T: Serialize>(path: &Path, rows: &[T]) -> Result<(), DatasetError> {
    let csv_err = |source| DatasetError::Csv { path: path.to_path_buf(), source };
    let mut w = csv::Writer::from_path(path).map_err(csv_err)?;
    for r in rows {
        w.serialize(r).map_err(csv_err)?;
    }
    w.flush().map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })
}

/// Encodes and decodes a frame as JPEG, as an MJPEG camera delivers it. On an encoder failure the
/// frame is returned unchanged.
pub fn jpeg_round_trip(frame: &Frame, quality: u8) -> Frame {
    use image::codecs::jpeg::JpegEncoder;
    use image::{ExtendedColorType, ImageEncoder};
    let Some(pixels) = frame.as_gray8() else { return frame.clone() };
    let mut buf = Vec::new();
    let enc = JpegEncoder::new_with_quality(&mut buf, quality.clamp(1, 100));
    if enc.write_image(pixels, frame.width() as u32, frame.height() as u32, ExtendedColorType::L8).is_err() {
        return frame.clone();
    }
    // Decoded by the same codec that decodes a real MJPG camera's frames.
    crate::codec::decode_jpeg_gray(&buf, "simulated MJPG frame", &Default::default()).unwrap_or_else(|_| frame.clone())
}
