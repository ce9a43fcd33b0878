//! Runs and the cubes in them: a run's start and end, a cube's row from load through its verdict
//! to its sort or flag, and the counts every summary takes its numbers from.

use super::*;

/// A run with its counts.
#[derive(Clone, Debug, Serialize)]
pub struct RunRow {
    pub id: i64,
    pub started_utc: String,
    pub ended_utc: Option<String>,
    pub status: RunStatus,
    pub mode: String,
    pub owner: Option<String>,
    pub counts: RunCounts,
}

/// A cube's classification as committed: what it is, and where it is sent.
#[derive(Clone, Debug)]
pub struct Classification {
    pub verdict: Verdict,
    pub reasons: String,
    pub category: Option<u8>,
    pub z_face: Option<u8>,
    pub no_roll: bool,
    pub destination: Destination,
    /// Why the destination differs from what the verdict alone gives.
    pub detour: Option<Detour>,
    /// The second-pass queue row this cube's measurement answers (a cube loaded again for its
    /// second look): committed with it.
    pub remeasures: Option<i64>,
    /// The fingerprint of the criteria that gave the verdict and the category.
    pub criteria: String,
}

/// Counts of cubes, the one place every summary (run line, window, history, export) takes them
/// from. A sorted cube counts by its verdict; a flagged one as reinspect (it goes through
/// reinspection whatever its verdict was); a cube neither sorted nor flagged is unaccounted.
/// `cubes = acceptable + reinspect + defective + unaccounted`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RunCounts {
    pub cubes: usize,
    pub acceptable: usize,
    pub reinspect: usize,
    pub defective: usize,
    /// Loaded but neither sorted nor flagged.
    pub unaccounted: usize,
    /// Of the reinspect count: cubes taken off for reinspection (flagged).
    pub flagged: usize,
    /// Sorted cubes by destination: the acceptable, reinspect and defective boxes …
    pub in_box: [usize; 3],
    /// … and the robot's slots (index category − 1).
    pub in_slot: Vec<usize>,
}

impl RunCounts {
    /// Cubes the arm placed into slots.
    pub fn placed(&self) -> usize {
        self.in_slot.iter().sum()
    }

    pub(super) fn add(
        &mut self,
        state: CubeState,
        verdict: Option<Verdict>,
        destination: Option<Destination>,
        n: usize,
    ) {
        self.cubes += n;
        match (state, verdict) {
            (CubeState::Sorted, Some(Verdict::Acceptable)) => self.acceptable += n,
            (CubeState::Sorted, Some(Verdict::Reinspect)) => self.reinspect += n,
            (CubeState::Sorted, Some(Verdict::Defective)) => self.defective += n,
            (CubeState::Flagged, _) => {
                self.reinspect += n;
                self.flagged += n;
            }
            _ => self.unaccounted += n,
        }
        if state == CubeState::Sorted {
            match destination {
                Some(Destination::Box(v)) => self.in_box[v as usize] += n,
                Some(Destination::Slot(k)) => {
                    let i = (k as usize).saturating_sub(1);
                    if self.in_slot.len() <= i {
                        self.in_slot.resize(i + 1, 0);
                    }
                    self.in_slot[i] += n;
                }
                None => {}
            }
        }
    }
}

/// A cube as stored (for reports and checks).
#[derive(Clone, Debug, Serialize)]
pub struct CubeRow {
    pub label: String,
    pub seq: i64,
    pub platform: i64,
    pub tag: Option<String>,
    pub truth_verdict: Option<Verdict>,
    pub state: CubeState,
    pub verdict: Option<Verdict>,
    pub reasons: Option<String>,
    pub category: Option<u8>,
    pub no_roll: bool,
    pub destination: Option<Destination>,
    pub detour: Option<Detour>,
    pub note: Option<String>,
}

impl Database {
    pub fn start_run(&self, mode: &str, config_json: &str, owner: &str) -> Result<i64, DbError> {
        self.conn
            .execute(
                "INSERT INTO runs (started_utc, status, mode, software, config, owner) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![now_utc(), RunStatus::Running, mode, format!("cubeqc {}", crate::VERSION), config_json, owner],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid())
    }

    /// The proven settings of a run's cameras (identity, backend, mode, every control, hash).
    pub fn record_run_cameras(
        &self,
        run: i64,
        cameras: &[crate::hardware::camera::streamed::CameraSettings],
    ) -> Result<(), DbError> {
        for c in cameras {
            let json = serde_json::to_string(c).unwrap_or_default();
            self.conn
                .execute(
                    "INSERT OR REPLACE INTO run_cameras (run_id, camera, settings_hash, settings) VALUES (?1, ?2, ?3, ?4)",
                    params![run, c.camera as i64, c.hash, json],
                )
                .map_err(self.err())?;
        }
        Ok(())
    }

    /// Camera and settings hash of each camera a run recorded.
    pub fn run_camera_hashes(&self, run: i64) -> Result<Vec<(usize, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT camera, settings_hash FROM run_cameras WHERE run_id = ?1 ORDER BY camera")
            .map_err(self.err())?;
        let rows = st.query_map([run], |r| Ok((r.get::<_, i64>(0)? as usize, r.get(1)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    pub fn end_run(&self, run: i64) -> Result<(), DbError> {
        self.conn
            .execute(
                "UPDATE runs SET status = ?3, ended_utc = ?1 WHERE id = ?2",
                params![now_utc(), run, RunStatus::Ended],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// Records a cube put on the carousel; returns its row id.
    pub fn insert_cube(
        &self,
        run: i64,
        seq: u64,
        label: &str,
        platform: usize,
        tag: Option<&str>,
        truth: Option<Verdict>,
    ) -> Result<i64, DbError> {
        insert_cube_row(&self.conn, &NewCube { run, seq, label, platform, tag, truth }).map_err(self.err())
    }

    /// Commits a cube's faces and verdict in one transaction (before its valve moves).
    pub fn commit_classification(&mut self, cube: i64, faces: &[FaceRow], c: &Classification) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        tx.execute("DELETE FROM faces WHERE cube_id = ?1", [cube]).map_err(e)?;
        {
            let mut st = tx
                .prepare(
                    "INSERT INTO faces (cube_id, face, camera, platform, orientation, status, reason,
                       x_hole_mm, y_hole_mm, size_x_mm, size_y_mm,
                       raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm, p_bump, hole_d_mm, tilt_rad, image,
                       frame_sequence, exposed_after_ready_ms, stale_discarded, edge_sigma_px)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19,
                       ?20, ?21, ?22, ?23)",
                )
                .map_err(e)?;
            for f in faces {
                let v = |i: usize| f.values_mm.map(|q| q[i]);
                let r = |i: usize| f.raw_mm.map(|q| q[i]);
                st.execute(params![
                    cube,
                    f.face,
                    f.camera as i64,
                    f.platform as i64,
                    f.orientation,
                    f.status,
                    f.reason,
                    v(0),
                    v(1),
                    v(2),
                    v(3),
                    r(0),
                    r(1),
                    r(2),
                    r(3),
                    f.p_bump,
                    f.hole_d_mm,
                    f.tilt_rad,
                    f.image,
                    f.frame_sequence.map(|v| v as i64),
                    f.exposed_after_ready_ms,
                    f.stale_discarded,
                    f.edge_sigma_px
                ])
                .map_err(e)?;
            }
        }
        let n = tx
            .execute(
                "UPDATE cubes SET state = ?9, verdict = ?2, reasons = ?3, category = ?4, z_face = ?5,
                   no_roll = ?6, destination = ?7, destination_reason = ?10, classified_utc = ?8,
                   criteria = ?11, effective_verdict = ?2 WHERE id = ?1",
                params![
                    cube,
                    c.verdict,
                    c.reasons,
                    c.category,
                    c.z_face,
                    c.no_roll,
                    c.destination,
                    now_utc(),
                    CubeState::Classified,
                    c.detour,
                    c.criteria
                ],
            )
            .map_err(e)?;
        if n != 1 {
            return Err(DbError::NoSuchCube { path, what: format!("with id {cube}") });
        }
        if let Some(queue_id) = c.remeasures {
            // Measured meanwhile from its stored images: the earlier second look stands, and this
            // cube row still says what the station saw.
            tx.execute(
                "UPDATE remeasurements SET measured_utc = ?2, verdict = ?3, reasons = ?4,
                   faces = (SELECT COUNT(*) FROM faces WHERE cube_id = ?5), new_cube_id = ?5
                 WHERE id = ?1 AND measured_utc IS NULL",
                params![queue_id, now_utc(), c.verdict, c.reasons, cube],
            )
            .map_err(e)?;
            // The second look stands for the cube: the first row is superseded, counted once.
            tx.execute(
                "UPDATE cubes SET superseded_by = ?2 WHERE id = (SELECT cube_id FROM remeasurements WHERE id = ?1)",
                params![queue_id, cube],
            )
            .map_err(e)?;
        }
        tx.commit().map_err(e)?;
        Ok(())
    }

    /// The cube reached the destination committed with its classification.
    pub fn mark_sorted(&self, cube: i64) -> Result<(), DbError> {
        let n = self
            .conn
            .execute(
                "UPDATE cubes SET state = ?3, sorted_utc = ?2 WHERE id = ?1",
                params![cube, now_utc(), CubeState::Sorted],
            )
            .map_err(self.err())?;
        self.one_cube(n, cube)
    }

    pub(super) fn one_cube(&self, changed: usize, cube: i64) -> Result<(), DbError> {
        if changed == 1 {
            Ok(())
        } else {
            Err(DbError::NoSuchCube { path: self.path.clone(), what: format!("with id {cube}") })
        }
    }

    /// Takes a cube off for reinspection. A classified cube keeps its destination (the valve may
    /// already have sent it there); one without a verdict goes to reinspection.
    pub fn flag(&self, cube: i64, note: &str) -> Result<(), DbError> {
        let n = self
            .conn
            .execute(
                "UPDATE cubes SET state = ?3, note = ?2, destination_reason = ?5,
                   destination = CASE WHEN state = ?4 THEN destination ELSE ?6 END WHERE id = ?1",
                params![
                    cube,
                    note,
                    CubeState::Flagged,
                    CubeState::Classified,
                    Detour::TakenOff,
                    Destination::Box(Verdict::Reinspect)
                ],
            )
            .map_err(self.err())?;
        self.one_cube(n, cube)
    }

    /// The counts of one run, or of every run with `None` (see [`RunCounts`]), from the counts
    /// the record keeps as it goes (`run_counts`, written by triggers in each cube's transaction):
    /// a read of a few rows, whatever the size of the record.
    pub fn counts(&self, run: Option<i64>) -> Result<RunCounts, DbError> {
        let sql = match run {
            Some(_) => "SELECT state, verdict, destination, n FROM run_counts WHERE run_id = ?1 AND n > 0",
            None => {
                "SELECT state, verdict, destination, SUM(n) FROM run_counts WHERE n > 0 AND ?1 IS NULL
                     GROUP BY state, verdict, destination"
            }
        };
        let mut st = self.conn.prepare_cached(sql).map_err(self.err())?;
        let rows = st.query_map([run], counts_row).map_err(self.err())?;
        let mut c = RunCounts::default();
        for row in rows {
            let (state, verdict, destination, n) = row.map_err(self.err())?;
            c.add(state, verdict, destination, n as usize);
        }
        Ok(c)
    }

    /// The counts of every run at once (History).
    pub fn counts_by_run(&self) -> Result<std::collections::HashMap<i64, RunCounts>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT run_id, state, verdict, destination, n FROM run_counts WHERE n > 0")
            .map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get::<_, i64>(0)?, counts_row_at(r, 1)?))).map_err(self.err())?;
        let mut out: std::collections::HashMap<i64, RunCounts> = std::collections::HashMap::new();
        for row in rows {
            let (run, (state, verdict, destination, n)) = row.map_err(self.err())?;
            out.entry(run).or_default().add(state, verdict, destination, n as usize);
        }
        Ok(out)
    }

    pub fn cubes(&self, run: Option<i64>) -> Result<Vec<CubeRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT label, seq, platform, tag, truth_verdict, state, verdict, reasons, no_roll, destination,
                   destination_reason, note, category
                 FROM cubes WHERE ?1 IS NULL OR run_id = ?1 ORDER BY id",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([run], |r| {
                Ok(CubeRow {
                    label: r.get(0)?,
                    seq: r.get(1)?,
                    platform: r.get(2)?,
                    tag: r.get(3)?,
                    truth_verdict: r.get(4)?,
                    state: r.get(5)?,
                    verdict: r.get(6)?,
                    reasons: r.get(7)?,
                    no_roll: r.get(8)?,
                    destination: r.get(9)?,
                    detour: r.get(10)?,
                    note: r.get(11)?,
                    category: r.get(12)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// The destination recorded for a cube.
    pub fn destination(&self, cube: i64) -> Result<Option<Destination>, DbError> {
        self.conn
            .query_row("SELECT destination FROM cubes WHERE id = ?1", [cube], |r| r.get::<_, Option<Destination>>(0))
            .optional()
            .map(|o| o.flatten())
            .map_err(self.err())
    }

    /// Runs, newest first, with their counts.
    pub fn runs(&self) -> Result<Vec<RunRow>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT id, started_utc, ended_utc, status, mode, owner FROM runs ORDER BY id DESC")
            .map_err(self.err())?;
        type Row = (i64, String, Option<String>, RunStatus, String, Option<String>);
        let rows: Vec<Row> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?)))
            .map_err(self.err())?
            .collect::<Result<_, _>>()
            .map_err(self.err())?;
        let mut counts = self.counts_by_run()?;
        Ok(rows
            .into_iter()
            .map(|(id, started_utc, ended_utc, status, mode, owner)| RunRow {
                id,
                started_utc,
                ended_utc,
                status,
                mode,
                owner,
                counts: counts.remove(&id).unwrap_or_default(),
            })
            .collect())
    }

    pub fn last_run(&self) -> Result<Option<i64>, DbError> {
        self.conn
            .query_row("SELECT MAX(id) FROM runs", [], |r| r.get(0))
            .optional()
            .map(|o| o.flatten())
            .map_err(self.err())
    }
}

type CountsRow = (CubeState, Option<Verdict>, Option<Destination>, i64);

/// A `run_counts` row from column `at` on: '' stands for no verdict or destination.
fn counts_row_at(r: &rusqlite::Row, at: usize) -> rusqlite::Result<CountsRow> {
    let opt =
        |i: usize| -> rusqlite::Result<Option<String>> { Ok(Some(r.get::<_, String>(i)?).filter(|s| !s.is_empty())) };
    let bad = |i: usize, what: &str| {
        rusqlite::Error::FromSqlConversionFailure(i, rusqlite::types::Type::Text, format!("run_counts: {what}").into())
    };
    let verdict = opt(at + 1)?.map(|s| s.parse::<Verdict>().map_err(|e| bad(at + 1, &e.to_string()))).transpose()?;
    let destination =
        opt(at + 2)?.map(|s| s.parse::<Destination>().map_err(|e| bad(at + 2, &e.to_string()))).transpose()?;
    Ok((r.get::<_, CubeState>(at)?, verdict, destination, r.get::<_, i64>(at + 3)?))
}

fn counts_row(r: &rusqlite::Row) -> rusqlite::Result<CountsRow> {
    counts_row_at(r, 0)
}

/// A cube put on the carousel, as its row is written.
#[derive(Clone, Copy, Debug)]
pub struct NewCube<'a> {
    pub run: i64,
    pub seq: u64,
    pub label: &'a str,
    pub platform: usize,
    /// The physical cube's identifier when the loader knows one.
    pub tag: Option<&'a str>,
    /// The true verdict (simulation only).
    pub truth: Option<Verdict>,
}

/// The row of a cube put on the carousel (on the connection or inside a transaction); its id.
pub(super) fn insert_cube_row(conn: &Connection, c: &NewCube) -> rusqlite::Result<i64> {
    conn.execute(
        "INSERT INTO cubes (run_id, seq, label, platform, tag, truth_verdict, state, loaded_utc, uid)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
        params![
            c.run,
            c.seq as i64,
            c.label,
            c.platform as i64,
            c.tag,
            c.truth,
            CubeState::OnCarousel,
            now_utc(),
            super::new_cube_uid(c.label)
        ],
    )?;
    Ok(conn.last_insert_rowid())
}
