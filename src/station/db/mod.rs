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

//!
//! One file per concern, each an `impl Database` block over the one connection: `runs` (runs and
//! cubes), `events` (events and faults), `faces`, `slots`, `decisions` (the reinspection queue,
//! decisions, the second pass), `users` (users, sign-in, the audit trail), `changes` (the fleet's
//! change feed), `export`; `migrations` holds the schema as numbered SQL files.

mod changes;
mod decisions;
mod events;
mod export;
mod faces;
mod identity;
mod input;
mod migrations;
mod runs;
mod slots;
mod stops;
#[cfg(test)]
mod tests;
mod users;

pub use changes::{SyncBatch, SyncCube, SyncDecision, SyncEvent, SyncRemeasurement, SyncRun};
pub use decisions::{QueueRow, SecondLook, REVIEW_COUNT_CAP};
pub use faces::{FaceRow, InventoryEntry, StoredFace};
pub use identity::{
    legacy_cube_uid, new_cube_uid, new_instance_id, new_push_token, Adoption, BoxContents, CriteriaCount, Elsewhere,
    PushTokens, ROW_KEYS,
};
pub use input::{InputBoxRow, PositionRow};
pub use migrations::REPLICATED_TABLES;
pub use runs::{Classification, CubeRow, NewCube, RunCounts, RunRow};
pub use stops::{StopRow, StopStatus};

use super::access::{self, Actor};
use super::lease::Lease;
use super::record::{AuditAction, CubeState, Decision, Destination, Detour, FaultKind, Role, RunStatus};
use crate::classify::{FaceRecord, Verdict};
use migrations::{migration_fixup, migration_sql};
use rusqlite::{params, Connection, OpenFlags, OptionalExtension, Transaction};
use serde::Serialize;
use std::path::Path;
use thiserror::Error;
use users::append_audit;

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
    #[error("results database {path}: {message}")]
    InputBox { path: String, message: String },
}

impl DbError {
    /// True when the database refused a write because it is opened read-only, on a read-only
    /// file or folder, or the disk is full.
    pub fn is_write_refused(&self) -> bool {
        matches!(self, DbError::Sql { source: rusqlite::Error::SqliteFailure(e, _), .. }
            if matches!(e.code, rusqlite::ErrorCode::ReadOnly | rusqlite::ErrorCode::DiskFull | rusqlite::ErrorCode::CannotOpen))
    }
}

pub struct Database {
    conn: Connection,
    path: String,
    read_only: bool,
}

/// Four REAL columns from `i` on as one value (`[x_hole, y_hole, size_x, size_y]` mm), None
/// unless all four are set.
pub(crate) fn quad_at(r: &rusqlite::Row, i: usize) -> rusqlite::Result<Option<[f64; 4]>> {
    let v: [Option<f64>; 4] = [r.get(i)?, r.get(i + 1)?, r.get(i + 2)?, r.get(i + 3)?];
    Ok(match v {
        [Some(a), Some(b), Some(c), Some(d)] => Some([a, b, c, d]),
        _ => None,
    })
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
        let supported = migrations::latest();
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

    pub(super) fn err(&self) -> impl Fn(rusqlite::Error) -> DbError + '_ {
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
        let supported = migrations::latest();
        if version > supported {
            return Err(DbError::TooNew { path, found: version, supported });
        }
        // Each step under a write lock, the version read again inside it: two processes opening a
        // new database at once (a station and a tool) do not both migrate.
        for i in (version as usize)..migrations::latest() as usize {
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
}
