//! The robot's sorting box: slot counts, a cube sorted into its slot, a destination changed.

use super::*;

impl Database {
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
        self.conn.execute("UPDATE slots SET count = 0", []).map_err(self.err())?;
        Ok(())
    }

    /// Cubes in each slot now, by slot number (index slot − 1), as far as the highest slot the
    /// record knows: 48 entries with the paper's box once every slot was used.
    pub fn slot_counts(&self) -> Result<Vec<u32>, DbError> {
        let mut out = Vec::new();
        let mut st = self.conn.prepare("SELECT category, count FROM slots").map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get::<_, u8>(0)?, r.get::<_, u32>(1)?))).map_err(self.err())?;
        for row in rows {
            let (c, n) = row.map_err(self.err())?;
            if c >= 1 {
                let i = c as usize - 1;
                if out.len() <= i {
                    out.resize(i + 1, 0);
                }
                out[i] = n;
            }
        }
        Ok(out)
    }

    /// A slot that did not take its cube takes no more until a lead clears it.
    pub fn block_slot(&self, category: u8, why: &str) -> Result<(), DbError> {
        self.conn
            .execute(
                "INSERT INTO slots (category, count, blocked) VALUES (?1, 0, ?2)
                 ON CONFLICT(category) DO UPDATE SET blocked = ?2",
                params![category, why],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// Why a slot is blocked, if it is.
    pub fn slot_blocked(&self, category: u8) -> Result<Option<String>, DbError> {
        self.conn
            .query_row("SELECT blocked FROM slots WHERE category = ?1", [category], |r| r.get::<_, Option<String>>(0))
            .optional()
            .map(Option::flatten)
            .map_err(self.err())
    }

    /// The blocked slots and why.
    pub fn blocked_slots(&self) -> Result<Vec<(u8, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT category, blocked FROM slots WHERE blocked IS NOT NULL ORDER BY category")
            .map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// A lead cleared a blocked slot (audited in the same transaction).
    pub fn clear_slot(&mut self, by: &Actor, category: u8) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        let why: Option<String> = tx
            .query_row("SELECT blocked FROM slots WHERE category = ?1", [category], |r| r.get(0))
            .optional()
            .map_err(e)?
            .flatten();
        let Some(why) = why else {
            return Err(DbError::NoSuchCube { path, what: format!("blocked slot {category}") });
        };
        tx.execute("UPDATE slots SET blocked = NULL WHERE category = ?1", [category]).map_err(e)?;
        append_audit(&tx, by, AuditAction::SlotCleared, &format!("slot {category}"), &why, "clear").map_err(e)?;
        tx.commit().map_err(e)
    }

    /// Cubes that went into a box under the stage since it was last emptied (for its capacity).
    pub fn box_count(&self, verdict: Verdict) -> Result<u32, DbError> {
        let key = format!("box_emptied:{verdict}");
        self.conn
            .query_row(
                "SELECT COUNT(*) FROM cubes WHERE state = ?1 AND destination = ?2
                   AND sorted_utc > COALESCE((SELECT value FROM meta WHERE key = ?3), '')",
                params![CubeState::Sorted, Destination::Box(verdict), key],
                |r| r.get(0),
            )
            .map_err(self.err())
    }

    /// Someone emptied a box under the stage (audited in the same transaction).
    pub fn empty_box(&mut self, by: &Actor, verdict: Verdict) -> Result<(), DbError> {
        let before = self.box_count(verdict)?;
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        tx.execute(
            "INSERT INTO meta (key, value) VALUES (?1, ?2) ON CONFLICT(key) DO UPDATE SET value = ?2",
            params![format!("box_emptied:{verdict}"), now_utc()],
        )
        .map_err(e)?;
        let object = format!("{verdict} box");
        append_audit(&tx, by, AuditAction::BoxEmptied, &object, &format!("{before} cubes"), "empty").map_err(e)?;
        tx.commit().map_err(e)
    }
}
