//! What a frame's content proves about it, cheaply (a coarse look at every 4th pixel, then every
//! pixel around the face: a few milliseconds on 8 Mpx): where the face's outline lies, how wide its edges are, the platform's
//! and the face's grey levels, and a small thumbnail of the view.
//!
//! Coordinates are full-resolution pixels, pixel centres at whole numbers (the convention of
//! [`crate::frame`]).
//!
//! - **Stillness.** A frame exposed while the stage still turned shows the cube displaced along
//!   the platform's path and smeared; two frames of a cube at rest agree to a fraction of a pixel.
//!   The capture measures a frame only when it and the frame before it agree within
//!   `cameras.still_px` ([`Outline::displacement_px`]).
//! - **Focus.** Edge width (the blur of the outline) inside the band stamped at commissioning.
//! - **Level.** Platform and face grey inside the band stamped at commissioning: automatic
//!   exposure switched on again by the camera's firmware shows here, whatever a cached read-back
//!   says.
//! - **View.** A 32 × 24 thumbnail of the empty imaging point, compared with every camera's stamp
//!   ([`view_score`]): a camera plugged into another's cable sees another's view.

use crate::frame::Frame;
use serde::{Deserialize, Serialize};

/// The coarse sampling step (px).
pub const STEP: usize = 4;
/// A frame with less contrast than this between platform and brightest part holds no cube.
pub const MIN_CONTRAST: f64 = 25.0;

/// A face's outline on a coarse look.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Outline {
    /// Centre of the bright region, px.
    pub centre_px: [f64; 2],
    /// Square root of its area, px.
    pub side_px: f64,
    /// Mean width of its edges (the band between a quarter and three quarters of the contrast), px.
    pub edge_px: f64,
}

/// What a coarse look at a frame gives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Look {
    /// None: no cube in view (an empty platform).
    pub outline: Option<Outline>,
    /// The platform's grey (the frame's median).
    pub background: f64,
    /// The face's grey (mean where the frame is at full contrast), None with no cube.
    pub face: Option<f64>,
}

impl Outline {
    /// How far two outlines lie apart: the largest of the centre's shift and the change of the
    /// side, px.
    pub fn displacement_px(&self, other: &Outline) -> f64 {
        let dx = self.centre_px[0] - other.centre_px[0];
        let dy = self.centre_px[1] - other.centre_px[1];
        (dx * dx + dy * dy).sqrt().max((self.side_px - other.side_px).abs())
    }
}

/// Whether two looks are of one scene at rest: both empty, or both a cube within `still_px`.
pub fn agree(a: &Look, b: &Look, still_px: f64) -> bool {
    match (&a.outline, &b.outline) {
        (None, None) => (a.background - b.background).abs() < MIN_CONTRAST / 2.0,
        (Some(x), Some(y)) => x.displacement_px(y) <= still_px,
        _ => false,
    }
}

/// A coarse look at `frame`.
pub fn look(frame: &Frame) -> Look {
    let (w, h) = (frame.width(), frame.height());
    let mut hist = [0u32; 256];
    let mut n = 0u32;
    for row in (0..h).step_by(STEP) {
        for col in (0..w).step_by(STEP) {
            hist[frame.gray_at(col, row).round().clamp(0.0, 255.0) as usize] += 1;
            n += 1;
        }
    }
    let quantile = |q: f64| -> f64 {
        let target = (q * n as f64).ceil() as u32;
        let mut acc = 0;
        for (v, &c) in hist.iter().enumerate() {
            acc += c;
            if acc >= target.max(1) {
                return v as f64;
            }
        }
        255.0
    };
    let background = quantile(0.5);
    let top = quantile(0.995);
    if top - background < MIN_CONTRAST {
        return Look { outline: None, background, face: None };
    }
    let lo = background + 0.25 * (top - background);
    let hi = background + 0.75 * (top - background);
    // The coarse pass finds where the face lies; the fine pass weighs every pixel there (a
    // coarse grid alone quantises a sharp edge to its step).
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0usize, 0usize);
    for row in (0..h).step_by(STEP) {
        for col in (0..w).step_by(STEP) {
            if frame.gray_at(col, row) as f64 > lo {
                (x0, y0, x1, y1) = (x0.min(col), y0.min(row), x1.max(col), y1.max(row));
            }
        }
    }
    let (x0, y0) = (x0.saturating_sub(2 * STEP), y0.saturating_sub(2 * STEP));
    let (x1, y1) = ((x1 + 2 * STEP).min(w.saturating_sub(1)), (y1 + 2 * STEP).min(h.saturating_sub(1)));
    let (mut sw, mut sx, mut sy, mut edge, mut face_sum, mut face_n) = (0.0, 0.0, 0.0, 0usize, 0.0, 0usize);
    for row in y0..=y1 {
        for col in x0..=x1 {
            let v = frame.gray_at(col, row) as f64;
            let wt = ((v - lo) / (hi - lo)).clamp(0.0, 1.0);
            if wt <= 0.0 {
                continue;
            }
            if wt < 1.0 {
                edge += 1;
            } else {
                face_sum += v;
                face_n += 1;
            }
            sw += wt;
            sx += wt * col as f64;
            sy += wt * row as f64;
        }
    }
    if sw <= 0.0 {
        return Look { outline: None, background, face: None };
    }
    let side_px = sw.sqrt();
    let outline = Outline { centre_px: [sx / sw, sy / sw], side_px, edge_px: edge as f64 / (4.0 * side_px).max(1.0) };
    Look { outline: Some(outline), background, face: (face_n > 0).then(|| face_sum / face_n as f64) }
}

/// Whether a coarse look shows a cube face: a bright region of about a face's side
/// (`face_side_px`, from the nominal size and pixel scale). A lit empty platform gives a region
/// far larger than a face, or none.
pub fn holds_cube(look: &Look, face_side_px: f64) -> bool {
    look.outline.is_some_and(|o| (o.side_px / face_side_px - 1.0).abs() <= 0.4)
}

/// The focus band stamped for a camera whose sharp frames show a coarse edge width of
/// `edge_px`: half of it to twice it plus a pixel (a frame outside is out of focus, or smeared by
/// motion), to a tenth of a pixel.
pub fn focus_band(edge_px: f64) -> [f64; 2] {
    let round = |v: f64| (v * 10.0).round() / 10.0;
    [round(edge_px * 0.5), round(edge_px * 2.0 + 1.0)]
}

/// A camera's view as stamped at commissioning: a thumbnail of its imaging point.
pub const THUMB_W: usize = 32;
pub const THUMB_H: usize = 24;

/// The frame shrunk to a [`THUMB_W`] × [`THUMB_H`] grey thumbnail (block means).
pub fn thumbnail(frame: &Frame) -> Vec<u8> {
    let (w, h) = (frame.width(), frame.height());
    let mut out = Vec::with_capacity(THUMB_W * THUMB_H);
    for ty in 0..THUMB_H {
        for tx in 0..THUMB_W {
            let (x0, x1) = (tx * w / THUMB_W, ((tx + 1) * w / THUMB_W).max(tx * w / THUMB_W + 1));
            let (y0, y1) = (ty * h / THUMB_H, ((ty + 1) * h / THUMB_H).max(ty * h / THUMB_H + 1));
            let (mut s, mut n) = (0.0, 0usize);
            for y in (y0..y1.min(h)).step_by(STEP) {
                for x in (x0..x1.min(w)).step_by(STEP) {
                    s += frame.gray_at(x, y) as f64;
                    n += 1;
                }
            }
            out.push((s / n.max(1) as f64).round().clamp(0.0, 255.0) as u8);
        }
    }
    out
}

/// How alike two thumbnails are: their normalised correlation (1 the same view, about 0 two
/// unrelated ones). Uniform thumbnails correlate with nothing.
pub fn view_score(a: &[u8], b: &[u8]) -> f64 {
    if a.len() != b.len() || a.is_empty() {
        return 0.0;
    }
    let mean = |v: &[u8]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa < 1e-9 || sbb < 1e-9 {
        return 0.0;
    }
    sab / (saa * sbb).sqrt()
}

/// A view matches another camera's stamp better than its own by this much: the cables are
/// swapped (two thumbnails of one view score about 1, of two views about 0).
pub const SWAP_MARGIN: f64 = 0.2;

/// Why camera `camera` is not who its cable says, by its view of its empty imaging point: it
/// matches another position's stamped view better than its own. None: it is (or nothing was
/// stamped for it).
pub fn swapped_view(camera: usize, view: &[u8], stored: &std::collections::BTreeMap<usize, Vec<u8>>) -> Option<String> {
    let own = stored.get(&camera).map(|s| view_score(view, s))?;
    let (other, best) = stored
        .iter()
        .filter(|(c, _)| **c != camera)
        .map(|(c, s)| (*c, view_score(view, s)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    (best > own + SWAP_MARGIN)
        .then(|| format!("sees camera {other}'s view (score {best:.2} vs {own:.2} for its own): cables swapped?"))
}

/// What commissioning stamped for one camera (`cubeqc cameras check --stamp`, `cubeqc cameras
/// latency`): kept in the calibration under `[camera_stamps.N]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraStamp {
    /// Platform and face grey on the coarse look.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub levels: Option<[f64; 2]>,
    /// The band the edge width must lie in, px.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edge_px: Option<[f64; 2]>,
    /// The view's thumbnail, hex, [`THUMB_W`] × [`THUMB_H`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view: Option<String>,
    /// Delay from a change of light to the first buffer stamp that shows it, ms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_ms: Option<f64>,
    /// The settings hash the latency was measured with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_settings: Option<String>,
}

impl CameraStamp {
    pub fn view_bytes(&self) -> Option<Vec<u8>> {
        let hex = self.view.as_deref()?;
        (0..hex.len() / 2).map(|i| u8::from_str_radix(hex.get(2 * i..2 * i + 2)?, 16).ok()).collect()
    }
    pub fn set_view(&mut self, bytes: &[u8]) {
        self.view = Some(bytes.iter().map(|b| format!("{b:02x}")).collect());
    }
    /// Whether nothing was stamped.
    pub fn is_empty(&self) -> bool {
        self.levels.is_none() && self.edge_px.is_none() && self.view.is_none() && self.latency_ms.is_none()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A 400 × 300 frame: platform 12, a 120 px square face of 180 from `(x0, y0)` (continuous
    /// coordinates; edge pixels take their covered share), noise of σ ≈ 2 grey.
    fn square(x0: f64, y0: f64, seed: u64) -> Frame {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let cover = |p: usize, a: f64| ((p as f64 + 0.5).min(a + 120.0) - (p as f64 - 0.5).max(a)).clamp(0.0, 1.0);
        let mut px = Vec::with_capacity(400 * 300);
        for y in 0..300 {
            for x in 0..400 {
                let c = cover(x, x0) * cover(y, y0);
                let noise: f64 = (0..3).map(|_| rng.random_range(-2.0..2.0)).sum();
                px.push((12.0 + 168.0 * c + noise).round().clamp(0.0, 255.0) as u8);
            }
        }
        Frame::gray8(400, 300, px).unwrap()
    }

    #[test]
    fn two_frames_at_rest_agree_to_a_tenth_of_a_pixel_and_a_shift_of_one_pixel_is_seen() {
        let a = look(&square(140.0, 90.0, 1));
        let b = look(&square(140.0, 90.0, 2));
        let (oa, ob) = (a.outline.unwrap(), b.outline.unwrap());
        // The square spans x = 140‥260 and y = 90‥210 (pixel centres at whole numbers, so the
        // pixels at 140 and 260 are half covered): its centre is (200, 150).
        assert!((oa.centre_px[0] - 200.0).abs() < 0.05 && (oa.centre_px[1] - 150.0).abs() < 0.05, "{oa:?}");
        assert!((oa.side_px - 120.0).abs() < 2.0, "{oa:?}");
        assert!(oa.displacement_px(&ob) < 0.1, "noise alone: {}", oa.displacement_px(&ob));
        let c = look(&square(141.0, 90.0, 3)).outline.unwrap();
        let d = oa.displacement_px(&c);
        assert!((0.7..1.3).contains(&d), "a 1 px shift measured as {d}");
        assert!(agree(&a, &b, 0.3) && !agree(&a, &look(&square(141.0, 90.0, 3)), 0.3));
        // The levels: platform 12, face 180 (± the noise).
        assert!((a.background - 12.0).abs() <= 2.0 && (a.face.unwrap() - 180.0).abs() < 2.0, "{a:?}");
    }

    #[test]
    fn a_cube_is_a_face_sized_bright_region_and_a_lit_platform_is_not() {
        // A 120 px face at grey 180 on 12: a cube for a face side of 120 px.
        assert!(holds_cube(&look(&square(140.0, 90.0, 3)), 120.0));
        // The same face where 300 px faces are expected (a wrong scale by 2.5) is not one.
        assert!(!holds_cube(&look(&square(140.0, 90.0, 3)), 300.0));
        // A lit platform edge: grey 50 over the lowest 100 of 300 rows on 12 (a region of side
        // √(400 × 100) = 200 px), no face.
        let px: Vec<u8> = (0..300 * 400).map(|i| if i / 400 >= 200 { 50 } else { 12 }).collect();
        let platform = look(&Frame::gray8(400, 300, px).unwrap());
        assert!(platform.outline.is_some(), "bright enough to be seen: {platform:?}");
        assert!(!holds_cube(&platform, 120.0), "{platform:?}");
        assert!(!holds_cube(&look(&Frame::gray8(400, 300, vec![12; 120_000]).unwrap()), 120.0));
    }

    #[test]
    fn an_empty_platform_has_no_outline_and_views_are_told_apart() {
        let empty = Frame::gray8(400, 300, vec![12; 120_000]).unwrap();
        let l = look(&empty);
        assert!(l.outline.is_none() && l.face.is_none() && l.background == 12.0);
        let (a, b, c) =
            (thumbnail(&square(40.0, 40.0, 1)), thumbnail(&square(40.0, 40.0, 2)), thumbnail(&square(240.0, 160.0, 3)));
        assert!(view_score(&a, &b) > 0.95, "{}", view_score(&a, &b));
        assert!(view_score(&a, &c) < 0.3, "{}", view_score(&a, &c));
        assert_eq!(view_score(&thumbnail(&empty), &a), 0.0);
        let mut s = CameraStamp::default();
        s.set_view(&a);
        assert_eq!(s.view_bytes().unwrap(), a);
    }
}
