//! Coarse location on a 4× reduced image: is there one bright object, not cut off, of a plausible
//! size, and where is its region of interest. Class statistics come from a histogram.

use super::*;

/// The face located on the coarse image.
pub(super) struct Located {
    /// Region of interest in frame px: x, y, width, height.
    pub(super) roi: [usize; 4],
}

pub(super) fn locate(gray: GrayRef<'_>, cfg: &AnalysisConfig) -> Result<Located, FaceError> {
    let k = cfg.coarse_factor.max(1);
    let small = cv::downscale(gray, k)?;
    let lo = small.data.iter().copied().min().unwrap_or(0);
    let hi = small.data.iter().copied().max().unwrap_or(0);
    if hi.saturating_sub(lo) < 40 {
        return Err(FaceError::NoObject(format!("no contrast in the frame (grey levels {lo}–{hi})")));
    }
    let blurred = cv::gaussian_blur(&small, 3)?;
    let t = cv::otsu_threshold(&blurred)?;
    // A face on the platform gives two well separated grey-level classes; noise or a blank frame does not.
    let (lo_mean, lo_sd, hi_mean, hi_sd) = class_stats(&blurred, t);
    if hi_mean - lo_mean < 4.0 * (lo_sd + hi_sd) {
        return Err(FaceError::NoObject(format!(
            "grey levels are not bimodal (classes {lo_mean:.0}±{lo_sd:.0} and {hi_mean:.0}±{hi_sd:.0}): no face on a dark platform"
        )));
    }
    let bin = cv::binarize(&blurred, t)?;
    let contours = cv::find_contours(&bin, false)?;
    let expected_px = cfg.nominal_size_mm / cfg.mm_per_px() / k as f64;
    let expected_area = expected_px * expected_px;
    let big: Vec<&Contour> = contours.iter().filter(|c| c.area_px > 0.25 * expected_area).collect();
    let Some(best) = big.iter().max_by(|a, b| a.area_px.total_cmp(&b.area_px)) else {
        let largest = contours.iter().map(|c| c.area_px).fold(0.0, f64::max);
        return Err(FaceError::NoObject(format!(
            "largest bright region is {:.0} % of a face at {} µm/px",
            100.0 * largest / expected_area,
            cfg.um_per_px
        )));
    };
    let [bx, by, bw, bh] = best.bbox;
    let fill = best.area_px / (bw as f64 * bh as f64).max(1.0);
    let touches = [
        (by <= 1, "top"),
        (bx + bw >= small.width as i32 - 1, "right"),
        (by + bh >= small.height as i32 - 1, "bottom"),
        (bx <= 1, "left"),
    ];
    // The coarse image says the region reaches a border; the full-resolution border row or column
    // says whether the face really touches it or lies a few pixels inside.
    let touching = |side: usize| -> bool {
        let k = k as i32;
        let (w, h) = (gray.width as i32, gray.height as i32);
        let span = |a: i32, b: i32, n: i32| ((a * k).max(0), ((a + b) * k).min(n));
        let run = |samples: &mut dyn Iterator<Item = u8>| {
            let mut longest = 0;
            let mut cur = 0;
            for v in samples {
                cur = if v as f64 >= t { cur + 1 } else { 0 };
                longest = longest.max(cur);
            }
            longest >= 3
        };
        match side {
            0 | 2 => {
                let y = if side == 0 { 0 } else { h - 1 };
                let (x0, x1) = span(bx, bw, w);
                run(&mut (x0..x1).map(|x| gray.at(x as usize, y as usize)))
            }
            _ => {
                let x = if side == 3 { 0 } else { w - 1 };
                let (y0, y1) = span(by, bh, h);
                run(&mut (y0..y1).map(|y| gray.at(x as usize, y as usize)))
            }
        }
    };
    let cut = touches.iter().enumerate().find(|(i, (t, _))| *t && touching(*i)).map(|(_, s)| s);
    if let Some((_, side)) = cut {
        if fill < 0.6 {
            return Err(FaceError::NoObject(format!(
                "no cube-like object (bright region fills {:.0} % of its box)",
                fill * 100.0
            )));
        }
        return Err(FaceError::CutOff(side));
    }
    if fill < 0.75 {
        return Err(FaceError::NoObject(format!(
            "no cube-like object (bright region fills {:.0} % of its box)",
            fill * 100.0
        )));
    }
    if big.len() > 1 {
        return Err(FaceError::MultipleObjects(big.len()));
    }
    let (w_mm, h_mm) = (bw as f64 * k as f64 * cfg.mm_per_px(), bh as f64 * k as f64 * cfg.mm_per_px());
    let tol = cfg.size_tolerance;
    let ok = |v: f64| (v - cfg.nominal_size_mm).abs() <= tol * cfg.nominal_size_mm + 0.06 * cfg.nominal_size_mm;
    if !ok(w_mm) || !ok(h_mm) {
        return Err(FaceError::ImplausibleSize {
            w_mm,
            h_mm,
            expected_mm: cfg.nominal_size_mm,
            um_per_px: cfg.um_per_px,
        });
    }
    let margin = (6.0 * cfg.blur_px()).ceil() as i32 + 2 * k as i32 + 8;
    let x0 = (bx * k as i32 - margin).max(0) as usize;
    let y0 = (by * k as i32 - margin).max(0) as usize;
    let x1 = (((bx + bw) * k as i32 + margin) as usize).min(gray.width);
    let y1 = (((by + bh) * k as i32 + margin) as usize).min(gray.height);
    Ok(Located { roi: [x0, y0, x1 - x0, y1 - y0] })
}

/// Mean and standard deviation of the two classes split at `t`.
pub(super) fn class_stats(img: &Gray8, t: f64) -> (f64, f64, f64, f64) {
    // From the histogram: the sums of integer grey levels and their squares are exact in f64, so
    // this equals summing pixel by pixel, at a fraction of the cost.
    let mut hist = [0u64; 256];
    for &v in &img.data {
        hist[v as usize] += 1;
    }
    let mut acc = [[0.0f64; 3]; 2];
    for (v, &n) in hist.iter().enumerate() {
        let (v, n) = (v as f64, n as f64);
        let k = (v >= t) as usize;
        acc[k][0] += n;
        acc[k][1] += n * v;
        acc[k][2] += n * v * v;
    }
    let stats = |a: [f64; 3]| {
        let n = a[0].max(1.0);
        let m = a[1] / n;
        (m, (a[2] / n - m * m).max(0.0).sqrt())
    };
    let (lm, ls) = stats(acc[0]);
    let (hm, hs) = stats(acc[1]);
    (lm, ls, hm, hs)
}

pub(super) fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Means of the platform and face classes split at Otsu's threshold, sampled on a grid.
pub(super) fn class_levels(img: &Gray8, t: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (Vec::new(), Vec::new());
    for v in img.data.iter().step_by(7) {
        if (*v as f64) < t {
            lo.push(*v as f64);
        } else {
            hi.push(*v as f64);
        }
    }
    // Use the upper half of the face class: robust against the blurred rim and dust.
    hi.sort_by(|a, b| a.total_cmp(b));
    let face = mean(&hi[hi.len() / 4..]);
    (mean(&lo), face)
}
