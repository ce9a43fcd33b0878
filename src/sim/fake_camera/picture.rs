//! What a fake camera does to a rendered frame: the light level, the smear of an exposure that
//! overlaps a move, the bytes of its format, and the damage cheap cameras deliver.

use crate::frame::Frame;
use crate::hardware::camera::device::{DeviceError, Mode};
use std::time::Duration;

/// The stage's last move as the world knows it: a platform turned from `start` to `end`
/// (station time) over `travel_px` pixels of the cameras' image, along +x.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Motion {
    pub start: Duration,
    pub end: Duration,
    pub travel_px: f64,
}

impl Motion {
    /// How far the cube at an imaging point still was from its rest position at `t`, px. The
    /// driver ramps the speed up and down (a smooth step: no jerk at either end), so a frame
    /// exposed in the move's last milliseconds is displaced by a few pixels only.
    pub fn remaining_px(&self, t: Duration) -> f64 {
        if t >= self.end {
            return 0.0;
        }
        if t <= self.start || self.end <= self.start {
            return self.travel_px;
        }
        let tau = (t - self.start).as_secs_f64() / (self.end - self.start).as_secs_f64();
        self.travel_px * (1.0 - tau * tau * (3.0 - 2.0 * tau))
    }
}

/// The frame an exposure from `from` for `exposure` sees of `still` (the view at rest) while the
/// stage ends `motion`: each row averaged over the displacements the exposure swept. Pixels that
/// came from outside the frame take the row's edge value (the platform).
pub fn smeared(still: &Frame, motion: &Motion, from: Duration, exposure: Duration) -> Frame {
    let Some(px) = still.as_gray8() else { return still.clone() };
    let (w, h) = (still.width(), still.height());
    // The displacement at 32 instants of the exposure, rounded to whole pixels.
    const N: usize = 32;
    let shifts: Vec<i64> = (0..N)
        .map(|i| {
            let t = from + exposure.mul_f64((i as f64 + 0.5) / N as f64);
            motion.remaining_px(t).round() as i64
        })
        .collect();
    let mut groups: Vec<(i64, u32)> = Vec::new();
    for &d in &shifts {
        match groups.iter_mut().find(|(s, _)| *s == d) {
            Some((_, n)) => *n += 1,
            None => groups.push((d, 1)),
        }
    }
    let (lo, hi) = (shifts.iter().copied().min().unwrap_or(0), shifts.iter().copied().max().unwrap_or(0));
    let mut out = vec![0u8; w * h];
    // The row padded with its edge values by the largest shift on each side.
    let pad = lo.abs().max(hi.abs()) as usize;
    let mut padded = vec![0u32; w + 2 * pad];
    let mut prefix = vec![0u64; w + 2 * pad + 1];
    for row in 0..h {
        let line = &px[row * w..(row + 1) * w];
        for (i, p) in padded.iter_mut().enumerate() {
            *p = line[(i as i64 - pad as i64).clamp(0, w as i64 - 1) as usize] as u32;
        }
        let dst = &mut out[row * w..(row + 1) * w];
        if groups.len() <= 4 {
            // A few displacements: their weighted sum.
            for (x, o) in dst.iter_mut().enumerate() {
                let sum: u32 = groups.iter().map(|&(d, n)| n * padded[(x as i64 + pad as i64 - d) as usize]).sum();
                *o = ((sum + N as u32 / 2) / N as u32) as u8;
            }
        } else {
            // A long sweep: the mean over every displacement between the least and the most.
            for (i, &p) in padded.iter().enumerate() {
                prefix[i + 1] = prefix[i] + p as u64;
            }
            let n = (hi - lo + 1) as u64;
            for (x, o) in dst.iter_mut().enumerate() {
                let a = (x as i64 + pad as i64 - hi) as usize;
                let b = (x as i64 + pad as i64 - lo) as usize;
                *o = ((prefix[b + 1] - prefix[a] + n / 2) / n) as u8;
            }
        }
    }
    Frame::gray8(w, h, out).unwrap_or_else(|_| still.clone())
}

/// The frame with every grey level multiplied by `gain`.
pub fn scale(frame: &Frame, gain: f64) -> Frame {
    let Some(px) = frame.as_gray8() else { return frame.clone() };
    let lut: Vec<u8> = (0..256).map(|v| (v as f64 * gain).round().clamp(0.0, 255.0) as u8).collect();
    let out: Vec<u8> = px.iter().map(|&v| lut[v as usize]).collect();
    Frame::gray8(frame.width(), frame.height(), out).unwrap_or_else(|_| frame.clone())
}

/// The bytes a camera in `mode` delivers for `frame`.
pub fn encode(frame: &Frame, mode: &Mode) -> Result<Vec<u8>, DeviceError> {
    let px = frame.as_gray8().ok_or_else(|| DeviceError::Io("the rendered frame is not 8-bit grey".into()))?;
    match mode.fourcc.as_str() {
        "GREY" => Ok(px.to_vec()),
        "YUYV" => Ok(px.iter().flat_map(|&y| [y, 128]).collect()),
        _ => crate::codec::encode_jpeg_gray(px, frame.width(), frame.height(), 92).map_err(DeviceError::Io),
    }
}

/// What a UVC camera's first frame after stream start often is: the sensor not yet settled,
/// bands of grey at the frame's size.
pub fn stripes(mode: &Mode) -> Result<Vec<u8>, DeviceError> {
    let (w, h) = (mode.width_px as usize, mode.height_px as usize);
    let px: Vec<u8> = (0..w * h).map(|i| if (i / w / 37) % 2 == 0 { 40 } else { 200 }).collect();
    let f = Frame::gray8(w, h, px).map_err(|e| DeviceError::Io(e.to_string()))?;
    encode(&f, mode)
}

/// A frame cut short at byte `at` (a frame whose last packets were lost).
pub fn truncated(mut bytes: Vec<u8>, at: usize) -> Vec<u8> {
    bytes.truncate(at.clamp(1, bytes.len().max(1)));
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_remaining_travel_falls_smoothly_to_zero_at_the_stop() {
        let m = Motion { start: Duration::from_millis(0), end: Duration::from_millis(1000), travel_px: 2000.0 };
        assert_eq!(m.remaining_px(Duration::ZERO), 2000.0);
        assert_eq!(m.remaining_px(Duration::from_millis(500)), 1000.0);
        assert_eq!(m.remaining_px(Duration::from_millis(1000)), 0.0);
        // 10 ms before the stop: 2000 × (3 × 0.01² − 2 × 0.01³) = 0.596 px.
        assert!((m.remaining_px(Duration::from_millis(990)) - 0.596).abs() < 1e-9);
    }

    #[test]
    fn an_exposure_over_the_move_shifts_and_smears_a_bright_bar_along_x() {
        // A bar of 255 at x = 40‥59 on 0, in a 100 × 2 frame.
        let mut px = vec![0u8; 200];
        for row in 0..2 {
            for x in 40..60 {
                px[row * 100 + x] = 255;
            }
        }
        let still = Frame::gray8(100, 2, px).unwrap();
        // Constant remaining travel of 10 px (the move ends after the exposure): the bar moves
        // 10 px to the right, unsmeared.
        let m = Motion { start: Duration::ZERO, end: Duration::from_secs(10), travel_px: 10.0 };
        let f =
            smeared(&still, &Motion { start: Duration::from_secs(20), ..m }, Duration::ZERO, Duration::from_millis(1));
        let g = f.as_gray8().unwrap();
        assert_eq!((g[49], g[50], g[69], g[70]), (0, 255, 255, 0));
        // An exposure that ends after the stop: half at rest.
        let m = Motion { start: Duration::ZERO, end: Duration::from_millis(10), travel_px: 10.0 };
        let f = smeared(&still, &m, Duration::from_millis(10) - Duration::from_micros(1), Duration::from_millis(2));
        assert_eq!(f.as_gray8().unwrap()[45], 255, "inside the bar at rest");
    }
}
