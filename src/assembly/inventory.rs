//! The screened inventory as the planner sees it: one [`InventoryCube`] per measured cube, built from
//! its face records by [`InventoryCube::from_faces`], whatever the source — a batch results folder
//! (`faces.csv` + `cubes.csv`), a station database, or the fleet's central database.
//!
//! A cube's pose is a rotation of its frame ([`crate::cube_frame`]): the Z hole the classifier
//! chose goes along the detector's Z and the classifier's X pair along X, in the one pose of
//! [`POSES`] that does so. Every hole end is put into the cube frame through the frame of the face
//! that measured it, turned into the detector by the pose, and read off as the two detector
//! coordinates across the hole — so which face a fibre enters and which coordinate is which come
//! from the rotation, with its handedness, not from the faces' labels.

use super::{Axis, Hole};
use crate::batch::{CubeRow as BatchCubeRow, FaceRow};
use crate::classify::{cube_axes, face_frame_hole, Criteria, FaceRecord, Verdict};
use crate::cube_frame::{face_frame, hole_axis_of_face, AxisDir, Rotation, POSES};
use crate::station::record::Destination;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum InventoryError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("{path}: not a batch results folder (faces.csv and cubes.csv), a station database or a postgres:// URL")]
    UnknownSource { path: String },
    #[error(
        "{source_name}: cubes of {} criteria sets ({}): a category means something only under its criteria; plan one with --criteria FP",
        .fingerprints.len(), .fingerprints.join(", ")
    )]
    SeveralCriteria { source_name: String, fingerprints: Vec<String> },
    #[error("{source_name}: no cubes under criteria {wanted}; the inventory holds {}", if .fingerprints.is_empty() { "none".to_string() } else { .fingerprints.join(", ") })]
    NoSuchCriteria { source_name: String, wanted: String, fingerprints: Vec<String> },
    #[error(transparent)]
    Database(#[from] crate::station::db::DbError),
    #[error(transparent)]
    Fleet(#[from] crate::fleet::FleetError),
}

/// Where a cube waits for assembly.
#[derive(Clone, Debug, PartialEq)]
pub enum Origin {
    /// A station's box or slot, and the cube's label there (its human name; the id is its uid).
    Station { station: Option<std::sync::Arc<str>>, destination: Option<Destination>, label: String },
    /// A batch results folder: the cube is where the batch's images were taken.
    Batch,
}

impl Origin {
    /// Text for the picking list.
    pub fn text(&self) -> String {
        match self {
            Origin::Station { station, destination, label } => {
                let place = match destination {
                    Some(Destination::Box(v)) => format!("box {v}"),
                    Some(Destination::Slot(n)) => format!("slot {n}"),
                    None => "not sorted".into(),
                };
                match station {
                    Some(s) => format!("{s} {place} label {label}"),
                    None => format!("{place} label {label}"),
                }
            }
            Origin::Batch => "batch".into(),
        }
    }
}

/// A measured cube ready for planning. Holes and sizes are indexed by detector axis (X, Y, Z), in
/// the cube's pose.
#[derive(Clone, Debug, PartialEq)]
pub struct InventoryCube {
    pub id: String,
    /// The effective verdict: a lead's decision or a second look where there is one.
    pub verdict: Verdict,
    /// A lead or a second look found it defective after the station classified it (the arm may
    /// have kept it in a slot all the same).
    pub rejected: bool,
    pub category: Option<u8>,
    pub origin: Origin,
    /// The pose: detector ← cube.
    pub pose: Rotation,
    /// Each hole's ends across its fibre, from the turned cube's lowest corner: for the X hole
    /// `(y, z)`, the Y hole `(x, z)`, the Z hole `(x, y)`.
    pub holes: [Hole; 3],
    /// The turned cube's extent along X, Y and Z, mm.
    pub size_mm: [f32; 3],
}

/// Why a cube cannot be placed.
#[derive(Clone, Debug, PartialEq)]
pub struct Unplaced {
    pub id: String,
    pub reason: String,
}

/// A measured cube in its own frame: edge lengths and each hole's two ends (cube frame, mm).
#[derive(Clone, Debug, PartialEq)]
pub struct MeasuredSolid {
    pub lengths_mm: [f64; 3],
    /// Per cube axis: the hole's end on the low face and on the high face.
    pub hole_ends_mm: [[[f64; 3]; 2]; 3],
    pub hole_d_mm: [f64; 3],
}

impl MeasuredSolid {
    /// The solid from six measured faces (each edge length the mean of the four faces that show
    /// it); the reason when a face is missing or unusable.
    pub fn from_faces(faces: &[FaceRecord]) -> Result<Self, String> {
        let mut measured: [Option<&crate::analysis::FaceMeasurement>; 6] = [None; 6];
        for f in faces {
            if let (Some(slot), Ok(m)) = (measured.get_mut(usize::from(f.face).wrapping_sub(1)), f.result.as_ref()) {
                slot.get_or_insert(m);
            }
        }
        let mut sums = [0.0f64; 3];
        let mut counts = [0u32; 3];
        for (i, m) in measured.iter().enumerate() {
            let m = m.ok_or_else(|| format!("face {} not measured", i + 1))?;
            let frame = face_frame(i as u8 + 1).ok_or("face label")?;
            let size = face_frame_size(m);
            for (dir, len) in [(frame.u, size[0]), (frame.v, size[1])] {
                sums[dir.axis as usize] += len;
                counts[dir.axis as usize] += 1;
            }
        }
        let lengths_mm = [0, 1, 2].map(|j| sums[j] / f64::from(counts[j].max(1)));
        let mut hole_ends_mm = [[[0.0; 3]; 2]; 3];
        let mut hole_d_mm = [0.0; 3];
        for low in 1..=3u8 {
            let j = hole_axis_of_face(low) as usize;
            let high = mate_of(low);
            let ends = [low, high].map(|label| {
                let m = measured[usize::from(label) - 1];
                let frame = face_frame(label);
                match (m, frame) {
                    (Some(m), Some(f)) => (f.point(face_frame_hole(m), lengths_mm), m.hole_d_mm),
                    _ => ([0.0; 3], 0.0),
                }
            });
            hole_ends_mm[j] = [ends[0].0, ends[1].0];
            let (dl, dh) = (ends[0].1, ends[1].1);
            hole_d_mm[j] = if dl > 0.0 && dh > 0.0 { (dl + dh) / 2.0 } else { dl.max(dh) };
            if hole_d_mm[j] <= 0.0 {
                return Err(format!("faces {low}/{high}: no hole diameter"));
            }
        }
        Ok(Self { lengths_mm, hole_ends_mm, hole_d_mm })
    }

    /// The holes and extents in the detector frame of a cube turned by `pose`.
    pub fn placed(&self, pose: Rotation) -> ([Hole; 3], [f32; 3]) {
        let ext = pose.extents(self.lengths_mm);
        let mut holes = [Hole::straight(0.0, 0.0, 0.0); 3];
        for j in 0..3u8 {
            let axis = pose.turn(AxisDir::new(j, true)).axis as usize;
            let ends = self.hole_ends_mm[j as usize].map(|p| pose.place(p, self.lengths_mm));
            // The fibre runs along +axis: it enters through the end with the lower coordinate.
            let (entry, exit) = if ends[0][axis] <= ends[1][axis] { (ends[0], ends[1]) } else { (ends[1], ends[0]) };
            let across = |p: [f64; 3]| {
                let mut t = (0..3).filter(|&i| i != axis).map(|i| p[i] as f32);
                [t.next().unwrap_or(0.0), t.next().unwrap_or(0.0)]
            };
            holes[axis] =
                Hole { entry_mm: across(entry), exit_mm: across(exit), d_mm: self.hole_d_mm[j as usize] as f32 };
        }
        (holes, ext.map(|v| v as f32))
    }
}

/// The pose of [`POSES`] that turns cube axis `z_axis` to the detector's Z and `x_axis` to X.
pub fn pose_for(z_axis: u8, x_axis: u8) -> Option<Rotation> {
    POSES
        .iter()
        .copied()
        .find(|r| r.turn(AxisDir::new(z_axis, true)).axis == 2 && r.turn(AxisDir::new(x_axis, true)).axis == 0)
}

impl InventoryCube {
    /// Builds the planner's view of one cube from its measured faces (every verdict: which cubes a
    /// plan uses is the planner's choice); the reason when it cannot.
    pub fn from_faces(
        id: &str,
        verdict: Verdict,
        category: Option<u8>,
        origin: Origin,
        faces: &[FaceRecord],
        criteria: &Criteria,
    ) -> Result<Self, String> {
        let axes =
            cube_axes(faces, criteria.hole.nominal_mm).ok_or_else(|| "not all six faces measured".to_string())?;
        let solid = MeasuredSolid::from_faces(faces)?;
        let pose = pose_for(hole_axis_of_face(axes.z.0.face), hole_axis_of_face(axes.x.0.face))
            .ok_or("no pose puts its holes on the fibres")?;
        let (holes, size_mm) = solid.placed(pose);
        Ok(Self { id: id.to_string(), verdict, rejected: false, category, origin, pose, holes, size_mm })
    }

    pub fn hole(&self, axis: Axis) -> &Hole {
        &self.holes[axis.index()]
    }

    /// The die label that looks down −axis: the entry face of that axis's fibre.
    pub fn entry_face(&self, axis: Axis) -> u8 {
        self.pose.face_towards(AxisDir::new(axis.index() as u8, false))
    }

    /// Whether the station's arm keeps the cube (it has a category).
    pub fn eligible(&self) -> bool {
        self.category.is_some()
    }
}

/// The opposite face of a die label (1–6, 2–5, 3–4).
pub fn mate_of(face: u8) -> u8 {
    7u8.saturating_sub(face)
}

/// The face's edge lengths along its own frame's `u` and `v`.
fn face_frame_size(m: &crate::analysis::FaceMeasurement) -> [f64; 2] {
    if m.orientation.is_multiple_of(2) {
        [m.size_x_mm, m.size_y_mm]
    } else {
        [m.size_y_mm, m.size_x_mm]
    }
}

/// The inventory and the cubes that cannot be part of it.
#[derive(Debug, Default)]
pub struct Inventory {
    pub cubes: Vec<InventoryCube>,
    pub unplaced: Vec<Unplaced>,
    /// The criteria fingerprints the source's cubes were classified under, with their cubes.
    pub criteria: std::collections::BTreeMap<String, u64>,
}

impl Inventory {
    /// A station's cube, by its uid, counted under its criteria; kept when of criteria `only`.
    fn add(
        &mut self,
        c: crate::station::db::InventoryEntry,
        station: Option<std::sync::Arc<str>>,
        only: Option<&str>,
        criteria: &Criteria,
    ) {
        *self.criteria.entry(c.criteria.clone()).or_default() += 1;
        if only.is_some_and(|o| o != c.criteria) {
            return;
        }
        let origin = Origin::Station { station, destination: c.destination, label: c.label };
        let rejected = c.decided && c.verdict == Verdict::Defective;
        let cube = InventoryCube::from_faces(&c.uid, c.verdict, c.category, origin, &c.faces, criteria)
            .map(|cube| InventoryCube { rejected, ..cube });
        self.push(cube, &c.uid);
    }

    fn push(&mut self, r: Result<InventoryCube, String>, id: &str) {
        match r {
            Ok(c) => self.cubes.push(c),
            Err(reason) => self.unplaced.push(Unplaced { id: id.to_string(), reason }),
        }
    }
}

/// Where the inventory comes from, told apart from the argument's text and what is on disk.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    BatchFolder(PathBuf),
    StationDatabase(PathBuf),
    Central(String),
}

impl Source {
    pub fn parse(arg: &str) -> Result<Self, InventoryError> {
        if arg.starts_with("postgres://") || arg.starts_with("postgresql://") {
            return Ok(Source::Central(arg.to_string()));
        }
        let p = PathBuf::from(arg);
        if p.is_dir() && p.join("faces.csv").is_file() && p.join("cubes.csv").is_file() {
            Ok(Source::BatchFolder(p))
        } else if p.is_file() {
            Ok(Source::StationDatabase(p))
        } else {
            Err(InventoryError::UnknownSource { path: arg.to_string() })
        }
    }
}

/// Loads the inventory from any source: of a station's or the fleet's cubes, those classified
/// under criteria `only` (a fingerprint); without it, a source holding cubes of several criteria
/// sets is refused with their list (a category number means something only under its criteria).
pub fn load(
    source: &Source,
    passfile: Option<&Path>,
    criteria: &Criteria,
    only: Option<&str>,
) -> Result<Inventory, InventoryError> {
    let (name, inv) = match source {
        Source::BatchFolder(dir) => return load_batch(dir, criteria),
        Source::StationDatabase(path) => (path.display().to_string(), load_station(path, criteria, only)?),
        Source::Central(url) => {
            let central = crate::fleet::Central::parse(url, passfile)?;
            let mut inv = Inventory::default();
            let mut names: HashMap<String, std::sync::Arc<str>> = HashMap::new();
            // A cube at a time, as the server's rows stream in.
            crate::fleet::for_each_inventory_cube(&central, only, |row| {
                let name = names.entry(row.station.clone()).or_insert_with(|| row.station.as_str().into()).clone();
                inv.add(row.cube, Some(name), only, criteria);
            })?;
            (central.shown.clone(), inv)
        }
    };
    let fingerprints: Vec<String> = inv.criteria.keys().cloned().collect();
    match only {
        None if fingerprints.len() > 1 => Err(InventoryError::SeveralCriteria { source_name: name, fingerprints }),
        Some(w) if !inv.criteria.contains_key(w) && !fingerprints.is_empty() => {
            Err(InventoryError::NoSuchCriteria { source_name: name, wanted: w.to_string(), fingerprints })
        }
        _ => Ok(inv),
    }
}

/// The rows of a CSV file one at a time (a batch folder's `faces.csv` holds six rows per cube: a
/// year's would not fit in memory as rows).
fn csv_rows<T: serde::de::DeserializeOwned>(
    path: &Path,
) -> Result<impl Iterator<Item = Result<T, InventoryError>>, InventoryError> {
    let shown = path.display().to_string();
    let r = csv::Reader::from_path(path)
        .map_err(|e| InventoryError::Format { path: shown.clone(), message: e.to_string() })?;
    Ok(r.into_deserialize::<T>()
        .map(move |x| x.map_err(|e| InventoryError::Format { path: shown.clone(), message: e.to_string() })))
}

/// A batch results folder: verdict and category from `cubes.csv`, faces from `faces.csv`. Both are
/// read a row at a time: a first pass counts each cube's face rows (so the rows of one cube need
/// not be together), and a cube's entry is built as soon as its last face row is read — so the
/// inventory is in the order the cubes' last rows come. What is kept per cube is its entry and one
/// map entry from its id to a few bytes of state.
pub fn load_batch(dir: &Path, criteria: &Criteria) -> Result<Inventory, InventoryError> {
    /// What the loader knows of a cube while reading (its faces wait in `open` while its rows come).
    struct Slot {
        listed: Option<(Verdict, Option<u8>)>,
        rows_left: u32,
    }
    let cubes_path = dir.join("cubes.csv");
    let faces_path = dir.join("faces.csv");
    let mut slots: HashMap<String, Slot> = HashMap::new();
    let mut listed = 0usize;
    for c in csv_rows::<BatchCubeRow>(&cubes_path)? {
        let c = c?;
        let verdict: Verdict = c.verdict.parse().map_err(|_| InventoryError::Format {
            path: cubes_path.display().to_string(),
            message: format!("cube {}: unknown verdict '{}'", c.cube_id, c.verdict),
        })?;
        slots.insert(c.cube_id, Slot { listed: Some((verdict, c.category)), rows_left: 0 });
        listed += 1;
    }
    #[derive(serde::Deserialize)]
    struct Id {
        cube_id: String,
    }
    for r in csv_rows::<Id>(&faces_path)? {
        let id = r?.cube_id;
        match slots.get_mut(&id) {
            Some(slot) => slot.rows_left += 1,
            None => {
                slots.insert(id, Slot { listed: None, rows_left: 1 });
            }
        }
    }
    let mut inv = Inventory { cubes: Vec::with_capacity(listed), unplaced: Vec::new(), criteria: Default::default() };
    let mut open: HashMap<String, Vec<FaceRecord>> = HashMap::new();
    for r in csv_rows::<FaceRow>(&faces_path)? {
        let r = r?;
        let Some(slot) = slots.get_mut(&r.cube_id) else { continue };
        if slot.rows_left == u32::MAX {
            continue;
        }
        slot.rows_left = slot.rows_left.saturating_sub(1);
        let done = slot.rows_left == 0;
        let mut faces = if done { open.remove(&r.cube_id).unwrap_or_default() } else { Vec::new() };
        if r.status != "missing" {
            let record = r.to_record();
            if done {
                faces.push(record);
            } else {
                open.entry(r.cube_id.clone()).or_default().push(record);
            }
        }
        if done {
            match slot.listed {
                Some((verdict, category)) => {
                    let cube =
                        InventoryCube::from_faces(&r.cube_id, verdict, category, Origin::Batch, &faces, criteria);
                    inv.push(cube, &r.cube_id);
                }
                None => inv
                    .unplaced
                    .push(Unplaced { id: r.cube_id.clone(), reason: "in faces.csv but not in cubes.csv".into() }),
            }
            // Done: a second row set of the same id is not read again.
            slot.listed = None;
            slot.rows_left = u32::MAX;
        }
    }
    // Cubes listed without any face row.
    for (id, slot) in slots {
        if let (Some((verdict, category)), 0) = (slot.listed, slot.rows_left) {
            inv.push(InventoryCube::from_faces(&id, verdict, category, Origin::Batch, &[], criteria), &id);
        }
    }
    Ok(inv)
}

/// A station database: the cubes sorted into a box or slot with a verdict (those of criteria
/// `only` where given), each by its uid.
pub fn load_station(path: &Path, criteria: &Criteria, only: Option<&str>) -> Result<Inventory, InventoryError> {
    let db = crate::station::db::Database::open_read_only(path)?;
    let station: Option<std::sync::Arc<str>> = db.station_name()?.map(Into::into);
    let mut inv = Inventory::default();
    // A cube at a time: only its entry is kept.
    db.for_each_inventory_cube(|c| inv.add(c, station.clone(), only, criteria))?;
    Ok(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A simulated cube with every size and hole nominal and no wander.
    fn nominal_spec() -> crate::sim::cube::CubeSpec {
        use crate::sim::cube::{CubeSpec, HoleSpec};
        let hole = HoleSpec { diameter_mm: 1.5, entry_mm: [2.92, 2.92], exit_mm: [2.92, 2.92], machine: 0 };
        CubeSpec { id: "n".into(), lengths_mm: [10.215; 3], holes: [hole.clone(), hole.clone(), hole], bumps: vec![] }
    }

    #[test]
    fn a_hole_offset_towards_a_face_stays_on_that_faces_side_in_every_pose() {
        // The X hole (cube axis X) runs at y = Ly − a: 0.2 mm more of `a` on face 2 moves it 0.2 mm
        // towards face 3 (the −Y face, y = 0), the whole way through.
        let mut spec = nominal_spec();
        spec.holes[0].entry_mm[0] += 0.2;
        spec.holes[0].exit_mm[0] += 0.2;
        let offset = MeasuredSolid::from_faces(&crate::assembly::mc::measured_faces(&spec)).unwrap();
        let nominal = MeasuredSolid::from_faces(&crate::assembly::mc::measured_faces(&nominal_spec())).unwrap();
        for &pose in POSES.iter() {
            let along = pose.turn(AxisDir::new(0, true)).axis as usize;
            // Where face 3 ends up: its outward normal turned into the detector.
            let towards = pose.turn(AxisDir::new(1, false));
            let k = (towards.axis as usize) - usize::from(towards.axis as usize > along);
            let (h, _) = offset.placed(pose);
            let (n, _) = nominal.placed(pose);
            for (end, (got, was)) in
                [(h[along].entry_mm, n[along].entry_mm), (h[along].exit_mm, n[along].exit_mm)].into_iter().enumerate()
            {
                // Face 3 on the low side: the hole is 0.2 mm lower there; on the high side, higher.
                let expect = if towards.positive { 0.2 } else { -0.2 };
                assert!((got[k] - was[k] - expect).abs() < 1e-5, "{pose:?} end {end}: {got:?} vs {was:?}");
                assert!((got[1 - k] - was[1 - k]).abs() < 1e-5, "{pose:?}: the other coordinate stays");
            }
        }
    }

    #[test]
    fn every_pose_of_a_measured_cube_maps_back_to_its_six_faces() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let pop = crate::sim::config::PopulationConfig::paper_with_tails();
        let spec = crate::sim::cube::CubeSpec::sample(
            "s".into(),
            &pop,
            &crate::sim::config::DefectConfig::default(),
            &mut rng,
        );
        let faces = crate::assembly::mc::measured_faces(&spec);
        let solid = MeasuredSolid::from_faces(&faces).unwrap();
        for &pose in POSES.iter() {
            let (holes, ext) = solid.placed(pose);
            for f in &faces {
                let frame = face_frame(f.face).unwrap();
                let m = f.result.as_ref().unwrap();
                // The face in the detector: the side its normal turns to, and the hole end there.
                let dir = pose.turn(frame.normal);
                let axis = dir.axis as usize;
                let h = &holes[axis];
                let end = if dir.positive { h.exit_mm } else { h.entry_mm };
                let mut q = [0.0f64; 3];
                let mut across = end.iter();
                for (i, c) in q.iter_mut().enumerate() {
                    *c = if i == axis {
                        if dir.positive {
                            ext[i] as f64
                        } else {
                            0.0
                        }
                    } else {
                        *across.next().unwrap() as f64
                    };
                }
                let uv = frame.uv(pose.unplace(q, solid.lengths_mm), solid.lengths_mm);
                assert!(
                    (uv[0] - m.x_hole_mm).abs() < 1e-4 && (uv[1] - m.y_hole_mm).abs() < 1e-4,
                    "{pose:?} face {}: {uv:?} vs ({}, {})",
                    f.face,
                    m.x_hole_mm,
                    m.y_hole_mm
                );
            }
        }
    }

    #[test]
    fn the_fibres_enter_the_faces_the_rotation_turns_towards_them() {
        // Worked by hand: with the X pair's hole closest to nominal it goes along Z and the
        // classifier's next pair (1/6, the cube's Z hole) along X. The pose that keeps the holes on
        // the fibres turns cube +X to −Z, cube +Z to −X and so (handedness) cube +Y to −Y: the Z
        // fibre enters face 5, the X fibre face 6, the Y fibre face 4.
        let mut spec = nominal_spec();
        spec.holes[2].entry_mm = [3.05, 2.92];
        spec.holes[2].exit_mm = [3.05, 2.92];
        spec.holes[1].entry_mm = [3.10, 2.92];
        spec.holes[1].exit_mm = [3.10, 2.92];
        let faces = crate::assembly::mc::measured_faces(&spec);
        let c = InventoryCube::from_faces("c", Verdict::Acceptable, None, Origin::Batch, &faces, &Criteria::default())
            .unwrap();
        assert_eq!([Axis::Z, Axis::X, Axis::Y].map(|a| c.entry_face(a)), [5, 6, 4]);
        // The cube's Z hole is 0.13 mm off along the cube's x, towards face 5 (+X) — which looks
        // down −Z: along X in the detector its hole stays at the nominal (L − s, ·), now 0.13 mm
        // lower in z (towards face 5 at the bottom).
        let x = c.hole(Axis::X);
        assert!((x.entry_mm[0] - (10.215 - 2.92)).abs() < 1e-4, "{x:?}");
        assert!((x.entry_mm[1] - (10.215 - 2.92 - 0.13)).abs() < 1e-4, "{x:?}");
    }

    #[test]
    fn incomplete_cubes_are_refused_and_defective_ones_kept_with_their_verdict() {
        let faces = crate::assembly::mc::measured_faces(&nominal_spec());
        let d = InventoryCube::from_faces("d", Verdict::Defective, None, Origin::Batch, &faces, &Criteria::default());
        assert_eq!(d.map(|c| c.verdict), Ok(Verdict::Defective));
        let mut faces = faces;
        faces[4].result = Err("no hole found".into());
        let r = InventoryCube::from_faces("m", Verdict::Reinspect, None, Origin::Batch, &faces, &Criteria::default());
        assert_eq!(r, Err("not all six faces measured".to_string()));
    }

    #[test]
    fn a_batch_folder_is_read_a_row_at_a_time_whatever_the_order_of_its_rows() {
        let dir = tempfile::tempdir().unwrap();
        let row = |id: &str, face: u8| {
            format!("{id},{face},{id}/face{face}.png,ok,,2.92,2.93,10.2,10.3,10.22,10.32,0.01,1.5,0.1,0,{face},1,0.05,0.05,,,,,\n")
        };
        let mut faces = String::from(
            "cube_id,face,file,status,reason,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm,extent_x_mm,extent_y_mm,\
             p_bump,hole_d_mm,tilt_deg,orientation,camera,platform,edge_rms_px,circle_rms_px,x_hole_raw_mm,\
             y_hole_raw_mm,size_x_raw_mm,size_y_raw_mm,lens\n",
        );
        // Cube a's rows interleaved with b's; c only in faces.csv; d only in cubes.csv.
        for f in 1..=6 {
            faces.push_str(&row("a", f));
            faces.push_str(&row("b", f));
        }
        faces.push_str(&row("c", 1));
        std::fs::write(dir.path().join("faces.csv"), faces).unwrap();
        std::fs::write(
            dir.path().join("cubes.csv"),
            "cube_id,verdict,reasons,z_face,category\nb,acceptable,,1,5\na,reinspect,x,1,\nd,acceptable,,,\n",
        )
        .unwrap();
        let inv = load_batch(dir.path(), &Criteria::default()).unwrap();
        let ids: Vec<&str> = inv.cubes.iter().map(|c| c.id.as_str()).collect();
        assert_eq!(ids, ["a", "b"], "in the order each cube's last face row comes");
        assert_eq!(inv.cubes[1].category, Some(5));
        assert!(inv.cubes.iter().all(|c| (c.hole(Axis::X).d_mm - 1.5).abs() < 1e-6));
        let unplaced: Vec<(&str, &str)> = inv.unplaced.iter().map(|u| (u.id.as_str(), u.reason.as_str())).collect();
        assert_eq!(unplaced, [("c", "in faces.csv but not in cubes.csv"), ("d", "not all six faces measured")]);
    }
}
