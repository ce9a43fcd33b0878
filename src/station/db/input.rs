//! The input box in the record: the boxes put in, what became of every position, and the cube each
//! picked position gave (written in the same transaction as the cube's row).

use super::*;
use crate::station::input_box::{BoxCounts, BoxShape, InputPosition};
use crate::station::record::PositionState;

/// A position as the record holds it.
#[derive(Clone, Debug, PartialEq)]
pub struct PositionRow {
    pub position: InputPosition,
    pub state: PositionState,
    /// The cube's label, for a picked position.
    pub label: Option<String>,
    pub note: String,
}

/// The input box in use: the newest box not replaced.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InputBoxRow {
    pub id: String,
    pub shape: BoxShape,
    pub created_utc: String,
}

impl Database {
    /// The box in use, if any.
    pub fn input_box(&self) -> Result<Option<InputBoxRow>, DbError> {
        self.conn
            .query_row(
                "SELECT id, columns, rows, layers, created_utc FROM input_boxes WHERE replaced_utc IS NULL
                 ORDER BY rowid DESC LIMIT 1",
                [],
                |r| {
                    Ok(InputBoxRow {
                        id: r.get(0)?,
                        shape: BoxShape { columns: r.get(1)?, rows: r.get(2)?, layers: r.get(3)? },
                        created_utc: r.get(4)?,
                    })
                },
            )
            .optional()
            .map_err(self.err())
    }

    /// Makes `id` the box in use: a box of that id already recorded is resumed (its shape must be
    /// the same), otherwise it is added. Returns the box.
    pub fn use_input_box(&self, id: &str, shape: BoxShape) -> Result<InputBoxRow, DbError> {
        switch_box(&self.conn, &self.path, id, shape)?;
        self.input_box()?
            .ok_or_else(|| DbError::NoSuchCube { path: self.path.clone(), what: format!("input box {id}") })
    }

    /// A lead put in a new box (audited in the same transaction).
    pub fn replace_input_box(&mut self, by: &Actor, id: &str, shape: BoxShape) -> Result<InputBoxRow, DbError> {
        let before = self.input_box()?.map(|b| format!("{} {}", b.id, b.shape)).unwrap_or_default();
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        switch_box(&tx, &path, id, shape)?;
        append_audit(&tx, by, AuditAction::InputBoxReplaced, "input box", &before, &format!("{id} {shape}"))
            .map_err(e)?;
        tx.commit().map_err(e)?;
        self.input_box()?.ok_or_else(|| DbError::NoSuchCube { path, what: format!("input box {id}") })
    }

    /// Every recorded position of a box.
    pub fn input_positions(&self, box_id: &str) -> Result<Vec<PositionRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT p.layer, p.row, p.col, p.state, c.label, p.note FROM input_positions p
                 LEFT JOIN cubes c ON c.id = p.cube_id WHERE p.box = ?1 ORDER BY p.layer, p.row, p.col",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([box_id], |r| {
                Ok(PositionRow {
                    position: InputPosition { layer: r.get(0)?, row: r.get(1)?, column: r.get(2)? },
                    state: r.get(3)?,
                    label: r.get(4)?,
                    note: r.get(5)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Records what became of a position (not `picked`: that comes with the cube's row).
    pub fn set_position(
        &self,
        box_id: &str,
        p: InputPosition,
        state: PositionState,
        note: &str,
    ) -> Result<(), DbError> {
        self.conn
            .execute(
                "INSERT INTO input_positions (box, layer, row, col, state, note, utc) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)
                 ON CONFLICT (box, layer, row, col) DO UPDATE SET state = ?5, note = ?6, utc = ?7",
                params![box_id, p.layer, p.row, p.column, state, note, now_utc()],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// A position being picked goes back to the positions to go (the operator found its cube
    /// back in the box).
    pub fn forget_position(&self, box_id: &str, p: InputPosition) -> Result<(), DbError> {
        self.conn
            .execute(
                "DELETE FROM input_positions WHERE box = ?1 AND layer = ?2 AND row = ?3 AND col = ?4 AND state = ?5",
                params![box_id, p.layer, p.row, p.column, PositionState::Picking],
            )
            .map_err(self.err())?;
        Ok(())
    }

    /// A cube loaded from an input position: its row and the position's `picked` in one
    /// transaction, so that a crash leaves both or neither.
    pub fn insert_cube_from(&mut self, cube: &NewCube, from: (&str, InputPosition)) -> Result<i64, DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(e)?;
        let now = now_utc();
        let id = super::runs::insert_cube_row(&tx, cube).map_err(e)?;
        let (b, p) = from;
        tx.execute(
            "INSERT INTO input_positions (box, layer, row, col, state, cube_id, note, utc)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, '', ?7)
             ON CONFLICT (box, layer, row, col) DO UPDATE SET state = ?5, cube_id = ?6, note = '', utc = ?7",
            params![b, p.layer, p.row, p.column, PositionState::Picked, id, now],
        )
        .map_err(e)?;
        tx.commit().map_err(e)?;
        Ok(id)
    }

    /// The counts of a box: picked, empty, failed, and to go (a position being picked counts as
    /// to go).
    pub fn input_counts(&self, box_id: &str, shape: BoxShape) -> Result<BoxCounts, DbError> {
        Ok(BoxCounts::of(shape, self.input_positions(box_id)?.into_iter().map(|r| r.state)))
    }

    /// The input position a cube came from.
    pub fn cube_position(&self, label: &str) -> Result<Option<(String, InputPosition)>, DbError> {
        self.conn
            .query_row(
                "SELECT p.box, p.layer, p.row, p.col FROM input_positions p JOIN cubes c ON c.id = p.cube_id
                 WHERE c.label = ?1",
                [label],
                |r| Ok((r.get(0)?, InputPosition { layer: r.get(1)?, row: r.get(2)?, column: r.get(3)? })),
            )
            .optional()
            .map_err(self.err())
    }
}

/// Makes `id` the box in use on `conn` (the connection, or inside a transaction): a box of that id
/// already recorded is resumed (its shape must be the same), otherwise it is added; every other box
/// is marked replaced.
fn switch_box(conn: &Connection, path: &str, id: &str, shape: BoxShape) -> Result<(), DbError> {
    let e = |source| DbError::Sql { path: path.to_string(), source };
    let known: Option<(u32, u32, u32)> = conn
        .query_row("SELECT columns, rows, layers FROM input_boxes WHERE id = ?1", [id], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })
        .optional()
        .map_err(e)?;
    match known {
        Some((c, r, l)) if (c, r, l) != (shape.columns, shape.rows, shape.layers) => {
            return Err(DbError::InputBox {
                path: path.to_string(),
                message: format!(
                    "input box {id} is recorded as {c}x{r}x{l}, not {shape}: give a new box a new name (loader.box_id)"
                ),
            })
        }
        Some(_) => conn.execute("UPDATE input_boxes SET replaced_utc = NULL WHERE id = ?1", [id]).map_err(e)?,
        None => conn
            .execute(
                "INSERT INTO input_boxes (id, columns, rows, layers, created_utc) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![id, shape.columns, shape.rows, shape.layers, now_utc()],
            )
            .map_err(e)?,
    };
    conn.execute(
        "UPDATE input_boxes SET replaced_utc = ?2 WHERE id <> ?1 AND replaced_utc IS NULL",
        params![id, now_utc()],
    )
    .map_err(e)?;
    Ok(())
}
