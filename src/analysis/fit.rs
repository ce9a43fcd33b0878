//! Least-squares geometry: straight lines (total least squares) and circles (geometric fit, Gauss–
//! Newton from an algebraic start), each with robust rejection of outlying points. Pure functions over
//! point lists in image pixels.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// A straight line through `point` with unit direction `dir` (image px).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Line {
    pub point: [f64; 2],
    pub dir: [f64; 2],
}

impl Line {
    /// From the Hough normal form `x cos θ + y sin θ = ρ`.
    pub fn from_hough(rho: f64, theta: f64) -> Self {
        let (s, c) = theta.sin_cos();
        Line { point: [rho * c, rho * s], dir: [-s, c] }
    }

    /// Signed distance of `p` from the line, positive on the side of the normal `n = (−dir.y, dir.x)`.
    pub fn signed_distance(&self, p: [f64; 2]) -> f64 {
        -self.dir[1] * (p[0] - self.point[0]) + self.dir[0] * (p[1] - self.point[1])
    }

    /// Coordinate of the foot of `p` along the line.
    pub fn along(&self, p: [f64; 2]) -> f64 {
        self.dir[0] * (p[0] - self.point[0]) + self.dir[1] * (p[1] - self.point[1])
    }

    pub fn at(&self, t: f64) -> [f64; 2] {
        [self.point[0] + t * self.dir[0], self.point[1] + t * self.dir[1]]
    }

    /// x where the line crosses the row `y` (None for horizontal lines).
    pub fn x_at_y(&self, y: f64) -> Option<f64> {
        (self.dir[1].abs() > 1e-9).then(|| self.point[0] + (y - self.point[1]) * self.dir[0] / self.dir[1])
    }

    /// y where the line crosses the column `x` (None for vertical lines).
    pub fn y_at_x(&self, x: f64) -> Option<f64> {
        (self.dir[0].abs() > 1e-9).then(|| self.point[1] + (x - self.point[0]) * self.dir[1] / self.dir[0])
    }

    /// Intersection with another line (None when parallel).
    pub fn intersect(&self, o: &Line) -> Option<[f64; 2]> {
        let det = self.dir[0] * o.dir[1] - self.dir[1] * o.dir[0];
        if det.abs() < 1e-12 {
            return None;
        }
        let (dx, dy) = (o.point[0] - self.point[0], o.point[1] - self.point[1]);
        let t = (dx * o.dir[1] - dy * o.dir[0]) / det;
        Some(self.at(t))
    }
}

/// A circle in image px.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    pub centre: [f64; 2],
    pub r: f64,
}

/// Result of a fit: the model, the RMS residual of the kept points and how many were kept / rejected.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fit<T> {
    pub model: T,
    pub rms_px: f64,
    pub used: usize,
    pub rejected: usize,
}

/// Total-least-squares line through points (None for fewer than two distinct points).
pub fn fit_line(points: &[[f64; 2]]) -> Option<Line> {
    if points.len() < 2 {
        return None;
    }
    let n = points.len() as f64;
    let mx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let my = points.iter().map(|p| p[1]).sum::<f64>() / n;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    if sxx + syy < 1e-18 {
        return None;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    Some(Line { point: [mx, my], dir: [angle.cos(), angle.sin()] })
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    v[mid]
}

/// Robust scale of residuals: 1.4826 × median absolute residual.
fn robust_sigma(residuals: &[f64]) -> f64 {
    let mut a: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
    1.4826 * median(&mut a)
}

/// Line fit that drops points further than `k` robust sigmas (at least `floor_px`) and refits. The first
/// residuals are taken against `prior` when given (for example a Hough line), else against a plain fit
/// with a tighter first cut, so that a long outlying span cannot hide by tilting the first fit.
pub fn fit_line_robust(points: &[[f64; 2]], prior: Option<Line>, k: f64, floor_px: f64) -> Option<Fit<Line>> {
    let mut line = match prior {
        Some(l) => l,
        None => fit_line(points)?,
    };
    let mut kept: Vec<[f64; 2]> = points.to_vec();
    for round in 0..8 {
        let res: Vec<f64> = points.iter().map(|p| line.signed_distance(*p)).collect();
        let k_round = if round == 0 && prior.is_none() { k.min(2.0) } else { k };
        let centre = if round == 0 && prior.is_some() { median(&mut res.clone()) } else { 0.0 };
        let spread: Vec<f64> = res.iter().map(|r| r - centre).collect();
        let tol = (k_round * robust_sigma(&spread)).max(floor_px);
        let next: Vec<[f64; 2]> = points.iter().zip(&spread).filter(|(_, r)| r.abs() <= tol).map(|(p, _)| *p).collect();
        if next.len() < 2 {
            break;
        }
        let same = next == kept;
        kept = next;
        line = fit_line(&kept)?;
        if same && round > 0 {
            break;
        }
    }
    let rms = (kept.iter().map(|p| line.signed_distance(*p).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
    Some(Fit { model: line, rms_px: rms, used: kept.len(), rejected: points.len() - kept.len() })
}

/// Algebraic (Kåsa) circle fit: least squares of `x² + y² + D x + E y + F = 0`.
pub fn fit_circle_algebraic(points: &[[f64; 2]]) -> Option<Circle> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let (mx, my) = (points.iter().map(|p| p[0]).sum::<f64>() / n, points.iter().map(|p| p[1]).sum::<f64>() / n);
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::<f64>::zeros();
    for p in points {
        let (x, y) = (p[0] - mx, p[1] - my);
        let row = Vector3::new(x, y, 1.0);
        a += row * row.transpose();
        b -= row * (x * x + y * y);
    }
    let sol = a.lu().solve(&b)?;
    let (cx, cy) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cx * cx + cy * cy - sol[2];
    (r2 > 0.0).then(|| Circle { centre: [cx + mx, cy + my], r: r2.sqrt() })
}

/// Geometric circle fit: minimises Σ (|p − c| − r)² by Gauss–Newton from `start`.
pub fn fit_circle_geometric(points: &[[f64; 2]], start: Circle) -> Option<Circle> {
    if points.len() < 3 {
        return None;
    }
    let mut c = start;
    for _ in 0..30 {
        let mut jtj = Matrix3::<f64>::zeros();
        let mut jtr = Vector3::<f64>::zeros();
        for p in points {
            let (dx, dy) = (p[0] - c.centre[0], p[1] - c.centre[1]);
            let d = dx.hypot(dy).max(1e-12);
            let j = Vector3::new(-dx / d, -dy / d, -1.0);
            let r = d - c.r;
            jtj += j * j.transpose();
            jtr += j * r;
        }
        let step = jtj.lu().solve(&(-jtr))?;
        c = Circle { centre: [c.centre[0] + step[0], c.centre[1] + step[1]], r: c.r + step[2] };
        if step.norm() < 1e-10 {
            break;
        }
    }
    (c.r.is_finite() && c.r > 0.0).then_some(c)
}

/// Geometric circle fit with robust rejection, started from the algebraic fit or `start`.
pub fn fit_circle_robust(points: &[[f64; 2]], start: Option<Circle>, k: f64, floor_px: f64) -> Option<Fit<Circle>> {
    let init = start.or_else(|| fit_circle_algebraic(points))?;
    let mut circle = fit_circle_geometric(points, init)?;
    let residual = |c: &Circle, p: &[f64; 2]| (p[0] - c.centre[0]).hypot(p[1] - c.centre[1]) - c.r;
    let mut kept: Vec<[f64; 2]> = points.to_vec();
    for _ in 0..5 {
        let res: Vec<f64> = points.iter().map(|p| residual(&circle, p)).collect();
        let tol = (k * robust_sigma(&res)).max(floor_px);
        let next: Vec<[f64; 2]> = points.iter().zip(&res).filter(|(_, r)| r.abs() <= tol).map(|(p, _)| *p).collect();
        if next.len() < 3 {
            break;
        }
        let same = next.len() == kept.len();
        kept = next;
        circle = fit_circle_geometric(&kept, circle)?;
        if same {
            break;
        }
    }
    let rms = (kept.iter().map(|p| residual(&circle, p).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
    Some(Fit { model: circle, rms_px: rms, used: kept.len(), rejected: points.len() - kept.len() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_fit_recovers_line_and_rejects_outliers() {
        let truth = Line { point: [10.0, 20.0], dir: [0.02f64.cos(), 0.02f64.sin()] };
        let mut pts: Vec<[f64; 2]> = (0..200).map(|i| truth.at(i as f64 - 100.0)).collect();
        for p in pts.iter_mut().take(20) {
            p[1] -= 5.0; // a protrusion span
        }
        let fit = fit_line_robust(&pts, None, 3.5, 0.05).unwrap();
        assert_eq!(fit.rejected, 20);
        assert!(truth.signed_distance(fit.model.point).abs() < 1e-9);
        assert!((fit.model.dir[1] / fit.model.dir[0] - 0.02f64.tan()).abs() < 1e-9);
        // From a prior one pixel off, as a Hough line would be.
        let prior = Line { point: [10.0, 21.0], dir: truth.dir };
        let fit = fit_line_robust(&pts, Some(prior), 3.5, 0.05).unwrap();
        assert_eq!(fit.rejected, 20);
    }

    #[test]
    fn circle_fits_recover_circle() {
        let truth = Circle { centre: [50.3, 40.7], r: 49.9 };
        let pts: Vec<[f64; 2]> = (0..100)
            .map(|i| {
                let a = i as f64 * 0.0628;
                let wobble = if i % 2 == 0 { 0.01 } else { -0.01 };
                [truth.centre[0] + (truth.r + wobble) * a.cos(), truth.centre[1] + (truth.r + wobble) * a.sin()]
            })
            .collect();
        let fit = fit_circle_robust(&pts, None, 3.5, 0.05).unwrap().model;
        assert!(
            (fit.centre[0] - 50.3).abs() < 1e-6 && (fit.centre[1] - 40.7).abs() < 1e-6 && (fit.r - 49.9).abs() < 1e-4
        );
        let alg = fit_circle_algebraic(&pts).unwrap();
        assert!((alg.r - 49.9).abs() < 0.01);
    }

    #[test]
    fn hough_form_and_intersection() {
        let l = Line::from_hough(10.0, 0.0); // x = 10
        assert!((l.x_at_y(123.0).unwrap() - 10.0).abs() < 1e-12);
        let m = Line::from_hough(5.0, std::f64::consts::FRAC_PI_2); // y = 5
        let p = l.intersect(&m).unwrap();
        assert!((p[0] - 10.0).abs() < 1e-9 && (p[1] - 5.0).abs() < 1e-9);
    }
}
