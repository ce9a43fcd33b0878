//! Protrusions: where the outline leaves the fitted edges, and the bright fraction beyond the edge
//! that tells a real bump from dust.

use super::*;

/// A protrusion candidate: contour points beyond an edge, grouped along it.
pub(super) struct Candidate {
    pub(super) side: usize,
    pub(super) along: [f64; 2],
    pub(super) max_beyond: f64,
}

pub(super) fn protrusion_candidates(
    outer: &Contour,
    edges: &[Line; 4],
    corners: &[[f64; 2]; 4],
    min_px: f64,
) -> Vec<Candidate> {
    let mut out = Vec::new();
    for (i, e) in edges.iter().enumerate() {
        let (ta, tb) = (e.along(corners[i]), e.along(corners[(i + 1) % 4]));
        let mut pts: Vec<(f64, f64)> = outer
            .points
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64])
            .filter_map(|p| {
                let t = e.along(p);
                let d = beyond(e, p);
                (t > ta + 3.0 && t < tb - 3.0 && d > min_px).then_some((t, d))
            })
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut run: Option<Candidate> = None;
        for (t, d) in pts {
            match &mut run {
                Some(r) if t - r.along[1] <= 3.0 => {
                    r.along[1] = t;
                    r.max_beyond = r.max_beyond.max(d);
                }
                _ => {
                    if let Some(r) = run.take() {
                        out.push(r);
                    }
                    run = Some(Candidate { side: i, along: [t, t], max_beyond: d });
                }
            }
        }
        out.extend(run);
    }
    out
}

/// Protrusion index of a candidate: fraction of bright pixels among the foreground pixels of the region
/// beyond the ideal edge.
pub(super) fn protrusion(
    c: &Candidate,
    edge: &Line,
    img: &GrayRoi,
    fg_level: f32,
    bright_level: f32,
    mm_per_px: f64,
) -> Protrusion {
    let (t0, t1) = (c.along[0] - 1.0, c.along[1] + 1.0);
    let top = c.max_beyond + 1.0;
    let n = [edge.dir[1], -edge.dir[0]]; // outward normal
    let corner = |t: f64, d: f64| {
        let p = edge.at(t);
        [p[0] + d * n[0], p[1] + d * n[1]]
    };
    let region = vec![corner(t0, 0.0), corner(t1, 0.0), corner(t1, top), corner(t0, top)];
    let xs = region.iter().map(|p| p[0]);
    let ys = region.iter().map(|p| p[1]);
    let (xa, xb) =
        (xs.clone().fold(f64::INFINITY, f64::min).floor() as i64, xs.fold(f64::NEG_INFINITY, f64::max).ceil() as i64);
    let (ya, yb) =
        (ys.clone().fold(f64::INFINITY, f64::min).floor() as i64, ys.fold(f64::NEG_INFINITY, f64::max).ceil() as i64);
    let (mut fg, mut bright) = (0usize, 0usize);
    for y in ya..=yb {
        for x in xa..=xb {
            let p = [x as f64, y as f64];
            let (t, d) = (edge.along(p), beyond(edge, p));
            if t < t0 || t > t1 || d <= 0.0 || d > top {
                continue;
            }
            if let Some(v) = img.get(x, y) {
                if v >= fg_level {
                    fg += 1;
                    if v >= bright_level {
                        bright += 1;
                    }
                }
            }
        }
    }
    Protrusion {
        side: c.side,
        height_mm: c.max_beyond * mm_per_px,
        width_mm: (c.along[1] - c.along[0]) * mm_per_px,
        p_bump: if fg > 0 { bright as f64 / fg as f64 } else { 0.0 },
        region,
    }
}
