//! The schema's forward migrations: `NNNN_name.sql` takes the schema from version `NNNN − 1` to
//! `NNNN` (`PRAGMA user_version`), included at compile time. Four migrations have a Rust side beside
//! their SQL: 0005 writes the change-tracking triggers of every replicated table, 0004 computes
//! robot-mode verdicts again from the stored faces, 0012 gives the database its instance id and
//! old cubes their criteria and effective verdicts, 0014 gives old cubes their uids.

use rusqlite::Transaction;

#[path = "0004_destination_and_owner.rs"]
mod m0004;
#[path = "0005_change_tracking.rs"]
mod m0005;
#[path = "0012_criteria_and_instance.rs"]
mod m0012;
#[path = "0014_cube_uid.rs"]
mod m0014;

pub use m0005::REPLICATED_TABLES;

/// The fixed SQL of every migration; entry `i` takes the schema from version `i` to `i + 1`.
pub(super) const MIGRATIONS: &[&str] = &[
    include_str!("0001_initial.sql"),
    include_str!("0002_decisions.sql"),
    include_str!("0003_slots.sql"),
    include_str!("0004_destination_and_owner.sql"),
    include_str!("0005_change_tracking.sql"),
    include_str!("0006_users_and_audit.sql"),
    include_str!("0007_second_pass_queue.sql"),
    include_str!("0008_second_look_on_station.sql"),
    include_str!("0009_input_box.sql"),
    include_str!("0010_counts_and_review_index.sql"),
    include_str!("0011_camera_frames.sql"),
    include_str!("0012_criteria_and_instance.sql"),
    include_str!("0013_stops.sql"),
    include_str!("0014_cube_uid.sql"),
    include_str!("0015_effective_counts.sql"),
    include_str!("0016_stop_acts_unix.sql"),
];

/// The schema version this software writes.
pub(super) fn latest() -> i64 {
    MIGRATIONS.len() as i64
}

/// The SQL of migration `i`: its file, and for version 5 the change tracking of every replicated
/// table.
pub(super) fn migration_sql(i: usize) -> String {
    let mut sql = MIGRATIONS[i].to_string();
    if i + 1 == 5 {
        sql.push_str(&m0005::change_tracking_sql(&m0005::REPLICATED_TABLES));
    }
    if i + 1 == 12 {
        // The second-pass queue is forwarded from now on.
        sql.push_str(&m0005::change_tracking_sql(&["remeasurements"]));
    }
    sql
}

/// Rust steps after a migration's SQL, by the version they lead to.
pub(super) fn migration_fixup(version: i64, tx: &Transaction) -> rusqlite::Result<()> {
    match version {
        4 => m0004::fix_robot_verdicts(tx),
        12 => m0012::identify(tx),
        14 => m0014::give_uids(tx),
        _ => Ok(()),
    }
}
