//! Cube verdicts from face measurements: the paper's criteria (§3.8), the reinspection rule (§5.2) and
//! the categories of the robot sorting (§6.1; 48 with the paper's quadrants). Pure functions over [`FaceRecord`]s.
//!
//! Face frame of a measured face: `(u, v)` are the hole's distances from the two edges it is near,
//! independent of how the face lay on the platform: for orientations 0 and 2 `u = x_hole`,
//! `v = y_hole`; for 1 and 3 (the face turned by 90°) they swap.
//!
//! Which face of an opposite pair gives a hole's position for the categories: the one imaged at
//! imaging point 2 (cameras 4–6, from the manifest; without a manifest the higher die label, 4–6),
//! because that is the pose in which the arm picks the cube and keeps its orientation into the slot.

mod identity;
pub use identity::{CriteriaIdentity, UNKNOWN_CRITERIA};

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

/// The robot categories (§6.1): the Z hole's axis (3) × the X face's hole group × the Y face's hole
/// group. A face's group is the cell of its hole's `(u, v)` among the cuts along `u` and along `v`:
/// `n` cuts along an axis give `n + 1` groups there. One cut on each axis (the paper's quadrants)
/// gives 4 groups per face and 3 × 4 × 4 = 48 categories; two cuts give 9 per face and 243.
///
/// Categories are numbered `axis × (Gx·Gy) + gx × Gy + gy + 1` with `Gx`, `Gy` the groups per
/// face and `gx = iu × (cuts_v + 1) + iv` the group of the X face's hole (the same for `gy`); the
/// slot of the robot's box a category goes to has the same number. At most 255 categories.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CategoryCutsFile")]
pub struct CategoryCuts {
    /// Cuts along `u` and along `v` of the X face's hole, ascending.
    pub x_face_u_cuts_mm: Vec<f64>,
    pub x_face_v_cuts_mm: Vec<f64>,
    /// Cuts along `u` and along `v` of the Y face's hole, ascending.
    pub y_face_u_cuts_mm: Vec<f64>,
    pub y_face_v_cuts_mm: Vec<f64>,
    pub xy_limit_mm: f64,
}

/// `[categories]` as written: the four cut lists, or the older `x_face_cuts_mm = [u, v]` form (one
/// cut per axis) that files from before any number of cuts still use.
#[derive(Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct CategoryCutsFile {
    x_face_u_cuts_mm: Option<Vec<f64>>,
    x_face_v_cuts_mm: Option<Vec<f64>>,
    y_face_u_cuts_mm: Option<Vec<f64>>,
    y_face_v_cuts_mm: Option<Vec<f64>>,
    x_face_cuts_mm: Option<[f64; 2]>,
    y_face_cuts_mm: Option<[f64; 2]>,
    xy_limit_mm: Option<f64>,
}

impl TryFrom<CategoryCutsFile> for CategoryCuts {
    type Error = String;
    fn try_from(f: CategoryCutsFile) -> Result<Self, String> {
        let d = CategoryCuts::default();
        let face = |name: &str,
                    pair: Option<[f64; 2]>,
                    u: Option<Vec<f64>>,
                    v: Option<Vec<f64>>,
                    du: Vec<f64>,
                    dv: Vec<f64>| {
            match (pair, u.is_some() || v.is_some()) {
                (Some(_), true) => Err(format!(
                    "categories: {name}_face_cuts_mm and {name}_face_u_cuts_mm / {name}_face_v_cuts_mm both given: keep one form"
                )),
                (Some([cu, cv]), false) => Ok((vec![cu], vec![cv])),
                (None, _) => Ok((u.unwrap_or(du), v.unwrap_or(dv))),
            }
        };
        let (xu, xv) = face(
            "x",
            f.x_face_cuts_mm,
            f.x_face_u_cuts_mm,
            f.x_face_v_cuts_mm,
            d.x_face_u_cuts_mm,
            d.x_face_v_cuts_mm,
        )?;
        let (yu, yv) = face(
            "y",
            f.y_face_cuts_mm,
            f.y_face_u_cuts_mm,
            f.y_face_v_cuts_mm,
            d.y_face_u_cuts_mm,
            d.y_face_v_cuts_mm,
        )?;
        Ok(CategoryCuts {
            x_face_u_cuts_mm: xu,
            x_face_v_cuts_mm: xv,
            y_face_u_cuts_mm: yu,
            y_face_v_cuts_mm: yv,
            xy_limit_mm: f.xy_limit_mm.unwrap_or(d.xy_limit_mm),
        })
    }
}

/// The most categories a station can sort into: a slot number is one byte in the record.
pub const MAX_CATEGORIES: usize = 255;

impl CategoryCuts {
    /// The paper's quadrants with every cut at `cut_mm`.
    pub fn quadrants(cut_mm: f64) -> Self {
        Self {
            x_face_u_cuts_mm: vec![cut_mm],
            x_face_v_cuts_mm: vec![cut_mm],
            y_face_u_cuts_mm: vec![cut_mm],
            y_face_v_cuts_mm: vec![cut_mm],
            xy_limit_mm: 0.35,
        }
    }

    /// Hole groups on the X face and on the Y face.
    pub fn groups_per_face(&self) -> (usize, usize) {
        (
            (self.x_face_u_cuts_mm.len() + 1) * (self.x_face_v_cuts_mm.len() + 1),
            (self.y_face_u_cuts_mm.len() + 1) * (self.y_face_v_cuts_mm.len() + 1),
        )
    }

    /// Categories: 3 axes × X groups × Y groups.
    pub fn count(&self) -> usize {
        let (gx, gy) = self.groups_per_face();
        3 * gx * gy
    }

    /// Group of the X face's hole at `uv` (0 ‥ X groups − 1).
    pub fn x_group(&self, uv: [f64; 2]) -> usize {
        cell(uv, &self.x_face_u_cuts_mm, &self.x_face_v_cuts_mm)
    }

    /// Group of the Y face's hole at `uv` (0 ‥ Y groups − 1).
    pub fn y_group(&self, uv: [f64; 2]) -> usize {
        cell(uv, &self.y_face_u_cuts_mm, &self.y_face_v_cuts_mm)
    }

    /// The category (1 ‥ [`Self::count`]) of a cube whose Z hole is along `axis` (0‥2) with its X
    /// and Y faces' holes in groups `gx` and `gy`.
    pub fn category(&self, axis: usize, gx: usize, gy: usize) -> usize {
        let (nx, ny) = self.groups_per_face();
        axis * nx * ny + gx * ny + gy + 1
    }

    /// What a category number stands for: `(axis, gx, gy)`, or none outside 1 ‥ [`Self::count`].
    pub fn decompose(&self, category: usize) -> Option<(usize, usize, usize)> {
        let (nx, ny) = self.groups_per_face();
        (1..=self.count()).contains(&category).then(|| {
            let i = category - 1;
            (i / (nx * ny), (i % (nx * ny)) / ny, i % ny)
        })
    }

    fn check(&self, bad: &dyn Fn(&'static str, String, &'static str) -> ConfigError) -> Result<(), ConfigError> {
        for (key, cuts) in [
            ("categories.x_face_u_cuts_mm", &self.x_face_u_cuts_mm),
            ("categories.x_face_v_cuts_mm", &self.x_face_v_cuts_mm),
            ("categories.y_face_u_cuts_mm", &self.y_face_u_cuts_mm),
            ("categories.y_face_v_cuts_mm", &self.y_face_v_cuts_mm),
        ] {
            let shown = || format!("{cuts:?}");
            if !cuts.iter().all(|v| v.is_finite() && *v > 0.0) {
                return Err(bad(key, shown(), "every cut must be a positive number of mm"));
            }
            if cuts.windows(2).any(|w| w[0] >= w[1]) {
                return Err(bad(key, shown(), "cuts must be in ascending order, each once"));
            }
        }
        if self.count() > MAX_CATEGORIES {
            let (gx, gy) = self.groups_per_face();
            return Err(bad(
                "categories",
                format!("3 axes × {gx} × {gy} groups = {} categories", self.count()),
                "a station sorts into at most 255 categories: use fewer cuts",
            ));
        }
        Ok(())
    }
}

/// Cell of `uv` among ascending cuts along u and along v: `iu × (v cuts + 1) + iv`, where `iu` is
/// the number of u cuts below `u` (a value on a cut belongs to the lower cell).
fn cell(uv: [f64; 2], u_cuts: &[f64], v_cuts: &[f64]) -> usize {
    let iu = u_cuts.iter().filter(|&&c| uv[0] > c).count();
    let iv = v_cuts.iter().filter(|&&c| uv[1] > c).count();
    iu * (v_cuts.len() + 1) + iv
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
        Self::quadrants(2.92)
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
        let bad_cuts = |key: &'static str, value: String, why: &'static str| ConfigError::Invalid {
            path: origin.to_string(),
            key,
            value,
            why,
        };
        c.categories.check(&bad_cuts)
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
    /// Robot category (1‥48 with the paper's quadrants) when the arm takes the cube.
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

/// The Z face and the robot category (1 ‥ [`CategoryCuts::count`]), or no category when the arm
/// must leave the cube.
pub fn categorize(faces: &[FaceRecord], c: &Criteria) -> (Option<u8>, Option<u8>) {
    let Some(axes) = cube_axes(faces, c.hole.nominal_mm) else { return (None, None) };
    let z_face = Some(axes.z.0.face);
    if !eligible(faces, &axes, c) {
        return (z_face, None);
    }
    let k = &c.categories;
    let category =
        k.category(axes.axis as usize, k.x_group(face_frame_hole(axes.x.1)), k.y_group(face_frame_hole(axes.y.1)));
    // `validate` keeps the count within a byte.
    (z_face, u8::try_from(category).ok())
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
    /// Groups per face axis the cuts were derived for.
    pub groups_per_axis: usize,
    pub cuts: CategoryCuts,
    /// Each group's count and spread, X face then Y face, by group number.
    pub x_groups: Vec<GroupStat>,
    pub y_groups: Vec<GroupStat>,
    pub categories: std::collections::BTreeMap<u8, usize>,
    pub cubes_used: usize,
    pub cubes_left: usize,
}

/// The `k`-th of `n − 1` cuts that split `values` into `n` groups of nearly equal counts (the
/// median for `n = 2`); `fallback` for no values.
fn quantile_cuts(mut values: Vec<f64>, n: usize, fallback: f64) -> Vec<f64> {
    values.sort_by(|a, b| a.total_cmp(b));
    let len = values.len();
    let mut cuts: Vec<f64> = (1..n)
        .map(|k| {
            if len == 0 {
                return fallback;
            }
            // Midway between the last value of group k − 1 and the first of group k.
            let pos = k * len / n;
            if pos == 0 {
                values[0]
            } else if pos >= len {
                values[len - 1]
            } else {
                (values[pos - 1] + values[pos]) / 2.0
            }
        })
        .collect();
    // Ties leave equal cuts; spread them by a nanometre so that the list stays ascending.
    for i in 1..cuts.len() {
        if cuts[i] <= cuts[i - 1] {
            cuts[i] = cuts[i - 1] + 1e-6;
        }
    }
    cuts
}

fn group_stats(points: &[([f64; 2], usize)], groups: usize) -> Vec<GroupStat> {
    (0..groups)
        .map(|g| {
            let pts: Vec<[f64; 2]> = points.iter().filter(|(_, k)| *k == g).map(|(p, _)| *p).collect();
            let mut stat = GroupStat { count: pts.len(), spread_um: 0.0 };
            if pts.len() > 1 {
                let range = |k: usize| {
                    let lo = pts.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
                    let hi = pts.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
                    hi - lo
                };
                stat.spread_um = range(0).hypot(range(1)) * 1000.0;
            }
            stat
        })
        .collect()
}

/// Derives cuts that split the X and Y faces' hole coordinates into `groups_per_axis` groups of
/// nearly equal counts along each face axis (for 2, the medians: a quarter of the cubes per group,
/// as the paper did), and reports each group's count and spread. The limits other than the cuts
/// come from `c`. Refused when the categories would not fit a station ([`MAX_CATEGORIES`]).
pub fn derive_cuts(cubes: &[Vec<FaceRecord>], c: &Criteria, groups_per_axis: usize) -> Result<CutsReport, ConfigError> {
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
    let n = groups_per_axis.max(1);
    let nominal = c.hole.nominal_mm;
    let cuts_of = |pts: &[[f64; 2]], k: usize| quantile_cuts(pts.iter().map(|p| p[k]).collect(), n, nominal);
    let mut with_cuts = c.clone();
    with_cuts.categories = CategoryCuts {
        x_face_u_cuts_mm: cuts_of(&xs, 0),
        x_face_v_cuts_mm: cuts_of(&xs, 1),
        y_face_u_cuts_mm: cuts_of(&ys, 0),
        y_face_v_cuts_mm: cuts_of(&ys, 1),
        xy_limit_mm: c.categories.xy_limit_mm,
    };
    with_cuts.validate("the derived cuts")?;
    let k = &with_cuts.categories;
    let mut categories = std::collections::BTreeMap::new();
    for faces in &eligible_cubes {
        if let (_, Some(cat)) = categorize(faces, &with_cuts) {
            *categories.entry(cat).or_insert(0) += 1;
        }
    }
    let (gx, gy) = k.groups_per_face();
    let xg: Vec<([f64; 2], usize)> = xs.iter().map(|p| (*p, k.x_group(*p))).collect();
    let yg: Vec<([f64; 2], usize)> = ys.iter().map(|p| (*p, k.y_group(*p))).collect();
    Ok(CutsReport {
        groups_per_axis: n,
        x_groups: group_stats(&xg, gx),
        y_groups: group_stats(&yg, gy),
        cuts: with_cuts.categories,
        categories,
        cubes_used: xs.len(),
        cubes_left: left,
    })
}

/// `[2.910, 2.935]` with three decimals, as the criteria file takes it.
fn mm_list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", items.join(", "))
}

impl CutsReport {
    pub fn text(&self) -> String {
        let mut s = format!(
            "{} cubes used, {} left by the arm (defects, unusable faces, or beyond the X/Y limit)\n",
            self.cubes_used, self.cubes_left
        );
        let k = &self.cuts;
        for (name, u, v, groups) in [
            ("X", &k.x_face_u_cuts_mm, &k.x_face_v_cuts_mm, &self.x_groups),
            ("Y", &k.y_face_u_cuts_mm, &k.y_face_v_cuts_mm, &self.y_groups),
        ] {
            s += &format!("{name} face cuts: u {} mm, v {} mm\n", mm_list(u), mm_list(v));
            for (g, st) in groups.iter().enumerate() {
                let ok = if st.spread_um < 500.0 { "ok" } else { "TOO WIDE for a fibre" };
                let (iu, iv) = (g / (v.len() + 1), g % (v.len() + 1));
                s += &format!(
                    "  group {g} (u {}, v {}): {:>5} cubes, spread {:>5.0} um {ok}\n",
                    iu + 1,
                    iv + 1,
                    st.count,
                    st.spread_um
                );
            }
        }
        let (gx, gy) = k.groups_per_face();
        s += &format!(
            "categories filled: {} of {} (3 axes × {gx} × {gy}); the robot's box needs robot.box_layout = [3, {gx}, {gy}] or larger\n",
            self.categories.len(),
            k.count()
        );
        s += &format!(
            "\n[categories]\nx_face_u_cuts_mm = {}\nx_face_v_cuts_mm = {}\ny_face_u_cuts_mm = {}\ny_face_v_cuts_mm = {}\n",
            mm_list(&k.x_face_u_cuts_mm),
            mm_list(&k.x_face_v_cuts_mm),
            mm_list(&k.y_face_u_cuts_mm),
            mm_list(&k.y_face_v_cuts_mm)
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_cut_per_axis_numbers_the_paper_s_48_categories() {
        let k = CategoryCuts::default();
        assert_eq!(k.groups_per_face(), (4, 4));
        assert_eq!(k.count(), 48);
        // Hand-worked: Z along axis 2, X face's hole beyond the u cut and below the v cut (group 2),
        // Y face's hole beyond both (group 3): 2·16 + 2·4 + 3 + 1 = 44.
        assert_eq!(k.x_group([3.0, 2.8]), 2);
        assert_eq!(k.y_group([3.0, 3.0]), 3);
        assert_eq!(k.category(2, 2, 3), 44);
        assert_eq!(k.decompose(44), Some((2, 2, 3)));
        assert_eq!(k.decompose(49), None);
        // On a cut: the lower group.
        assert_eq!(k.x_group([2.92, 2.92]), 0);
    }

    #[test]
    fn two_cuts_per_axis_give_243_categories() {
        let mut k = CategoryCuts::quadrants(2.92);
        k.x_face_u_cuts_mm = vec![2.85, 2.99];
        k.x_face_v_cuts_mm = vec![2.85, 2.99];
        k.y_face_u_cuts_mm = vec![2.85, 2.99];
        k.y_face_v_cuts_mm = vec![2.85, 2.99];
        assert_eq!(k.groups_per_face(), (9, 9));
        assert_eq!(k.count(), 243);
        // u 3.1 is beyond both cuts (iu 2), v 2.9 between them (iv 1): 2·3 + 1 = 7.
        assert_eq!(k.x_group([3.1, 2.9]), 7);
        assert_eq!(k.category(0, 7, 0), 7 * 9 + 1);
        assert_eq!(k.category(2, 8, 8), 243);
        for c in 1..=243 {
            let (a, gx, gy) = k.decompose(c).unwrap();
            assert_eq!(k.category(a, gx, gy), c);
        }
    }

    #[test]
    fn too_many_categories_and_unordered_cuts_are_refused_with_the_numbers() {
        let mut c = Criteria::default();
        c.categories.x_face_u_cuts_mm = vec![2.8, 2.9, 3.0];
        c.categories.y_face_u_cuts_mm = vec![2.8, 2.9, 3.0];
        // 3 × 8 × 8 = 192: fits.
        c.validate("criteria.toml").unwrap();
        c.categories.x_face_v_cuts_mm = vec![2.8, 2.9, 3.0];
        // 3 × 16 × 8 = 384: does not.
        let e = c.validate("criteria.toml").unwrap_err().to_string();
        assert!(e.contains("3 axes × 16 × 8 groups = 384 categories") && e.contains("at most 255"), "{e}");
        c.categories.x_face_v_cuts_mm = vec![3.0, 2.9];
        let e = c.validate("criteria.toml").unwrap_err().to_string();
        assert!(e.contains("categories.x_face_v_cuts_mm") && e.contains("ascending"), "{e}");
    }

    #[test]
    fn the_older_one_cut_form_still_loads_and_both_forms_at_once_do_not() {
        let old: Criteria = toml::from_str("[categories]\nx_face_cuts_mm = [2.9, 2.95]\n").unwrap();
        assert_eq!(old.categories.x_face_u_cuts_mm, vec![2.9]);
        assert_eq!(old.categories.x_face_v_cuts_mm, vec![2.95]);
        assert_eq!(old.categories.y_face_u_cuts_mm, vec![2.92]);
        let both = toml::from_str::<Criteria>("[categories]\nx_face_cuts_mm = [2.9, 2.95]\nx_face_u_cuts_mm = [2.9]\n");
        let e = both.unwrap_err().to_string();
        assert!(e.contains("keep one form"), "{e}");
    }

    #[test]
    fn quantile_cuts_split_into_equal_groups() {
        let v: Vec<f64> = (0..9).map(|i| i as f64).collect();
        // 9 values into 3 groups of 3: between 2 and 3, and between 5 and 6.
        assert_eq!(quantile_cuts(v.clone(), 3, 0.0), vec![2.5, 5.5]);
        // Into 2: four values below the cut, five above.
        assert_eq!(quantile_cuts(v, 2, 0.0), vec![3.5]);
        assert_eq!(quantile_cuts(vec![], 2, 2.92), vec![2.92]);
    }
}
