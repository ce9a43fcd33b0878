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
}
