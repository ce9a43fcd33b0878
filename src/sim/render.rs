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

/// A rectangular region of a frame with one `f32` per pixel.
#[derive(Clone, Debug)]
pub struct Roi {
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Roi {
    fn zeros(x0: usize, y0: usize, width: usize, height: usize) -> Self {
        Self { x0, y0, width, height, data: vec![0.0; width * height] }
    }
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }
}

/// Coverage maps of one face over its region of interest.
#[derive(Clone, Debug)]
pub struct Coverage {
    /// Fraction of each pixel covered by the cube outline (face rectangle and protrusions).
    pub outline: Roi,
    /// Fraction covered by the hole.
    pub hole: Roi,
    /// Fraction covered by dust, and the dust's relative grey level there.
    pub dust: Roi,
    pub dust_level: Roi,
    /// Through a lens: the ideal image position of every pixel centre of the region (row-major).
    pub ideal_px: Option<Vec<[f64; 2]>>,
}

const HALF_DIAG: f64 = std::f64::consts::FRAC_1_SQRT_2 + 1e-9;

/// Area of the unit pixel square centred at the origin where `n · p ≤ d` (`n` a unit vector).
pub fn halfplane_coverage(nx: f64, ny: f64, d: f64) -> f64 {
    let (a, b) = {
        let (a, b) = (nx.abs(), ny.abs());
        if a >= b {
            (a, b)
        } else {
            (b, a)
        }
    };
    let t = d + (a + b) / 2.0;
    if t <= 0.0 {
        return 0.0;
    }
    if t >= a + b {
        return 1.0;
    }
    if b < 1e-12 {
        return (t / a).clamp(0.0, 1.0);
    }
    if t <= b {
        t * t / (2.0 * a * b)
    } else if t <= a {
        (t - b / 2.0) / a
    } else {
        let u = a + b - t;
        1.0 - u * u / (2.0 * a * b)
    }
}

/// Area of the unit square centred at `(cx, cy)` inside the convex polygon given by half-planes
/// `n · p ≤ d`, by clipping.
fn clipped_square_area(cx: f64, cy: f64, planes: &[([f64; 2], f64)]) -> f64 {
    let mut poly: Vec<[f64; 2]> =
        vec![[cx - 0.5, cy - 0.5], [cx + 0.5, cy - 0.5], [cx + 0.5, cy + 0.5], [cx - 0.5, cy + 0.5]];
    for &(n, d) in planes {
        let mut out = Vec::with_capacity(poly.len() + 2);
        for i in 0..poly.len() {
            let p = poly[i];
            let q = poly[(i + 1) % poly.len()];
            let fp = n[0] * p[0] + n[1] * p[1] - d;
            let fq = n[0] * q[0] + n[1] * q[1] - d;
            if fp <= 0.0 {
                out.push(p);
            }
            if (fp < 0.0 && fq > 0.0) || (fp > 0.0 && fq < 0.0) {
                let t = fp / (fp - fq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
        poly = out;
        if poly.len() < 3 {
            return 0.0;
        }
    }
    let mut area = 0.0;
    for i in 0..poly.len() {
        let p = poly[i];
        let q = poly[(i + 1) % poly.len()];
        area += p[0] * q[1] - q[0] * p[1];
    }
    (area / 2.0).abs()
}

/// Whether a layout point lies inside a protrusion.
fn in_bump(b: &LayoutBump, layout: &FaceLayout, p: [f64; 2]) -> bool {
    let (along, out) = match b.side {
        Side::Top => (p[0], -p[1]),
        Side::Bottom => (p[0], p[1] - layout.size_y_mm),
        Side::Left => (p[1], -p[0]),
        Side::Right => (p[1], p[0] - layout.size_x_mm),
    };
    let t = (along - b.along_mm) / (b.width_mm / 2.0);
    if t.abs() >= 1.0 || out < -1e-9 {
        return false;
    }
    out <= b.height_mm * (1.0 - t * t).sqrt()
}

fn bump_bbox_mm(b: &LayoutBump, layout: &FaceLayout) -> [f64; 4] {
    let (w, h) = (b.width_mm / 2.0, b.height_mm);
    // Include a little of the face so the seam between exact and supersampled coverage is smooth.
    let inner = 0.02;
    match b.side {
        Side::Top => [b.along_mm - w, -h, b.along_mm + w, inner],
        Side::Bottom => [b.along_mm - w, layout.size_y_mm - inner, b.along_mm + w, layout.size_y_mm + h],
        Side::Left => [-h, b.along_mm - w, inner, b.along_mm + w],
        Side::Right => [layout.size_x_mm - inner, b.along_mm - w, layout.size_x_mm + h, b.along_mm + w],
    }
}

/// Pixel bounding box (inclusive) of a layout-space box, clamped to the region.
fn px_box(
    t: &FaceTransform,
    lens: Option<&LensModel>,
    bb: [f64; 4],
    roi: &Roi,
) -> Option<(usize, usize, usize, usize)> {
    let corners = [[bb[0], bb[1]], [bb[2], bb[1]], [bb[2], bb[3]], [bb[0], bb[3]]].map(|c| {
        let q = t.image_from_layout(c);
        lens.map(|l| l.distort(q)).unwrap_or(q)
    });
    let xmin = corners.iter().map(|c| c[0]).fold(f64::INFINITY, f64::min).floor() - 1.0;
    let xmax = corners.iter().map(|c| c[0]).fold(f64::NEG_INFINITY, f64::max).ceil() + 1.0;
    let ymin = corners.iter().map(|c| c[1]).fold(f64::INFINITY, f64::min).floor() - 1.0;
    let ymax = corners.iter().map(|c| c[1]).fold(f64::NEG_INFINITY, f64::max).ceil() + 1.0;
    let (rx0, ry0) = (roi.x0 as f64, roi.y0 as f64);
    let (rx1, ry1) = ((roi.x0 + roi.width - 1) as f64, (roi.y0 + roi.height - 1) as f64);
    if xmax < rx0 || ymax < ry0 || xmin > rx1 || ymin > ry1 {
        return None;
    }
    Some((
        xmin.max(rx0) as usize - roi.x0,
        ymin.max(ry0) as usize - roi.y0,
        xmax.min(rx1) as usize - roi.x0,
        ymax.min(ry1) as usize - roi.y0,
    ))
}

/// A half-plane `n · p ≤ d`: unit normal `n` and offset `d`, image px.
type HalfPlane = ([f64; 2], f64);

/// The face's corners in image px (top-left, top-right, bottom-right, bottom-left) and the outward
/// half-planes `n · p ≤ d` of its four edges (top, right, bottom, left).
fn face_edges(t: &FaceTransform, l: &FaceLayout) -> ([[f64; 2]; 4], [HalfPlane; 4]) {
    let corners_mm = [[0.0, 0.0], [l.size_x_mm, 0.0], [l.size_x_mm, l.size_y_mm], [0.0, l.size_y_mm]];
    let corners = corners_mm.map(|c| t.image_from_layout(c));
    let planes = [0, 1, 2, 3].map(|i| {
        let a = corners[i];
        let b = corners[(i + 1) % 4];
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = dx.hypot(dy);
        // Corners run clockwise on screen (y down), so the outward normal is (dy, −dx).
        let n = [dy / len, -dx / len];
        (n, n[0] * a[0] + n[1] * a[1])
    });
    (corners, planes)
}

const SUPERSAMPLE: usize = 8;

/// Exact (outline, hole) and supersampled (protrusions, dust) coverage of every pixel of the
/// region of interest around the face.
pub fn coverage(scene: &FaceScene, cam: &CameraConfig) -> Coverage {
    let t = FaceTransform::new(scene, cam);
    let l = &scene.layout;
    let (corners, planes) = face_edges(&t, l);
    let sigma_px = cam.blur_sigma_um / cam.um_per_px;
    let mut extra_mm = l.bumps.iter().map(|b| b.height_mm).fold(0.0, f64::max);
    for d in &scene.dust {
        let bb = d.bbox_mm();
        extra_mm = extra_mm.max(-bb[0]).max(-bb[1]).max(bb[2] - l.size_x_mm).max(bb[3] - l.size_y_mm);
    }
    let margin = (4.0 * sigma_px).ceil() + 4.0 + extra_mm / t.mm_per_px * 1.1;
    let lens = scene.lens.filter(|l| !l.is_ideal());
    // Through a lens an edge bows: its image is bounded by points along it, not by the corners.
    let outline_px: Vec<[f64; 2]> = match &lens {
        None => corners.to_vec(),
        Some(lm) => (0..4)
            .flat_map(|i| {
                let (a, b) = (corners[i], corners[(i + 1) % 4]);
                (0..16).map(move |k| {
                    let f = k as f64 / 16.0;
                    [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
                })
            })
            .map(|q| lm.distort(q))
            .collect(),
    };
    let xmin = (outline_px.iter().map(|c| c[0]).fold(f64::INFINITY, f64::min) - margin).floor().max(0.0);
    let ymin = (outline_px.iter().map(|c| c[1]).fold(f64::INFINITY, f64::min) - margin).floor().max(0.0);
    let xmax = (outline_px.iter().map(|c| c[0]).fold(f64::NEG_INFINITY, f64::max) + margin)
        .ceil()
        .min(cam.width_px as f64 - 1.0);
    let ymax = (outline_px.iter().map(|c| c[1]).fold(f64::NEG_INFINITY, f64::max) + margin)
        .ceil()
        .min(cam.height_px as f64 - 1.0);
    let (x0, y0) = (xmin.max(0.0) as usize, ymin.max(0.0) as usize);
    let width = (xmax - xmin + 1.0).max(1.0) as usize;
    let height = (ymax - ymin + 1.0).max(1.0) as usize;

    let hole_true = t.image_from_layout(l.hole_centre_mm);
    let shift = scene.systematics.hole_shift_mm;
    let hole_c = [hole_true[0] + shift[0] / t.mm_per_px, hole_true[1] + shift[1] / t.mm_per_px];
    let hole_r = l.hole_d_mm / 2.0 / t.mm_per_px * (t.scale[0] * t.scale[1]).sqrt();
    // The tangent half-plane overestimates a convex disk by 1/(24 r) px² per boundary pixel on average.
    let curvature = 1.0 / (24.0 * hole_r.max(1.0));

    let mut outline = Roi::zeros(x0, y0, width, height);
    let mut hole = Roi::zeros(x0, y0, width, height);
    let ideal_px = lens.as_ref().map(|lm| {
        let (outline, hole) = (&mut outline, &mut hole);
        lens_coverage(lm, (x0, y0, width), &planes, (hole_c, hole_r, curvature), outline, hole)
    });
    if lens.is_none() {
        outline.data.par_chunks_mut(width).zip(hole.data.par_chunks_mut(width)).enumerate().for_each(
            |(j, (orow, hrow))| {
                let cy = (y0 + j) as f64;
                let mut near: Vec<([f64; 2], f64)> = Vec::with_capacity(4);
                for i in 0..width {
                    let cx = (x0 + i) as f64;
                    near.clear();
                    let mut outside = false;
                    for &(n, d) in &planes {
                        let s = n[0] * cx + n[1] * cy - d; // > 0 outside
                        if s >= HALF_DIAG {
                            outside = true;
                            break;
                        }
                        if s > -HALF_DIAG {
                            near.push((n, d));
                        }
                    }
                    orow[i] = if outside {
                        0.0
                    } else {
                        match near.len() {
                            0 => 1.0,
                            1 => {
                                let (n, d) = near[0];
                                halfplane_coverage(n[0], n[1], d - (n[0] * cx + n[1] * cy)) as f32
                            }
                            _ => clipped_square_area(cx, cy, &near) as f32,
                        }
                    };
                    let (dx, dy) = (cx - hole_c[0], cy - hole_c[1]);
                    let rho = dx.hypot(dy);
                    let dist = rho - hole_r;
                    hrow[i] = if dist >= HALF_DIAG {
                        0.0
                    } else if dist <= -HALF_DIAG {
                        1.0
                    } else {
                        halfplane_coverage(dx / rho, dy / rho, -dist - curvature) as f32
                    };
                }
            },
        );
    }
    // A sample of pixel (col, row) at image px q → layout mm: through the pixel's local inverse of
    // the lens, found once per pixel (`pixel_map`) and applied to each of its sub-samples.
    let pixel_map = |col: usize, row: usize| -> Option<([f64; 2], [[f64; 2]; 2])> {
        match (&lens, &ideal_px) {
            (Some(lm), Some(map)) => {
                let c = map[(row - y0) * width + (col - x0)];
                Some((c, inverse_jacobian(lm, c)))
            }
            _ => None,
        }
    };
    let to_layout = |col: usize, row: usize, local: &Option<([f64; 2], [[f64; 2]; 2])>, q: [f64; 2]| -> [f64; 2] {
        match local {
            Some((c, a)) => {
                let (dx, dy) = (q[0] - col as f64, q[1] - row as f64);
                t.layout_from_image([c[0] + a[0][0] * dx + a[0][1] * dy, c[1] + a[1][0] * dx + a[1][1] * dy])
            }
            None => t.layout_from_image(q),
        }
    };

    // Protrusions: supersample the union of face and bump inside each bump's box.
    for b in &l.bumps {
        if let Some((i0, j0, i1, j1)) = px_box(&t, lens.as_ref(), bump_bbox_mm(b, l), &outline) {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let local = pixel_map(x0 + i, y0 + j);
                    let frac = supersample(x0 + i, y0 + j, |q| {
                        let p = to_layout(x0 + i, y0 + j, &local, q);
                        in_bump(b, l, p) || (p[0] >= 0.0 && p[1] >= 0.0 && p[0] <= l.size_x_mm && p[1] <= l.size_y_mm)
                    });
                    let k = j * width + i;
                    outline.data[k] = outline.data[k].max(frac);
                }
            }
        }
    }

    let mut dust = Roi::zeros(x0, y0, width, height);
    let mut dust_level = Roi::zeros(x0, y0, width, height);
    for d in &scene.dust {
        if let Some((i0, j0, i1, j1)) = px_box(&t, lens.as_ref(), d.bbox_mm(), &dust) {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let local = pixel_map(x0 + i, y0 + j);
                    let frac = supersample(x0 + i, y0 + j, |q| d.contains(to_layout(x0 + i, y0 + j, &local, q)));
                    let k = j * width + i;
                    if frac > 0.0 {
                        dust.data[k] = (dust.data[k] + frac).min(1.0);
                        dust_level.data[k] = d.level() as f32;
                    }
                }
            }
        }
    }
    Coverage { outline, hole, dust, dust_level, ideal_px }
}

/// d ideal px / d image px at the ideal point `q`: the inverse of the lens's Jacobian.
pub(crate) fn inverse_jacobian(lens: &LensModel, q: [f64; 2]) -> [[f64; 2]; 2] {
    let j = lens.jacobian(q);
    let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
    [[j[1][1] / det, -j[0][1] / det], [-j[1][0] / det, j[0][0] / det]]
}

/// The outline and hole coverage of every pixel of the region through a lens. Each pixel's square
/// is carried into the ideal image by the lens's local inverse (its Jacobian at the pixel: over one
/// pixel the lens departs from that affine map by less than 1e-6 px), and the half-planes of the
/// edges and of the rim's tangent are brought into the pixel's own frame, so that the coverage is
/// computed in the distorted geometry, not resampled from an ideal image. Returns the ideal
/// position of every pixel centre.
fn lens_coverage(
    lens: &LensModel,
    (x0, y0, width): (usize, usize, usize),
    planes: &[HalfPlane; 4],
    (hole_c, hole_r, curvature): ([f64; 2], f64, f64),
    outline: &mut Roi,
    hole: &mut Roi,
) -> Vec<[f64; 2]> {
    let mut ideal = vec![[0.0f64; 2]; outline.data.len()];
    outline
        .data
        .par_chunks_mut(width)
        .zip(hole.data.par_chunks_mut(width))
        .zip(ideal.par_chunks_mut(width))
        .enumerate()
        .for_each(|(j, ((orow, hrow), irow))| {
            let cy = (y0 + j) as f64;
            let mut guess = lens.undistort([x0 as f64, cy]);
            let mut near: Vec<HalfPlane> = Vec::with_capacity(4);
            for i in 0..width {
                let c = [(x0 + i) as f64, cy];
                let q = lens.undistort_from(c, guess);
                guess = [q[0] + 1.0, q[1]];
                irow[i] = q;
                let a = inverse_jacobian(lens, q);
                // A half-plane n·p ≤ d of the ideal image, in the pixel's frame s (p = q + A s).
                let local = |n: [f64; 2], d: f64| -> HalfPlane {
                    let m = [a[0][0] * n[0] + a[1][0] * n[1], a[0][1] * n[0] + a[1][1] * n[1]];
                    let len = m[0].hypot(m[1]);
                    ([m[0] / len, m[1] / len], (d - (n[0] * q[0] + n[1] * q[1])) / len)
                };
                near.clear();
                let mut outside = false;
                for &(n, d) in planes {
                    let (m, off) = local(n, d);
                    if -off >= HALF_DIAG {
                        outside = true;
                        break;
                    }
                    if -off > -HALF_DIAG {
                        near.push((m, off));
                    }
                }
                orow[i] = if outside {
                    0.0
                } else {
                    match near.len() {
                        0 => 1.0,
                        1 => halfplane_coverage(near[0].0[0], near[0].0[1], near[0].1) as f32,
                        _ => clipped_square_area(0.0, 0.0, &near) as f32,
                    }
                };
                let (dx, dy) = (q[0] - hole_c[0], q[1] - hole_c[1]);
                let rho = dx.hypot(dy).max(1e-12);
                // Inside the rim: u·(p − q) ≤ r − ρ along the outward radial direction u.
                let (m, off) = local([dx / rho, dy / rho], hole_r - rho + dx / rho * q[0] + dy / rho * q[1]);
                let off = off - curvature;
                hrow[i] = if off <= -HALF_DIAG {
                    0.0
                } else if off >= HALF_DIAG {
                    1.0
                } else {
                    halfplane_coverage(m[0], m[1], off) as f32
                };
            }
        });
    ideal
}

fn supersample(col: usize, row: usize, inside: impl Fn([f64; 2]) -> bool) -> f32 {
    let mut n = 0;
    for sy in 0..SUPERSAMPLE {
        for sx in 0..SUPERSAMPLE {
            let q = [
                col as f64 - 0.5 + (sx as f64 + 0.5) / SUPERSAMPLE as f64,
                row as f64 - 0.5 + (sy as f64 + 0.5) / SUPERSAMPLE as f64,
            ];
            if inside(q) {
                n += 1;
            }
        }
    }
    n as f32 / (SUPERSAMPLE * SUPERSAMPLE) as f32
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
