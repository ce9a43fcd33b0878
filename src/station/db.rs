//! The results database: SQLite in WAL mode with `synchronous = FULL`, schema versioned with
//! `PRAGMA user_version` and migrated forward on open.
//!
//! Tables: `runs` (with their owner: pid@host), `cubes` (one row per loaded cube, written at load,
//! updated with its verdict and then its sort), `faces` (raw and corrected values, configuration,
//! status, reason, image path), `events`, `faults`, `decisions` and `slots`. A cube's `verdict` is
//! what the classifier said (acceptable / reinspect / defective); its `destination` is where it
//! went (a box or a slot 1‥48), with `destination_reason` when that differs from what the verdict
//! alone gives. The lifecycle and its enums are in [`super::record`]. Only the holder of the
//! database's [`Lease`] writes; readers use [`Database::open_read_only`].

use super::access::{self, Actor};
use super::lease::Lease;
use super::record::{AuditAction, CubeState, Decision, Destination, Detour, FaultKind, Role, RunStatus};
use crate::classify::{classify, Criteria, FaceRecord, Verdict};
use rusqlite::{params, Connection, OpenFlags, OptionalExtension, Transaction};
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
    #[error("results database {path} has schema version {found}; a station opening it for writing migrates it to {supported} (read-only views cannot)")]
    NeedsMigration { path: String, found: i64, supported: i64 },
    #[error("results database {path}: no cube {what}")]
    NoSuchCube { path: String, what: String },
    #[error("results database {path} belongs to station {owner}, not {wanted}: give each station its own database")]
    OtherStation { path: String, owner: String, wanted: String },
    #[error("results database {path}: {message}")]
    Users { path: String, message: String },
}

impl DbError {
    /// True when the database refused a write because it is opened read-only, on a read-only
    /// file or folder, or the disk is full.
    pub fn is_write_refused(&self) -> bool {
        matches!(self, DbError::Sql { source: rusqlite::Error::SqliteFailure(e, _), .. }
            if matches!(e.code, rusqlite::ErrorCode::ReadOnly | rusqlite::ErrorCode::DiskFull | rusqlite::ErrorCode::CannotOpen))
    }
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
    // Version 4: what a cube is and where it went are separate columns (robot mode used to write
    // the slot into `verdict`); runs name their owner. `fix_robot_verdicts` follows in the same
    // transaction.
    "ALTER TABLE cubes RENAME COLUMN box TO destination;
    ALTER TABLE cubes ADD COLUMN destination_reason TEXT;  -- record::Detour, when it differs from the verdict
    ALTER TABLE runs ADD COLUMN owner TEXT;                 -- pid@host of the process that ran it",
    // Version 5: change tracking for the central database (`fleet`): one counter, a `change_seq`
    // on every replicated row set by triggers in the writing transaction (see `change_tracking`);
    // the station's name.
    "CREATE TABLE sync_counter (n INTEGER NOT NULL);
    INSERT INTO sync_counter VALUES (0);
    CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);",
    // Version 6: users and roles, and the hash-chained, append-only audit trail (`access`).
    "CREATE TABLE users (
        name TEXT PRIMARY KEY,
        role TEXT NOT NULL,              -- record::Role
        password_phc TEXT NOT NULL,      -- Argon2id hash in PHC format, never the password
        disabled INTEGER NOT NULL DEFAULT 0,
        created_utc TEXT NOT NULL
    );
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY,          -- 1, 2, 3, … without gaps
        utc TEXT NOT NULL,
        user TEXT NOT NULL,
        role TEXT NOT NULL,
        action TEXT NOT NULL,            -- record::AuditAction
        object TEXT NOT NULL,
        before TEXT NOT NULL,
        after TEXT NOT NULL,
        prev_hash TEXT NOT NULL,
        hash TEXT NOT NULL               -- SHA-256 over prev_hash and the fields (access::row_hash)
    );
    CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
      BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only'); END;
    CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
      BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only'); END;",
    // Version 7: the second-pass queue. A re-measure decision queues the cube; measuring its
    // stored images again fills the row, linked to the cube whose first result stays as it was.
    "CREATE TABLE remeasurements (
        id INTEGER PRIMARY KEY,
        cube_id INTEGER NOT NULL REFERENCES cubes(id),
        queued_utc TEXT NOT NULL,
        queued_by TEXT NOT NULL,
        measured_utc TEXT,
        verdict TEXT,                    -- the second look's verdict (reinspect counts as defective)
        reasons TEXT,
        faces INTEGER                    -- faces measured again
    );
    CREATE INDEX remeasurements_cube ON remeasurements(cube_id);",
    // Version 8: a second look taken on the station (the cube loaded again and triggered) is a
    // cube row of its own; the queue row links to it.
    "ALTER TABLE remeasurements ADD COLUMN new_cube_id INTEGER REFERENCES cubes(id);",
];

/// Tables whose rows the fleet replicates, numbered by `change_seq`.
pub const REPLICATED_TABLES: [&str; 4] = ["runs", "cubes", "decisions", "events"];

/// The SQL of migration `i`: the fixed text, and for version 5 the change tracking of every
/// replicated table (existing rows numbered in id order, then a trigger per insert and update).
fn migration_sql(i: usize) -> String {
    let mut sql = MIGRATIONS[i].to_string();
    if i + 1 == 5 {
        for t in REPLICATED_TABLES {
            let bump = format!(
                "UPDATE sync_counter SET n = n + 1;
                 UPDATE {t} SET change_seq = (SELECT n FROM sync_counter) WHERE id = NEW.id;"
            );
            sql.push_str(&format!(
                "ALTER TABLE {t} ADD COLUMN change_seq INTEGER;
                 UPDATE {t} SET change_seq = id + (SELECT n FROM sync_counter);
                 UPDATE sync_counter SET n = n + (SELECT COALESCE(MAX(id), 0) FROM {t});
                 CREATE INDEX {t}_change_seq ON {t}(change_seq);
                 CREATE TRIGGER {t}_seq_insert AFTER INSERT ON {t} BEGIN {bump} END;
                 CREATE TRIGGER {t}_seq_update AFTER UPDATE ON {t} WHEN NEW.change_seq IS OLD.change_seq
                   BEGIN {bump} END;"
            ));
        }
    }
    sql
}

/// Rust steps after a migration's SQL, by the version they lead to.
fn migration_fixup(version: i64, tx: &Transaction) -> rusqlite::Result<()> {
    match version {
        4 => fix_robot_verdicts(tx),
        _ => Ok(()),
    }
}

/// Migration 4: where `verdict` holds a slot (`slot 47`) or robot mode stored a cube that did not
/// roll as `defective`, the classifier's verdict is computed again from the stored faces with the
/// paper's criteria (the criteria file in force then was not recorded per cube).
fn fix_robot_verdicts(tx: &Transaction) -> rusqlite::Result<()> {
    let cubes: Vec<(i64, String, bool)> = {
        let mut st = tx.prepare(
            "SELECT id, label, no_roll FROM cubes WHERE verdict IS NOT NULL
               AND (verdict NOT IN ('acceptable', 'reinspect', 'defective') OR no_roll = 1)",
        )?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        rows.collect::<Result<_, _>>()?
    };
    let criteria = Criteria::default();
    for (id, label, no_roll) in cubes {
        let records: Vec<FaceRecord> = {
            let mut st = tx.prepare(
                "SELECT face, camera, status, reason, orientation,
                   x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, p_bump
                 FROM faces WHERE cube_id = ?1 AND (?2 = 0 OR camera <= 3) ORDER BY camera",
            )?;
            let rows = st.query_map(params![id, no_roll], |r| {
                let status: String = r.get(2)?;
                let reason: Option<String> = r.get(3)?;
                Ok(FaceRecord::from_stored(
                    r.get(0)?,
                    Some(r.get::<_, i64>(1)? as usize),
                    &status,
                    reason.as_deref(),
                    r.get(4)?,
                    quad_at(r, 5)?,
                    r.get(9)?,
                    None,
                ))
            })?;
            rows.collect::<Result<_, _>>()?
        };
        let mut verdict = classify(&label, &records, &criteria, false).verdict;
        if no_roll {
            verdict = verdict.max(Verdict::Reinspect);
        }
        tx.execute("UPDATE cubes SET verdict = ?2 WHERE id = ?1", params![id, verdict])?;
    }
    tx.execute(
        "UPDATE cubes SET destination_reason = ?1 WHERE no_roll = 1 AND destination IS NOT NULL
           AND destination <> verdict AND destination_reason IS NULL",
        [Detour::NoRoll],
    )?;
    tx.execute(
        "UPDATE cubes SET destination_reason = ?1 WHERE state = ?2 AND destination_reason IS NULL",
        params![Detour::TakenOff, CubeState::Flagged],
    )?;
    Ok(())
}

/// A cube waiting in the reinspection queue (flagged, or sorted into the reinspection box).
#[derive(Clone, Debug, Serialize)]
pub struct QueueRow {
    pub label: String,
    pub run: i64,
    pub state: CubeState,
    pub verdict: Option<Verdict>,
    pub destination: Option<Destination>,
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
    pub status: RunStatus,
    pub mode: String,
    pub owner: Option<String>,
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
}

/// A cube's second look: queued by a lead's re-measure decision, measured from its stored images
/// or on the station.
#[derive(Clone, Debug, PartialEq)]
pub struct SecondLook {
    pub queued_utc: String,
    pub queued_by: String,
    pub measured_utc: Option<String>,
    /// The second look's verdict (reinspect counts as defective).
    pub verdict: Option<Verdict>,
    pub reasons: Option<String>,
    /// The label the cube was measured under when it was loaded on the station again (None when
    /// its stored images were measured).
    pub measured_as: Option<String>,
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

    fn add(&mut self, state: CubeState, verdict: Option<Verdict>, destination: Option<Destination>, n: usize) {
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
                    if self.in_slot.len() < Destination::SLOTS as usize {
                        self.in_slot.resize(Destination::SLOTS as usize, 0);
                    }
                    self.in_slot[k as usize - 1] += n;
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

/// A run as replicated.
#[derive(Clone, Debug)]
pub struct SyncRun {
    pub id: i64,
    pub started_utc: String,
    pub ended_utc: Option<String>,
    pub status: RunStatus,
    pub mode: String,
    pub software: String,
    pub owner: Option<String>,
    pub config: String,
}

/// A cube as replicated, with its faces.
#[derive(Clone, Debug)]
pub struct SyncCube {
    pub id: i64,
    pub run: i64,
    pub label: String,
    pub seq: i64,
    pub platform: i64,
    pub tag: Option<String>,
    pub state: CubeState,
    pub verdict: Option<Verdict>,
    pub reasons: Option<String>,
    pub category: Option<u8>,
    pub z_face: Option<u8>,
    pub no_roll: bool,
    pub destination: Option<Destination>,
    pub detour: Option<Detour>,
    pub note: Option<String>,
    pub loaded_utc: String,
    pub classified_utc: Option<String>,
    pub sorted_utc: Option<String>,
    pub faces: Vec<FaceRow>,
}

#[derive(Clone, Debug)]
pub struct SyncDecision {
    pub id: i64,
    pub cube: i64,
    pub utc: String,
    pub user: String,
    pub decision: Decision,
    pub note: String,
}

#[derive(Clone, Debug)]
pub struct SyncEvent {
    pub id: i64,
    pub run: Option<i64>,
    pub utc: String,
    pub station_ms: i64,
    pub kind: String,
    pub text: String,
}

/// The rows changed after a mark, complete up to `up_to` (every change with a sequence number
/// ≤ `up_to` is in the batch or was in an earlier one).
#[derive(Clone, Debug, Default)]
pub struct SyncBatch {
    pub runs: Vec<SyncRun>,
    pub cubes: Vec<SyncCube>,
    pub decisions: Vec<SyncDecision>,
    pub events: Vec<SyncEvent>,
    pub up_to: i64,
}

impl SyncBatch {
    pub fn len(&self) -> usize {
        self.runs.len() + self.cubes.len() + self.decisions.len() + self.events.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

pub struct Database {
    conn: Connection,
    path: String,
    read_only: bool,
}

/// Four REAL columns from `i` on as one value (`[x_hole, y_hole, size_x, size_y]` mm), None
/// unless all four are set.
fn quad_at(r: &rusqlite::Row, i: usize) -> rusqlite::Result<Option<[f64; 4]>> {
    let v: [Option<f64>; 4] = [r.get(i)?, r.get(i + 1)?, r.get(i + 2)?, r.get(i + 3)?];
    Ok(match v {
        [Some(a), Some(b), Some(c), Some(d)] => Some([a, b, c, d]),
        _ => None,
    })
}

/// An Argon2id hash nobody knows the password of: checked against when a name is unknown.
fn dummy_phc() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| access::hash_password("no such user here").unwrap_or_default())
}

/// Appends an audit row inside `tx`, chained to the last one.
fn append_audit(
    tx: &Transaction,
    by: &Actor,
    action: AuditAction,
    object: &str,
    before: &str,
    after: &str,
) -> rusqlite::Result<()> {
    let last: Option<(i64, String)> = tx
        .query_row("SELECT id, hash FROM audit ORDER BY id DESC LIMIT 1", [], |r| Ok((r.get(0)?, r.get(1)?)))
        .optional()?;
    let row = access::AuditRow::new(
        last.as_ref().map(|(id, h)| (id, h.as_str())),
        &now_utc(),
        by,
        action,
        object,
        before,
        after,
    );
    tx.execute(
        "INSERT INTO audit (id, utc, user, role, action, object, before, after, prev_hash, hash)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
        params![
            row.id,
            row.utc,
            row.user,
            row.role,
            row.action,
            row.object,
            row.before,
            row.after,
            row.prev_hash,
            row.hash
        ],
    )?;
    Ok(())
}

pub fn now_utc() -> String {
    crate::calibration::now_utc()
}

/// How long a write waits for another connection's lock before it fails (a reader's
/// transaction, a backup); beyond it the station faults with the database error.
pub const DEFAULT_BUSY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

impl Database {
    /// Opens for writing (creating it and its folder when needed) and migrates the database. The
    /// caller holds the database's [`Lease`] (a station) or owns the file outright (a tool, a test).
    pub fn open(path: &Path) -> Result<Self, DbError> {
        Self::open_with_timeout(path, DEFAULT_BUSY_TIMEOUT)
    }

    pub fn open_with_timeout(path: &Path, busy_timeout: std::time::Duration) -> Result<Self, DbError> {
        let p = path.display().to_string();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| DbError::Folder { path: p.clone(), source })?;
        }
        let conn = Connection::open(path).map_err(|source| DbError::Sql { path: p.clone(), source })?;
        let mut db = Self { conn, path: p, read_only: false };
        db.setup(busy_timeout)?;
        Ok(db)
    }

    /// Opens an existing database read-only (history, export, a window opened on a database that
    /// another station writes). Never migrates, never writes.
    pub fn open_read_only(path: &Path) -> Result<Self, DbError> {
        let p = path.display().to_string();
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX | OpenFlags::SQLITE_OPEN_URI;
        let conn =
            Connection::open_with_flags(path, flags).map_err(|source| DbError::Sql { path: p.clone(), source })?;
        let e = |source| DbError::Sql { path: p.clone(), source };
        conn.busy_timeout(DEFAULT_BUSY_TIMEOUT).map_err(e)?;
        let found: i64 = conn.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(e)?;
        let supported = MIGRATIONS.len() as i64;
        if found > supported {
            return Err(DbError::TooNew { path: p, found, supported });
        }
        if found < supported {
            return Err(DbError::NeedsMigration { path: p, found, supported });
        }
        Ok(Self { conn, path: p, read_only: true })
    }

    /// An in-memory database (tests).
    pub fn in_memory() -> Result<Self, DbError> {
        let conn = Connection::open_in_memory().map_err(|source| DbError::Sql { path: ":memory:".into(), source })?;
        let mut db = Self { conn, path: ":memory:".into(), read_only: false };
        db.setup(DEFAULT_BUSY_TIMEOUT)?;
        Ok(db)
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn is_read_only(&self) -> bool {
        self.read_only
    }

    fn err(&self) -> impl Fn(rusqlite::Error) -> DbError + '_ {
        move |source| DbError::Sql { path: self.path.clone(), source }
    }

    /// Sets the connection up and migrates. Switching a new file to WAL and the first reads of a
    /// database that another connection is creating or recovering can fail with `SQLITE_BUSY`
    /// without SQLite calling the busy handler; those are retried here, up to `busy_timeout`.
    fn setup(&mut self, busy_timeout: std::time::Duration) -> Result<(), DbError> {
        let deadline = std::time::Instant::now() + busy_timeout;
        let mut pause = std::time::Duration::from_millis(2);
        loop {
            match self.setup_once(busy_timeout) {
                Err(DbError::Sql { source: rusqlite::Error::SqliteFailure(f, _), .. })
                    if f.code == rusqlite::ErrorCode::DatabaseBusy && std::time::Instant::now() < deadline =>
                {
                    std::thread::sleep(pause);
                    pause = (pause * 2).min(std::time::Duration::from_millis(50));
                }
                other => return other,
            }
        }
    }

    fn setup_once(&mut self, busy_timeout: std::time::Duration) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        self.conn.busy_timeout(busy_timeout).map_err(e)?;
        let mode: String = self.conn.pragma_query_value(None, "journal_mode", |r| r.get(0)).map_err(e)?;
        if !mode.eq_ignore_ascii_case("wal") && !mode.eq_ignore_ascii_case("memory") {
            self.conn.pragma_update(None, "journal_mode", "WAL").map_err(e)?;
        }
        self.conn.pragma_update(None, "synchronous", "FULL").map_err(e)?;
        self.conn.pragma_update(None, "foreign_keys", "ON").map_err(e)?;
        let version: i64 = self.conn.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(e)?;
        let supported = MIGRATIONS.len() as i64;
        if version > supported {
            return Err(DbError::TooNew { path, found: version, supported });
        }
        // Each step under a write lock, the version read again inside it: two processes opening a
        // new database at once (a station and a tool) do not both migrate.
        for i in (version as usize)..MIGRATIONS.len() {
            let tx = self.conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate).map_err(e)?;
            let now: i64 = tx.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(e)?;
            if now > i as i64 {
                continue;
            }
            tx.execute_batch(&migration_sql(i)).map_err(e)?;
            migration_fixup(i as i64 + 1, &tx).map_err(e)?;
            tx.pragma_update(None, "user_version", (i + 1) as i64).map_err(e)?;
            tx.commit().map_err(e)?;
        }
        Ok(())
    }

    pub fn schema_version(&self) -> Result<i64, DbError> {
        self.conn.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(self.err())
    }

    /// Finds cubes that runs which never ended left on the carousel and flags them for
    /// reinspection; marks such runs interrupted. Needs the database's lease: whoever holds it is
    /// the only writer, so every run still `running` belongs to a process that is gone. Returns the
    /// labels flagged.
    pub fn recover(&mut self, _lease: &Lease) -> Result<Vec<String>, DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        let labels: Vec<String> = {
            let mut st = tx
                .prepare(
                    "SELECT c.label FROM cubes c JOIN runs r ON r.id = c.run_id
                     WHERE r.status = ?1 AND c.state IN (?2, ?3) ORDER BY c.id",
                )
                .map_err(e)?;
            let rows = st
                .query_map(params![RunStatus::Running, CubeState::OnCarousel, CubeState::Classified], |r| r.get(0))
                .map_err(e)?;
            rows.collect::<Result<_, _>>().map_err(e)?
        };
        let now = now_utc();
        tx.execute(
            "UPDATE cubes SET state = ?1, destination = CASE WHEN state = ?4 THEN destination ELSE ?5 END,
               destination_reason = ?6,
               note = 'on the carousel when the station stopped without ending its run (crash or kill): reinspect'
             WHERE state IN (?3, ?4) AND run_id IN (SELECT id FROM runs WHERE status = ?2)",
            params![
                CubeState::Flagged,
                RunStatus::Running,
                CubeState::OnCarousel,
                CubeState::Classified,
                Destination::Box(Verdict::Reinspect),
                Detour::TakenOff
            ],
        )
        .map_err(e)?;
        tx.execute(
            "UPDATE runs SET status = ?1, ended_utc = ?2 WHERE status = ?3",
            params![RunStatus::Interrupted, now, RunStatus::Running],
        )
        .map_err(e)?;
        tx.commit().map_err(e)?;
        Ok(labels)
    }

    pub fn start_run(&self, mode: &str, config_json: &str, owner: &str) -> Result<i64, DbError> {
        self.conn
            .execute(
                "INSERT INTO runs (started_utc, status, mode, software, config, owner) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![now_utc(), RunStatus::Running, mode, format!("cubeqc {}", crate::VERSION), config_json, owner],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid())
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
        self.conn
            .execute(
                "INSERT INTO cubes (run_id, seq, label, platform, tag, truth_verdict, state, loaded_utc)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![run, seq as i64, label, platform as i64, tag, truth, CubeState::OnCarousel, now_utc()],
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
        let n = tx
            .execute(
                "UPDATE cubes SET state = ?9, verdict = ?2, reasons = ?3, category = ?4, z_face = ?5,
                   no_roll = ?6, destination = ?7, destination_reason = ?10, classified_utc = ?8 WHERE id = ?1",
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
                    c.detour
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
        }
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

    fn one_cube(&self, changed: usize, cube: i64) -> Result<(), DbError> {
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
        kind: FaultKind,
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

    /// The faults recorded for a run: (cycle, kind, text).
    pub fn faults(&self, run: i64) -> Result<Vec<(u64, FaultKind, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT cycle, kind, text FROM faults WHERE run_id = ?1 ORDER BY id")
            .map_err(self.err())?;
        let rows =
            st.query_map([run], |r| Ok((r.get::<_, i64>(0)? as u64, r.get(1)?, r.get(2)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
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

    /// The counts of one run, or of every run with `None` (see [`RunCounts`]).
    pub fn counts(&self, run: Option<i64>) -> Result<RunCounts, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT state, verdict, destination, COUNT(*) FROM cubes WHERE ?1 IS NULL OR run_id = ?1
                 GROUP BY state, verdict, destination",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([run], |r| {
                Ok((
                    r.get::<_, CubeState>(0)?,
                    r.get::<_, Option<Verdict>>(1)?,
                    r.get::<_, Option<Destination>>(2)?,
                    r.get::<_, i64>(3)?,
                ))
            })
            .map_err(self.err())?;
        let mut c = RunCounts { in_slot: vec![0; Destination::SLOTS as usize], ..Default::default() };
        for row in rows {
            let (state, verdict, destination, n) = row.map_err(self.err())?;
            c.add(state, verdict, destination, n as usize);
        }
        Ok(c)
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

    /// The destination recorded for a cube.
    pub fn destination(&self, cube: i64) -> Result<Option<Destination>, DbError> {
        self.conn
            .query_row("SELECT destination FROM cubes WHERE id = ?1", [cube], |r| r.get::<_, Option<Destination>>(0))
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
                     WHERE d.cube_id = c.id ORDER BY d.id DESC LIMIT 1), c.destination
                 FROM cubes c
                 WHERE (c.state = ?2 OR (c.state = ?3 AND c.destination = ?4))
                   AND (?1 = '' OR instr(lower(COALESCE(c.reasons, '') || ' ' || COALESCE(c.note, '')), lower(?1)) > 0)
                 ORDER BY c.id DESC",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map(
                params![filter, CubeState::Flagged, CubeState::Sorted, Destination::Box(Verdict::Reinspect)],
                |r| {
                    Ok(QueueRow {
                        label: r.get(0)?,
                        run: r.get(1)?,
                        state: r.get(2)?,
                        verdict: r.get(3)?,
                        reasons: r.get(4)?,
                        note: r.get(5)?,
                        loaded_utc: r.get(6)?,
                        decision: r.get(7)?,
                        destination: r.get(8)?,
                    })
                },
            )
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// The cubes waiting for assembly: sorted into a box or slot, with a verdict, with their faces
    /// (corrected values), in the order they were loaded.
    #[allow(clippy::type_complexity)]
    pub fn inventory_faces(
        &self,
    ) -> Result<Vec<(String, Verdict, Option<u8>, Option<Destination>, Vec<FaceRecord>)>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT c.id, c.label, c.verdict, c.category, c.destination, f.face, f.camera, f.status, f.reason,
                   f.orientation, f.x_hole_mm, f.y_hole_mm, f.size_x_mm, f.size_y_mm, f.p_bump, f.hole_d_mm
                 FROM cubes c JOIN faces f ON f.cube_id = c.id
                 WHERE c.state = ?1 AND c.verdict IS NOT NULL ORDER BY c.id, f.camera",
            )
            .map_err(self.err())?;
        let mut rows = st.query([CubeState::Sorted]).map_err(self.err())?;
        let mut out: Vec<(String, Verdict, Option<u8>, Option<Destination>, Vec<FaceRecord>)> = Vec::new();
        let mut last_id = None;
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
            if last_id != Some(id) {
                last_id = Some(id);
                out.push((
                    r.get(1).map_err(self.err())?,
                    r.get(2).map_err(self.err())?,
                    r.get(3).map_err(self.err())?,
                    r.get(4).map_err(self.err())?,
                    Vec::new(),
                ));
            }
            if let Some(last) = out.last_mut() {
                last.4.push(face);
            }
        }
        Ok(out)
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

    /// The second-pass queue: (queue row, cube label) of every cube waiting to be measured again.
    pub fn remeasure_queue(&self) -> Result<Vec<(i64, String)>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT r.id, c.label FROM remeasurements r JOIN cubes c ON c.id = r.cube_id
                 WHERE r.measured_utc IS NULL ORDER BY r.id",
            )
            .map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Records the second look at a queued cube.
    pub fn record_remeasurement(
        &self,
        queue_id: i64,
        verdict: Verdict,
        reasons: &str,
        faces: usize,
    ) -> Result<(), DbError> {
        self.conn
            .execute(
                "UPDATE remeasurements SET measured_utc = ?2, verdict = ?3, reasons = ?4, faces = ?5 WHERE id = ?1",
                params![queue_id, now_utc(), verdict, reasons, faces as i64],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// A cube's second looks, oldest first.
    pub fn remeasurements(&self, label: &str) -> Result<Vec<SecondLook>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT r.queued_utc, r.queued_by, r.measured_utc, r.verdict, r.reasons, n.label
                 FROM remeasurements r JOIN cubes c ON c.id = r.cube_id LEFT JOIN cubes n ON n.id = r.new_cube_id
                 WHERE c.label = ?1 ORDER BY r.id",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([label], |r| {
                Ok(SecondLook {
                    queued_utc: r.get(0)?,
                    queued_by: r.get(1)?,
                    measured_utc: r.get(2)?,
                    verdict: r.get(3)?,
                    reasons: r.get(4)?,
                    measured_as: r.get(5)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// The waiting second-pass queue row of a cube, with the tag it was loaded with: what the
    /// station needs to measure it again at the next trigger. None when it is not waiting.
    pub fn waiting_second_look(&self, label: &str) -> Result<Option<(i64, Option<String>)>, DbError> {
        self.conn
            .query_row(
                "SELECT r.id, c.tag FROM remeasurements r JOIN cubes c ON c.id = r.cube_id
                 WHERE c.label = ?1 AND r.measured_utc IS NULL ORDER BY r.id LIMIT 1",
                [label],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
            .map_err(self.err())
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
        let rows = st
            .query_map([label], |r| {
                Ok(StoredFace {
                    face: r.get(0)?,
                    camera: r.get::<_, i64>(1)? as usize,
                    platform: r.get::<_, i64>(2)? as usize,
                    status: r.get(3)?,
                    reason: r.get(4)?,
                    values_mm: quad_at(r, 5)?,
                    raw_mm: quad_at(r, 9)?,
                    p_bump: r.get(13)?,
                    hole_d_mm: r.get(14)?,
                    image: r.get(15)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Records a shift lead's decision on a cube; the original result stays as it was.
    pub fn record_decision(&self, label: &str, user: &str, decision: Decision, note: &str) -> Result<(), DbError> {
        let n = self
            .conn
            .execute(
                "INSERT INTO decisions (cube_id, utc, user, decision, note)
                 SELECT id, ?2, ?3, ?4, ?5 FROM cubes WHERE label = ?1",
                params![label, now_utc(), user, decision, note],
            )
            .map_err(self.err())?;
        if n == 0 {
            return Err(DbError::NoSuchCube { path: self.path.clone(), what: format!("labelled {label}") });
        }
        Ok(())
    }

    /// Records a decision on a cube and its audit row in one transaction; only a lead or admin may.
    pub fn record_decision_by(
        &mut self,
        by: &Actor,
        label: &str,
        decision: Decision,
        note: &str,
    ) -> Result<(), DbError> {
        let path = self.path.clone();
        access::require(by, Role::Lead, decision.as_str())
            .map_err(|e| DbError::Users { path: path.clone(), message: e.to_string() })?;
        let p2 = self.path.clone();
        let e = move |source| DbError::Sql { path: p2.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        let n = tx
            .execute(
                "INSERT INTO decisions (cube_id, utc, user, decision, note)
                 SELECT id, ?2, ?3, ?4, ?5 FROM cubes WHERE label = ?1",
                params![label, now_utc(), by.name, decision, note],
            )
            .map_err(&e)?;
        if n == 0 {
            return Err(DbError::NoSuchCube { path, what: format!("labelled {label}") });
        }
        let before: String = tx
            .query_row("SELECT COALESCE(verdict, '') || ' ' || state FROM cubes WHERE label = ?1", [label], |r| {
                r.get(0)
            })
            .map_err(&e)?;
        let after = if note.is_empty() { decision.to_string() } else { format!("{decision}: {note}") };
        append_audit(&tx, by, AuditAction::Decision, label, &before, &after).map_err(&e)?;
        if decision == Decision::Remeasure {
            tx.execute(
                "INSERT INTO remeasurements (cube_id, queued_utc, queued_by)
                 SELECT id, ?2, ?3 FROM cubes WHERE label = ?1",
                params![label, now_utc(), by.name],
            )
            .map_err(&e)?;
        }
        tx.commit().map_err(&e)
    }

    /// Adds a user (the command line or an admin); the password arrives hashed.
    pub fn add_user(&mut self, by: &Actor, name: &str, role: Role, password_phc: &str) -> Result<(), DbError> {
        self.users_change(by, |tx, e| {
            let exists: bool =
                tx.query_row("SELECT count(*) > 0 FROM users WHERE name = ?1", [name], |r| r.get(0)).map_err(e)?;
            if exists {
                return Ok(Err(format!("user {name} exists")));
            }
            tx.execute(
                "INSERT INTO users (name, role, password_phc, created_utc) VALUES (?1, ?2, ?3, ?4)",
                params![name, role, password_phc, now_utc()],
            )
            .map_err(e)?;
            append_audit(tx, by, AuditAction::UserAdded, name, "", role.as_str()).map_err(e)?;
            Ok(Ok(()))
        })
    }

    /// Disables or enables a user.
    pub fn set_user_disabled(&mut self, by: &Actor, name: &str, disabled: bool) -> Result<(), DbError> {
        self.users_change(by, |tx, e| {
            let n = tx.execute("UPDATE users SET disabled = ?2 WHERE name = ?1", params![name, disabled]).map_err(e)?;
            if n == 0 {
                return Ok(Err(format!("no user {name}")));
            }
            let (action, before, after) = if disabled {
                (AuditAction::UserDisabled, "enabled", "disabled")
            } else {
                (AuditAction::UserEnabled, "disabled", "enabled")
            };
            append_audit(tx, by, action, name, before, after).map_err(e)?;
            Ok(Ok(()))
        })
    }

    /// Gives a user another role.
    pub fn set_user_role(&mut self, by: &Actor, name: &str, role: Role) -> Result<(), DbError> {
        self.users_change(by, |tx, e| {
            let before: Option<Role> =
                tx.query_row("SELECT role FROM users WHERE name = ?1", [name], |r| r.get(0)).optional().map_err(e)?;
            let Some(before) = before else { return Ok(Err(format!("no user {name}"))) };
            tx.execute("UPDATE users SET role = ?2 WHERE name = ?1", params![name, role]).map_err(e)?;
            append_audit(tx, by, AuditAction::RoleChanged, name, before.as_str(), role.as_str()).map_err(e)?;
            Ok(Ok(()))
        })
    }

    #[allow(clippy::type_complexity)]
    fn users_change(
        &mut self,
        by: &Actor,
        f: impl FnOnce(&Transaction, &dyn Fn(rusqlite::Error) -> DbError) -> Result<Result<(), String>, DbError>,
    ) -> Result<(), DbError> {
        let path = self.path.clone();
        access::require(by, Role::Admin, "changing users")
            .map_err(|e| DbError::Users { path: path.clone(), message: e.to_string() })?;
        let p2 = self.path.clone();
        let e = move |source| DbError::Sql { path: p2.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        match f(&tx, &e)? {
            Ok(()) => tx.commit().map_err(&e),
            Err(message) => Err(DbError::Users { path, message }),
        }
    }

    /// Every user: (name, role, disabled, created).
    pub fn users(&self) -> Result<Vec<(String, Role, bool, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT name, role, disabled, created_utc FROM users ORDER BY name")
            .map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Checks a password; the sign-in (or the refusal) goes into the audit trail when the database
    /// is writable. The same refusal for an unknown name and a wrong password.
    pub fn sign_in(&mut self, name: &str, password: &str) -> Result<Result<Actor, access::AccessError>, DbError> {
        let row: Option<(Role, String, bool)> = self
            .conn
            .query_row("SELECT role, password_phc, disabled FROM users WHERE name = ?1", [name], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .optional()
            .map_err(self.err())?;
        let outcome = match row {
            Some((_, phc, _)) if !access::password_matches(password, &phc) => Err(access::AccessError::Refused),
            Some((_, _, true)) => Err(access::AccessError::Disabled(name.to_string())),
            Some((role, _, false)) => Ok(Actor { name: name.to_string(), role }),
            None => {
                // The same work as a real check, so that timing does not tell names apart.
                let _same_work = access::password_matches(password, dummy_phc());
                Err(access::AccessError::Refused)
            }
        };
        if !self.is_read_only() {
            let (who, action, after) = match &outcome {
                Ok(a) => (a.clone(), AuditAction::SignIn, a.role.to_string()),
                Err(e) => {
                    (Actor { name: name.to_string(), role: Role::Operator }, AuditAction::SignInRefused, e.to_string())
                }
            };
            let p2 = self.path.clone();
            let e = move |source| DbError::Sql { path: p2.clone(), source };
            let tx = self.conn.transaction().map_err(&e)?;
            append_audit(&tx, &who, action, name, "", &after).map_err(&e)?;
            tx.commit().map_err(&e)?;
        }
        Ok(outcome)
    }

    /// Appends one audit row on its own (sign-out, box replacement, …).
    pub fn audit(
        &mut self,
        by: &Actor,
        action: AuditAction,
        object: &str,
        before: &str,
        after: &str,
    ) -> Result<(), DbError> {
        let p2 = self.path.clone();
        let e = move |source| DbError::Sql { path: p2.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        append_audit(&tx, by, action, object, before, after).map_err(&e)?;
        tx.commit().map_err(&e)
    }

    /// The audit trail in id order.
    pub fn audit_rows(&self) -> Result<Vec<access::AuditRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT id, utc, user, role, action, object, before, after, prev_hash, hash FROM audit ORDER BY id",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([], |r| {
                Ok(access::AuditRow {
                    id: r.get(0)?,
                    utc: r.get(1)?,
                    user: r.get(2)?,
                    role: r.get(3)?,
                    action: r.get(4)?,
                    object: r.get(5)?,
                    before: r.get(6)?,
                    after: r.get(7)?,
                    prev_hash: r.get(8)?,
                    hash: r.get(9)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Every decision recorded on a cube, oldest first: (utc, user, decision, note).
    pub fn decisions(&self, label: &str) -> Result<Vec<(String, String, Decision, String)>, DbError> {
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
            .prepare("SELECT id, started_utc, ended_utc, status, mode, owner FROM runs ORDER BY id DESC")
            .map_err(self.err())?;
        type Row = (i64, String, Option<String>, RunStatus, String, Option<String>);
        let rows: Vec<Row> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?)))
            .map_err(self.err())?
            .collect::<Result<_, _>>()
            .map_err(self.err())?;
        rows.into_iter()
            .map(|(id, started_utc, ended_utc, status, mode, owner)| {
                Ok(RunRow { id, started_utc, ended_utc, status, mode, owner, counts: self.counts(Some(id))? })
            })
            .collect()
    }

    /// Writes a run's cubes with their faces as CSV (one row per face).
    pub fn export_run_csv(&self, run: i64, path: &Path) -> Result<usize, DbError> {
        let io = |e: std::io::Error| DbError::Folder { path: path.display().to_string(), source: e };
        let mut st = self
            .conn
            .prepare(
                "SELECT c.label, c.platform, c.state, c.verdict, c.destination, COALESCE(c.destination_reason, ''),
                   COALESCE(c.reasons, ''), c.no_roll, c.category,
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
            "destination",
            "destination_reason",
            "reasons",
            "no_roll",
            "category",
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

    /// The station this database belongs to, once one has claimed it.
    pub fn station_name(&self) -> Result<Option<String>, DbError> {
        self.conn
            .query_row("SELECT value FROM meta WHERE key = 'station'", [], |r| r.get(0))
            .optional()
            .map_err(self.err())
    }

    /// Records `name` as this database's station, or refuses when another station owns it.
    pub fn claim_station(&self, name: &str) -> Result<(), DbError> {
        match self.station_name()? {
            Some(owner) if owner != name => {
                Err(DbError::OtherStation { path: self.path.clone(), owner, wanted: name.to_string() })
            }
            Some(_) => Ok(()),
            None => {
                self.conn
                    .execute("INSERT INTO meta (key, value) VALUES ('station', ?1)", [name])
                    .map_err(self.err())?;
                Ok(())
            }
        }
    }

    /// Rows of `table` changed after `mark` (at most `limit`), each with its change number; notes
    /// the last number read and whether the limit was hit in `seqs`.
    fn changed<T>(
        &self,
        table: &str,
        columns: &str,
        (mark, limit): (i64, i64),
        seqs: &mut Vec<(i64, bool)>,
        mut row: impl FnMut(&rusqlite::Row) -> rusqlite::Result<T>,
    ) -> Result<Vec<(T, i64)>, DbError> {
        let e = self.err();
        let mut st = self
            .conn
            .prepare(&format!(
                "SELECT {columns}, change_seq FROM {table} WHERE change_seq > ?1 ORDER BY change_seq LIMIT ?2"
            ))
            .map_err(&e)?;
        let seq_column = st.column_count() - 1;
        let rows = st.query_map(params![mark, limit], |r| Ok((row(r)?, r.get::<_, i64>(seq_column)?))).map_err(&e)?;
        let rows: Vec<(T, i64)> = rows.collect::<Result<_, _>>().map_err(&e)?;
        if let Some(last) = rows.last() {
            seqs.push((last.1, rows.len() as i64 == limit));
        }
        Ok(rows)
    }

    /// Replicated rows changed after `mark` (see [`SyncBatch`]); at most `limit` per table.
    pub fn changes_since(&self, mark: i64, limit: usize) -> Result<SyncBatch, DbError> {
        let window = (mark, limit as i64);
        let mut seqs: Vec<(i64, bool)> = Vec::new(); // (last number, table hit the limit)
        let mut b = SyncBatch::default();
        let runs = self.changed(
            "runs",
            "id, started_utc, ended_utc, status, mode, software, owner, config",
            window,
            &mut seqs,
            |r| {
                Ok(SyncRun {
                    id: r.get(0)?,
                    started_utc: r.get(1)?,
                    ended_utc: r.get(2)?,
                    status: r.get(3)?,
                    mode: r.get(4)?,
                    software: r.get(5)?,
                    owner: r.get(6)?,
                    config: r.get(7)?,
                })
            },
        )?;
        let cubes = self.changed(
            "cubes",
            "id, run_id, label, seq, platform, tag, state, verdict, reasons, category, z_face, no_roll,
             destination, destination_reason, note, loaded_utc, classified_utc, sorted_utc",
            window,
            &mut seqs,
            |r| {
                Ok(SyncCube {
                    id: r.get(0)?,
                    run: r.get(1)?,
                    label: r.get(2)?,
                    seq: r.get(3)?,
                    platform: r.get(4)?,
                    tag: r.get(5)?,
                    state: r.get(6)?,
                    verdict: r.get(7)?,
                    reasons: r.get(8)?,
                    category: r.get(9)?,
                    z_face: r.get(10)?,
                    no_roll: r.get(11)?,
                    destination: r.get(12)?,
                    detour: r.get(13)?,
                    note: r.get(14)?,
                    loaded_utc: r.get(15)?,
                    classified_utc: r.get(16)?,
                    sorted_utc: r.get(17)?,
                    faces: Vec::new(),
                })
            },
        )?;
        let decisions =
            self.changed("decisions", "id, cube_id, utc, user, decision, note", window, &mut seqs, |r| {
                Ok(SyncDecision {
                    id: r.get(0)?,
                    cube: r.get(1)?,
                    utc: r.get(2)?,
                    user: r.get(3)?,
                    decision: r.get(4)?,
                    note: r.get(5)?,
                })
            })?;
        let events = self.changed("events", "id, run_id, utc, station_ms, kind, text", window, &mut seqs, |r| {
            Ok(SyncEvent {
                id: r.get(0)?,
                run: r.get(1)?,
                utc: r.get(2)?,
                station_ms: r.get(3)?,
                kind: r.get(4)?,
                text: r.get(5)?,
            })
        })?;
        // Complete up to the smallest last sequence of a table that hit its limit, else everything.
        let up_to = seqs
            .iter()
            .filter(|(_, full)| *full)
            .map(|(s, _)| *s)
            .min()
            .unwrap_or_else(|| seqs.iter().map(|(s, _)| *s).max().unwrap_or(mark));
        b.runs = runs.into_iter().filter(|(_, s)| *s <= up_to).map(|(r, _)| r).collect();
        b.cubes = cubes.into_iter().filter(|(_, s)| *s <= up_to).map(|(c, _)| c).collect();
        b.decisions = decisions.into_iter().filter(|(_, s)| *s <= up_to).map(|(d, _)| d).collect();
        b.events = events.into_iter().filter(|(_, s)| *s <= up_to).map(|(v, _)| v).collect();
        b.up_to = up_to;
        for c in b.cubes.iter_mut() {
            c.faces = self.face_rows(c.id)?;
        }
        Ok(b)
    }

    /// The stored faces of a cube as rows.
    fn face_rows(&self, cube: i64) -> Result<Vec<FaceRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT face, camera, platform, orientation, status, COALESCE(reason, ''), x_hole_mm, y_hole_mm,
                   size_x_mm, size_y_mm, raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm, p_bump,
                   hole_d_mm, tilt_rad, image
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
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Replicated rows changed after `mark`.
    pub fn changes_pending(&self, mark: i64) -> Result<u64, DbError> {
        self.conn
            .query_row(
                "SELECT (SELECT COUNT(*) FROM runs WHERE change_seq > ?1) + (SELECT COUNT(*) FROM cubes WHERE change_seq > ?1)
                   + (SELECT COUNT(*) FROM decisions WHERE change_seq > ?1) + (SELECT COUNT(*) FROM events WHERE change_seq > ?1)",
                [mark],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n as u64)
            .map_err(self.err())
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
        let slot = Destination::slot(category)
            .ok_or_else(|| DbError::NoSuchCube { path: path.clone(), what: format!("slot {category}") })?;
        let tx = self.conn.transaction().map_err(e)?;
        tx.execute(
            "INSERT INTO slots (category, count) VALUES (?1, 1) ON CONFLICT(category) DO UPDATE SET count = count + 1",
            [category],
        )
        .map_err(e)?;
        let n = tx
            .execute(
                "UPDATE cubes SET state = ?4, destination = ?2, sorted_utc = ?3 WHERE id = ?1",
                params![cube, slot, now_utc(), CubeState::Sorted],
            )
            .map_err(e)?;
        if n != 1 {
            return Err(DbError::NoSuchCube { path, what: format!("with id {cube}") });
        }
        tx.commit().map_err(e)
    }

    /// Records that a cube goes elsewhere than planned (a failed pick, a full slot), and why.
    pub fn set_destination(&self, cube: i64, to: Destination, why: Detour, note: &str) -> Result<(), DbError> {
        let n = self
            .conn
            .execute(
                "UPDATE cubes SET destination = ?2, destination_reason = ?3, note = ?4 WHERE id = ?1",
                params![cube, to, why, note],
            )
            .map_err(self.err())?;
        self.one_cube(n, cube)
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
        // Twenty new files, each opened by four threads at once: the WAL switch and the first reads
        // race (SQLITE_BUSY without the busy handler) about one time in ten.
        let dir = tempfile::tempdir().unwrap();
        for round in 0..20 {
            let path = dir.path().join(format!("race{round}.sqlite"));
            let handles: Vec<_> = (0..4)
                .map(|_| {
                    let p = path.clone();
                    std::thread::spawn(move || Database::open(&p).map(|d| d.schema_version().unwrap()))
                })
                .collect();
            for h in handles {
                assert_eq!(h.join().unwrap().unwrap(), MIGRATIONS.len() as i64, "round {round}");
            }
        }
    }

    fn classification(verdict: Verdict, destination: Destination) -> Classification {
        Classification {
            verdict,
            reasons: String::new(),
            category: None,
            z_face: None,
            no_roll: false,
            destination,
            detour: None,
            remeasures: None,
        }
    }

    #[test]
    fn cube_lifecycle_counts_and_recovery() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/station.sqlite");
        let lease = Lease::acquire(&path).unwrap();
        let mut db = Database::open(&path).unwrap();
        assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
        let run = db.start_run("simulated", "{}", "pid 1 on test").unwrap();
        let a = db.insert_cube(run, 1, "1-00001", 3, Some("sim00001"), Some(Verdict::Acceptable)).unwrap();
        let b = db.insert_cube(run, 2, "1-00002", 2, None, None).unwrap();
        let c = db.insert_cube(run, 3, "1-00003", 1, None, None).unwrap();
        let d = db.insert_cube(run, 4, "1-00004", 4, None, None).unwrap();
        let face = FaceRow { face: 1, camera: 1, platform: 3, status: "ok".into(), ..Default::default() };
        let cls = classification(Verdict::Acceptable, Destination::Box(Verdict::Acceptable));
        db.commit_classification(a, std::slice::from_ref(&face), &cls).unwrap();
        db.commit_classification(a, &[face.clone(), face], &cls).unwrap(); // a retry replaces the faces
        assert_eq!(db.face_count(run).unwrap(), 2);
        db.mark_sorted(a).unwrap();
        db.commit_classification(b, &[], &classification(Verdict::Defective, Destination::Box(Verdict::Defective)))
            .unwrap();
        // Robot mode: a reinspect cube placed into slot 7 stays reinspect, and is counted so.
        db.commit_classification(d, &[], &classification(Verdict::Reinspect, Destination::Slot(7))).unwrap();
        db.sort_into_slot(d, 7).unwrap();
        assert_eq!(db.slot_count(7).unwrap(), 1);
        assert!(db.mark_sorted(999).is_err(), "no such cube is an error, not a silent no-op");
        drop(db);
        drop(lease);
        // A crash: b (classified) and c (on the carousel) were not sorted.
        let lease = Lease::acquire(&path).unwrap();
        let mut db = Database::open(&path).unwrap();
        let flagged = db.recover(&lease).unwrap();
        assert_eq!(flagged, ["1-00002", "1-00003"]);
        let counts = db.counts(Some(run)).unwrap();
        let mut in_slot = vec![0; 48];
        in_slot[6] = 1;
        let expected = RunCounts {
            cubes: 4,
            acceptable: 1,
            reinspect: 3,
            defective: 0,
            unaccounted: 0,
            flagged: 2,
            in_box: [1, 0, 0],
            in_slot,
        };
        assert_eq!(counts, expected);
        assert_eq!(db.counts(None).unwrap(), expected, "one run: all runs count the same");
        let rows = db.cubes(Some(run)).unwrap();
        assert_eq!(rows[1].destination, Some(Destination::Box(Verdict::Defective)), "b keeps its committed box");
        assert_eq!(rows[2].destination, Some(Destination::Box(Verdict::Reinspect)));
        assert_eq!((rows[2].state, rows[2].detour), (CubeState::Flagged, Some(Detour::TakenOff)));
        assert_eq!((rows[3].verdict, rows[3].destination), (Some(Verdict::Reinspect), Some(Destination::Slot(7))));
        let _ = c;
        assert!(db.recover(&lease).unwrap().is_empty(), "recovery runs once");
        assert_eq!(db.runs().unwrap()[0].status, RunStatus::Interrupted);
        // The shift lead's queue and decisions.
        let q = db.reinspection_queue("").unwrap();
        assert_eq!(q.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(), ["1-00003", "1-00002"]);
        assert!(
            db.reinspection_queue("crash").unwrap().len() == 2 && db.reinspection_queue("bump").unwrap().is_empty()
        );
        db.record_decision("1-00002", "lead", Decision::Accept, "edge chip only").unwrap();
        db.record_decision("1-00002", "lead", Decision::Reject, "second look: crack").unwrap();
        let e = db.record_decision("9-99999", "lead", Decision::Accept, "").unwrap_err().to_string();
        assert!(e.contains("no cube labelled 9-99999"), "{e}");
        let q = db.reinspection_queue("").unwrap();
        assert!(q[1].decision.as_deref().unwrap().starts_with("reject by lead"), "{q:?}");
        assert_eq!(db.decisions("1-00002").unwrap().len(), 2);
        assert_eq!(db.cubes(Some(run)).unwrap()[1].state, CubeState::Flagged, "the original result is kept");
        assert_eq!(db.cube_faces("1-00001").unwrap().len(), 2);
        let runs = db.runs().unwrap();
        assert_eq!((runs.len(), runs[0].counts.cubes), (1, 4));
        let csv = dir.path().join("run.csv");
        assert_eq!(db.export_run_csv(run, &csv).unwrap(), 5, "two face rows of a, one row each for b, c and d");
        let text = std::fs::read_to_string(&csv).unwrap();
        assert!(text.starts_with("label,platform,state,verdict,destination,destination_reason"), "{text}");
        assert!(text.contains("1-00004,4,sorted,reinspect,slot 7,"), "{text}");
    }

    #[test]
    fn a_read_only_view_never_writes_and_says_why_it_cannot() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ro.sqlite");
        let db = Database::open(&path).unwrap();
        let run = db.start_run("simulated", "{}", "pid 1 on test").unwrap();
        let view = Database::open_read_only(&path).unwrap();
        assert!(view.is_read_only());
        assert_eq!(view.runs().unwrap().len(), 1);
        let e = view.insert_cube(run, 1, "1-00001", 1, None, None).unwrap_err();
        assert!(e.is_write_refused(), "{e}");
        assert!(e.to_string().contains("ro.sqlite") && e.to_string().contains("readonly"), "{e}");
        assert!(Database::open_read_only(&dir.path().join("none.sqlite")).is_err(), "a view creates nothing");
    }

    #[test]
    fn a_write_waits_for_another_connections_lock_then_fails_with_database_locked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("busy.sqlite");
        let db = Database::open_with_timeout(&path, std::time::Duration::from_millis(200)).unwrap();
        let other = Connection::open(&path).unwrap();
        other.execute_batch("BEGIN IMMEDIATE").unwrap();
        let t0 = std::time::Instant::now();
        let e = db.start_run("simulated", "{}", "me").unwrap_err().to_string();
        assert!(t0.elapsed() >= std::time::Duration::from_millis(190), "it waited the busy timeout");
        assert!(e.contains("busy.sqlite") && e.contains("locked"), "{e}");
        other.execute_batch("ROLLBACK").unwrap();
        db.start_run("simulated", "{}", "me").unwrap();
    }

    #[test]
    fn a_full_disk_is_an_error_on_the_write_that_hit_it() {
        // SQLite's own limit on the file's pages stands in for a full file system here; the
        // station test fills a real (small) file system.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("full.sqlite");
        let db = Database::open(&path).unwrap();
        let run = db.start_run("simulated", "{}", "me").unwrap();
        let pages: i64 = db.conn.pragma_query_value(None, "page_count", |r| r.get(0)).unwrap();
        db.conn.pragma_update(None, "max_page_count", pages).unwrap();
        let mut err = None;
        for i in 0..10_000u64 {
            if let Err(e) = db.insert_cube(run, i + 1, &format!("1-{i:05}"), 1, None, None) {
                err = Some(e);
                break;
            }
        }
        let e = err.expect("the database filled up");
        assert!(e.is_write_refused() && e.to_string().contains("full"), "{e}");
    }

    /// A database as a release with schema `version` left it: its migrations' SQL only, none of
    /// the later ones.
    fn database_at_version(path: &Path, version: usize) -> Connection {
        let conn = Connection::open(path).unwrap();
        for i in 0..version {
            conn.execute_batch(&migration_sql(i)).unwrap();
        }
        conn.pragma_update(None, "user_version", version as i64).unwrap();
        conn
    }

    /// A database written by the version before the lifecycle enums (schema 3): robot mode stored
    /// the slot as the verdict, and a cube that did not roll as defective.
    #[test]
    fn migration_4_separates_what_a_cube_is_from_where_it_went() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("old.sqlite");
        {
            let conn = database_at_version(&path, 3);
            conn.execute_batch(
                "INSERT INTO runs VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
                 INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, category, no_roll, box, loaded_utc)
                 VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'slot 47', 47, 0, 'slot 47', 't'),
                        (2, 1, 2, '1-00002', 2, 'sorted', 'slot 5', 5, 0, 'slot 5', 't'),
                        (3, 1, 3, '1-00003', 3, 'sorted', 'defective', NULL, 1, 'defective', 't');",
            )
            .unwrap();
            // Cube 1: every face nominal (acceptable). Cube 2: face 1's x hole 2.92 + 0.20 mm, in
            // the reinspection band (0.19 < 0.20 ≤ 0.21). Cube 3: nominal faces 1–3, no roll.
            let mut st = conn
                .prepare(
                    "INSERT INTO faces (cube_id, face, camera, platform, orientation, status,
                       x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, p_bump) VALUES (?1, ?2, ?3, 1, 0, 'ok', ?4, 2.92, 10.215, 10.215, 0.0)",
                )
                .unwrap();
            for cube in 1..=3i64 {
                for camera in 1..=6i64 {
                    let face = [0, 1, 2, 3, 6, 5, 4][camera as usize];
                    let x = if cube == 2 && camera == 1 { 3.12 } else { 2.92 };
                    if cube == 3 && camera > 3 {
                        continue;
                    }
                    st.execute(params![cube, face, camera, x]).unwrap();
                }
            }
        }
        let db = Database::open(&path).unwrap();
        assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
        let rows = db.cubes(None).unwrap();
        let got: Vec<_> = rows.iter().map(|c| (c.verdict, c.destination, c.detour)).collect();
        assert_eq!(
            got,
            [
                (Some(Verdict::Acceptable), Some(Destination::Slot(47)), None),
                (Some(Verdict::Reinspect), Some(Destination::Slot(5)), None),
                (Some(Verdict::Reinspect), Some(Destination::Box(Verdict::Defective)), Some(Detour::NoRoll)),
            ]
        );
        let c = db.counts(Some(1)).unwrap();
        assert_eq!((c.acceptable, c.reinspect, c.defective, c.placed()), (1, 2, 0, 2));
    }

    /// A database of the release before the station's second look (schema 7) with a cube waiting
    /// in the second-pass queue: migration 8 keeps the row, and the station can still take it.
    #[test]
    fn a_version_7_second_pass_queue_is_kept_and_can_be_measured_on_the_station() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v7.sqlite");
        {
            let conn = database_at_version(&path, 7);
            conn.execute_batch(
                "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
                   VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
                 INSERT INTO cubes (id, run_id, seq, label, platform, tag, state, verdict, no_roll, destination, loaded_utc)
                   VALUES (1, 1, 1, '1-00001', 1, 'sim00001', 'sorted', 'reinspect', 0, 'reinspect', 't');
                 INSERT INTO remeasurements (id, cube_id, queued_utc, queued_by) VALUES (1, 1, 'q', 'lead1');",
            )
            .unwrap();
        }
        let mut db = Database::open(&path).unwrap();
        assert_eq!(db.schema_version().unwrap(), 8);
        let looks = db.remeasurements("1-00001").unwrap();
        assert_eq!((looks.len(), looks[0].queued_by.as_str(), looks[0].measured_as.clone()), (1, "lead1", None));
        assert_eq!(db.waiting_second_look("1-00001").unwrap(), Some((1, Some("sim00001".to_string()))));
        // Loaded again under a new label: its verdict fills the old queue row.
        let run = db.start_run("simulated", "{}", "me").unwrap();
        let again = db.insert_cube(run, 1, "2-00001", 3, Some("sim00001"), None).unwrap();
        let c = Classification {
            remeasures: Some(1),
            ..classification(Verdict::Defective, Destination::Box(Verdict::Defective))
        };
        db.commit_classification(again, &[], &c).unwrap();
        let looks = db.remeasurements("1-00001").unwrap();
        assert_eq!((looks[0].verdict, looks[0].measured_as.as_deref()), (Some(Verdict::Defective), Some("2-00001")));
        assert_eq!(db.waiting_second_look("1-00001").unwrap(), None);
    }

    #[test]
    fn a_version_5_database_gains_users_audit_and_the_second_pass_queue_and_keeps_its_cubes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v5.sqlite");
        {
            let conn = database_at_version(&path, 5);
            conn.execute_batch(
                "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
                   VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
                 INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, no_roll, destination, loaded_utc)
                   VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'reinspect', 0, 'reinspect', 't');",
            )
            .unwrap();
        }
        let mut db = Database::open(&path).unwrap();
        assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
        assert_eq!(db.cubes(None).unwrap()[0].verdict, Some(Verdict::Reinspect), "the old cube is kept");
        assert!(db.users().unwrap().is_empty() && db.audit_rows().unwrap().is_empty());
        // The old cube can be decided on: the decision is audited and queues a second look.
        let lead = Actor { name: "lead1".into(), role: Role::Lead };
        db.record_decision_by(&lead, "1-00001", Decision::Remeasure, "").unwrap();
        assert_eq!(db.remeasure_queue().unwrap(), vec![(1, "1-00001".to_string())]);
        let trail = db.audit_rows().unwrap();
        assert_eq!(
            (trail.len(), trail[0].action.as_str(), trail[0].before.as_str()),
            (1, "decision", "reinspect sorted")
        );
    }

    #[test]
    fn changes_are_numbered_in_commit_order_and_batches_are_complete_up_to_their_mark() {
        let db = Database::in_memory().unwrap();
        let run = db.start_run("simulated", "{}", "me").unwrap();
        let a = db.insert_cube(run, 1, "1-00001", 1, None, None).unwrap();
        let b = db.insert_cube(run, 2, "1-00002", 2, None, None).unwrap();
        db.event(Some(run), 5, "start", "hello").unwrap();
        // run, a, b, event: four changes.
        let all = db.changes_since(0, 100).unwrap();
        assert_eq!((all.runs.len(), all.cubes.len(), all.events.len(), all.up_to), (1, 2, 1, 4));
        assert_eq!(db.changes_pending(0).unwrap(), 4);
        assert_eq!(db.changes_pending(all.up_to).unwrap(), 0);
        // An update renumbers the row: it is pending again, once.
        db.flag(a, "test").unwrap();
        assert_eq!(db.changes_pending(4).unwrap(), 1);
        let next = db.changes_since(4, 100).unwrap();
        assert_eq!((next.cubes.len(), next.cubes[0].state, next.up_to), (1, CubeState::Flagged, 5));
        // With one row per table the batch stops at the smallest last number of a full table: the
        // run (1), so that nothing numbered ≤ up_to is left out.
        let small = db.changes_since(0, 1).unwrap();
        assert_eq!((small.up_to, small.runs.len(), small.cubes.len(), small.events.len()), (1, 1, 0, 0));
        let rest = db.changes_since(small.up_to, 1).unwrap();
        assert_eq!((rest.up_to, rest.cubes.len()), (3, 1), "b (3) comes before a's new number (5)");
        assert_eq!(rest.cubes[0].id, b);
        // The station's name is claimed once.
        db.claim_station("st1").unwrap();
        db.claim_station("st1").unwrap();
        let e = db.claim_station("st2").unwrap_err().to_string();
        assert!(e.contains("belongs to station st1, not st2"), "{e}");
    }
}
