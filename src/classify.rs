//! Cube verdicts from face measurements: the paper's criteria (§3.8), the reinspection rule (§5.2) and
//! the 48 categories of the robot sorting (§6.1). Pure functions over [`FaceRecord`]s.
//!
//! Face frame of a measured face: `(u, v)` are the hole's distances from the two edges it is near,
//! independent of how the face lay on the platform: for orientations 0 and 2 `u = x_hole`,
//! `v = y_hole`; for 1 and 3 (the face turned by 90°) they swap.
//!
//! Which face of an opposite pair gives a hole's position for the categories: the one imaged at
//! imaging point 2 (cameras 4–6, from the manifest; without a manifest the higher die label, 4–6),
//! because that is the pose in which the arm picks the cube and keeps its orientation into the slot.

use crate::analysis::FaceMeasurement;
use crate::config::{load_toml, ConfigError};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HoleCriteria {
    pub nominal_mm: f64,
    pub reinspect_mm: f64,
    pub defect_mm: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SizeCriteria {
    pub nominal_mm: f64,
    pub reinspect_mm: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BumpCriteria {
    pub reinspect: f64,
    pub defect: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CategoryCuts {
    /// (u, v) cuts of the X face's hole and of the Y face's hole.
    pub x_face_cuts_mm: [f64; 2],
    pub y_face_cuts_mm: [f64; 2],
    pub xy_limit_mm: f64,
}

/// All classification criteria (`config/criteria.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Criteria {
    pub hole: HoleCriteria,
    pub size: SizeCriteria,
    pub bump: BumpCriteria,
    pub categories: CategoryCuts,
}

impl Default for HoleCriteria {
    fn default() -> Self {
        Self { nominal_mm: 2.92, reinspect_mm: 0.19, defect_mm: 0.21 }
    }
}
impl Default for SizeCriteria {
    fn default() -> Self {
        Self { nominal_mm: 10.215, reinspect_mm: 0.115 }
    }
}
impl Default for BumpCriteria {
    fn default() -> Self {
        Self { reinspect: 0.5, defect: 0.7 }
    }
}
impl Default for CategoryCuts {
    fn default() -> Self {
        Self { x_face_cuts_mm: [2.92, 2.92], y_face_cuts_mm: [2.92, 2.92], xy_limit_mm: 0.35 }
    }
}

impl Criteria {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let c: Self = load_toml(path)?;
        c.validate(&path.display().to_string())?;
        Ok(c)
    }

    /// The checks of [`Criteria::load`] on criteria already in memory (a form being edited);
    /// `origin` names them in the message.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let c = self;
        let bad = |key: &'static str, v: f64, why: &'static str| ConfigError::Invalid {
            path: origin.to_string(),
            key,
            value: v.to_string(),
            why,
        };
        if c.hole.reinspect_mm > c.hole.defect_mm {
            return Err(bad("hole.reinspect_mm", c.hole.reinspect_mm, "must not exceed hole.defect_mm"));
        }
        if c.bump.reinspect > c.bump.defect {
            return Err(bad("bump.reinspect", c.bump.reinspect, "must not exceed bump.defect"));
        }
        for (key, v) in [
            ("hole.nominal_mm", c.hole.nominal_mm),
            ("hole.reinspect_mm", c.hole.reinspect_mm),
            ("hole.defect_mm", c.hole.defect_mm),
            ("size.nominal_mm", c.size.nominal_mm),
            ("size.reinspect_mm", c.size.reinspect_mm),
            ("bump.reinspect", c.bump.reinspect),
            ("categories.xy_limit_mm", c.categories.xy_limit_mm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(key, v, "must be a positive number"));
            }
        }
        Ok(())
    }
}

/// The verdict of a cube.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Acceptable,
    Reinspect,
    Defective,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Acceptable => "acceptable",
            Verdict::Reinspect => "reinspect",
            Verdict::Defective => "defective",
        }
    }
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One face of a cube as the batch or the station saw it.
#[derive(Clone, Debug)]
pub struct FaceRecord {
    pub face: u8,
    /// Camera 1‥6 when known (manifest or station).
    pub camera: Option<usize>,
    pub result: Result<FaceMeasurement, String>,
}

impl FaceRecord {
    /// A face rebuilt from stored columns (a database row): `ok` with its four measured values
    /// (x_hole, y_hole, size_x, size_y) is a measurement, anything else the stored error.
    #[allow(clippy::too_many_arguments)]
    pub fn from_stored(
        face: u8,
        camera: Option<usize>,
        status: &str,
        reason: Option<&str>,
        orientation: Option<u8>,
        values_mm: Option<[f64; 4]>,
        p_bump: Option<f64>,
        hole_d_mm: Option<f64>,
    ) -> Self {
        let result = match (status, values_mm) {
            ("ok", Some([x, y, sx, sy])) => Ok(FaceMeasurement {
                x_hole_mm: x,
                y_hole_mm: y,
                size_x_mm: sx,
                size_y_mm: sy,
                extent_x_mm: sx,
                extent_y_mm: sy,
                p_bump: p_bump.unwrap_or(0.0),
                hole_d_mm: hole_d_mm.unwrap_or(0.0),
                orientation: orientation.unwrap_or(0),
                ..Default::default()
            }),
            ("ok", None) => Err("incomplete measurement row".to_string()),
            (s, _) => Err(reason.filter(|r| !r.is_empty()).unwrap_or(s).to_string()),
        };
        FaceRecord { face, camera, result }
    }
}

/// A reason for a verdict, with the severity it implies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reason {
    pub verdict: Verdict,
    /// A short key for counting (`x_hole`, `size_y`, `p_bump`, `unusable`, …).
    pub key: String,
    pub text: String,
}

/// The classification of one cube.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CubeResult {
    pub cube_id: String,
    pub verdict: Verdict,
    pub reasons: Vec<Reason>,
    /// Die label of the Z face (the one whose hole is closest to nominal).
    pub z_face: Option<u8>,
    /// Robot category 1‥48 when the arm takes the cube.
    pub category: Option<u8>,
}

/// The hole's distances from its two near edges in the face's own frame.
pub fn face_frame_hole(m: &FaceMeasurement) -> [f64; 2] {
    if m.orientation.is_multiple_of(2) {
        [m.x_hole_mm, m.y_hole_mm]
    } else {
        [m.y_hole_mm, m.x_hole_mm]
    }
}

/// Classifies one cube. `reinspection_pass` turns reinspect into defective (the second look).
pub fn classify(cube_id: &str, faces: &[FaceRecord], c: &Criteria, reinspection_pass: bool) -> CubeResult {
    let mut reasons = Vec::new();
    let mut push = |verdict: Verdict, key: &str, text: String| reasons.push(Reason { verdict, key: key.into(), text });
    for label in 1..=6u8 {
        let recs: Vec<&FaceRecord> = faces.iter().filter(|f| f.face == label).collect();
        if recs.is_empty() {
            push(Verdict::Reinspect, "missing_face", format!("face {label}: missing"));
            continue;
        }
        for rec in recs {
            let m = match &rec.result {
                Ok(m) => m,
                Err(e) => {
                    push(Verdict::Reinspect, "unusable", format!("face {label}: {e}"));
                    continue;
                }
            };
            let h = &c.hole;
            for (name, v) in [("x_hole", m.x_hole_mm), ("y_hole", m.y_hole_mm)] {
                let dev = v - h.nominal_mm;
                let sign = if dev > 0.0 { ">" } else { "<" };
                let pm = if dev > 0.0 { "+" } else { "-" };
                if dev.abs() > h.defect_mm {
                    push(
                        Verdict::Defective,
                        name,
                        format!("face {label}: {name} {v:.3} mm {sign} {}{pm}{}", h.nominal_mm, h.defect_mm),
                    );
                } else if dev.abs() > h.reinspect_mm {
                    push(
                        Verdict::Reinspect,
                        name,
                        format!("face {label}: {name} {v:.3} mm {sign} {}{pm}{}", h.nominal_mm, h.reinspect_mm),
                    );
                }
            }
            let s = &c.size;
            for (name, v) in [("size_x", m.size_x_mm), ("size_y", m.size_y_mm)] {
                let dev = v - s.nominal_mm;
                if dev.abs() > s.reinspect_mm {
                    let (sign, pm) = if dev > 0.0 { (">", "+") } else { ("<", "-") };
                    push(
                        Verdict::Reinspect,
                        name,
                        format!("face {label}: {name} {v:.3} mm {sign} {}{pm}{}", s.nominal_mm, s.reinspect_mm),
                    );
                }
            }
            if m.p_bump > c.bump.defect {
                push(Verdict::Defective, "p_bump", format!("face {label}: P_bump {:.2} > {}", m.p_bump, c.bump.defect));
            } else if m.p_bump > c.bump.reinspect {
                push(
                    Verdict::Reinspect,
                    "p_bump",
                    format!("face {label}: P_bump {:.2} > {}", m.p_bump, c.bump.reinspect),
                );
            }
        }
    }
    let mut verdict = reasons.iter().map(|r| r.verdict).max().unwrap_or(Verdict::Acceptable);
    if reinspection_pass && verdict == Verdict::Reinspect {
        verdict = Verdict::Defective;
    }
    let (z_face, category) = categorize(faces, c);
    CubeResult { cube_id: cube_id.to_string(), verdict, reasons, z_face, category }
}

/// Pair index (0: faces 1/6, 1: 2/5, 2: 3/4) of a die label.
fn pair_of(face: u8) -> usize {
    match face {
        1 | 6 => 0,
        2 | 5 => 1,
        _ => 2,
    }
}

/// The face of a pair that gives the hole position: imaged at point 2 when known, else label 4‥6.
fn reading_face(faces: &[FaceRecord], pair: usize) -> Option<(&FaceRecord, &FaceMeasurement)> {
    let ok: Vec<(&FaceRecord, &FaceMeasurement)> = faces
        .iter()
        .filter(|f| pair_of(f.face) == pair)
        .filter_map(|f| f.result.as_ref().ok().map(|m| (f, m)))
        .collect();
    ok.iter()
        .find(|(f, _)| f.camera.is_some_and(|c| c >= 4))
        .or_else(|| ok.iter().find(|(f, _)| f.camera.is_none() && f.face >= 4))
        .or(ok.first())
        .copied()
}

/// The roles of a cube's three holes: Z (closest to nominal), X and Y (the other two pairs in
/// order), each with the face record its position is read from, and the axis (0‥2) the Z hole lay
/// along during imaging.
pub struct CubeAxes<'a> {
    pub z: (&'a FaceRecord, &'a FaceMeasurement),
    pub x: (&'a FaceRecord, &'a FaceMeasurement),
    pub y: (&'a FaceRecord, &'a FaceMeasurement),
    pub axis: u8,
}

/// Assigns Z, X and Y; None unless all six faces were measured.
pub fn cube_axes<'a>(faces: &'a [FaceRecord], nominal_mm: f64) -> Option<CubeAxes<'a>> {
    if faces.len() < 6 || faces.iter().any(|f| f.result.is_err()) {
        return None;
    }
    let per_pair: Vec<(&FaceRecord, &FaceMeasurement)> =
        (0..3).map(|p| reading_face(faces, p)).collect::<Option<Vec<_>>>()?;
    let deviation = |m: &FaceMeasurement| (m.x_hole_mm - nominal_mm).hypot(m.y_hole_mm - nominal_mm);
    let z = (0..3).min_by(|&a, &b| deviation(per_pair[a].1).total_cmp(&deviation(per_pair[b].1)))?;
    let others: Vec<usize> = (0..3).filter(|&p| p != z).collect();
    // The axis the Z hole lies along during imaging: from the camera that saw the Z face, else its pair.
    let axis = per_pair[z].0.camera.map(|cam| (cam.max(1) - 1) % 3).unwrap_or(z) as u8;
    Some(CubeAxes { z: per_pair[z], x: per_pair[others[0]], y: per_pair[others[1]], axis })
}

/// Whether the arm may take the cube: no size or protrusion defect, Z hole within the defect cuts,
/// X and Y holes within the category limit.
fn eligible(faces: &[FaceRecord], axes: &CubeAxes, c: &Criteria) -> bool {
    let nominal = c.hole.nominal_mm;
    let sized_ok = faces.iter().filter_map(|f| f.result.as_ref().ok()).all(|m| {
        (m.size_x_mm - c.size.nominal_mm).abs() <= c.size.reinspect_mm
            && (m.size_y_mm - c.size.nominal_mm).abs() <= c.size.reinspect_mm
            && m.p_bump <= c.bump.defect
    });
    let zm = axes.z.1;
    let z_ok = (zm.x_hole_mm - nominal).abs() <= c.hole.defect_mm && (zm.y_hole_mm - nominal).abs() <= c.hole.defect_mm;
    let xy_ok = [axes.x.1, axes.y.1]
        .iter()
        .all(|m| face_frame_hole(m).iter().all(|v| (v - nominal).abs() <= c.categories.xy_limit_mm));
    sized_ok && z_ok && xy_ok
}

/// Group 0‥3 of a hole position: quadrant against the (u, v) cuts.
fn group(uv: [f64; 2], cuts: [f64; 2]) -> u8 {
    (uv[0] > cuts[0]) as u8 * 2 + (uv[1] > cuts[1]) as u8
}

/// The Z face and the robot category (1‥48), or no category when the arm must leave the cube.
pub fn categorize(faces: &[FaceRecord], c: &Criteria) -> (Option<u8>, Option<u8>) {
    let Some(axes) = cube_axes(faces, c.hole.nominal_mm) else { return (None, None) };
    let z_face = Some(axes.z.0.face);
    if !eligible(faces, &axes, c) {
        return (z_face, None);
    }
    let gx = group(face_frame_hole(axes.x.1), c.categories.x_face_cuts_mm);
    let gy = group(face_frame_hole(axes.y.1), c.categories.y_face_cuts_mm);
    (z_face, Some(axes.axis * 16 + gx * 4 + gy + 1))
}

/// Count and positional spread of one group.
#[derive(Clone, Debug, Default, Serialize)]
pub struct GroupStat {
    pub count: usize,
    /// Diagonal of the bounding box of the group's (u, v) positions: an upper bound of the largest
    /// distance between two holes of the group.
    pub spread_um: f64,
}

/// Cuts derived from measured data.
#[derive(Clone, Debug, Serialize)]
pub struct CutsReport {
    pub x_face_cuts_mm: [f64; 2],
    pub y_face_cuts_mm: [f64; 2],
    pub x_groups: [GroupStat; 4],
    pub y_groups: [GroupStat; 4],
    pub categories: std::collections::BTreeMap<u8, usize>,
    pub cubes_used: usize,
    pub cubes_left: usize,
}

fn median_of(mut v: Vec<f64>, fallback: f64) -> f64 {
    if v.is_empty() {
        return fallback;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn group_stats(points: &[([f64; 2], u8)]) -> [GroupStat; 4] {
    let mut out: [GroupStat; 4] = Default::default();
    for (g, stat) in out.iter_mut().enumerate() {
        let pts: Vec<[f64; 2]> = points.iter().filter(|(_, k)| *k as usize == g).map(|(p, _)| *p).collect();
        stat.count = pts.len();
        if pts.len() > 1 {
            let range = |k: usize| {
                let lo = pts.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
                let hi = pts.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
                hi - lo
            };
            stat.spread_um = range(0).hypot(range(1)) * 1000.0;
        }
    }
    out
}

/// Derives quadrant cuts at the medians of the X and Y faces' hole coordinates (so each group gets
/// about a quarter of the cubes, as the paper did), and reports each group's count and spread.
pub fn derive_cuts(cubes: &[Vec<FaceRecord>], c: &Criteria) -> CutsReport {
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    let mut left = 0;
    let mut eligible_cubes = Vec::new();
    for faces in cubes {
        match cube_axes(faces, c.hole.nominal_mm) {
            Some(axes) if eligible(faces, &axes, c) => {
                xs.push(face_frame_hole(axes.x.1));
                ys.push(face_frame_hole(axes.y.1));
                eligible_cubes.push(faces);
            }
            _ => left += 1,
        }
    }
    let n = c.hole.nominal_mm;
    let cut = |pts: &[[f64; 2]], k: usize| median_of(pts.iter().map(|p| p[k]).collect(), n);
    let x_cuts = [cut(&xs, 0), cut(&xs, 1)];
    let y_cuts = [cut(&ys, 0), cut(&ys, 1)];
    let mut with_cuts = c.clone();
    with_cuts.categories.x_face_cuts_mm = x_cuts;
    with_cuts.categories.y_face_cuts_mm = y_cuts;
    let mut categories = std::collections::BTreeMap::new();
    for faces in &eligible_cubes {
        if let (_, Some(cat)) = categorize(faces, &with_cuts) {
            *categories.entry(cat).or_insert(0) += 1;
        }
    }
    let xg: Vec<([f64; 2], u8)> = xs.iter().map(|p| (*p, group(*p, x_cuts))).collect();
    let yg: Vec<([f64; 2], u8)> = ys.iter().map(|p| (*p, group(*p, y_cuts))).collect();
    CutsReport {
        x_face_cuts_mm: x_cuts,
        y_face_cuts_mm: y_cuts,
        x_groups: group_stats(&xg),
        y_groups: group_stats(&yg),
        categories,
        cubes_used: xs.len(),
        cubes_left: left,
    }
}

impl CutsReport {
    pub fn text(&self) -> String {
        let mut s = format!(
            "{} cubes used, {} left by the arm (defects, unusable faces, or beyond the X/Y limit)\n",
            self.cubes_used, self.cubes_left
        );
        for (name, cuts, groups) in
            [("X", self.x_face_cuts_mm, &self.x_groups), ("Y", self.y_face_cuts_mm, &self.y_groups)]
        {
            s += &format!("{name} face cuts: u {:.3} mm, v {:.3} mm\n", cuts[0], cuts[1]);
            for (g, st) in groups.iter().enumerate() {
                let ok = if st.spread_um < 500.0 { "ok" } else { "TOO WIDE for a fibre" };
                s += &format!(
                    "  group {g} (u {}, v {}): {:>5} cubes, spread {:>5.0} um {ok}\n",
                    if g >= 2 { ">" } else { "<=" },
                    if g % 2 == 1 { ">" } else { "<=" },
                    st.count,
                    st.spread_um
                );
            }
        }
        s += &format!("categories filled: {} of 48\n", self.categories.len());
        s += &format!(
            "\n[categories]\nx_face_cuts_mm = [{:.3}, {:.3}]\ny_face_cuts_mm = [{:.3}, {:.3}]\n",
            self.x_face_cuts_mm[0], self.x_face_cuts_mm[1], self.y_face_cuts_mm[0], self.y_face_cuts_mm[1]
        );
        s
    }
}
