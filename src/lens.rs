//! The lens: how a point of the measurement plane lands on the sensor, and back.
//!
//! A camera looks at a plane (the cube face, or a calibration plate lying where the face lies).
//! Through an ideal lens that plane maps onto the sensor by a similarity: one scale (µm per pixel),
//! a rotation and a shift. A real lens bends that map. The model here is the Brown–Conrady model of
//! OpenCV's `calib3d`, written in pixels of this frame:
//!
//! - `ideal_px` is where a point would image through an ideal lens; `image_px` where it images
//!   through this one (both in the product's pixel-centre convention, see [`crate::frame`]);
//! - with `x = (ideal − centre_px) / radius_px`, `r² = x² + y²`:
//!   `x_d = x (1 + k1 r² + k2 r⁴) + 2 p1 x y + p2 (r² + 2 x²)`,
//!   `y_d = y (1 + k1 r² + k2 r⁴) + p1 (r² + 2 y²) + 2 p2 x y`, and `image_px = centre_px + radius_px · (x_d, y_d)`.
//!
//! `centre_px` is the principal point (the centre of the distortion, not necessarily the frame's
//! centre); `radius_px` only normalises the coefficients (half the frame diagonal), so that
//! `k1 + k2` is the radial distortion at the frame corner (negative: barrel). The focal length of
//! the pinhole model does not appear: for a single plane it cannot be told from the distance, and
//! all a measurement in that plane needs is the scale there ([`LensFile::um_per_px`], at the
//! principal point).
//!
//! A point goes from pixels to millimetres in two steps: [`LensModel::undistort`] (Newton's method
//! on the model, to 1e-9 px), then the scale. The analysis undistorts its sub-pixel edge and rim
//! points only, never the whole image.

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// Radial and tangential distortion about a principal point (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensModel {
    /// The principal point, image px.
    pub centre_px: [f64; 2],
    /// The length that normalises the coefficients: half the frame diagonal, px.
    pub radius_px: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
}

impl LensModel {
    /// The ideal lens of a `width` × `height` frame (no distortion, principal point at the centre).
    pub fn ideal(width_px: usize, height_px: usize) -> Self {
        Self {
            centre_px: [(width_px as f64 - 1.0) / 2.0, (height_px as f64 - 1.0) / 2.0],
            radius_px: (width_px as f64).hypot(height_px as f64) / 2.0,
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        }
    }

    pub fn is_ideal(&self) -> bool {
        self.k1 == 0.0 && self.k2 == 0.0 && self.p1 == 0.0 && self.p2 == 0.0
    }

    /// Where a point that would image at `ideal_px` through an ideal lens images through this one.
    pub fn distort(&self, ideal_px: [f64; 2]) -> [f64; 2] {
        let (x, y) = self.normalised(ideal_px);
        let (xd, yd) = self.distort_normalised(x, y);
        [self.centre_px[0] + self.radius_px * xd, self.centre_px[1] + self.radius_px * yd]
    }

    fn normalised(&self, p: [f64; 2]) -> (f64, f64) {
        ((p[0] - self.centre_px[0]) / self.radius_px, (p[1] - self.centre_px[1]) / self.radius_px)
    }

    fn distort_normalised(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        (
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// d image_px / d ideal_px at `ideal_px`: [[dxd/dx, dxd/dy], [dyd/dx, dyd/dy]] (the
    /// normalisation cancels).
    pub fn jacobian(&self, ideal_px: [f64; 2]) -> [[f64; 2]; 2] {
        let (x, y) = self.normalised(ideal_px);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        let dradial = 2.0 * (self.k1 + 2.0 * self.k2 * r2); // d radial / d(x or y), divided by x or y
        [
            [
                radial + x * x * dradial + 2.0 * self.p1 * y + 6.0 * self.p2 * x,
                x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            ],
            [
                x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
                radial + y * y * dradial + 6.0 * self.p1 * y + 2.0 * self.p2 * x,
            ],
        ]
    }

    /// Where a point seen at `image_px` would image through an ideal lens: the inverse of
    /// [`Self::distort`], by Newton's method from `guess` (the point itself when none).
    pub fn undistort_from(&self, image_px: [f64; 2], guess: [f64; 2]) -> [f64; 2] {
        if self.is_ideal() {
            return image_px;
        }
        let mut q = guess;
        for _ in 0..20 {
            let d = self.distort(q);
            let (ex, ey) = (d[0] - image_px[0], d[1] - image_px[1]);
            if ex.abs() < 1e-10 && ey.abs() < 1e-10 {
                break;
            }
            let j = self.jacobian(q);
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if det.abs() < 1e-12 {
                break;
            }
            q[0] -= (j[1][1] * ex - j[0][1] * ey) / det;
            q[1] -= (-j[1][0] * ex + j[0][0] * ey) / det;
        }
        q
    }

    pub fn undistort(&self, image_px: [f64; 2]) -> [f64; 2] {
        self.undistort_from(image_px, image_px)
    }

    /// The radial distortion at the corners of a `width` × `height` frame, percent of the radius
    /// (negative: barrel): the largest in magnitude of the four corners.
    pub fn corner_distortion_pct(&self, width_px: usize, height_px: usize) -> f64 {
        let (w, h) = (width_px as f64 - 1.0, height_px as f64 - 1.0);
        let mut worst: f64 = 0.0;
        for c in [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]] {
            let d = self.distort(c);
            let r = (c[0] - self.centre_px[0]).hypot(c[1] - self.centre_px[1]);
            let rd = (d[0] - self.centre_px[0]).hypot(d[1] - self.centre_px[1]);
            let pct = 100.0 * (rd - r) / r.max(1e-9);
            if pct.abs() > worst.abs() {
                worst = pct;
            }
        }
        worst
    }

    /// How far (px) the lens moves the image of each point of a `cols` × `rows` grid over the frame:
    /// row-major, for the distortion map the window draws.
    pub fn displacement_grid(&self, width_px: usize, height_px: usize, cols: usize, rows: usize) -> Vec<f64> {
        let mut out = Vec::with_capacity(cols * rows);
        for j in 0..rows {
            for i in 0..cols {
                let p = [
                    (i as f64 + 0.5) * width_px as f64 / cols as f64 - 0.5,
                    (j as f64 + 0.5) * height_px as f64 / rows as f64 - 0.5,
                ];
                let d = self.distort(p);
                out.push((d[0] - p[0]).hypot(d[1] - p[1]));
            }
        }
        out
    }
}

/// One image a lens fit refused, and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefusedImage {
    pub file: String,
    pub reason: String,
}

/// What a lens fit must reach before its file is written (`[lens]` of `config/analysis.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LensFitLimits {
    /// A fit whose reprojection rms exceeds this writes no lens file (a sanity bound: the
    /// station's own plates fit far better).
    pub max_rms_px: f64,
    /// A plate image tilted further out of the measurement plane is refused by name.
    pub max_tilt_deg: f64,
}

impl Default for LensFitLimits {
    fn default() -> Self {
        Self { max_rms_px: 1.0, max_tilt_deg: 12.0 }
    }
}

/// How the fit went.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitReport {
    /// When it was fitted (UTC, RFC 3339).
    pub fitted_utc: String,
    /// Root mean square and worst distance between a found corner and the model's, px.
    pub rms_px: f64,
    pub worst_px: f64,
    /// The image of the worst corner.
    pub worst_image: String,
    pub corners: usize,
    /// The radial distortion at the frame corners, percent (negative: barrel).
    pub corner_distortion_pct: f64,
    pub images_used: Vec<String>,
    /// Images used whose board only `findChessboardCornersSB` found (`findChessboardCorners`
    /// did not): hand-held, unevenly lit or noisy photographs.
    #[serde(default)]
    pub found_by_sector: Vec<String>,
    #[serde(default)]
    pub refused: Vec<RefusedImage>,
}

/// The frame the lens was fitted on.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameSize {
    pub width_px: usize,
    pub height_px: usize,
}

/// A lens file (`calibration/lens-NAME.toml`): the model, the scale in the measurement plane and
/// how the fit went. Human-readable; written by `cubeqc lens fit`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensFile {
    pub lens: LensModel,
    /// The scale in the measurement plane at the principal point, µm per px.
    pub um_per_px: f64,
    pub frame: FrameSize,
    pub fit: FitReport,
}

#[derive(Debug, Error)]
pub enum LensError {
    #[error("lens file {path}: {message}")]
    File { path: String, message: String },
    #[error("lens file {path}: {key} = {value}: {why}")]
    Invalid { path: String, key: &'static str, value: String, why: &'static str },
    #[error("lens file {path} was fitted on {fitted_w}×{fitted_h} frames, but this frame is {width}×{height}")]
    FrameSize { path: String, fitted_w: usize, fitted_h: usize, width: usize, height: usize },
}

impl LensFile {
    pub fn load(path: &Path) -> Result<Self, LensError> {
        let err = |message: String| LensError::File { path: path.display().to_string(), message };
        let text = crate::files::read_text(path).map_err(|e| err(e.to_string()))?;
        let f: Self = toml::from_str(&text).map_err(|e| err(e.message().to_string()))?;
        let bad = |key: &'static str, value: f64, why: &'static str| LensError::Invalid {
            path: path.display().to_string(),
            key,
            value: value.to_string(),
            why,
        };
        if !(0.5..=100.0).contains(&f.um_per_px) {
            return Err(bad("um_per_px", f.um_per_px, "must lie in 0.5–100"));
        }
        if f.lens.radius_px.is_nan() || f.lens.radius_px <= 1.0 {
            return Err(bad("lens.radius_px", f.lens.radius_px, "must be above 1"));
        }
        for (key, v) in [("lens.k1", f.lens.k1), ("lens.k2", f.lens.k2), ("lens.p1", f.lens.p1), ("lens.p2", f.lens.p2)]
        {
            if !v.is_finite() || v.abs() > 0.5 {
                return Err(bad(key, v, "must lie in ±0.5 (a distortion of at most 50 % at the corner)"));
            }
        }
        Ok(f)
    }

    pub fn to_toml(&self) -> String {
        let body = toml::to_string(self).unwrap_or_default();
        format!(
            "# A lens calibration of cubeqc (`cubeqc lens fit`): the lens model (module `lens`: Brown-Conrady\n\
             # distortion about the principal point, coefficients normalised by radius_px), the scale in the\n\
             # measurement plane at the principal point, and how the fit went.\n\n{body}"
        )
    }

    /// What the analysis needs of it, named for the record.
    pub fn in_use(&self, name: &str) -> LensInUse {
        LensInUse {
            name: name.to_string(),
            model: self.lens,
            um_per_px: self.um_per_px,
            frame: self.frame,
            fit: self.fit.clone(),
        }
    }
}

/// A lens the analysis measures through: its model, the scale, and the file it came from (for
/// `faces.csv` and the record).
#[derive(Clone, Debug, PartialEq)]
pub struct LensInUse {
    pub name: String,
    pub model: LensModel,
    pub um_per_px: f64,
    pub frame: FrameSize,
    /// How the fit went (the Calibration screen shows it).
    pub fit: FitReport,
}

impl LensInUse {
    /// A lens known by its model (a simulated camera's, a test's), named `name`, without a fit.
    pub fn known(name: &str, model: LensModel, um_per_px: f64, width_px: usize, height_px: usize) -> Self {
        Self {
            name: name.to_string(),
            model,
            um_per_px,
            frame: FrameSize { width_px, height_px },
            fit: FitReport {
                fitted_utc: String::new(),
                rms_px: 0.0,
                worst_px: 0.0,
                worst_image: String::new(),
                corners: 0,
                corner_distortion_pct: model.corner_distortion_pct(width_px, height_px),
                images_used: Vec::new(),
                found_by_sector: Vec::new(),
                refused: Vec::new(),
            },
        }
    }

    /// Loads `path` as the lens of a measurement.
    pub fn load(path: &Path) -> Result<Self, LensError> {
        Ok(LensFile::load(path)?.in_use(&path.display().to_string()))
    }

    /// Refuses a frame of another size than the lens was fitted on.
    pub fn check_frame(&self, width_px: usize, height_px: usize) -> Result<(), LensError> {
        if (width_px, height_px) == (self.frame.width_px, self.frame.height_px) {
            Ok(())
        } else {
            Err(LensError::FrameSize {
                path: self.name.clone(),
                fitted_w: self.frame.width_px,
                fitted_h: self.frame.height_px,
                width: width_px,
                height: height_px,
            })
        }
    }
}

/// One row of `targets.csv`: an image and its plate (squares, not inner corners).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TargetRow {
    pub file: String,
    pub cols: usize,
    pub rows: usize,
    pub square_mm: f64,
}

/// The lenses of a measurement: one for every camera, and/or one per camera (which wins).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Lenses {
    pub all: Option<LensInUse>,
    pub cameras: std::collections::BTreeMap<usize, LensInUse>,
}

impl Lenses {
    /// From `--lens` values: `FILE` (every camera) or `CAMERA=FILE` (camera 1‥6).
    pub fn from_args(args: &[String]) -> Result<Self, LensError> {
        let mut out = Self::default();
        for a in args {
            match a.split_once('=') {
                Some((cam, file)) if cam.parse::<usize>().is_ok() => {
                    let camera: usize = cam.parse().unwrap_or(0);
                    if !(1..=6).contains(&camera) {
                        return Err(LensError::File {
                            path: file.to_string(),
                            message: format!("--lens {a}: a camera is 1‥6"),
                        });
                    }
                    out.cameras.insert(camera, LensInUse::load(Path::new(file))?);
                }
                _ => out.all = Some(LensInUse::load(Path::new(a))?),
            }
        }
        Ok(out)
    }

    pub fn is_empty(&self) -> bool {
        self.all.is_none() && self.cameras.is_empty()
    }

    /// The lens of a face seen by `camera` (unknown: the lens for every camera).
    pub fn for_camera(&self, camera: Option<usize>) -> Option<&LensInUse> {
        camera.and_then(|c| self.cameras.get(&c)).or(self.all.as_ref())
    }
}

pub mod fit;
pub mod folder;
pub mod plate;

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> LensModel {
        LensModel { centre_px: [1650.0, 1200.0], radius_px: 2040.0, k1: -0.0045, k2: -0.0006, p1: 2e-4, p2: -1e-4 }
    }

    #[test]
    fn undistort_inverts_distort_over_the_frame() {
        let l = lens();
        for &(x, y) in &[(0.0, 0.0), (3263.0, 2447.0), (1631.5, 1223.5), (100.0, 2000.0), (3000.0, 50.0)] {
            let d = l.distort([x, y]);
            let back = l.undistort(d);
            assert!((back[0] - x).abs() < 1e-8 && (back[1] - y).abs() < 1e-8, "{x},{y} -> {d:?} -> {back:?}");
        }
    }

    #[test]
    fn the_jacobian_matches_finite_differences() {
        let l = lens();
        let p = [400.0, 2100.0];
        let j = l.jacobian(p);
        let h = 1e-3;
        for k in 0..2 {
            let mut a = p;
            let mut b = p;
            a[k] -= h;
            b[k] += h;
            let (da, db) = (l.distort(a), l.distort(b));
            for i in 0..2 {
                let fd = (db[i] - da[i]) / (2.0 * h);
                assert!((fd - j[i][k]).abs() < 1e-7, "d{i}/d{k}: {fd} vs {}", j[i][k]);
            }
        }
    }

    #[test]
    fn corner_distortion_is_k1_plus_k2_for_a_centred_radial_lens() {
        // Hand-worked: at the corner r = 1, so r_d / r − 1 = k1 + k2 = −0.5 %.
        let mut l = LensModel::ideal(3264, 2448);
        l.k1 = -0.0045;
        l.k2 = -0.0005;
        let pct = l.corner_distortion_pct(3264, 2448);
        assert!((pct + 0.5).abs() < 1e-3, "{pct}");
        // The frame centre does not move; a point half-way to the corner moves by k1/4 + k2/16.
        let c = l.centre_px;
        assert_eq!(l.distort(c), c);
        let half = [c[0] + 816.0, c[1] + 612.0]; // r = 0.5 (radius 2040)
        let d = l.distort(half);
        let expect = 1.0 + l.k1 * 0.25 + l.k2 * 0.0625;
        assert!(((d[0] - c[0]) / 816.0 - expect).abs() < 1e-12);
    }
}
