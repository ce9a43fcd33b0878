//! The shift lead's side: the reinspection queue, decisions on cubes, and the second-pass queue.

use super::*;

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

/// The reinspection queue is counted this far; beyond it a screen says "more than".
pub const REVIEW_COUNT_CAP: usize = 10_000;

impl Database {
    /// Every cube of the reinspection queue under `filter` (see [`Self::reinspection_queue_page`]).
    pub fn reinspection_queue(&self, filter: &str) -> Result<Vec<QueueRow>, DbError> {
        Ok(self.reinspection_queue_page(filter, 0, i64::MAX as usize)?.0)
    }

    /// One page of the reinspection queue, newest first: flagged cubes and cubes sorted into the
    /// reinspection box whose reasons or note contain `filter` (any case; empty: all), `limit` rows
    /// from `offset`, and how many the queue holds under the filter — counted up to
    /// [`REVIEW_COUNT_CAP`] + 1, which stands for "more". The queue's partial index (`cubes_review`)
    /// keeps this to the queue's own rows, whatever the size of the record.
    pub fn reinspection_queue_page(
        &self,
        filter: &str,
        offset: usize,
        limit: usize,
    ) -> Result<(Vec<QueueRow>, usize), DbError> {
        // The condition is the index's own, as literal texts of the enums, so that the planner
        // can use it.
        let queued = format!(
            "(c.state = '{}' OR (c.state = '{}' AND c.destination = '{}'))",
            CubeState::Flagged.as_str(),
            CubeState::Sorted.as_str(),
            Destination::Box(Verdict::Reinspect)
        );
        let matches =
            "(?1 = '' OR instr(lower(COALESCE(c.reasons, '') || ' ' || COALESCE(c.note, '')), lower(?1)) > 0)";
        let total: i64 = self
            .conn
            .prepare_cached(&format!(
                "SELECT COUNT(*) FROM (SELECT 1 FROM cubes c INDEXED BY cubes_review WHERE {queued} AND {matches}
                 LIMIT {})",
                REVIEW_COUNT_CAP + 1
            ))
            .and_then(|mut st| st.query_row([filter], |r| r.get(0)))
            .map_err(self.err())?;
        let mut st = self
            .conn
            .prepare_cached(&format!(
                "SELECT c.label, c.run_id, c.state, c.verdict, COALESCE(c.reasons, ''), c.note, c.loaded_utc,
                   (SELECT d.decision || ' by ' || d.user || ' at ' || d.utc || ': ' || d.note FROM decisions d
                     WHERE d.cube_id = c.id ORDER BY d.id DESC LIMIT 1), c.destination
                 FROM cubes c INDEXED BY cubes_review
                 WHERE {queued} AND {matches}
                 ORDER BY c.id DESC LIMIT ?2 OFFSET ?3"
            ))
            .map_err(self.err())?;
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        let offset = i64::try_from(offset).unwrap_or(i64::MAX);
        let rows = st
            .query_map(params![filter, limit, offset], |r| {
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
            })
            .map_err(self.err())?;
        let rows = rows.collect::<Result<_, _>>().map_err(self.err())?;
        Ok((rows, total as usize))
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
        // The second look from the stored images is the cube's verdict from now on.
        self.conn
            .execute(
                "UPDATE cubes SET effective_verdict = ?2 WHERE id = (SELECT cube_id FROM remeasurements WHERE id = ?1)",
                params![queue_id, verdict],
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
        set_effective_verdict(&self.conn, label, decision).map_err(self.err())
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
        set_effective_verdict(&tx, label, decision).map_err(&e)?;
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
}

/// A decision's effect on its cube's effective verdict, in the decision's transaction.
fn set_effective_verdict(conn: &Connection, label: &str, decision: Decision) -> rusqlite::Result<()> {
    if let Some(v) = decision.verdict() {
        conn.execute("UPDATE cubes SET effective_verdict = ?2 WHERE label = ?1", params![label, v])?;
    }
    Ok(())
}
