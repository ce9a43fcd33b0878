//! The results database: SQLite in WAL mode with `synchronous = FULL`, schema versioned with
//! `PRAGMA user_version` and migrated forward on open.
//!
//! Tables: `runs`, `cubes` (one row per loaded cube, written at load, updated with its verdict and
//! then its sort), `faces` (raw and corrected values, configuration, status, reason, image path),
//! `events` and `faults`. A cube's life: `on_carousel` → `classified` (verdict committed, before
//! the valve moves) → `sorted` (it fell into its box), or `flagged` (taken off for reinspection
//! after a fault or a crash). Opening the database finds cubes left `on_carousel`/`classified` by
//! a run that did not end and flags them.

use rusqlite::{params, Connection, OptionalExtension};
use serde::Serialize;
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum DbError {
    #[error("results database {path}: {source}")]
    Sql { path: String, source: rusqlite::Error },
    #[error("results database {path}: cannot create its folder: {source}")]
    Folder { path: String, source: std::io::Error },
    #[error("results database {path} has schema version {found}, newer than this software ({supported})")]
    TooNew { path: String, found: i64, supported: i64 },
}

/// Forward migrations; entry `i` takes the schema from version `i` to `i + 1`.
const MIGRATIONS: &[&str] = &[
    "CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        started_utc TEXT NOT NULL,
        ended_utc TEXT,
        status TEXT NOT NULL,            -- running, ended, interrupted
        mode TEXT NOT NULL,              -- simulated or hardware
        software TEXT NOT NULL,
        config TEXT NOT NULL             -- the station configuration as JSON
    );
    CREATE TABLE cubes (
        id INTEGER PRIMARY KEY,
        run_id INTEGER NOT NULL REFERENCES runs(id),
        seq INTEGER NOT NULL,
        label TEXT NOT NULL UNIQUE,      -- R-SSSSS
        platform INTEGER NOT NULL,
        tag TEXT,                        -- physical cube id when known (simulation)
        truth_verdict TEXT,              -- simulation only
        state TEXT NOT NULL,             -- on_carousel, classified, sorted, flagged
        verdict TEXT,
        reasons TEXT,
        category INTEGER,
        z_face INTEGER,
        no_roll INTEGER NOT NULL DEFAULT 0,
        box TEXT,                        -- where it went (or goes)
        note TEXT,
        loaded_utc TEXT NOT NULL,
        classified_utc TEXT,
        sorted_utc TEXT,
        UNIQUE (run_id, seq)
    );
    CREATE TABLE faces (
        id INTEGER PRIMARY KEY,
        cube_id INTEGER NOT NULL REFERENCES cubes(id),
        face INTEGER NOT NULL,
        camera INTEGER NOT NULL,
        platform INTEGER NOT NULL,
        orientation INTEGER,
        status TEXT NOT NULL,            -- ok or the error kind
        reason TEXT,
        x_hole_mm REAL, y_hole_mm REAL, size_x_mm REAL, size_y_mm REAL,
        raw_x_hole_mm REAL, raw_y_hole_mm REAL, raw_size_x_mm REAL, raw_size_y_mm REAL,
        p_bump REAL, hole_d_mm REAL, tilt_rad REAL,
        image TEXT
    );
    CREATE INDEX faces_cube ON faces(cube_id);
    CREATE TABLE events (
        id INTEGER PRIMARY KEY,
        run_id INTEGER,
        utc TEXT NOT NULL,
        station_ms INTEGER NOT NULL,
        kind TEXT NOT NULL,
        text TEXT NOT NULL
    );
    CREATE TABLE faults (
        id INTEGER PRIMARY KEY,
        run_id INTEGER,
        utc TEXT NOT NULL,
        cycle INTEGER NOT NULL,
        kind TEXT NOT NULL,
        text TEXT NOT NULL,
        state_known INTEGER NOT NULL,
        acknowledged_utc TEXT
    );",
    "CREATE TABLE decisions (
        id INTEGER PRIMARY KEY,
        cube_id INTEGER NOT NULL REFERENCES cubes(id),
        utc TEXT NOT NULL,
        user TEXT NOT NULL,
        decision TEXT NOT NULL,          -- remeasure, accept, reject
        note TEXT NOT NULL
    );
    CREATE INDEX decisions_cube ON decisions(cube_id);",
    "CREATE TABLE slots (
        category INTEGER PRIMARY KEY,    -- 1..48: the slot of the sorting box
        count INTEGER NOT NULL
    );",
];

/// A cube waiting in the reinspection queue (flagged, or sorted into the reinspection box).
#[derive(Clone, Debug, Serialize)]
pub struct QueueRow {
    pub label: String,
    pub run: i64,
    pub state: String,
    pub verdict: Option<String>,
    pub reasons: String,
    pub note: Option<String>,
    pub loaded_utc: String,
    /// Latest decision, if any: `decision by user at utc: note`.
    pub decision: Option<String>,
}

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

/// A run with its counts.
#[derive(Clone, Debug, Serialize)]
pub struct RunRow {
    pub id: i64,
    pub started_utc: String,
    pub ended_utc: Option<String>,
    pub status: String,
    pub mode: String,
    pub counts: RunCounts,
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
}

/// A cube's classification as committed.
#[derive(Clone, Debug, Default)]
pub struct Classification {
    pub verdict: String,
    pub reasons: String,
    pub category: Option<u8>,
    pub z_face: Option<u8>,
    pub no_roll: bool,
    pub box_name: String,
}

/// Counts of a run's cubes.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RunCounts {
    pub cubes: usize,
    pub acceptable: usize,
    pub reinspect: usize,
    pub defective: usize,
    /// Loaded but neither sorted nor flagged.
    pub unaccounted: usize,
}

/// A cube as stored (for reports and checks).
#[derive(Clone, Debug, Serialize)]
pub struct CubeRow {
    pub label: String,
    pub seq: i64,
    pub platform: i64,
    pub tag: Option<String>,
    pub truth_verdict: Option<String>,
    pub state: String,
    pub verdict: Option<String>,
    pub reasons: Option<String>,
    pub no_roll: bool,
    pub box_name: Option<String>,
    pub note: Option<String>,
}

pub struct Database {
    conn: Connection,
    path: String,
}

pub fn now_utc() -> String {
    crate::calibration::now_utc()
}

impl Database {
    /// Opens (creating it and its folder when needed) and migrates the database.
    pub fn open(path: &Path) -> Result<Self, DbError> {
        let p = path.display().to_string();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| DbError::Folder { path: p.clone(), source })?;
        }
        let conn = Connection::open(path).map_err(|source| DbError::Sql { path: p.clone(), source })?;
        let mut db = Self { conn, path: p };
        db.setup()?;
        Ok(db)
    }

    /// An in-memory database (tests).
    pub fn in_memory() -> Result<Self, DbError> {
        let conn = Connection::open_in_memory().map_err(|source| DbError::Sql { path: ":memory:".into(), source })?;
        let mut db = Self { conn, path: ":memory:".into() };
        db.setup()?;
        Ok(db)
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    fn err(&self) -> impl Fn(rusqlite::Error) -> DbError + '_ {
        move |source| DbError::Sql { path: self.path.clone(), source }
    }

    fn setup(&mut self) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        self.conn.busy_timeout(std::time::Duration::from_secs(5)).map_err(e)?;
        self.conn.pragma_update(None, "journal_mode", "WAL").map_err(e)?;
        self.conn.pragma_update(None, "synchronous", "FULL").map_err(e)?;
        self.conn.pragma_update(None, "foreign_keys", "ON").map_err(e)?;
        let version: i64 = self.conn.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(e)?;
        let supported = MIGRATIONS.len() as i64;
        if version > supported {
            return Err(DbError::TooNew { path, found: version, supported });
        }
        // Each step under a write lock, the version read again inside it: two processes opening a
        // new database at once (a station and a reader) do not both migrate.
        for (i, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
            let tx = self.conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate).map_err(e)?;
            let now: i64 = tx.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(e)?;
            if now > i as i64 {
                continue;
            }
            tx.execute_batch(sql).map_err(e)?;
            tx.pragma_update(None, "user_version", (i + 1) as i64).map_err(e)?;
            tx.commit().map_err(e)?;
        }
        Ok(())
    }

    pub fn schema_version(&self) -> Result<i64, DbError> {
        self.conn.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(self.err())
    }

    /// Makes the connection refuse writes (fault injection: a database that is not writable) or
    /// writable again.
    pub fn set_read_only(&self, read_only: bool) -> Result<(), DbError> {
        self.conn.pragma_update(None, "query_only", read_only).map_err(self.err())
    }

    /// Finds cubes a run that never ended left on the carousel and flags them for reinspection;
    /// marks such runs interrupted. Returns the labels flagged.
    pub fn recover(&mut self) -> Result<Vec<String>, DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        let labels: Vec<String> = {
            let mut st = tx
                .prepare(
                    "SELECT c.label FROM cubes c JOIN runs r ON r.id = c.run_id
                     WHERE r.status = 'running' AND c.state IN ('on_carousel', 'classified') ORDER BY c.id",
                )
                .map_err(e)?;
            let rows = st.query_map([], |r| r.get(0)).map_err(e)?;
            rows.collect::<Result<_, _>>().map_err(e)?
        };
        let now = now_utc();
        tx.execute(
            "UPDATE cubes SET state = 'flagged', box = 'reinspect',
               note = 'on the carousel when the station stopped without ending its run (crash or kill): reinspect'
             WHERE state IN ('on_carousel', 'classified')
               AND run_id IN (SELECT id FROM runs WHERE status = 'running')",
            [],
        )
        .map_err(e)?;
        tx.execute("UPDATE runs SET status = 'interrupted', ended_utc = ?1 WHERE status = 'running'", [&now])
            .map_err(e)?;
        tx.commit().map_err(e)?;
        Ok(labels)
    }

    pub fn start_run(&self, mode: &str, config_json: &str) -> Result<i64, DbError> {
        self.conn
            .execute(
                "INSERT INTO runs (started_utc, status, mode, software, config) VALUES (?1, 'running', ?2, ?3, ?4)",
                params![now_utc(), mode, format!("cubeqc {}", crate::VERSION), config_json],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid())
    }

    pub fn end_run(&self, run: i64) -> Result<(), DbError> {
        self.conn
            .execute("UPDATE runs SET status = 'ended', ended_utc = ?1 WHERE id = ?2", params![now_utc(), run])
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
        truth: Option<&str>,
    ) -> Result<i64, DbError> {
        self.conn
            .execute(
                "INSERT INTO cubes (run_id, seq, label, platform, tag, truth_verdict, state, loaded_utc)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, 'on_carousel', ?7)",
                params![run, seq as i64, label, platform as i64, tag, truth, now_utc()],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid())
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
                       raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm, p_bump, hole_d_mm, tilt_rad, image)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19)",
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
                    f.image
                ])
                .map_err(e)?;
            }
        }
        tx.execute(
            "UPDATE cubes SET state = 'classified', verdict = ?2, reasons = ?3, category = ?4, z_face = ?5,
               no_roll = ?6, box = ?7, classified_utc = ?8 WHERE id = ?1",
            params![cube, c.verdict, c.reasons, c.category, c.z_face, c.no_roll, c.box_name, now_utc()],
        )
        .map_err(e)?;
        tx.commit().map_err(e)?;
        Ok(())
    }

    pub fn set_face_image(&self, cube: i64, camera: usize, image: &str) -> Result<(), DbError> {
        self.conn
            .execute(
                "UPDATE faces SET image = ?3 WHERE cube_id = ?1 AND camera = ?2",
                params![cube, camera as i64, image],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn mark_sorted(&self, cube: i64) -> Result<(), DbError> {
        self.conn
            .execute("UPDATE cubes SET state = 'sorted', sorted_utc = ?2 WHERE id = ?1", params![cube, now_utc()])
            .map_err(self.err())?;
        Ok(())
    }

    pub fn flag(&self, cube: i64, note: &str) -> Result<(), DbError> {
        self.conn
            .execute(
                "UPDATE cubes SET state = 'flagged', note = ?2,
                   box = CASE WHEN state = 'classified' THEN box ELSE 'reinspect' END WHERE id = ?1",
                params![cube, note],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn event(&self, run: Option<i64>, station_ms: u64, kind: &str, text: &str) -> Result<(), DbError> {
        self.conn
            .execute(
                "INSERT INTO events (run_id, utc, station_ms, kind, text) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![run, now_utc(), station_ms as i64, kind, text],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn fault(
        &self,
        run: Option<i64>,
        cycle: u64,
        kind: &str,
        text: &str,
        state_known: bool,
    ) -> Result<i64, DbError> {
        self.conn
            .execute(
                "INSERT INTO faults (run_id, utc, cycle, kind, text, state_known) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![run, now_utc(), cycle as i64, kind, text, state_known],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid())
    }

    pub fn acknowledge_faults(&self, run: Option<i64>) -> Result<(), DbError> {
        self.conn
            .execute(
                "UPDATE faults SET acknowledged_utc = ?1 WHERE acknowledged_utc IS NULL AND run_id IS ?2",
                params![now_utc(), run],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// Counts of a run by the box each cube went to (flagged cubes count as reinspect).
    pub fn counts(&self, run: i64) -> Result<RunCounts, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT state, box, COUNT(*) FROM cubes WHERE run_id = ?1 GROUP BY state, box")
            .map_err(self.err())?;
        let rows = st
            .query_map([run], |r| Ok((r.get::<_, String>(0)?, r.get::<_, Option<String>>(1)?, r.get::<_, i64>(2)?)))
            .map_err(self.err())?;
        let mut c = RunCounts::default();
        for row in rows {
            let (state, b, n) = row.map_err(self.err())?;
            let n = n as usize;
            c.cubes += n;
            match (state.as_str(), b.as_deref()) {
                ("flagged", _) => c.reinspect += n,
                ("sorted", Some("acceptable")) => c.acceptable += n,
                ("sorted", Some("reinspect")) => c.reinspect += n,
                ("sorted", Some("defective")) => c.defective += n,
                ("sorted", Some(b)) if b.starts_with("slot ") => c.acceptable += n,
                _ => c.unaccounted += n,
            }
        }
        Ok(c)
    }

    pub fn cubes(&self, run: Option<i64>) -> Result<Vec<CubeRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT label, seq, platform, tag, truth_verdict, state, verdict, reasons, no_roll, box, note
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
                    box_name: r.get(9)?,
                    note: r.get(10)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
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

    /// The box recorded for a cube.
    pub fn cubes_box(&self, cube: i64) -> Result<Option<String>, DbError> {
        self.conn
            .query_row("SELECT box FROM cubes WHERE id = ?1", [cube], |r| r.get::<_, Option<String>>(0))
            .optional()
            .map(|o| o.flatten())
            .map_err(self.err())
    }

    /// Cubes for the shift lead, newest first; `filter` matches reasons and notes (empty: all).
    pub fn reinspection_queue(&self, filter: &str) -> Result<Vec<QueueRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT c.label, c.run_id, c.state, c.verdict, COALESCE(c.reasons, ''), c.note, c.loaded_utc,
                   (SELECT d.decision || ' by ' || d.user || ' at ' || d.utc || ': ' || d.note FROM decisions d
                     WHERE d.cube_id = c.id ORDER BY d.id DESC LIMIT 1)
                 FROM cubes c
                 WHERE (c.state = 'flagged' OR (c.state = 'sorted' AND c.box = 'reinspect'))
                   AND (?1 = '' OR instr(lower(COALESCE(c.reasons, '') || ' ' || COALESCE(c.note, '')), lower(?1)) > 0)
                 ORDER BY c.id DESC",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([filter], |r| {
                Ok(QueueRow {
                    label: r.get(0)?,
                    run: r.get(1)?,
                    state: r.get(2)?,
                    verdict: r.get(3)?,
                    reasons: r.get(4)?,
                    note: r.get(5)?,
                    loaded_utc: r.get(6)?,
                    decision: r.get(7)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// The stored faces of a cube by label.
    pub fn cube_faces(&self, label: &str) -> Result<Vec<StoredFace>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT f.face, f.camera, f.platform, f.status, f.reason, f.x_hole_mm, f.y_hole_mm, f.size_x_mm,
                   f.size_y_mm, f.raw_x_hole_mm, f.raw_y_hole_mm, f.raw_size_x_mm, f.raw_size_y_mm, f.p_bump,
                   f.hole_d_mm, f.image
                 FROM faces f JOIN cubes c ON c.id = f.cube_id WHERE c.label = ?1 ORDER BY f.camera",
            )
            .map_err(self.err())?;
        let quad = |r: &rusqlite::Row, i: usize| -> rusqlite::Result<Option<[f64; 4]>> {
            let v: [Option<f64>; 4] = [r.get(i)?, r.get(i + 1)?, r.get(i + 2)?, r.get(i + 3)?];
            Ok(match v {
                [Some(a), Some(b), Some(c), Some(d)] => Some([a, b, c, d]),
                _ => None,
            })
        };
        let rows = st
            .query_map([label], |r| {
                Ok(StoredFace {
                    face: r.get(0)?,
                    camera: r.get::<_, i64>(1)? as usize,
                    platform: r.get::<_, i64>(2)? as usize,
                    status: r.get(3)?,
                    reason: r.get(4)?,
                    values_mm: quad(r, 5)?,
                    raw_mm: quad(r, 9)?,
                    p_bump: r.get(13)?,
                    hole_d_mm: r.get(14)?,
                    image: r.get(15)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Records a shift lead's decision on a cube; the original result stays as it was.
    pub fn record_decision(&self, label: &str, user: &str, decision: &str, note: &str) -> Result<(), DbError> {
        let n = self
            .conn
            .execute(
                "INSERT INTO decisions (cube_id, utc, user, decision, note)
                 SELECT id, ?2, ?3, ?4, ?5 FROM cubes WHERE label = ?1",
                params![label, now_utc(), user, decision, note],
            )
            .map_err(self.err())?;
        if n == 0 {
            return Err(DbError::Sql { path: self.path.clone(), source: rusqlite::Error::QueryReturnedNoRows });
        }
        Ok(())
    }

    /// Every decision recorded on a cube, oldest first: (utc, user, decision, note).
    pub fn decisions(&self, label: &str) -> Result<Vec<(String, String, String, String)>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT d.utc, d.user, d.decision, d.note FROM decisions d JOIN cubes c ON c.id = d.cube_id
                 WHERE c.label = ?1 ORDER BY d.id",
            )
            .map_err(self.err())?;
        let rows = st.query_map([label], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Runs, newest first, with their counts.
    pub fn runs(&self) -> Result<Vec<RunRow>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT id, started_utc, ended_utc, status, mode FROM runs ORDER BY id DESC")
            .map_err(self.err())?;
        let rows: Vec<(i64, String, Option<String>, String, String)> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?)))
            .map_err(self.err())?
            .collect::<Result<_, _>>()
            .map_err(self.err())?;
        rows.into_iter()
            .map(|(id, started_utc, ended_utc, status, mode)| {
                Ok(RunRow { id, started_utc, ended_utc, status, mode, counts: self.counts(id)? })
            })
            .collect()
    }

    /// Writes a run's cubes with their faces as CSV (one row per face).
    pub fn export_run_csv(&self, run: i64, path: &Path) -> Result<usize, DbError> {
        let io = |e: std::io::Error| DbError::Folder { path: path.display().to_string(), source: e };
        let mut st = self
            .conn
            .prepare(
                "SELECT c.label, c.platform, c.state, c.verdict, c.box, COALESCE(c.reasons, ''), c.no_roll,
                   f.face, f.camera, f.orientation, f.status, f.x_hole_mm, f.y_hole_mm, f.size_x_mm, f.size_y_mm,
                   f.raw_x_hole_mm, f.raw_y_hole_mm, f.raw_size_x_mm, f.raw_size_y_mm, f.p_bump, f.hole_d_mm,
                   COALESCE(f.image, '')
                 FROM cubes c LEFT JOIN faces f ON f.cube_id = c.id WHERE c.run_id = ?1 ORDER BY c.id, f.camera",
            )
            .map_err(self.err())?;
        let mut w = csv::Writer::from_path(path).map_err(|e| io(std::io::Error::other(e.to_string())))?;
        let header = [
            "label",
            "platform",
            "state",
            "verdict",
            "box",
            "reasons",
            "no_roll",
            "face",
            "camera",
            "orientation",
            "status",
            "x_hole_mm",
            "y_hole_mm",
            "size_x_mm",
            "size_y_mm",
            "raw_x_hole_mm",
            "raw_y_hole_mm",
            "raw_size_x_mm",
            "raw_size_y_mm",
            "p_bump",
            "hole_d_mm",
            "image",
        ];
        w.write_record(header).map_err(|e| io(std::io::Error::other(e.to_string())))?;
        let mut rows = st.query([run]).map_err(self.err())?;
        let mut n = 0;
        while let Some(r) = rows.next().map_err(self.err())? {
            let mut rec = Vec::with_capacity(header.len());
            for i in 0..header.len() {
                let v: rusqlite::types::Value = r.get(i).map_err(self.err())?;
                rec.push(match v {
                    rusqlite::types::Value::Null => String::new(),
                    rusqlite::types::Value::Integer(i) => i.to_string(),
                    rusqlite::types::Value::Real(f) => format!("{f:.6}"),
                    rusqlite::types::Value::Text(t) => t,
                    rusqlite::types::Value::Blob(_) => String::new(),
                });
            }
            w.write_record(&rec).map_err(|e| io(std::io::Error::other(e.to_string())))?;
            n += 1;
        }
        w.flush().map_err(io)?;
        Ok(n)
    }

    /// Cubes in a slot of the sorting box now.
    pub fn slot_count(&self, category: u8) -> Result<u32, DbError> {
        self.conn
            .query_row("SELECT count FROM slots WHERE category = ?1", [category], |r| r.get::<_, u32>(0))
            .optional()
            .map(|o| o.unwrap_or(0))
            .map_err(self.err())
    }

    /// Marks a cube sorted into slot `category` and counts it, in one transaction.
    pub fn sort_into_slot(&mut self, cube: i64, category: u8) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        tx.execute(
            "INSERT INTO slots (category, count) VALUES (?1, 1) ON CONFLICT(category) DO UPDATE SET count = count + 1",
            [category],
        )
        .map_err(e)?;
        tx.execute(
            "UPDATE cubes SET state = 'sorted', box = ?2, sorted_utc = ?3 WHERE id = ?1",
            params![cube, format!("slot {category}"), now_utc()],
        )
        .map_err(e)?;
        tx.commit().map_err(e)
    }

    /// Records where a cube goes when its planned box changed (e.g. a failed pick).
    pub fn set_box(&self, cube: i64, box_name: &str, note: &str) -> Result<(), DbError> {
        self.conn
            .execute("UPDATE cubes SET box = ?2, note = ?3 WHERE id = ?1", params![cube, box_name, note])
            .map_err(self.err())?;
        Ok(())
    }

    /// A new, empty sorting box: every slot count back to zero.
    pub fn reset_slots(&self) -> Result<(), DbError> {
        self.conn.execute("DELETE FROM slots", []).map_err(self.err())?;
        Ok(())
    }

    pub fn slot_counts(&self) -> Result<[u32; 48], DbError> {
        let mut out = [0u32; 48];
        let mut st = self.conn.prepare("SELECT category, count FROM slots").map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get::<_, u8>(0)?, r.get::<_, u32>(1)?))).map_err(self.err())?;
        for row in rows {
            let (c, n) = row.map_err(self.err())?;
            if (1..=48).contains(&c) {
                out[c as usize - 1] = n;
            }
        }
        Ok(out)
    }

    pub fn last_run(&self) -> Result<Option<i64>, DbError> {
        self.conn
            .query_row("SELECT MAX(id) FROM runs", [], |r| r.get(0))
            .optional()
            .map(|o| o.flatten())
            .map_err(self.err())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concurrent_opens_of_a_new_database_migrate_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("race.sqlite");
        let handles: Vec<_> = (0..4)
            .map(|_| {
                let p = path.clone();
                std::thread::spawn(move || Database::open(&p).map(|d| d.schema_version().unwrap()))
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().unwrap().unwrap(), MIGRATIONS.len() as i64);
        }
    }

    #[test]
    fn cube_lifecycle_counts_and_recovery() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/station.sqlite");
        let mut db = Database::open(&path).unwrap();
        assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
        let run = db.start_run("simulated", "{}").unwrap();
        let a = db.insert_cube(run, 1, "1-00001", 3, Some("sim00001"), Some("acceptable")).unwrap();
        let b = db.insert_cube(run, 2, "1-00002", 2, None, None).unwrap();
        let c = db.insert_cube(run, 3, "1-00003", 1, None, None).unwrap();
        let face = FaceRow { face: 1, camera: 1, platform: 3, status: "ok".into(), ..Default::default() };
        let cls = Classification { verdict: "acceptable".into(), box_name: "acceptable".into(), ..Default::default() };
        db.commit_classification(a, std::slice::from_ref(&face), &cls).unwrap();
        db.commit_classification(a, &[face.clone(), face], &cls).unwrap(); // a retry replaces the faces
        assert_eq!(db.face_count(run).unwrap(), 2);
        db.mark_sorted(a).unwrap();
        db.commit_classification(b, &[], &Classification { box_name: "defective".into(), ..cls.clone() }).unwrap();
        // A write while read-only fails with a clear message and changes nothing.
        db.set_read_only(true).unwrap();
        let e = db.mark_sorted(b).unwrap_err().to_string();
        assert!(e.contains("station.sqlite") && e.contains("readonly"), "{e}");
        db.set_read_only(false).unwrap();
        drop(db);
        // A crash: b (classified) and c (on the carousel) were not sorted.
        let mut db = Database::open(&path).unwrap();
        let flagged = db.recover().unwrap();
        assert_eq!(flagged, ["1-00002", "1-00003"]);
        let counts = db.counts(run).unwrap();
        assert_eq!(counts, RunCounts { cubes: 3, acceptable: 1, reinspect: 2, defective: 0, unaccounted: 0 });
        let _ = c;
        assert!(db.recover().unwrap().is_empty(), "recovery runs once");
        // The shift lead's queue and decisions.
        let q = db.reinspection_queue("").unwrap();
        assert_eq!(q.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(), ["1-00003", "1-00002"]);
        assert!(
            db.reinspection_queue("crash").unwrap().len() == 2 && db.reinspection_queue("bump").unwrap().is_empty()
        );
        db.record_decision("1-00002", "lead", "accept", "edge chip only").unwrap();
        db.record_decision("1-00002", "lead", "reject", "second look: crack").unwrap();
        assert!(db.record_decision("9-99999", "lead", "accept", "").is_err());
        let q = db.reinspection_queue("").unwrap();
        assert!(q[1].decision.as_deref().unwrap().starts_with("reject by lead"), "{q:?}");
        assert_eq!(db.decisions("1-00002").unwrap().len(), 2);
        assert_eq!(db.cubes(Some(run)).unwrap()[1].state, "flagged", "the original result is kept");
        assert_eq!(db.cube_faces("1-00001").unwrap().len(), 2);
        let runs = db.runs().unwrap();
        assert_eq!((runs.len(), runs[0].counts.cubes), (1, 3));
        let csv = dir.path().join("run.csv");
        assert_eq!(db.export_run_csv(run, &csv).unwrap(), 4, "two face rows of a, one row each for b and c");
        assert!(std::fs::read_to_string(&csv).unwrap().starts_with("label,platform,state"));
    }
}
