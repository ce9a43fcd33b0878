//! The standard Hough transform for lines, on a set of points instead of an image.
//!
//! The analysis needs the four straight edges of a face from its outline's few thousand points.
//! OpenCV's `HoughLines` finds them, but it scans a whole region image for those points and
//! allocates and scans a fresh accumulator for each angle range; on an 8-megapixel face that was the
//! largest single cost of the analysis (about 4.4 ms of 10). This is the same transform, computed
//! for the points alone with a reused accumulator, and it gives OpenCV's result exactly (same
//! trigonometric table in `f32`, same rounding of every vote, same local-maximum rule, same order of
//! the lines), which the tests check against OpenCV on random point sets:
//!
//! - angle `n` is `θ_min + n·Δθ` (the table accumulates in `f32`), for `n < round((θ_max − θ_min)/Δθ)`;
//! - a point `(x, y)` votes for `ρ = round_half_even(x·cos θ + y·sin θ)` (in `f32`) at every angle;
//!   a point given twice votes once, as a pixel does;
//! - a cell is a line when its votes exceed the threshold, are greater than its lower neighbours and
//!   at least its upper neighbours in ρ and in θ;
//! - lines come strongest first, ties in the accumulator's order (angle-major, then ρ).
//!
//! `ρ` is measured from the origin of the region the points are given in, with a step of one pixel.

use std::cell::RefCell;

/// One line of the transform: `x·cos θ + y·sin θ = rho_px`, with its votes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HoughLine {
    pub rho_px: f32,
    pub theta_rad: f32,
    pub votes: u32,
}

/// `v` rounded to the nearest integer, ties to even, as OpenCV's `cvRound` does, for |v| < 2²²:
/// adding 1.5·2²³ leaves no fraction bits, so the addition itself rounds (in the default rounding
/// mode). `f32::round_ties_even` gives the same but is a library call on baseline x86-64; it
/// takes the values beyond.
#[inline(always)]
fn round_half_even(v: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0;
    if v.abs() < 4_194_304.0 {
        ((v + MAGIC) - MAGIC) as i32
    } else {
        v.round_ties_even() as i32
    }
}

thread_local! {
    static ACCUMULATOR: RefCell<Vec<u32>> = const { RefCell::new(Vec::new()) };
}

/// Lines through `points` (pixel centres inside a `width × height` region) with more than
/// `min_votes` votes, for angles in `[theta_min, theta_max)` at steps of `theta_step_rad`.
pub fn lines(
    points: &[[i32; 2]],
    width: usize,
    height: usize,
    theta_step_rad: f64,
    min_votes: i32,
    theta_min: f64,
    theta_max: f64,
) -> Vec<HoughLine> {
    let step = theta_step_rad as f32;
    if step.is_nan() || step <= 0.0 || theta_max < theta_min {
        return Vec::new();
    }
    let numangle = ((theta_max - theta_min) / step as f64).round_ties_even() as i64;
    let max_rho = (width + height) as i64;
    let numrho = 2 * max_rho + 1;
    if numangle <= 0 {
        return Vec::new();
    }
    let (numangle, numrho) = (numangle as usize, numrho as usize);
    let stride = numrho + 2;

    // Points inside the region, each once (an image has one pixel per place).
    let mut pts: Vec<[i32; 2]> = points
        .iter()
        .copied()
        .filter(|p| p[0] >= 0 && p[1] >= 0 && (p[0] as usize) < width && (p[1] as usize) < height)
        .collect();
    pts.sort_unstable();
    pts.dedup();

    // The trigonometric table exactly as OpenCV builds it: the angle accumulates in f32.
    let mut sin_t = Vec::with_capacity(numangle);
    let mut cos_t = Vec::with_capacity(numangle);
    let mut ang = theta_min as f32;
    for _ in 0..numangle {
        sin_t.push((ang as f64).sin() as f32);
        cos_t.push((ang as f64).cos() as f32);
        ang += step;
    }

    ACCUMULATOR.with(|cell| {
        let mut acc = cell.borrow_mut();
        acc.clear();
        acc.resize((numangle + 2) * stride, 0);
        let offset = ((numrho as i64 - 1) / 2) as i32;
        // |ρ| ≤ width + height, so every vote lands inside the accumulator.
        // Angle by angle, so that one accumulator row (a few kilobytes) takes all of its votes
        // while it is in cache; the counts do not depend on the order of the votes.
        let xs: Vec<f32> = pts.iter().map(|p| p[0] as f32).collect();
        let ys: Vec<f32> = pts.iter().map(|p| p[1] as f32).collect();
        for (n, (c, s)) in cos_t.iter().zip(&sin_t).enumerate() {
            let row = &mut acc[(n + 1) * stride + 1..(n + 2) * stride - 1];
            for (x, y) in xs.iter().zip(&ys) {
                let r = round_half_even(x * c + y * s) + offset;
                row[r as usize] += 1;
            }
        }
        // The ρ span each angle's votes can reach (ρ is linear in x and y, so its extremes over the
        // points' bounding box are at its corners); cells outside hold no votes and are no lines.
        let (x0, x1) = (pts.iter().map(|p| p[0]).min().unwrap_or(0), pts.iter().map(|p| p[0]).max().unwrap_or(0));
        let (y0, y1) = (pts.iter().map(|p| p[1]).min().unwrap_or(0), pts.iter().map(|p| p[1]).max().unwrap_or(0));
        let span: Vec<(usize, usize)> = cos_t
            .iter()
            .zip(&sin_t)
            .map(|(c, s)| {
                let rho = |x: i32, y: i32| round_half_even(x as f32 * c + y as f32 * s) + offset;
                let v = [rho(x0, y0), rho(x0, y1), rho(x1, y0), rho(x1, y1)];
                let lo = v.iter().min().copied().unwrap_or(0).max(0) as usize;
                let hi = (v.iter().max().copied().unwrap_or(0) as usize).min(numrho - 1);
                if pts.is_empty() {
                    (1, 0)
                } else {
                    (lo, hi)
                }
            })
            .collect();
        let threshold = min_votes.max(0) as u32;
        let mut found: Vec<usize> = Vec::new();
        for (n, &(lo, hi)) in span.iter().enumerate() {
            if lo > hi {
                continue;
            }
            for r in lo..=hi {
                let base = (n + 1) * stride + r + 1;
                let v = acc[base];
                if v > threshold
                    && v > acc[base - 1]
                    && v >= acc[base + 1]
                    && v > acc[base - stride]
                    && v >= acc[base + stride]
                {
                    found.push(base);
                }
            }
        }
        found.sort_unstable_by(|&a, &b| acc[b].cmp(&acc[a]).then(a.cmp(&b)));
        found
            .iter()
            .map(|&idx| {
                let n = idx / stride - 1;
                let r = idx - (n + 1) * stride - 1;
                HoughLine {
                    rho_px: r as f32 - (numrho as f32 - 1.0) * 0.5,
                    theta_rad: theta_min as f32 + n as f32 * step,
                    votes: acc[idx],
                }
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// OpenCV's `HoughLines` on the same points is the reference: every line, its ρ, θ and votes,
    /// in the same order.
    #[test]
    fn same_lines_as_opencv_on_random_outlines() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for case in 0..12 {
            let (w, h) = (rng.random_range(200..700usize), rng.random_range(200..700usize));
            // A tilted rectangle's outline with jitter, plus scattered points and duplicates.
            let tilt: f64 = rng.random_range(-0.08..0.08);
            let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
            let half = 0.35 * w.min(h) as f64;
            let mut pts = Vec::new();
            for k in 0..4 {
                for i in 0..(2.0 * half) as i32 {
                    let t = i as f64 - half;
                    let (u, v) = match k {
                        0 => (t, -half),
                        1 => (half, t),
                        2 => (-t, half),
                        _ => (-half, -t),
                    };
                    let (s, c) = tilt.sin_cos();
                    let j: f64 = rng.random_range(-0.7..0.7);
                    let x = cx + c * u - s * v + j;
                    let y = cy + s * u + c * v + j;
                    pts.push([x.round() as i32, y.round() as i32]);
                }
            }
            for _ in 0..200 {
                pts.push([rng.random_range(-5..w as i32 + 5), rng.random_range(-5..h as i32 + 5)]);
            }
            let dup: Vec<[i32; 2]> = pts.iter().step_by(7).copied().collect();
            pts.extend(dup);
            let step = (2.0 / (2.0 * half)).clamp(0.05f64.to_radians(), 0.25f64.to_radians());
            let votes = (0.2 * 2.0 * half) as i32;
            let r = |d: f64| d.to_radians();
            let mut compared = 0;
            for (lo, hi) in [(0.0, r(20.0)), (r(160.0), std::f64::consts::PI), (r(70.0), r(110.0))] {
                let ours = lines(&pts, w, h, step, votes, lo, hi);
                let theirs = crate::cv::hough_lines(&pts, w, h, step, votes, &[(lo, hi)]).unwrap();
                assert_eq!(ours.len(), theirs.len(), "case {case}, range {lo}..{hi}");
                compared += theirs.len();
                for (a, b) in ours.iter().zip(&theirs) {
                    assert_eq!(
                        (a.rho_px, a.theta_rad, a.votes as f32),
                        (b.0 as f32, b.1 as f32, b.2 as f32),
                        "case {case}, range {lo}..{hi}"
                    );
                }
            }
            assert!(compared >= 4, "case {case}: the four edges are lines of both ({compared} compared)");
        }
    }

    #[test]
    fn a_horizontal_row_of_points_is_one_line_at_its_height() {
        // Hand-worked: 100 points on y = 40 vote 100 times for θ = 90°, ρ = 40.
        let pts: Vec<[i32; 2]> = (10..110).map(|x| [x, 40]).collect();
        let found = lines(&pts, 200, 100, 0.5f64.to_radians(), 50, 80f64.to_radians(), 100f64.to_radians());
        let best = found[0];
        assert_eq!(best.votes, 100);
        assert!((best.theta_rad as f64 - 90f64.to_radians()).abs() < 0.6f64.to_radians(), "{best:?}");
        assert!((best.rho_px - 40.0).abs() <= 0.5, "{best:?}");
    }
}
