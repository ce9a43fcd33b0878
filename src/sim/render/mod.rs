//! The face renderer: what a camera sees of one face of a simulated cube.
//!
//! The image is formed the way a real one is, in this order:
//! 1. exact area coverage of every pixel by the face rectangle (pixel square clipped against the
//!    tilted, possibly anisotropically scaled rectangle), minus the hole (half-plane coverage against
//!    the local tangent with a curvature correction), plus protrusions and dust (8×8 supersampling);
//! 2. grey levels: black platform, etched face with slow texture, fine grain and (with systematics) a
//!    darker rim along the unlit edges, dark hole, grey dust;
//! 3. lens blur (separable Gaussian, sigma given at the object so it scales with the pixel size);
//! 4. read and shot noise, quantisation to 8 bits.
//!
//! Only a region of interest around the face is rasterised and blurred; the rest of the frame is
//! background noise drawn from a table. Rows use independent random streams, so a frame is the same
//! bytes for the same seed however many threads render it.

use super::config::CameraConfig;
use super::cube::{FaceLayout, LayoutBump, Side};
use crate::frame::Frame;
use crate::lens::LensModel;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

mod coverage;
use coverage::face_edges;
pub(crate) use coverage::inverse_jacobian;
pub use coverage::{coverage, halfplane_coverage, Coverage, Roi};

/// Station systematics for one render: what calibration must remove. [`Systematics::none`] for
/// accuracy studies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Systematics {
    /// Image magnification along the image x and y axes relative to the nominal pixel scale.
    pub scale_x: f64,
    pub scale_y: f64,
    /// Extra in-plane rotation (added to the face's own tilt).
    pub rotation_rad: f64,
    /// Offset of the face centre in the image.
    pub offset_mm: [f64; 2],
    /// Image sides (top, right, bottom, left) whose edges are not lit.
    pub unlit_sides: [bool; 4],
    /// Depth of the darker rim along unlit edges (fraction of the face level) and its width.
    pub rim_depth: f64,
    pub rim_width_mm: f64,
    /// Apparent shift of the hole in the image (x, y) from the asymmetric lighting (rim shadow).
    #[serde(default)]
    pub hole_shift_mm: [f64; 2],
}

impl Systematics {
    pub fn none() -> Self {
        Self {
            scale_x: 1.0,
            scale_y: 1.0,
            rotation_rad: 0.0,
            offset_mm: [0.0, 0.0],
            unlit_sides: [false; 4],
            rim_depth: 0.0,
            rim_width_mm: 0.045,
            hole_shift_mm: [0.0, 0.0],
        }
    }
}

impl Default for Systematics {
    fn default() -> Self {
        Self::none()
    }
}

/// Dust on the face, straddling an edge. Not a defect: it is grey, not bright.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Dust {
    /// A round speck.
    Speck { centre_mm: [f64; 2], radius_mm: f64, level: f64 },
    /// A straight fibre from `a_mm` to `b_mm`.
    Fibre { a_mm: [f64; 2], b_mm: [f64; 2], width_mm: f64, level: f64 },
}

impl Dust {
    fn bbox_mm(&self) -> [f64; 4] {
        match self {
            Dust::Speck { centre_mm: c, radius_mm: r, .. } => [c[0] - r, c[1] - r, c[0] + r, c[1] + r],
            Dust::Fibre { a_mm: a, b_mm: b, width_mm: w, .. } => {
                [a[0].min(b[0]) - w, a[1].min(b[1]) - w, a[0].max(b[0]) + w, a[1].max(b[1]) + w]
            }
        }
    }
    fn level(&self) -> f64 {
        match self {
            Dust::Speck { level, .. } | Dust::Fibre { level, .. } => *level,
        }
    }
    fn contains(&self, p: [f64; 2]) -> bool {
        match self {
            Dust::Speck { centre_mm: c, radius_mm: r, .. } => (p[0] - c[0]).hypot(p[1] - c[1]) <= *r,
            Dust::Fibre { a_mm: a, b_mm: b, width_mm: w, .. } => {
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let len2 = (dx * dx + dy * dy).max(1e-12);
                let t = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0);
                (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy) <= w / 2.0
            }
        }
    }
}

/// Everything that defines one rendered face image.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaceScene {
    pub layout: FaceLayout,
    /// Rotation of the face in the image; positive turns it clockwise as seen (y down).
    pub tilt_rad: f64,
    /// Image position of the face centre.
    pub centre_px: [f64; 2],
    pub dust: Vec<Dust>,
    pub systematics: Systematics,
    /// The camera's lens (none: ideal). The layout maps to ideal image px through
    /// [`FaceTransform`], then through the lens to the image.
    #[serde(default)]
    pub lens: Option<crate::lens::LensModel>,
    /// Seed of the face's surface texture (a property of the cube face).
    pub texture_seed: u64,
    /// Seed of the sensor noise (new for every exposure).
    pub noise_seed: u64,
}

/// Switches for parts of the image model, all on for realistic renders. Tests of the geometry turn
/// the stochastic parts off.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    pub noise: bool,
    pub texture: bool,
    pub blur: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { noise: true, texture: true, blur: true }
    }
}

/// The map between the image-aligned face layout (mm) and the image (px).
#[derive(Clone, Debug)]
pub struct FaceTransform {
    mm_per_px: f64,
    cos: f64,
    sin: f64,
    scale: [f64; 2],
    layout_centre_mm: [f64; 2],
    image_centre_px: [f64; 2],
}

impl FaceTransform {
    pub fn new(scene: &FaceScene, cam: &CameraConfig) -> Self {
        let s = &scene.systematics;
        let mm_per_px = cam.um_per_px / 1000.0;
        let angle = scene.tilt_rad + s.rotation_rad;
        Self {
            mm_per_px,
            cos: angle.cos(),
            sin: angle.sin(),
            scale: [s.scale_x, s.scale_y],
            layout_centre_mm: [scene.layout.size_x_mm / 2.0, scene.layout.size_y_mm / 2.0],
            image_centre_px: [
                scene.centre_px[0] + s.offset_mm[0] / mm_per_px,
                scene.centre_px[1] + s.offset_mm[1] / mm_per_px,
            ],
        }
    }

    pub fn image_from_layout(&self, p_mm: [f64; 2]) -> [f64; 2] {
        let x = (p_mm[0] - self.layout_centre_mm[0]) * self.scale[0] / self.mm_per_px;
        let y = (p_mm[1] - self.layout_centre_mm[1]) * self.scale[1] / self.mm_per_px;
        [self.image_centre_px[0] + self.cos * x - self.sin * y, self.image_centre_px[1] + self.sin * x + self.cos * y]
    }

    pub fn layout_from_image(&self, q_px: [f64; 2]) -> [f64; 2] {
        let dx = q_px[0] - self.image_centre_px[0];
        let dy = q_px[1] - self.image_centre_px[1];
        let x = self.cos * dx + self.sin * dy;
        let y = -self.sin * dx + self.cos * dy;
        [
            self.layout_centre_mm[0] + x * self.mm_per_px / self.scale[0],
            self.layout_centre_mm[1] + y * self.mm_per_px / self.scale[1],
        ]
    }
}

/// Standard normal quantiles of 65536 equiprobable bins, indexed by 16 random bits.
pub(crate) fn normal_table() -> &'static [f32] {
    static TABLE: OnceLock<Vec<f32>> = OnceLock::new();
    TABLE.get_or_init(|| (0..65536).map(|k| inverse_normal_cdf((k as f64 + 0.5) / 65536.0) as f32).collect())
}

#[allow(clippy::excessive_precision)] // the published coefficients, kept as printed
/// Acklam's rational approximation of the standard normal quantile (relative error < 1.2e-9).
pub fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] =
        [-5.447609879822406e1, 1.615858368580409e2, -1.556989798598866e2, 6.680131188771972e1, -1.328068155288572e1];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// A smooth random field: a sum of plane waves with wavelengths of 0.8–4 mm, unit variance.
struct Texture {
    waves: Vec<([f64; 2], f64, f64)>,
}

impl Texture {
    fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e57_u64);
        let n = 8;
        let waves = (0..n)
            .map(|_| {
                let lambda = rng.random_range(0.8..4.0);
                let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let k = std::f64::consts::TAU / lambda;
                (
                    [k * angle.cos(), k * angle.sin()],
                    rng.random_range(0.0..std::f64::consts::TAU),
                    (2.0 / n as f64).sqrt(),
                )
            })
            .collect();
        Self { waves }
    }
    fn at(&self, p: [f64; 2]) -> f64 {
        self.waves.iter().map(|(k, phase, a)| a * (k[0] * p[0] + k[1] * p[1] + phase).cos()).sum()
    }
}

/// Renders the face into a full camera frame (8-bit grey).
pub fn render_face(scene: &FaceScene, cam: &CameraConfig, opts: RenderOptions) -> Frame {
    let cov = coverage(scene, cam);
    let t = FaceTransform::new(scene, cam);
    let (x0, y0, rw, rh) = (cov.outline.x0, cov.outline.y0, cov.outline.width, cov.outline.height);
    let table = normal_table();

    // Slow texture on a coarse grid, bilinearly interpolated.
    const STEP: usize = 8;
    let gw = rw / STEP + 2;
    let gh = rh / STEP + 2;
    let tex = Texture::new(scene.texture_seed);
    let amp = if opts.texture { cam.texture_amplitude } else { 0.0 };
    let grid: Vec<f32> = (0..gw * gh)
        .map(|k| {
            let q = [(x0 + (k % gw) * STEP) as f64, (y0 + (k / gw) * STEP) as f64];
            let q = match &scene.lens {
                Some(l) => l.undistort(q),
                None => q,
            };
            (1.0 + amp * tex.at(t.layout_from_image(q))) as f32
        })
        .collect();

    let s = &scene.systematics;
    let (_, planes) = face_edges(&t, &scene.layout);
    let rim_edges: Vec<([f64; 2], f64)> =
        (0..4).filter(|&i| s.unlit_sides[i] && s.rim_depth > 0.0).map(|i| planes[i]).collect();
    let rim_width_px = s.rim_width_mm / t.mm_per_px;

    let (bg, face, hole) = (cam.background_level as f32, cam.face_level as f32, cam.hole_level as f32);
    let grain_sd = if opts.texture { cam.grain_sd as f32 } else { 0.0 };
    let mut ideal = vec![0.0f32; rw * rh];
    ideal.par_chunks_mut(rw).enumerate().for_each(|(j, row)| {
        let mut rng = ChaCha8Rng::seed_from_u64(scene.texture_seed);
        rng.set_stream(1_000_000 + (y0 + j) as u64);
        let gy = j / STEP;
        let fy = (j % STEP) as f32 / STEP as f32;
        let cy = (y0 + j) as f64;
        for (i, v) in row.iter_mut().enumerate() {
            let k = j * rw + i;
            let c_out = cov.outline.data[k];
            let c_hole = cov.hole.data[k];
            let c_face = (c_out - c_hole).max(0.0);
            let mut face_v = 0.0;
            if c_face > 0.0 {
                let gx = i / STEP;
                let fx = (i % STEP) as f32 / STEP as f32;
                let g = |a: usize, b: usize| grid[b * gw + a];
                let tx = (1.0 - fx) * ((1.0 - fy) * g(gx, gy) + fy * g(gx, gy + 1))
                    + fx * ((1.0 - fy) * g(gx + 1, gy) + fy * g(gx + 1, gy + 1));
                let grain =
                    if grain_sd > 0.0 { 1.0 + grain_sd * table[(rng.next_u32() & 0xffff) as usize] } else { 1.0 };
                let mut rim = 1.0f32;
                let p = cov.ideal_px.as_ref().map(|m| m[k]).unwrap_or([(x0 + i) as f64, cy]);
                for &(n, d) in &rim_edges {
                    let inside_px = d - (n[0] * p[0] + n[1] * p[1]);
                    if inside_px > -1.0 && inside_px < 8.0 * rim_width_px {
                        rim *= 1.0 - (s.rim_depth * (-inside_px.max(0.0) / rim_width_px).exp()) as f32;
                    }
                }
                face_v = face * tx * grain * rim;
            }
            let base = bg * (1.0 - c_out) + hole * c_hole + face_v * c_face;
            let c_dust = cov.dust.data[k];
            *v = if c_dust > 0.0 { base * (1.0 - c_dust) + face * cov.dust_level.data[k] * c_dust } else { base };
        }
    });

    let blurred = if opts.blur { gaussian_blur(&ideal, rw, rh, cam.blur_sigma_um / cam.um_per_px) } else { ideal };

    // Sensor: background everywhere from a quantised table, then the region of interest.
    let (w, h) = (cam.width_px, cam.height_px);
    let read = if opts.noise { cam.read_noise as f32 } else { 0.0 };
    let shot = if opts.noise { cam.shot_noise_at_face as f32 } else { 0.0 };
    let bg_sd = (read * read + shot * shot * bg / face).sqrt();
    let bg_table: Vec<u8> = table.iter().map(|z| (bg + bg_sd * z).round().clamp(0.0, 255.0) as u8).collect();
    let mut pixels = vec![0u8; w * h];
    pixels.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
        let mut rng = ChaCha8Rng::seed_from_u64(scene.noise_seed);
        rng.set_stream(row as u64);
        let mut bits = 0u32;
        for (col, px) in out.iter_mut().enumerate() {
            let z = if col % 2 == 0 {
                bits = rng.next_u32();
                (bits & 0xffff) as usize
            } else {
                (bits >> 16) as usize
            };
            let in_roi = row >= y0 && row < y0 + rh && col >= x0 && col < x0 + rw;
            *px = if in_roi {
                let v = blurred[(row - y0) * rw + (col - x0)];
                let sd = (read * read + shot * shot * v.max(0.0) / face).sqrt();
                (v + sd * table[z]).round().clamp(0.0, 255.0) as u8
            } else {
                bg_table[z]
            };
        }
    });
    // The dimensions match the buffer by construction.
    Frame::gray8(w, h, pixels).unwrap_or_else(|_| unreachable!("frame buffer sized from its dimensions"))
}

/// Separable Gaussian blur with clamped borders.
pub fn gaussian_blur(src: &[f32], w: usize, h: usize, sigma_px: f64) -> Vec<f32> {
    if sigma_px <= 0.05 {
        return src.to_vec();
    }
    let r = (3.5 * sigma_px).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma_px * sigma_px)).exp() as f32).collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let mut tmp = vec![0.0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
        let s = &src[j * w..(j + 1) * w];
        for (i, out) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (t, kv) in k.iter().enumerate() {
                let x = (i as isize + t as isize - r).clamp(0, w as isize - 1) as usize;
                acc += kv * s[x];
            }
            *out = acc;
        }
    });
    let mut dst = vec![0.0f32; w * h];
    dst.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
        for (t, kv) in k.iter().enumerate() {
            let y = (j as isize + t as isize - r).clamp(0, h as isize - 1) as usize;
            let s = &tmp[y * w..(y + 1) * w];
            for (out, v) in row.iter_mut().zip(s) {
                *out += kv * v;
            }
        }
    });
    dst
}

#[cfg(test)]
mod tests;
