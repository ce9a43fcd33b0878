//! Sub-pixel edge points: the position where an intensity profile across an edge crosses the midpoint
//! between the local levels on its two sides.
//!
//! Profiles run along image rows (for edges closer to vertical) or columns (closer to horizontal),
//! straight through the pixel samples without interpolation. For a straight or circular edge blurred by a
//! symmetric point-spread function, the midpoint contour is the edge itself (for a circle: shifted by
//! σ²/2r, corrected by the caller), and a row or column cut crosses it exactly there, so the points are
//! unbiased; the linear interpolation between the two samples around the crossing is accurate because
//! the crossing is the profile's inflection point.

/// A float grey image of a region of the frame; `(x0, y0)` is its top-left pixel in the frame.
#[derive(Clone, Debug)]
pub struct GrayRoi {
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl GrayRoi {
    /// Value at frame pixel `(x, y)`, None outside the region.
    #[inline]
    pub fn get(&self, x: i64, y: i64) -> Option<f32> {
        let (lx, ly) = (x - self.x0 as i64, y - self.y0 as i64);
        if lx < 0 || ly < 0 || lx >= self.width as i64 || ly >= self.height as i64 {
            return None;
        }
        Some(self.data[ly as usize * self.width + lx as usize])
    }
}

/// Direction of a profile through the pixel grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    /// Along a row (x varies).
    Row,
    /// Along a column (y varies).
    Column,
}

/// One edge crossing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crossing {
    /// The crossing point in frame px.
    pub point: [f64; 2],
    /// Level difference between the bright and the dark side.
    pub contrast: f32,
    /// Distance between the 25 % and 75 % crossings, px along the profile.
    pub width_px: f64,
}

/// How profiles are read: `half_window` px either side of the predicted crossing, side levels from the
/// `n_level` samples at each end, profiles with less than `min_contrast` between them ignored.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProfileParams {
    pub half_window: usize,
    pub n_level: usize,
    pub min_contrast: f32,
}

/// Finds the midpoint crossing of a profile along `axis` at row/column `fixed`, around the
/// `predicted` coordinate. `dark_first` says whether the dark side lies at smaller coordinates.
pub fn crossing(
    img: &GrayRoi,
    axis: Axis,
    fixed: i64,
    predicted: f64,
    dark_first: bool,
    p: ProfileParams,
) -> Option<Crossing> {
    let ProfileParams { half_window, n_level, min_contrast } = p;
    let start = predicted.round() as i64 - half_window as i64;
    let len = 2 * half_window + 1;
    let mut v: Vec<f32> = Vec::with_capacity(len);
    // Samples of the window before the region begins (a face close to the frame's border).
    let mut lead = 0usize;
    for k in 0..len as i64 {
        let c = start + k;
        let s = match axis {
            Axis::Row => img.get(c, fixed),
            Axis::Column => img.get(fixed, c),
        };
        match s {
            Some(s) => v.push(s),
            None if v.is_empty() => lead += 1,
            None => break,
        }
    }
    if v.len() < len {
        return truncated_crossing(v, start + lead as i64, predicted, axis, fixed, dark_first, p);
    }
    if !dark_first {
        v.reverse();
    }
    let n = n_level.min(len / 3).max(1);
    let dark = v[..n].iter().sum::<f32>() / n as f32;
    let bright = v[len - n..].iter().sum::<f32>() / n as f32;
    let contrast = bright - dark;
    if contrast < min_contrast {
        return None;
    }
    let level = |f: f32| dark + f * contrast;
    let centre = half_window as f64;
    let cross = |l: f32| -> Option<f64> {
        // The crossing (from dark to bright) nearest the window centre.
        let mut best: Option<f64> = None;
        for k in 0..len - 1 {
            if v[k] < l && v[k + 1] >= l {
                let t = k as f64 + refine(&v, k, l);
                if best.is_none_or(|b| (t - centre).abs() < (b - centre).abs()) {
                    best = Some(t);
                }
            }
        }
        best
    };
    let t = cross(level(0.5))?;
    let width_px = match (cross(level(0.25)), cross(level(0.75))) {
        (Some(a), Some(b)) => (b - a).abs(),
        _ => f64::NAN,
    };
    let idx = if dark_first { t } else { (len - 1) as f64 - t };
    let along = start as f64 + idx;
    let point = match axis {
        Axis::Row => [along, fixed as f64],
        Axis::Column => [fixed as f64, along],
    };
    Some(Crossing { point, contrast, width_px })
}

/// The crossing of a profile that the region's border cuts short (`v` starts at coordinate `first`):
/// the side levels cannot be read at the window's ends, so a blurred step
/// `dark + contrast · Φ((t − t0)/σ)` is fitted to the samples there are (Levenberg–Marquardt on the
/// four parameters). Symmetric like the level crossing, so unbiased for a symmetric point-spread
/// function. At least 2 px beyond the predicted crossing and 3 px more on the other side are needed.
fn truncated_crossing(
    v: Vec<f32>,
    first: i64,
    predicted: f64,
    axis: Axis,
    fixed: i64,
    dark_first: bool,
    p: ProfileParams,
) -> Option<Crossing> {
    let (before, after) = (predicted - first as f64, (first + v.len() as i64 - 1) as f64 - predicted);
    if before.min(after) < 2.0 || before.max(after) < p.half_window as f64 / 2.0 + 3.0 {
        return None;
    }
    let t: Vec<f64> = (0..v.len()).map(|k| (first + k as i64) as f64).collect();
    let y: Vec<f64> = v.iter().map(|&s| s as f64).collect();
    let n = p.n_level.min(v.len() / 3).max(1);
    let end_lo = y[..n].iter().sum::<f64>() / n as f64;
    let end_hi = y[y.len() - n..].iter().sum::<f64>() / n as f64;
    let (dark0, bright0) = if dark_first { (end_lo, end_hi) } else { (end_hi, end_lo) };
    // Parameters: dark level, signed contrast along the profile, position, σ.
    let sign = if dark_first { 1.0 } else { -1.0 };
    let mut q = [if dark_first { dark0 } else { bright0 }, sign * (bright0 - dark0), predicted, 1.5];
    let model = |q: &[f64; 4], x: f64| {
        let z = (x - q[2]) / q[3];
        (q[0] + q[1] * phi(z), z)
    };
    let cost = |q: &[f64; 4]| t.iter().zip(&y).map(|(&x, &yv)| (model(q, x).0 - yv).powi(2)).sum::<f64>();
    let mut lambda = 1e-3;
    let mut c = cost(&q);
    for _ in 0..60 {
        let mut jtj = nalgebra::Matrix4::<f64>::zeros();
        let mut jtr = nalgebra::Vector4::<f64>::zeros();
        for (&x, &yv) in t.iter().zip(&y) {
            let (f, z) = model(&q, x);
            let g = (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt();
            let j = nalgebra::Vector4::new(1.0, phi(z), -q[1] * g / q[3], -q[1] * g * z / q[3]);
            jtj += j * j.transpose();
            jtr += j * (yv - f);
        }
        let mut damped = jtj;
        for k in 0..4 {
            damped[(k, k)] *= 1.0 + lambda;
        }
        let Some(step) = damped.lu().solve(&jtr) else { break };
        let trial = [q[0] + step[0], q[1] + step[1], q[2] + step[2], (q[3] + step[3]).clamp(0.3, 20.0)];
        let ct = cost(&trial);
        if ct < c {
            let small = step[2].abs() < 1e-6;
            q = trial;
            c = ct;
            lambda = (lambda / 3.0).max(1e-9);
            if small {
                break;
            }
        } else {
            lambda *= 4.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    let contrast = (q[1] * sign) as f32;
    if contrast < p.min_contrast || (q[2] - predicted).abs() > p.half_window as f64 || !q[3].is_finite() {
        return None;
    }
    let point = match axis {
        Axis::Row => [q[2], fixed as f64],
        Axis::Column => [fixed as f64, q[2]],
    };
    Some(Crossing { point, contrast, width_px: 2.0 * 0.674_49 * q[3] })
}

/// The standard normal distribution function (Abramowitz–Stegun 7.1.26 for erf, |error| < 1.5e-7).
fn phi(z: f64) -> f64 {
    let x = z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let e = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t + 0.254_829_592)
            * t
            * (-x * x).exp();
    0.5 * (1.0 + if x >= 0.0 { e } else { -e })
}

/// Sub-sample position in `[0, 1]` after sample `k` where the profile reaches `level`: linear between
/// `v[k]` and `v[k + 1]`, refined on the cubic through the four samples around them when they exist.
fn refine(v: &[f32], k: usize, level: f32) -> f64 {
    let (a, b) = (v[k] as f64, v[k + 1] as f64);
    let l = level as f64;
    let mut t = (l - a) / (b - a);
    if k == 0 || k + 2 >= v.len() {
        return t;
    }
    let (p0, p3) = (v[k - 1] as f64, v[k + 2] as f64);
    // Lagrange cubic through (−1, p0), (0, a), (1, b), (2, p3).
    let c0 = a;
    let c1 = -p0 / 3.0 - a / 2.0 + b - p3 / 6.0;
    let c2 = p0 / 2.0 - a + b / 2.0;
    let c3 = -p0 / 6.0 + a / 2.0 - b / 2.0 + p3 / 6.0;
    for _ in 0..4 {
        let f = ((c3 * t + c2) * t + c1) * t + c0 - l;
        let df = (3.0 * c3 * t + 2.0 * c2) * t + c1;
        if df.abs() < 1e-9 {
            break;
        }
        t = (t - f / df).clamp(0.0, 1.0);
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: ProfileParams = ProfileParams { half_window: 12, n_level: 3, min_contrast: 20.0 };

    fn erf_edge(x_edge: f64, sigma: f64) -> GrayRoi {
        // Area-integrated blurred step along x, constant along y.
        let (w, h) = (40usize, 3usize);
        let erf = |x: f64| {
            // Abramowitz–Stegun 7.1.26, |error| < 1.5e-7.
            let t = 1.0 / (1.0 + 0.3275911 * x.abs());
            let y = 1.0
                - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592)
                    * t
                    * (-x * x).exp();
            if x >= 0.0 {
                y
            } else {
                -y
            }
        };
        let phi = |x: f64| 0.5 * (1.0 + erf(x / (sigma * std::f64::consts::SQRT_2)));
        let data = (0..w * h)
            .map(|k| {
                let x = (k % w) as f64;
                // Average over the pixel by Simpson's rule.
                let v = (phi(x - 0.5 - x_edge) + 4.0 * phi(x - x_edge) + phi(x + 0.5 - x_edge)) / 6.0;
                (10.0 + 190.0 * v) as f32
            })
            .collect();
        GrayRoi { x0: 0, y0: 0, width: w, height: h, data }
    }

    #[test]
    fn a_profile_cut_short_by_the_border_is_fitted_to_hundredths() {
        // The edge 4.3 px from the region's start: the window (12 px either side) loses 8 px of its
        // dark side. σ = 2 px, as at the station's blur.
        for (x_edge, dark_first) in [(4.3, true), (6.8, true), (3.6, true)] {
            let img = erf_edge(x_edge, 2.0);
            let c = crossing(&img, Axis::Row, 1, x_edge.round(), dark_first, P).expect("fitted");
            assert!((c.point[0] - x_edge).abs() < 0.02, "edge {x_edge}: {:?}", c.point);
            assert!((c.contrast - 190.0).abs() < 3.0, "{}", c.contrast);
        }
        // Cut on the bright side: the same edge seen from the other end of a mirrored region.
        let img = erf_edge(40.0 - 1.0 - 4.3, 2.0);
        let mut mirrored = img.clone();
        for y in 0..img.height {
            for x in 0..img.width {
                mirrored.data[y * img.width + x] = img.data[y * img.width + (img.width - 1 - x)];
            }
        }
        let c = crossing(&mirrored, Axis::Row, 1, 4.0, false, P).expect("fitted");
        assert!((c.point[0] - 4.3).abs() < 0.02, "{:?}", c.point);
        // Less than 2 px left beyond the edge: no crossing rather than a guess.
        let img = erf_edge(1.4, 2.0);
        assert!(crossing(&img, Axis::Row, 1, 1.0, true, P).is_none());
    }

    #[test]
    fn crossing_locates_blurred_edge_to_hundredths() {
        for &x_edge in &[19.0, 19.25, 19.5, 19.8] {
            for &sigma in &[0.8, 1.2, 3.0] {
                let img = erf_edge(x_edge, sigma);
                let c = crossing(&img, Axis::Row, 1, 19.0, true, P).unwrap();
                // Below one pixel of blur the profile is nearly a step and the cubic is less exact.
                let tol = if sigma < 1.0 { 0.015 } else { 0.01 };
                assert!((c.point[0] - x_edge).abs() < tol, "edge {x_edge} sigma {sigma}: {:?}", c.point);
                assert!((c.width_px - 1.349 * sigma).abs() < 0.25 + 0.1 * sigma, "width {}", c.width_px);
                // Reading the same edge from the other side.
                let mut flipped = img.clone();
                flipped.data.iter_mut().for_each(|v| *v = 210.0 - *v);
                let c2 = crossing(&flipped, Axis::Row, 1, 19.0, false, P).unwrap();
                assert!((c2.point[0] - x_edge).abs() < tol);
            }
        }
    }

    #[test]
    fn low_contrast_or_outside_gives_none() {
        let img = erf_edge(19.0, 1.0);
        assert!(crossing(&img, Axis::Row, 1, 19.0, true, ProfileParams { min_contrast: 500.0, ..P }).is_none());
        assert!(crossing(&img, Axis::Row, 1, 35.0, true, P).is_none());
    }
}
