//! The station's events and faults, and their acknowledgement.

use super::*;

impl Database {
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
}
