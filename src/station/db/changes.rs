//! The fleet's change feed: the station's name, and batches of rows committed since a mark,
//! complete up to their number.

use super::*;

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
    /// The cube's uid: its key everywhere beyond this database.
    pub uid: String,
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
    /// The criteria's fingerprint the classification was given under.
    pub criteria: Option<String>,
    pub effective_verdict: Option<Verdict>,
    /// A second look's cube row stands for this one.
    pub superseded: bool,
    pub faces: Vec<FaceRow>,
}

/// A second-pass queue row as replicated.
#[derive(Clone, Debug)]
pub struct SyncRemeasurement {
    pub id: i64,
    pub cube: i64,
    pub queued_utc: String,
    pub queued_by: String,
    pub measured_utc: Option<String>,
    pub verdict: Option<Verdict>,
    pub reasons: Option<String>,
    pub new_cube: Option<i64>,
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
    pub remeasurements: Vec<SyncRemeasurement>,
    pub up_to: i64,
}

impl SyncBatch {
    pub fn len(&self) -> usize {
        self.runs.len() + self.cubes.len() + self.decisions.len() + self.events.len() + self.remeasurements.len()
    }

    /// Takes out the rows the central record holds under an earlier instance (a database
    /// adopted after a restore), one batch per instance, to be written there: a cube of the
    /// earlier history that a lead decides on or a second look supersedes changes its own row,
    /// not a copy under this instance. Each batch keeps this one's `up_to`.
    pub fn split_elsewhere(
        &mut self,
        elsewhere: &std::collections::HashMap<(String, i64), String>,
    ) -> std::collections::BTreeMap<String, SyncBatch> {
        let mut out: std::collections::BTreeMap<String, SyncBatch> = std::collections::BTreeMap::new();
        if elsewhere.is_empty() {
            return out;
        }
        type Part<T> = fn(&mut SyncBatch) -> &mut Vec<T>;
        fn split<T>(
            rows: &mut Vec<T>,
            table: &str,
            id: impl Fn(&T) -> i64,
            part: Part<T>,
            elsewhere: &std::collections::HashMap<(String, i64), String>,
            out: &mut std::collections::BTreeMap<String, SyncBatch>,
            up_to: i64,
        ) {
            let mut kept = Vec::with_capacity(rows.len());
            for r in rows.drain(..) {
                match elsewhere.get(&(table.to_string(), id(&r))) {
                    Some(instance) => {
                        part(out.entry(instance.clone()).or_insert_with(|| SyncBatch { up_to, ..Default::default() }))
                            .push(r)
                    }
                    None => kept.push(r),
                }
            }
            *rows = kept;
        }
        let up_to = self.up_to;
        split(&mut self.runs, "runs", |r| r.id, |b| &mut b.runs, elsewhere, &mut out, up_to);
        split(&mut self.cubes, "cubes", |c| c.id, |b| &mut b.cubes, elsewhere, &mut out, up_to);
        split(&mut self.decisions, "decisions", |d| d.id, |b| &mut b.decisions, elsewhere, &mut out, up_to);
        split(&mut self.events, "events", |e| e.id, |b| &mut b.events, elsewhere, &mut out, up_to);
        split(
            &mut self.remeasurements,
            "remeasurements",
            |m| m.id,
            |b| &mut b.remeasurements,
            elsewhere,
            &mut out,
            up_to,
        );
        out
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Database {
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
    pub(super) fn changed<T>(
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
             destination, destination_reason, note, loaded_utc, classified_utc, sorted_utc,
             criteria, effective_verdict, superseded_by IS NOT NULL, uid",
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
                    criteria: r.get(18)?,
                    effective_verdict: r.get(19)?,
                    superseded: r.get(20)?,
                    uid: r.get(21)?,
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
        let remeasurements = self.changed(
            "remeasurements",
            "id, cube_id, queued_utc, queued_by, measured_utc, verdict, reasons, new_cube_id",
            window,
            &mut seqs,
            |r| {
                Ok(SyncRemeasurement {
                    id: r.get(0)?,
                    cube: r.get(1)?,
                    queued_utc: r.get(2)?,
                    queued_by: r.get(3)?,
                    measured_utc: r.get(4)?,
                    verdict: r.get(5)?,
                    reasons: r.get(6)?,
                    new_cube: r.get(7)?,
                })
            },
        )?;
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
        b.remeasurements = remeasurements.into_iter().filter(|(_, s)| *s <= up_to).map(|(v, _)| v).collect();
        b.up_to = up_to;
        for c in b.cubes.iter_mut() {
            c.faces = self.face_rows(c.id)?;
        }
        Ok(b)
    }

    /// Replicated rows changed after `mark`.
    pub fn changes_pending(&self, mark: i64) -> Result<u64, DbError> {
        self.conn
            .query_row(
                "SELECT (SELECT COUNT(*) FROM runs WHERE change_seq > ?1) + (SELECT COUNT(*) FROM cubes WHERE change_seq > ?1)
                   + (SELECT COUNT(*) FROM decisions WHERE change_seq > ?1) + (SELECT COUNT(*) FROM events WHERE change_seq > ?1)
                   + (SELECT COUNT(*) FROM remeasurements WHERE change_seq > ?1)",
                [mark],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n as u64)
            .map_err(self.err())
    }
}
