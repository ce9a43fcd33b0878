//! Many stations, one record: each station keeps writing its own SQLite database inside the cycle,
//! and a replication thread (`central-replicator`) forwards what it committed to a central
//! PostgreSQL server — in order, in batches, with idempotent upserts keyed by (station, local id),
//! so that a retry never duplicates a row. The cycle never waits for it: when the server cannot be
//! reached the thread backs off and tries again, and the number of rows still to send is shown.
//!
//! Change tracking: every row of `runs`, `cubes`, `decisions` and `events` carries a `change_seq`
//! from one counter, set by triggers in the same transaction that writes the row (SQLite has one
//! writer at a time, so sequence order is commit order). The central `sync_state` holds, per
//! station, the last sequence number it has; a batch and its new mark commit in one central
//! transaction. A cube's faces travel with the cube; slot counts travel as a snapshot.
//!
//! Least privilege: `cubeqc fleet init` makes a login role per station, member of
//! `cubeqc_station`, that may insert and update only rows whose `station` is its login's name
//! (row-level security on `session_user`: a `SET ROLE cubeqc_station` gains nothing), and
//! dashboard logins in `cubeqc_reader`, which may read everything. A station or reader named after
//! a group role or an existing role of another kind is refused. Passwords come from the URL or a
//! `PGPASSFILE`-style file, are sent to the server as SCRAM verifiers, never printed, never stored:
//! URLs are shown and recorded without them, and text that is not a URL is not shown at all.

mod adopt;
mod central;
mod forward;
mod schema;
pub mod throwaway;
mod watch;

pub use adopt::{adopt, Adopted};
pub use central::{check_schema, init, redact, Central, CENTRAL_SCHEMA};
pub use forward::{Forwarder, Pushed, Replication, ReplicationStatus};
pub use watch::{
    fleet_inventory, fleet_reclassify, fleet_status, for_each_inventory_cube, CriteriaBlock, FleetSnapshot, FleetWatch,
    InventoryRow, Reclassified, Refusal, StationStatus,
};

use crate::classify::{FaceRecord, Verdict};
use crate::station::db::{Database, DbError, SyncBatch};
use crate::station::{CubeState, Destination};
use postgres::{Client, NoTls};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum FleetError {
    #[error("central database {url}: {message}")]
    Server { url: String, message: String },
    #[error("the central database's URL is not a postgres://ROLE[:PASSWORD]@HOST[:PORT]/DATABASE URL (it is not repeated here: it may hold a password)")]
    Url,
    #[error("role name {name:?} refused: {why}")]
    RoleName { name: String, why: String },
    #[error("{path}: {message}")]
    PassFile { path: String, message: String },
    #[error(
        "central database {url}: role {role} writes only rows of station {role}, but this station is {station}: \
         connect as {station} (or give the station the name of its role)"
    )]
    WrongRole { url: String, role: String, station: String },
    #[error("station name {0:?}: use letters, digits, '-' and '_' (it is also the station's database role)")]
    StationName(String),
    #[error("central database: {what}")]
    Data { what: String },
    #[error(
        "station {station}: another forwarder of this station is connected to the central database (the window's \
         or a fleet sync); one at a time"
    )]
    Busy { station: String },
    #[error(
        "station {station}: the central record continues database instance {central} (mark {mark}), but this \
         database is instance {local} (change counter {counter}): {why}. A database restored from a backup, \
         re-initialised or copied to a second machine is continued by a lead with \
         `cubeqc fleet adopt --db FILE --central URL --reason TEXT`"
    )]
    Instance { station: String, local: String, counter: i64, central: String, mark: i64, why: String },
    #[error("central database {url}: {}", schema_text(*found, *known))]
    Schema { url: String, found: i32, known: i32 },
    #[error(
        "station {station}: the central {table} row {id} of instance {instance} is another row than this database's \
         ({central} there, {here} here): nothing of this batch was written"
    )]
    Conflict { station: String, instance: String, table: &'static str, id: i64, central: String, here: String },
    #[error(transparent)]
    Local(#[from] DbError),
}

fn schema_text(found: i32, known: i32) -> String {
    if found < known {
        format!("central schema {found}, this cubeqc needs {known}: run cubeqc fleet init --central ADMIN-URL")
    } else {
        format!("central schema {found} is newer than this cubeqc ({known}): upgrade cubeqc on this station")
    }
}

impl FleetError {
    /// A refusal that retrying does not change: a schema of another version (until the server or
    /// this software is upgraded), a database the record does not continue (until `fleet adopt`).
    pub fn is_schema(&self) -> bool {
        matches!(self, FleetError::Schema { .. })
    }
}

/// A station's name: also its PostgreSQL role, so it must be a plain identifier.
pub fn check_station_name(name: &str) -> Result<(), FleetError> {
    let ok = !name.is_empty()
        && name.len() <= 48
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        && name.chars().next().is_some_and(|c| c.is_ascii_alphabetic());
    if ok {
        Ok(())
    } else {
        Err(FleetError::StationName(name.to_string()))
    }
}

/// The server's own words when it said something, else the client's.
fn pg_message(e: &postgres::Error) -> String {
    match e.as_db_error() {
        Some(d) => format!("{}: {}", d.severity(), d.message()),
        None => {
            let mut s = e.to_string();
            let mut src = std::error::Error::source(e);
            while let Some(x) = src {
                s.push_str(&format!(": {x}"));
                src = x.source();
            }
            s
        }
    }
}

/// The destination text a central row holds, parsed (for tools reading the central database).
pub fn parse_destination(s: &str) -> Option<Destination> {
    s.parse().ok()
}

#[cfg(test)]
mod tests;
