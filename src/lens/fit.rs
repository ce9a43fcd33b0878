//! The lens fit: a flat chessboard plate lying in the measurement plane, imaged in several positions
//! and angles, gives the lens model and the scale in that plane.
//!
//! Each corner of the plate is at a known point `P = (i, j) · square_mm` of the plate. Through the
//! lens it images at `distort(R(θ) P / s + t)`: one rotation `θ` and shift `t` (ideal px) per
//! image, one scale `s` (mm per ideal px) and one [`LensModel`] for all. Levenberg–Marquardt on
//! the corners' image positions (nalgebra), from a start with no distortion and a similarity per
//! image. A plate that lies in the measurement plane cannot tell the focal length from the
//! distance, so there is none (see the module documentation of [`crate::lens`]).
//!
//! An image whose corners do not agree with the others (a plate that was moved while the shutter
//! was open, a wrong `targets.csv` line) is refused after the first fit and the fit is made again.

use super::LensModel;
use nalgebra::{DMatrix, DVector};

/// The corners found in one image: row-major over the inner corners, `cols` per row.
#[derive(Clone, Debug)]
pub struct PlateView {
    pub name: String,
    /// Inner corners per row and per column.
    pub cols: usize,
    pub rows: usize,
    pub square_mm: f64,
    pub corners_px: Vec<[f64; 2]>,
}

/// How far a plate lies tilted out of the measurement plane, degrees: the best affine map from
/// the board's corners (mm) to the image (px) scales the board by its singular values, and a plate
/// tilted by θ is foreshortened by cos θ across the tilt's axis (a flat plate, even through a
/// distorting lens, scales within a percent or two alike in every direction).
pub fn plate_tilt_deg(v: &PlateView) -> f64 {
    let n = v.corners_px.len();
    if n < 3 || v.cols == 0 {
        return 0.0;
    }
    // Least squares [x y] = A [u v 1] over the corners.
    let mut m = nalgebra::DMatrix::<f64>::zeros(n, 3);
    let mut b = nalgebra::DMatrix::<f64>::zeros(n, 2);
    for (k, c) in v.corners_px.iter().enumerate() {
        let (u, w) = ((k % v.cols) as f64 * v.square_mm, (k / v.cols) as f64 * v.square_mm);
        m[(k, 0)] = u;
        m[(k, 1)] = w;
        m[(k, 2)] = 1.0;
        b[(k, 0)] = c[0];
        b[(k, 1)] = c[1];
    }
    let Ok(sol) = m.svd(true, true).solve(&b, 1e-12) else { return 0.0 };
    let a = nalgebra::Matrix2::new(sol[(0, 0)], sol[(1, 0)], sol[(0, 1)], sol[(1, 1)]);
    let sv = a.singular_values();
    let (hi, lo) = (sv[0].max(sv[1]), sv[0].min(sv[1]));
    if hi <= 0.0 {
        return 0.0;
    }
    (lo / hi).clamp(0.0, 1.0).acos().to_degrees()
}

/// What the fit found.
#[derive(Clone, Debug)]
pub struct PlateFit {
    pub lens: LensModel,
    /// mm per (ideal) px in the plane: 1000 / µm per px.
    pub mm_per_px: f64,
    pub rms_px: f64,
    pub worst_px: f64,
    pub worst_image: String,
    pub corners: usize,
    /// Images used, and those refused after the first fit (name, why).
    pub used: Vec<String>,
    pub refused: Vec<(String, String)>,
    /// Per used image: rotation (rad) and shift (ideal px).
    pub poses: Vec<[f64; 3]>,
}

#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("{0} usable plate images; the lens fit needs at least 3")]
    TooFew(usize),
    #[error("the lens fit did not converge (the plate images may not cover the frame)")]
    Diverged,
}

/// The plate point of corner `k` of `v`, mm.
fn plate_point(v: &PlateView, k: usize) -> [f64; 2] {
    [(k % v.cols) as f64 * v.square_mm, (k / v.cols) as f64 * v.square_mm]
}

/// A similarity `u = [a −b; b a] P + t` fitted to `v`'s corners by least squares, after making the
/// corner order proper (a detector may number a plate's corners mirrored): (θ, mm per px, t).
fn similarity(v: &mut PlateView) -> Option<(f64, f64, [f64; 2])> {
    // Mirrored numbering: the affine map from plate to image has a negative determinant.
    let affine_det = {
        let n = v.corners_px.len() as f64;
        let (mut sp, mut su) = ([0.0; 2], [0.0; 2]);
        for (k, u) in v.corners_px.iter().enumerate() {
            let p = plate_point(v, k);
            sp = [sp[0] + p[0] / n, sp[1] + p[1] / n];
            su = [su[0] + u[0] / n, su[1] + u[1] / n];
        }
        let mut m = nalgebra::Matrix2::<f64>::zeros(); // Σ du dpᵀ
        let mut pp = nalgebra::Matrix2::<f64>::zeros();
        for (k, u) in v.corners_px.iter().enumerate() {
            let p = plate_point(v, k);
            let (dp, du) = (
                nalgebra::Vector2::new(p[0] - sp[0], p[1] - sp[1]),
                nalgebra::Vector2::new(u[0] - su[0], u[1] - su[1]),
            );
            m += du * dp.transpose();
            pp += dp * dp.transpose();
        }
        (m * pp.try_inverse()?).determinant()
    };
    if affine_det < 0.0 {
        let (cols, rows) = (v.cols, v.rows);
        let old = v.corners_px.clone();
        for j in 0..rows {
            for i in 0..cols {
                v.corners_px[j * cols + i] = old[j * cols + (cols - 1 - i)];
            }
        }
    }
    // Linear least squares in (a, b, tx, ty).
    let n = v.corners_px.len();
    let mut a = DMatrix::<f64>::zeros(2 * n, 4);
    let mut y = DVector::<f64>::zeros(2 * n);
    for (k, u) in v.corners_px.iter().enumerate() {
        let p = plate_point(v, k);
        a[(2 * k, 0)] = p[0];
        a[(2 * k, 1)] = -p[1];
        a[(2 * k, 2)] = 1.0;
        a[(2 * k + 1, 0)] = p[1];
        a[(2 * k + 1, 1)] = p[0];
        a[(2 * k + 1, 3)] = 1.0;
        y[2 * k] = u[0];
        y[2 * k + 1] = u[1];
    }
    let x = a.svd(true, true).solve(&y, 1e-12).ok()?;
    let scale_px_per_mm = x[0].hypot(x[1]);
    (scale_px_per_mm > 0.0).then(|| (x[1].atan2(x[0]), 1.0 / scale_px_per_mm, [x[2], x[3]]))
}

/// Parameters: [cx, cy, k1, k2, p1, p2, mm_per_px, then θ, tx, ty per image].
const GLOBAL: usize = 7;

fn lens_of(p: &DVector<f64>, radius_px: f64) -> LensModel {
    LensModel { centre_px: [p[0], p[1]], radius_px, k1: p[2], k2: p[3], p1: p[4], p2: p[5] }
}

fn residuals(p: &DVector<f64>, views: &[PlateView], radius_px: f64, out: &mut DVector<f64>) {
    let lens = lens_of(p, radius_px);
    let s = p[6];
    let mut r = 0;
    for (i, v) in views.iter().enumerate() {
        let (th, tx, ty) = (p[GLOBAL + 3 * i], p[GLOBAL + 3 * i + 1], p[GLOBAL + 3 * i + 2]);
        let (sn, cs) = th.sin_cos();
        for (k, u) in v.corners_px.iter().enumerate() {
            let q = plate_point(v, k);
            let ideal = [(cs * q[0] - sn * q[1]) / s + tx, (sn * q[0] + cs * q[1]) / s + ty];
            let d = lens.distort(ideal);
            out[r] = d[0] - u[0];
            out[r + 1] = d[1] - u[1];
            r += 2;
        }
    }
}

/// Levenberg–Marquardt from `p`; returns the parameters and the residuals.
fn solve(mut p: DVector<f64>, views: &[PlateView], radius_px: f64) -> Result<(DVector<f64>, DVector<f64>), FitError> {
    let m: usize = views.iter().map(|v| 2 * v.corners_px.len()).sum();
    let n = p.len();
    let mut r = DVector::<f64>::zeros(m);
    residuals(&p, views, radius_px, &mut r);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let steps: Vec<f64> = (0..n)
        .map(|k| match k {
            0 | 1 => 1e-3,
            2..=5 => 1e-7,
            6 => p[6] * 1e-7,
            _ if (k - GLOBAL).is_multiple_of(3) => 1e-7,
            _ => 1e-3,
        })
        .collect();
    let mut j = DMatrix::<f64>::zeros(m, n);
    let (mut ra, mut rb) = (DVector::<f64>::zeros(m), DVector::<f64>::zeros(m));
    for _ in 0..100 {
        for k in 0..n {
            let mut a = p.clone();
            let mut b = p.clone();
            a[k] -= steps[k];
            b[k] += steps[k];
            residuals(&a, views, radius_px, &mut ra);
            residuals(&b, views, radius_px, &mut rb);
            j.set_column(k, &((&rb - &ra) / (2.0 * steps[k])));
        }
        let jt = j.transpose();
        let jtj = &jt * &j;
        let g = &jt * &r;
        let mut improved = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for d in 0..n {
                a[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = chol.solve(&(-&g));
            let trial = &p + &delta;
            let mut rt = DVector::<f64>::zeros(m);
            residuals(&trial, views, radius_px, &mut rt);
            let c = rt.norm_squared();
            if c.is_finite() && c < cost {
                let gain = (cost - c) / cost.max(1e-300);
                p = trial;
                r = rt;
                cost = c;
                lambda = (lambda / 3.0).max(1e-12);
                improved = true;
                if gain < 1e-12 {
                    return Ok((p, r));
                }
                break;
            }
            lambda *= 8.0;
        }
        if !improved {
            break;
        }
    }
    if !cost.is_finite() {
        return Err(FitError::Diverged);
    }
    Ok((p, r))
}

/// Fits the lens of a `width` × `height` frame to plate views (at least 3).
pub fn fit_plate(views: Vec<PlateView>, width_px: usize, height_px: usize) -> Result<PlateFit, FitError> {
    let mut views = views;
    let mut refused = Vec::new();
    let mut starts = Vec::new();
    let mut kept = Vec::new();
    for mut v in views.drain(..) {
        match similarity(&mut v) {
            Some(s) => {
                starts.push(s);
                kept.push(v);
            }
            None => refused.push((v.name.clone(), "its corners do not span a plane".to_string())),
        }
    }
    let mut views = kept;
    let ideal = LensModel::ideal(width_px, height_px);
    loop {
        if views.len() < 3 {
            return Err(FitError::TooFew(views.len()));
        }
        let mut scales: Vec<f64> = starts.iter().map(|s| s.1).collect();
        scales.sort_by(f64::total_cmp);
        let mut p = DVector::<f64>::zeros(GLOBAL + 3 * views.len());
        p[0] = ideal.centre_px[0];
        p[1] = ideal.centre_px[1];
        p[6] = scales[scales.len() / 2];
        for (i, s) in starts.iter().enumerate() {
            p[GLOBAL + 3 * i] = s.0;
            p[GLOBAL + 3 * i + 1] = s.2[0];
            p[GLOBAL + 3 * i + 2] = s.2[1];
        }
        let (p, r) = solve(p, &views, ideal.radius_px)?;
        // Per image: the corners' rms; an image far off the others is refused and the fit made again.
        let mut offset = 0;
        let per_image: Vec<f64> = views
            .iter()
            .map(|v| {
                let n = v.corners_px.len();
                let ss: f64 = (0..n).map(|k| r[offset + 2 * k].powi(2) + r[offset + 2 * k + 1].powi(2)).sum();
                offset += 2 * n;
                (ss / n as f64).sqrt()
            })
            .collect();
        let mut sorted = per_image.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let limit = (4.0 * median).max(0.5);
        if let Some((worst, &rms)) =
            per_image.iter().enumerate().filter(|(_, &e)| e > limit).max_by(|a, b| a.1.total_cmp(b.1))
        {
            refused.push((
                views[worst].name.clone(),
                format!("its corners do not fit the other images (rms {rms:.2} px, others {median:.2} px)"),
            ));
            views.remove(worst);
            starts.remove(worst);
            continue;
        }
        let corners = r.len() / 2;
        let (mut worst_px, mut worst_image) = (0.0, String::new());
        let mut offset = 0;
        for v in &views {
            for k in 0..v.corners_px.len() {
                let e = r[offset + 2 * k].hypot(r[offset + 2 * k + 1]);
                if e > worst_px {
                    worst_px = e;
                    worst_image = v.name.clone();
                }
            }
            offset += 2 * v.corners_px.len();
        }
        let rms_px = (r.norm_squared() / corners as f64).sqrt();
        let poses =
            (0..views.len()).map(|i| [p[GLOBAL + 3 * i], p[GLOBAL + 3 * i + 1], p[GLOBAL + 3 * i + 2]]).collect();
        return Ok(PlateFit {
            lens: lens_of(&p, ideal.radius_px),
            mm_per_px: p[6],
            rms_px,
            worst_px,
            worst_image,
            corners,
            used: views.iter().map(|v| v.name.clone()).collect(),
            refused,
            poses,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Corners of a 13 × 9 inner-corner plate of 3 mm squares through `lens`, at `mm_per_px`.
    fn view(lens: &LensModel, mm_per_px: f64, theta: f64, t: [f64; 2], name: &str, mirrored: bool) -> PlateView {
        let (cols, rows) = (13, 9);
        let (sn, cs) = theta.sin_cos();
        let mut corners_px = Vec::new();
        for j in 0..rows {
            for i in 0..cols {
                let ii = if mirrored { cols - 1 - i } else { i };
                let q = [ii as f64 * 3.0, j as f64 * 3.0];
                let ideal = [(cs * q[0] - sn * q[1]) / mm_per_px + t[0], (sn * q[0] + cs * q[1]) / mm_per_px + t[1]];
                corners_px.push(lens.distort(ideal));
            }
        }
        PlateView { name: name.into(), cols, rows, square_mm: 3.0, corners_px }
    }

    #[test]
    fn a_known_lens_is_found_again_from_exact_corners() {
        let truth = LensModel {
            centre_px: [1660.0, 1190.0],
            radius_px: 2040.0,
            k1: -0.0042,
            k2: -0.0008,
            p1: 1.5e-4,
            p2: -1e-4,
        };
        let s = 0.015;
        let views = vec![
            view(&truth, s, 0.02, [300.0, 250.0], "a", false),
            view(&truth, s, -0.15, [450.0, 500.0], "b", true),
            view(&truth, s, 0.2, [200.0, 150.0], "c", false),
            view(&truth, s, 0.05, [700.0, 700.0], "d", false),
            view(&truth, s, -0.05, [100.0, 650.0], "e", false),
        ];
        let f = fit_plate(views, 3264, 2448).unwrap();
        assert!(f.rms_px < 1e-4, "{}", f.rms_px);
        assert!((f.mm_per_px - s).abs() < 1e-9, "{}", f.mm_per_px);
        // The model agrees with the truth everywhere on the frame to a thousandth of a pixel.
        for p in [[0.0, 0.0], [3263.0, 2447.0], [1631.0, 1223.0], [3263.0, 0.0]] {
            let (a, b) = (f.lens.distort(p), truth.distort(p));
            assert!((a[0] - b[0]).hypot(a[1] - b[1]) < 1e-3, "{p:?}: {a:?} vs {b:?}");
        }
        assert!(f.refused.is_empty());
    }

    #[test]
    fn an_image_that_does_not_fit_is_refused_and_the_fit_goes_on() {
        let truth = LensModel { centre_px: [1631.5, 1223.5], radius_px: 2040.0, k1: -0.005, k2: 0.0, p1: 0.0, p2: 0.0 };
        let mut views: Vec<PlateView> = (0..5)
            .map(|i| view(&truth, 0.015, 0.05 * i as f64, [200.0 + 100.0 * i as f64, 300.0], &format!("v{i}"), false))
            .collect();
        // A plate that moved during the exposure: every other row half a pixel off.
        for (k, c) in views[2].corners_px.iter_mut().enumerate() {
            if (k / 13) % 2 == 1 {
                c[0] += 3.0;
            }
        }
        let f = fit_plate(views, 3264, 2448).unwrap();
        assert_eq!(f.refused.len(), 1, "{:?}", f.refused);
        assert_eq!(f.refused[0].0, "v2");
        assert!(f.rms_px < 1e-3);
        assert!(matches!(fit_plate(vec![], 3264, 2448), Err(FitError::TooFew(0))));
    }

    #[test]
    fn a_plate_foreshortened_by_the_cosine_of_23_degrees_reads_23_degrees() {
        // 9 × 6 corners of 25 mm at 4 px/mm, the rows foreshortened by cos 23° (a tilt about x).
        let c = 23f64.to_radians().cos();
        let corners = (0..54).map(|k| [100.0 + (k % 9) as f64 * 100.0, 80.0 + (k / 9) as f64 * 100.0 * c]).collect();
        let v = PlateView { name: "left03.jpg".into(), cols: 9, rows: 6, square_mm: 25.0, corners_px: corners };
        assert!((plate_tilt_deg(&v) - 23.0).abs() < 1e-6, "{}", plate_tilt_deg(&v));
        // Turned in the plane by 30° and flat: no tilt.
        let (s30, c30) = 30f64.to_radians().sin_cos();
        let corners = (0..54)
            .map(|k| {
                let (u, w) = ((k % 9) as f64 * 100.0, (k / 9) as f64 * 100.0);
                [500.0 + c30 * u - s30 * w, 300.0 + s30 * u + c30 * w]
            })
            .collect();
        let v = PlateView { corners_px: corners, ..v };
        assert!(plate_tilt_deg(&v) < 1e-3, "{}", plate_tilt_deg(&v));
    }
}
