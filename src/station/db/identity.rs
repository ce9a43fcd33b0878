//! What the record's numbers mean and whose they are: the criteria in force (each text once, by
//! fingerprint, and every change a run saw), and the database's instance id (made at creation; a
//! database restored from a backup keeps it until a lead adopts it as a new instance).

use super::*;
use crate::classify::CriteriaIdentity;

/// A new instance id: 16 hex digits of [`unique_bits`] (the moment, the process, the machine):
/// not a random draw that a seed could repeat.
pub fn new_instance_id() -> String {
    unique_bits(&crate::station::lease::host_name()).iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// 128 bits as a UUID's text, with its version nibble and the RFC 9562 variant set.
fn uuid_text(mut b: [u8; 16], version: u8) -> String {
    b[6] = (b[6] & 0x0f) | (version << 4);
    b[8] = (b[8] & 0x3f) | 0x80;
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!("{}-{}-{}-{}-{}", &h[0..8], &h[8..12], &h[12..16], &h[16..20], &h[20..32])
}

/// The uid of a cube recorded before cubes had uids (schema 13 and earlier): a UUIDv8 whose bits
/// are the first 128 of SHA-256 of `"{instance} {id} {label} {loaded_utc}"`, so that the station's
/// migration and the central one give one cube one uid. The central migration computes the same
/// text in SQL (`cubeqc_legacy_uid`); `a_version_13_database_gives_its_cubes_uids_without_sending_them_again`
/// and `the_central_legacy_uid_is_the_stations` pin both to one hand-worked uid.
pub fn legacy_cube_uid(instance: &str, id: i64, label: &str, loaded_utc: &str) -> String {
    use sha2::{Digest, Sha256};
    let d = Sha256::digest(format!("{instance} {id} {label} {loaded_utc}").as_bytes());
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    uuid_text(b, 8)
}

/// 128 bits that no other call of this program, or of another on this machine or another, gives:
/// SHA-256 of the moment in nanoseconds, the process, a per-process counter, the machine and
/// `salt`. Not a random draw that a seed could repeat (a seeded simulation makes the same cubes
/// twice; their uids still differ).
fn unique_bits(salt: &str) -> [u8; 32] {
    use sha2::{Digest, Sha256};
    use std::sync::atomic::{AtomicU64, Ordering};
    static CALLS: AtomicU64 = AtomicU64::new(0);
    // Read once: a uid is made at every cube's load, inside the cycle.
    static MACHINE: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let machine =
        MACHINE.get_or_init(|| std::fs::read_to_string("/etc/machine-id").unwrap_or_default().trim().to_string());
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let n = CALLS.fetch_add(1, Ordering::Relaxed);
    Sha256::digest(format!("{nanos} {} {n} {machine} {salt}", std::process::id()).as_bytes()).into()
}

/// A new cube's uid: a UUIDv7 (RFC 9562: 48 bits of Unix milliseconds, then 74 unique bits), so
/// that uids sort by the time the cubes were loaded.
pub fn new_cube_uid(salt: &str) -> String {
    let ms =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis()).unwrap_or(0) as u64;
    let bits = unique_bits(salt);
    let mut b = [0u8; 16];
    b[..6].copy_from_slice(&ms.to_be_bytes()[2..8]);
    b[6..].copy_from_slice(&bits[..10]);
    uuid_text(b, 7)
}

/// A new push token: 32 hex digits no other push gives.
pub fn new_push_token() -> String {
    unique_bits("push token").iter().take(16).map(|b| format!("{b:02x}")).collect()
}

/// The push tokens a database holds: the one of the last push the server committed, and the one
/// of a push that was under way (written before it was sent, not yet known to be committed).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PushTokens {
    pub committed: Option<String>,
    pub pending: Option<String>,
}

/// Cubes a reload would mix under one slot number: what the sorting box holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BoxContents {
    pub cubes: u64,
    pub slots: usize,
}

/// Cubes of one (criteria, effective verdict, category) in the station's record.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CriteriaCount {
    pub criteria: String,
    pub verdict: Verdict,
    pub category: Option<u8>,
    pub cubes: u64,
}

impl Database {
    /// This database's instance id.
    pub fn instance(&self) -> Result<String, DbError> {
        self.conn.query_row("SELECT value FROM meta WHERE key = 'instance'", [], |r| r.get(0)).map_err(self.err())
    }

    /// Records the criteria `run` classifies under from now on (`why`: start or reload), keeping
    /// their text once.
    pub fn record_criteria(&self, run: i64, id: &CriteriaIdentity, why: &str) -> Result<(), DbError> {
        let now = now_utc();
        self.conn
            .execute(
                "INSERT OR IGNORE INTO criteria (fingerprint, categories, text, first_utc) VALUES (?1, ?2, ?3, ?4)",
                params![id.fingerprint, id.categories as i64, id.text, now],
            )
            .map_err(self.err())?;
        self.conn
            .execute(
                "INSERT INTO run_criteria (run_id, utc, fingerprint, why) VALUES (?1, ?2, ?3, ?4)",
                params![run, now, id.fingerprint, why],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// The criteria a run started with and every change: (utc, fingerprint, why).
    pub fn run_criteria(&self, run: i64) -> Result<Vec<(String, String, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT utc, fingerprint, why FROM run_criteria WHERE run_id = ?1 ORDER BY id")
            .map_err(self.err())?;
        let rows = st.query_map([run], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// The canonical text and category count of a fingerprint the record holds.
    pub fn criteria_text(&self, fingerprint: &str) -> Result<Option<(usize, String)>, DbError> {
        self.conn
            .query_row("SELECT categories, text FROM criteria WHERE fingerprint = ?1", [fingerprint], |r| {
                Ok((r.get::<_, i64>(0)? as usize, r.get(1)?))
            })
            .optional()
            .map_err(self.err())
    }

    /// Every criteria text the record holds: (fingerprint, categories, text).
    pub fn all_criteria(&self) -> Result<Vec<(String, usize, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT fingerprint, categories, text FROM criteria ORDER BY first_utc")
            .map_err(self.err())?;
        let rows =
            st.query_map([], |r| Ok((r.get(0)?, r.get::<_, i64>(1)? as usize, r.get(2)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// What the sorting box holds now.
    pub fn box_contents(&self) -> Result<BoxContents, DbError> {
        let counts = self.slot_counts()?;
        Ok(BoxContents {
            cubes: counts.iter().map(|&n| n as u64).sum(),
            slots: counts.iter().filter(|&&n| n > 0).count(),
        })
    }

    /// Cubes by (criteria, effective verdict, category) as the station counts them: sorted or
    /// flagged, not superseded by a second look (`unknown` criteria where unproven).
    pub fn counts_by_criteria(&self) -> Result<Vec<CriteriaCount>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT COALESCE(criteria, 'unknown'), effective_verdict, category, COUNT(*) FROM cubes
                 WHERE state IN (?1, ?2) AND superseded_by IS NULL AND effective_verdict IS NOT NULL
                 GROUP BY 1, 2, 3 ORDER BY 1, 2, 3",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map(params![CubeState::Sorted, CubeState::Flagged], |r| {
                Ok(CriteriaCount {
                    criteria: r.get(0)?,
                    verdict: r.get(1)?,
                    category: r.get(2)?,
                    cubes: r.get::<_, i64>(3)? as u64,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Starts adopting this database as a new instance of its station (a lead's act): the rows
    /// the central record already holds are recorded as they are compared
    /// ([`Adoption::compare`]), and [`Adoption::finish`] switches the instance. Dropped before it
    /// finishes, nothing has changed.
    pub fn begin_adoption(&mut self, by: &Actor) -> Result<Adoption<'_>, DbError> {
        let path = self.path.clone();
        access::require(by, Role::Lead, "adopt the database as a new instance")
            .map_err(|e| DbError::Users { path: path.clone(), message: e.to_string() })?;
        let tx = self.conn.transaction().map_err(|source| DbError::Sql { path: path.clone(), source })?;
        Ok(Adoption { tx, path, kept: 0, to_send: 0, first_to_send: None })
    }

    /// Of the rows of `batch`, those the central record holds under an earlier instance (a
    /// database adopted after a restore), with that instance, and the earlier instance of every
    /// cube its decisions and second looks name that is held there: looked up for the batch's ids
    /// only, never the whole table.
    pub fn elsewhere_in(&self, batch: &SyncBatch) -> Result<Elsewhere, DbError> {
        let mut out = Elsewhere::default();
        let mut st = self
            .conn
            .prepare_cached(
                // CROSS JOIN keeps the ids as the outer loop: one primary-key lookup each, whatever
                // the size of the table.
                "SELECT f.local_id, f.instance FROM json_each(?2) j CROSS JOIN forwarded_elsewhere f \
                 ON f.tbl = ?1 AND f.local_id = j.value",
            )
            .map_err(self.err())?;
        let mut look = |table: &str, ids: Vec<i64>| -> Result<Vec<(i64, String)>, DbError> {
            if ids.is_empty() {
                return Ok(Vec::new());
            }
            let json = serde_json::to_string(&ids).unwrap_or_else(|_| "[]".into());
            let rows = st.query_map(params![table, json], |r| Ok((r.get(0)?, r.get(1)?))).map_err(self.err())?;
            rows.collect::<Result<_, _>>().map_err(self.err())
        };
        let tables: [(&str, Vec<i64>); 5] = [
            ("runs", batch.runs.iter().map(|r| r.id).collect()),
            ("cubes", batch.cubes.iter().map(|c| c.id).collect()),
            ("decisions", batch.decisions.iter().map(|d| d.id).collect()),
            ("events", batch.events.iter().map(|e| e.id).collect()),
            ("remeasurements", batch.remeasurements.iter().map(|m| m.id).collect()),
        ];
        for (table, ids) in tables {
            for (id, instance) in look(table, ids)? {
                out.rows.insert((table.to_string(), id), instance);
            }
        }
        let named: Vec<i64> = batch
            .decisions
            .iter()
            .map(|d| d.cube)
            .chain(batch.remeasurements.iter().flat_map(|m| std::iter::once(m.cube).chain(m.new_cube)))
            .collect();
        out.cubes = look("cubes", named)?.into_iter().collect();
        Ok(out)
    }

    /// The fingerprint in force at the last run's latest start or reload (none before any run).
    pub fn current_criteria(&self) -> Result<Option<String>, DbError> {
        self.conn
            .query_row("SELECT fingerprint FROM run_criteria ORDER BY id DESC LIMIT 1", [], |r| r.get(0))
            .optional()
            .map_err(self.err())
    }

    /// The push tokens this database holds (none before its first push that carried one).
    pub fn push_tokens(&self) -> Result<PushTokens, DbError> {
        let get = |key: &str| {
            self.conn
                .query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get::<_, String>(0))
                .optional()
                .map_err(self.err())
        };
        Ok(PushTokens { committed: get("push_token")?, pending: get("push_token_pending")? })
    }

    /// Writes the token of a push about to be sent, as pending (committed before the push goes).
    pub fn set_pending_push_token(&self, token: &str) -> Result<(), DbError> {
        self.conn
            .execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('push_token_pending', ?1)", [token])
            .map_err(self.err())?;
        Ok(())
    }

    /// The server committed the push of `token`: it becomes the committed token.
    pub fn commit_push_token(&mut self, token: &str) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = move |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        tx.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('push_token', ?1)", [token]).map_err(&e)?;
        tx.execute("DELETE FROM meta WHERE key = 'push_token_pending'", []).map_err(&e)?;
        tx.commit().map_err(&e)
    }

    /// The change counter: the number the next committed change goes past.
    pub fn change_counter(&self) -> Result<i64, DbError> {
        self.conn.query_row("SELECT n FROM sync_counter", [], |r| r.get(0)).map_err(self.err())
    }

    /// Gives the cube `label` the uid migration 14 gives a cube of before uids (for tests that
    /// stand for a database which sent its cubes before it had uids).
    #[cfg(test)]
    pub(crate) fn give_legacy_uid_for_tests(&self, label: &str) -> Result<String, DbError> {
        let (id, loaded): (i64, String) = self
            .conn
            .query_row("SELECT id, loaded_utc FROM cubes WHERE label = ?1", [label], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(self.err())?;
        let uid = legacy_cube_uid(&self.instance()?, id, label, &loaded);
        self.conn.execute("UPDATE cubes SET uid = ?2 WHERE id = ?1", params![id, uid]).map_err(self.err())?;
        Ok(uid)
    }

    /// A cube's uid by its label (none for a label the record does not hold).
    pub fn cube_uid(&self, label: &str) -> Result<Option<String>, DbError> {
        self.conn
            .query_row("SELECT uid FROM cubes WHERE label = ?1", [label], |r| r.get(0))
            .optional()
            .map_err(self.err())
    }

    /// Where forwarding of `instance` starts when it was made by an adoption: every change up to
    /// this number is held centrally under an earlier instance (0 otherwise).
    pub fn adopted_start(&self, instance: &str) -> Result<i64, DbError> {
        let v: Option<String> = self
            .conn
            .query_row("SELECT value FROM meta WHERE key = 'adopted_start'", [], |r| r.get(0))
            .optional()
            .map_err(self.err())?;
        Ok(v.and_then(|v| {
            let (inst, n) = v.split_once(' ')?;
            (inst == instance).then(|| n.parse().ok()).flatten()
        })
        .unwrap_or(0))
    }

    /// A cube's identity as the central record can check it: (label, loaded_utc) by local id.
    pub fn cube_identity(&self, id: i64) -> Result<Option<(String, String)>, DbError> {
        self.conn
            .query_row("SELECT label, loaded_utc FROM cubes WHERE id = ?1", [id], |r| Ok((r.get(0)?, r.get(1)?)))
            .optional()
            .map_err(self.err())
    }
}

/// Each forwarded table's rows with their identity key and change number, in id order, for
/// matching against the central record: the key is what a row of another history cannot share (a
/// cube's uid, a run's start, a decision's or an event's time and text).
pub const ROW_KEYS: [(&str, &str); 5] = [
    ("runs", "SELECT id, started_utc, change_seq FROM runs ORDER BY id"),
    ("cubes", "SELECT id, COALESCE(uid, label || ' ' || loaded_utc), change_seq FROM cubes ORDER BY id"),
    ("decisions", "SELECT id, utc || ' ' || user || ' ' || decision, change_seq FROM decisions ORDER BY id"),
    ("events", "SELECT id, utc || ' ' || station_ms || ' ' || kind, change_seq FROM events ORDER BY id"),
    ("remeasurements", "SELECT id, queued_utc || ' ' || queued_by, change_seq FROM remeasurements ORDER BY id"),
];

/// What of a batch the central record holds under an earlier instance ([`Database::elsewhere_in`]).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Elsewhere {
    /// (table, local id) of the batch's rows held there, and the instance that holds each: sent
    /// under that instance (a row's later changes, such as a lead's decision on a cube, reach
    /// the row the central record holds).
    pub rows: std::collections::HashMap<(String, i64), String>,
    /// The earlier instance of each cube (by local id) the batch's decisions and second looks name.
    pub cubes: std::collections::HashMap<i64, String>,
}

/// An adoption under way ([`Database::begin_adoption`]): one transaction of the station's
/// database, holding no more than one row of each side at a time.
pub struct Adoption<'a> {
    tx: rusqlite::Transaction<'a>,
    path: String,
    /// Rows the central record already holds (recorded in `forwarded_elsewhere`).
    pub kept: usize,
    /// Rows still to send as the new instance's.
    pub to_send: usize,
    /// The lowest change number of a row to send: every change before it is held centrally.
    first_to_send: Option<i64>,
}

impl Adoption<'_> {
    /// Walks `table`'s rows in id order beside `central`: the central record's rows of that
    /// table as (local id, key, instance) in local id order. A row the central record holds under
    /// the same local id with the same key is kept there under its instance; any other is to be
    /// sent. `central` ends early (None) on an error its caller keeps.
    pub fn compare(
        &mut self,
        table: &str,
        central: &mut dyn Iterator<Item = (i64, String, String)>,
    ) -> Result<(), DbError> {
        let Some((_, sql)) = ROW_KEYS.iter().find(|(t, _)| *t == table) else {
            return Err(DbError::Sql {
                path: self.path.clone(),
                source: rusqlite::Error::InvalidParameterName(format!("no forwarded table {table}")),
            });
        };
        let path = self.path.clone();
        let e = move |source| DbError::Sql { path: path.clone(), source };
        let mut keep = self
            .tx
            .prepare("INSERT OR IGNORE INTO forwarded_elsewhere (tbl, local_id, instance) VALUES (?1, ?2, ?3)")
            .map_err(&e)?;
        let mut st = self.tx.prepare(sql).map_err(&e)?;
        let mut rows = st.query([]).map_err(&e)?;
        let mut next = central.next();
        let (mut kept, mut to_send) = (0usize, 0usize);
        let mut group: Vec<(String, String)> = Vec::new();
        while let Some(r) = rows.next().map_err(&e)? {
            let (id, key): (i64, String) = (r.get(0).map_err(&e)?, r.get(1).map_err(&e)?);
            let seq: i64 = r.get(2).map_err(&e)?;
            while next.as_ref().is_some_and(|c| c.0 < id) {
                next = central.next();
            }
            group.clear();
            while let Some((_, k, inst)) = next.take_if(|c| c.0 == id) {
                group.push((k, inst));
                next = central.next();
            }
            match group.iter().find(|(k, _)| *k == key) {
                Some((_, inst)) => {
                    keep.execute(params![table, id, inst]).map_err(&e)?;
                    kept += 1;
                }
                None => {
                    to_send += 1;
                    self.first_to_send = Some(self.first_to_send.map_or(seq, |f| f.min(seq)));
                }
            }
        }
        drop(rows);
        drop(st);
        drop(keep);
        self.kept += kept;
        self.to_send += to_send;
        Ok(())
    }

    /// Switches the database to the instance `new` with its first push token, audited.
    pub fn finish(self, by: &Actor, previous: &str, new: &str, token: &str, why: &str) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = move |source| DbError::Sql { path: path.clone(), source };
        let tx = self.tx;
        tx.execute("UPDATE meta SET value = ?1 WHERE key = 'instance'", [new]).map_err(&e)?;
        tx.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('push_token', ?1)", [token]).map_err(&e)?;
        tx.execute("DELETE FROM meta WHERE key = 'push_token_pending'", []).map_err(&e)?;
        // The new instance's forwarding starts where the first row to send lies: what comes before
        // is held centrally, and a year is not read again to find that out.
        let counter: i64 = tx.query_row("SELECT n FROM sync_counter", [], |r| r.get(0)).map_err(&e)?;
        let start = self.first_to_send.map_or(counter, |f| f - 1);
        tx.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('adopted_start', ?1)", [format!("{new} {start}")])
            .map_err(&e)?;
        append_audit(&tx, by, AuditAction::InstanceAdopted, new, previous, why).map_err(&e)?;
        tx.commit().map_err(&e)
    }
}
