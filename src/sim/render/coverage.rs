//! Step 1 of the renderer: the exact area coverage of every pixel of the region of interest by
//! the face rectangle minus the hole, with protrusions and dust supersampled; through the lens
//! when the camera has one.

use super::*;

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
pub(super) fn clipped_square_area(cx: f64, cy: f64, planes: &[([f64; 2], f64)]) -> f64 {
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
pub(super) fn in_bump(b: &LayoutBump, layout: &FaceLayout, p: [f64; 2]) -> bool {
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

pub(super) fn bump_bbox_mm(b: &LayoutBump, layout: &FaceLayout) -> [f64; 4] {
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
pub(super) fn px_box(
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
pub(super) type HalfPlane = ([f64; 2], f64);

/// The face's corners in image px (top-left, top-right, bottom-right, bottom-left) and the outward
/// half-planes `n · p ≤ d` of its four edges (top, right, bottom, left).
pub(super) fn face_edges(t: &FaceTransform, l: &FaceLayout) -> ([[f64; 2]; 4], [HalfPlane; 4]) {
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

pub(super) const SUPERSAMPLE: usize = 8;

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
pub(super) fn lens_coverage(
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

pub(super) fn supersample(col: usize, row: usize, inside: impl Fn([f64; 2]) -> bool) -> f32 {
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
