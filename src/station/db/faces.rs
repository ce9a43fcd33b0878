//! Faces: the rows written with a cube's verdict, and the readers of stored faces (a cube's faces,
//! the inventory for the assembly, a camera's values for its control chart).

use super::*;

/// A stored face (for the review screen).
#[derive(Clone, Debug, Serialize)]
pub struct StoredFace {
    pub face: u8,
    pub camera: usize,
    pub platform: usize,
    pub status: String,
    pub reason: Option<String>,
    pub values_mm: Option<[f64; 4]>,
    pub raw_mm: Option<[f64; 4]>,
    pub p_bump: Option<f64>,
    pub hole_d_mm: Option<f64>,
    pub image: Option<String>,
}

impl From<FaceRow> for StoredFace {
    fn from(f: FaceRow) -> Self {
        Self {
            face: f.face,
            camera: f.camera,
            platform: f.platform,
            status: f.status,
            reason: (!f.reason.is_empty()).then_some(f.reason),
            values_mm: f.values_mm,
            raw_mm: f.raw_mm,
            p_bump: f.p_bump,
            hole_d_mm: f.hole_d_mm,
            image: f.image,
        }
    }
}

/// One face as stored.
#[derive(Clone, Debug, Default, Serialize)]
pub struct FaceRow {
    pub face: u8,
    pub camera: usize,
    pub platform: usize,
    pub orientation: Option<u8>,
    pub status: String,
    pub reason: String,
    /// Corrected `[x_hole, y_hole, size_x, size_y]` in mm.
    pub values_mm: Option<[f64; 4]>,
    /// Raw values when a calibration corrected them.
    pub raw_mm: Option<[f64; 4]>,
    pub p_bump: Option<f64>,
    pub hole_d_mm: Option<f64>,
    pub tilt_rad: Option<f64>,
    pub image: Option<String>,
    /// The driver's sequence number of the frame the face was measured on.
    pub frame_sequence: Option<u64>,
    /// Start of that frame's exposure after the stage's READY.
    pub exposed_after_ready_ms: Option<f64>,
    /// Buffers discarded before it as exposed before the stop.
    pub stale_discarded: Option<u32>,
    /// The face's edge width (Gaussian sigma of its edge profiles): the focus.
    pub edge_sigma_px: Option<f64>,
}

/// A cube waiting for assembly, as the record holds it: its uid (its key beyond this record),
/// label (its human name), the criteria it was classified under (`unknown` where unproven), its
/// effective verdict, category, where it went, and its faces.
#[derive(Clone, Debug)]
pub struct InventoryEntry {
    pub uid: String,
    pub label: String,
    pub criteria: String,
    pub verdict: Verdict,
    /// A lead accepted or rejected it, or a second look measured it: its verdict is theirs.
    pub decided: bool,
    pub category: Option<u8>,
    pub destination: Option<Destination>,
    pub faces: Vec<FaceRecord>,
}

impl Database {
    pub fn set_face_image(&self, cube: i64, camera: usize, image: &str) -> Result<(), DbError> {
        self.conn
            .execute(
                "UPDATE faces SET image = ?3 WHERE cube_id = ?1 AND camera = ?2",
                params![cube, camera as i64, image],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn face_count(&self, run: i64) -> Result<usize, DbError> {
        self.conn
            .query_row(
                "SELECT COUNT(*) FROM faces f JOIN cubes c ON c.id = f.cube_id WHERE c.run_id = ?1",
                [run],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n as usize)
            .map_err(self.err())
    }
    /// The cubes waiting for assembly: sorted into a box or slot, with their effective verdict (a
    /// lead's decision or a second look where there is one), not superseded by a second look, with their faces
    /// (corrected values), in the order they were loaded, one cube at a time (a year's cubes with
    /// their faces would not fit in memory).
    pub fn for_each_inventory_cube(&self, mut each: impl FnMut(InventoryEntry)) -> Result<(), DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT c.id, c.label, COALESCE(c.effective_verdict, c.verdict), c.category, c.destination, f.face,
                   f.camera, f.status, f.reason,
                   f.orientation, f.x_hole_mm, f.y_hole_mm, f.size_x_mm, f.size_y_mm, f.p_bump, f.hole_d_mm,
                   COALESCE(c.uid, ''), COALESCE(c.criteria, ?2),
                   EXISTS (SELECT 1 FROM decisions d WHERE d.cube_id = c.id AND d.decision IN (?3, ?4))
                     OR EXISTS (SELECT 1 FROM remeasurements r WHERE r.cube_id = c.id AND r.measured_utc IS NOT NULL)
                 FROM cubes c JOIN faces f ON f.cube_id = c.id
                 WHERE c.state = ?1 AND c.verdict IS NOT NULL AND c.superseded_by IS NULL ORDER BY c.id, f.camera",
            )
            .map_err(self.err())?;
        let mut rows = st
            .query(params![CubeState::Sorted, crate::classify::UNKNOWN_CRITERIA, Decision::Accept, Decision::Reject])
            .map_err(self.err())?;
        let mut current: Option<(i64, InventoryEntry)> = None;
        while let Some(r) = rows.next().map_err(self.err())? {
            let id: i64 = r.get(0).map_err(self.err())?;
            let face = (|| -> rusqlite::Result<FaceRecord> {
                let reason: Option<String> = r.get(8)?;
                Ok(FaceRecord::from_stored(
                    r.get(5)?,
                    Some(r.get::<_, i64>(6)? as usize),
                    &r.get::<_, String>(7)?,
                    reason.as_deref(),
                    r.get(9)?,
                    quad_at(r, 10)?,
                    r.get(14)?,
                    r.get(15)?,
                ))
            })()
            .map_err(self.err())?;
            if current.as_ref().map(|c| c.0) != Some(id) {
                if let Some((_, done)) = current.take() {
                    each(done);
                }
                let entry = (|| -> rusqlite::Result<InventoryEntry> {
                    Ok(InventoryEntry {
                        uid: r.get(16)?,
                        label: r.get(1)?,
                        criteria: r.get(17)?,
                        verdict: r.get(2)?,
                        decided: r.get(18)?,
                        category: r.get(3)?,
                        destination: r.get(4)?,
                        faces: Vec::with_capacity(6),
                    })
                })()
                .map_err(self.err())?;
                current = Some((id, entry));
            }
            if let Some((_, c)) = current.as_mut() {
                c.faces.push(face);
            }
        }
        if let Some((_, done)) = current {
            each(done);
        }
        Ok(())
    }

    /// The last `limit` measurements of one camera (corrected x_hole, y_hole, size_x, size_y, mm),
    /// oldest first: the input of its control chart.
    pub fn camera_values(&self, camera: usize, limit: usize) -> Result<Vec<[f64; 4]>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT x_hole_mm, y_hole_mm, size_x_mm, size_y_mm FROM
                   (SELECT id, x_hole_mm, y_hole_mm, size_x_mm, size_y_mm FROM faces
                    WHERE camera = ?1 AND status = 'ok' ORDER BY id DESC LIMIT ?2)
                 ORDER BY id",
            )
            .map_err(self.err())?;
        let rows = st.query_map(params![camera as i64, limit as i64], |r| quad_at(r, 0)).map_err(self.err())?;
        let mut out = Vec::new();
        for r in rows {
            if let Some(q) = r.map_err(self.err())? {
                out.push(q);
            }
        }
        Ok(out)
    }

    /// The stored faces of a cube by label (none for an unknown label).
    pub fn cube_faces(&self, label: &str) -> Result<Vec<StoredFace>, DbError> {
        let id: Option<i64> = self
            .conn
            .query_row("SELECT id FROM cubes WHERE label = ?1", [label], |r| r.get(0))
            .optional()
            .map_err(self.err())?;
        let Some(id) = id else { return Ok(Vec::new()) };
        Ok(self.face_rows(id)?.into_iter().map(StoredFace::from).collect())
    }

    /// The stored faces of a cube as rows.
    pub(super) fn face_rows(&self, cube: i64) -> Result<Vec<FaceRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT face, camera, platform, orientation, status, COALESCE(reason, ''), x_hole_mm, y_hole_mm,
                   size_x_mm, size_y_mm, raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm, p_bump,
                   hole_d_mm, tilt_rad, image, frame_sequence, exposed_after_ready_ms, stale_discarded,
                   edge_sigma_px
                 FROM faces WHERE cube_id = ?1 ORDER BY camera",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([cube], |r| {
                Ok(FaceRow {
                    face: r.get(0)?,
                    camera: r.get::<_, i64>(1)? as usize,
                    platform: r.get::<_, i64>(2)? as usize,
                    orientation: r.get(3)?,
                    status: r.get(4)?,
                    reason: r.get(5)?,
                    values_mm: quad_at(r, 6)?,
                    raw_mm: quad_at(r, 10)?,
                    p_bump: r.get(14)?,
                    hole_d_mm: r.get(15)?,
                    tilt_rad: r.get(16)?,
                    image: r.get(17)?,
                    frame_sequence: r.get::<_, Option<i64>>(18)?.map(|v| v.max(0) as u64),
                    exposed_after_ready_ms: r.get(19)?,
                    stale_discarded: r.get::<_, Option<i64>>(20)?.map(|v| v.clamp(0, u32::MAX as i64) as u32),
                    edge_sigma_px: r.get(21)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }
}
