//! The screened inventory as the planner sees it: one [`InventoryCube`] per measured cube, built from
//! its face records by [`InventoryCube::from_faces`], whatever the source — a batch results folder
//! (`faces.csv` + `cubes.csv`), a station database, or the fleet's central database.
//!
//! A hole's two ends come from the two faces of its pair. The face frame of a face gives the hole's
//! distances from its two near edges ([`face_frame_hole`]); the face of the higher die label (4–6) of
//! a pair sees them swapped (it looks at the hole from the other side, its frame mirrored), so its
//! pair is swapped back before it serves as the hole's exit.

use super::{Axis, Hole};
use crate::batch::{CubeRow as BatchCubeRow, FaceRow};
use crate::classify::{cube_axes, face_frame_hole, Criteria, FaceRecord, Verdict};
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
    #[error(transparent)]
    Database(#[from] crate::station::db::DbError),
    #[error(transparent)]
    Fleet(#[from] crate::fleet::FleetError),
}

/// Where a cube waits for assembly.
#[derive(Clone, Debug, PartialEq)]
pub enum Origin {
    /// A station's box or slot.
    Station { station: Option<String>, destination: Option<Destination> },
    /// A batch results folder: the cube is where the batch's images were taken.
    Batch,
}

impl Origin {
    /// Text for the picking list.
    pub fn text(&self) -> String {
        match self {
            Origin::Station { station, destination } => {
                let place = match destination {
                    Some(Destination::Box(v)) => format!("box {v}"),
                    Some(Destination::Slot(n)) => format!("slot {n}"),
                    None => "not sorted".into(),
                };
                match station {
                    Some(s) => format!("{s} {place}"),
                    None => place,
                }
            }
            Origin::Batch => "batch".into(),
        }
    }
}

/// A measured cube ready for planning. Holes and sizes are indexed by detector axis (X, Y, Z).
#[derive(Clone, Debug, PartialEq)]
pub struct InventoryCube {
    pub id: String,
    pub verdict: Verdict,
    pub category: Option<u8>,
    pub origin: Origin,
    /// Die labels of the faces that face −Z and −X when placed (the entry faces of the Z and X holes).
    pub z_face: u8,
    pub x_face: u8,
    pub holes: [Hole; 3],
    /// Edge lengths along each hole's two transverse coordinates `(a, b)`, mm.
    pub size_mm: [[f32; 2]; 3],
}

/// Why a cube cannot be placed.
#[derive(Clone, Debug, PartialEq)]
pub struct Unplaced {
    pub id: String,
    pub reason: String,
}

impl InventoryCube {
    /// Builds the planner's view of one cube from its measured faces; the reason when it cannot.
    pub fn from_faces(
        id: &str,
        verdict: Verdict,
        category: Option<u8>,
        origin: Origin,
        faces: &[FaceRecord],
        criteria: &Criteria,
    ) -> Result<Self, String> {
        if verdict == Verdict::Defective {
            return Err("defective".into());
        }
        let axes =
            cube_axes(faces, criteria.hole.nominal_mm).ok_or_else(|| "not all six faces measured".to_string())?;
        let pair_hole = |reading: &FaceRecord| -> Result<(Hole, [f32; 2]), String> {
            let mate = mate_of(reading.face);
            let other = faces
                .iter()
                .find(|f| f.face == mate)
                .and_then(|f| f.result.as_ref().ok())
                .ok_or_else(|| format!("face {mate} not measured"))?;
            let this = reading.result.as_ref().map_err(|e| format!("face {}: {e}", reading.face))?;
            let (low, high) = if reading.face < mate { (this, other) } else { (other, this) };
            let entry = face_frame_hole(low);
            let exit = face_frame_hole(high);
            let size = face_frame_size(low);
            let d = if low.hole_d_mm > 0.0 && high.hole_d_mm > 0.0 {
                (low.hole_d_mm + high.hole_d_mm) / 2.0
            } else {
                low.hole_d_mm.max(high.hole_d_mm)
            };
            if d <= 0.0 {
                return Err(format!("face {}: no hole diameter", reading.face));
            }
            Ok((
                Hole {
                    entry_mm: [entry[0] as f32, entry[1] as f32],
                    exit_mm: [exit[1] as f32, exit[0] as f32],
                    d_mm: d as f32,
                },
                [size[0] as f32, size[1] as f32],
            ))
        };
        let (hx, sx) = pair_hole(axes.x.0)?;
        let (hy, sy) = pair_hole(axes.y.0)?;
        let (hz, sz) = pair_hole(axes.z.0)?;
        Ok(Self {
            id: id.to_string(),
            verdict,
            category,
            origin,
            z_face: axes.z.0.face.min(mate_of(axes.z.0.face)),
            x_face: axes.x.0.face.min(mate_of(axes.x.0.face)),
            holes: [hx, hy, hz],
            size_mm: [sx, sy, sz],
        })
    }

    pub fn hole(&self, axis: Axis) -> &Hole {
        &self.holes[axis.index()]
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
}

impl Inventory {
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

/// Loads the inventory from any source.
pub fn load(source: &Source, passfile: Option<&Path>, criteria: &Criteria) -> Result<Inventory, InventoryError> {
    match source {
        Source::BatchFolder(dir) => load_batch(dir, criteria),
        Source::StationDatabase(path) => load_station(path, criteria),
        Source::Central(url) => {
            let central = crate::fleet::Central::parse(url, passfile)?;
            let mut inv = Inventory::default();
            for (station, label, verdict, category, destination, faces) in crate::fleet::inventory_faces(&central)? {
                let origin = Origin::Station { station: Some(station.clone()), destination };
                let id = format!("{station}/{label}");
                inv.push(InventoryCube::from_faces(&id, verdict, category, origin, &faces, criteria), &id);
            }
            Ok(inv)
        }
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
/// read a row at a time: a cube's inventory entry is built as soon as its last face row is read
/// (a first pass counts each cube's rows, so rows of one cube need not be together), and only the
/// entries are kept — about 300 bytes a cube instead of the rows' several kilobytes.
pub fn load_batch(dir: &Path, criteria: &Criteria) -> Result<Inventory, InventoryError> {
    let cubes_path = dir.join("cubes.csv");
    let faces_path = dir.join("faces.csv");
    let mut order: Vec<String> = Vec::new();
    let mut wanted: HashMap<String, (Verdict, Option<u8>)> = HashMap::new();
    for c in csv_rows::<BatchCubeRow>(&cubes_path)? {
        let c = c?;
        let verdict: Verdict = c.verdict.parse().map_err(|_| InventoryError::Format {
            path: cubes_path.display().to_string(),
            message: format!("cube {}: unknown verdict '{}'", c.cube_id, c.verdict),
        })?;
        wanted.insert(c.cube_id.clone(), (verdict, c.category));
        order.push(c.cube_id);
    }
    #[derive(serde::Deserialize)]
    struct Id {
        cube_id: String,
    }
    let mut rows_left: HashMap<String, usize> = HashMap::new();
    let mut faces_order: Vec<String> = Vec::new();
    for r in csv_rows::<Id>(&faces_path)? {
        let id = r?.cube_id;
        match rows_left.get_mut(&id) {
            Some(n) => *n += 1,
            None => {
                faces_order.push(id.clone());
                rows_left.insert(id, 1);
            }
        }
    }
    let mut open: HashMap<String, Vec<FaceRecord>> = HashMap::new();
    let mut built: HashMap<String, Result<InventoryCube, String>> = HashMap::new();
    for r in csv_rows::<FaceRow>(&faces_path)? {
        let r = r?;
        let records = open.entry(r.cube_id.clone()).or_default();
        if r.status != "missing" {
            records.push(r.to_record());
        }
        let left = rows_left.get_mut(&r.cube_id).map(|n| {
            *n = n.saturating_sub(1);
            *n
        });
        if left == Some(0) {
            let faces = open.remove(&r.cube_id).unwrap_or_default();
            if let Some(&(verdict, category)) = wanted.get(&r.cube_id) {
                let cube = InventoryCube::from_faces(&r.cube_id, verdict, category, Origin::Batch, &faces, criteria);
                built.insert(r.cube_id.clone(), cube);
            }
        }
    }
    let mut inv = Inventory::default();
    for id in order {
        let Some(&(verdict, category)) = wanted.get(&id) else { continue };
        // A cube without face rows (or listed twice in cubes.csv) is refused by `from_faces`.
        let cube = built
            .remove(&id)
            .unwrap_or_else(|| InventoryCube::from_faces(&id, verdict, category, Origin::Batch, &[], criteria));
        inv.push(cube, &id);
    }
    for id in faces_order {
        if !wanted.contains_key(&id) {
            inv.unplaced.push(Unplaced { id, reason: "in faces.csv but not in cubes.csv".into() });
        }
    }
    Ok(inv)
}

/// A station database: the cubes sorted into a box or slot with a verdict.
pub fn load_station(path: &Path, criteria: &Criteria) -> Result<Inventory, InventoryError> {
    let db = crate::station::db::Database::open_read_only(path)?;
    let station = db.station_name()?;
    let mut inv = Inventory::default();
    // A cube at a time: only its entry is kept.
    db.for_each_inventory_cube(|label, verdict, category, destination, faces| {
        let origin = Origin::Station { station: station.clone(), destination };
        inv.push(InventoryCube::from_faces(&label, verdict, category, origin, &faces, criteria), &label);
    })?;
    Ok(inv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::FaceMeasurement;

    fn face(label: u8, x: f64, y: f64, orientation: u8) -> FaceRecord {
        FaceRecord {
            face: label,
            camera: None,
            result: Ok(FaceMeasurement {
                x_hole_mm: x,
                y_hole_mm: y,
                size_x_mm: 10.2,
                size_y_mm: 10.3,
                hole_d_mm: 1.5,
                orientation,
                ..Default::default()
            }),
        }
    }

    #[test]
    fn holes_come_from_both_faces_of_a_pair_with_the_high_face_swapped_back() {
        // Pair 3/4 closest to nominal: the Z hole. Face 4 sees (v, u) of the exit.
        let faces = vec![
            face(1, 3.00, 2.80, 0),
            face(6, 2.81, 3.02, 0),
            face(2, 3.10, 2.90, 0),
            face(5, 2.90, 3.10, 0),
            face(3, 2.93, 2.91, 1), // orientation 1: face frame (u, v) = (y, x) = (2.91, 2.93)
            face(4, 2.92, 2.95, 0),
        ];
        let c =
            InventoryCube::from_faces("c1", Verdict::Acceptable, Some(1), Origin::Batch, &faces, &Criteria::default())
                .expect("placeable");
        assert_eq!(c.z_face, 3);
        let z = c.hole(Axis::Z);
        assert!((z.entry_mm[0] - 2.91).abs() < 1e-6 && (z.entry_mm[1] - 2.93).abs() < 1e-6, "{z:?}");
        assert!((z.exit_mm[0] - 2.95).abs() < 1e-6 && (z.exit_mm[1] - 2.92).abs() < 1e-6, "{z:?}");
        // Sizes in the face frame of the low face: orientation 1 swaps them.
        assert_eq!(c.size_mm[2], [10.3, 10.2]);
    }

    #[test]
    fn defective_or_incomplete_cubes_are_refused_with_a_reason() {
        let mut faces: Vec<FaceRecord> = (1..=6).map(|l| face(l, 2.92, 2.92, 0)).collect();
        let r = InventoryCube::from_faces("d", Verdict::Defective, None, Origin::Batch, &faces, &Criteria::default());
        assert_eq!(r, Err("defective".to_string()));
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
        assert_eq!(ids, ["b", "a"], "in cubes.csv's order");
        assert_eq!(inv.cubes[0].category, Some(5));
        assert!(inv.cubes.iter().all(|c| (c.hole(Axis::X).d_mm - 1.5).abs() < 1e-6));
        let unplaced: Vec<(&str, &str)> = inv.unplaced.iter().map(|u| (u.id.as_str(), u.reason.as_str())).collect();
        assert_eq!(unplaced, [("d", "not all six faces measured"), ("c", "in faces.csv but not in cubes.csv")]);
    }
}
