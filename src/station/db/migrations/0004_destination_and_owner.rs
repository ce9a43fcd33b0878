//! Migration 4's Rust side: verdicts separated from destinations.

use crate::classify::{classify, Criteria, FaceRecord, Verdict};
use crate::station::db::quad_at;
use crate::station::record::{CubeState, Detour};
use rusqlite::{params, Transaction};

/// Migration 4: where `verdict` holds a slot (`slot 47`) or robot mode stored a cube that did not
/// roll as `defective`, the classifier's verdict is computed again from the stored faces with the
/// paper's criteria (the criteria file in force then was not recorded per cube).
pub(super) fn fix_robot_verdicts(tx: &Transaction) -> rusqlite::Result<()> {
    let cubes: Vec<(i64, String, bool)> = {
        let mut st = tx.prepare(
            "SELECT id, label, no_roll FROM cubes WHERE verdict IS NOT NULL
               AND (verdict NOT IN ('acceptable', 'reinspect', 'defective') OR no_roll = 1)",
        )?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        rows.collect::<Result<_, _>>()?
    };
    let criteria = Criteria::default();
    for (id, label, no_roll) in cubes {
        let records: Vec<FaceRecord> = {
            let mut st = tx.prepare(
                "SELECT face, camera, status, reason, orientation,
                   x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, p_bump
                 FROM faces WHERE cube_id = ?1 AND (?2 = 0 OR camera <= 3) ORDER BY camera",
            )?;
            let rows = st.query_map(params![id, no_roll], |r| {
                let status: String = r.get(2)?;
                let reason: Option<String> = r.get(3)?;
                Ok(FaceRecord::from_stored(
                    r.get(0)?,
                    Some(r.get::<_, i64>(1)? as usize),
                    &status,
                    reason.as_deref(),
                    r.get(4)?,
                    quad_at(r, 5)?,
                    r.get(9)?,
                    None,
                ))
            })?;
            rows.collect::<Result<_, _>>()?
        };
        let mut verdict = classify(&label, &records, &criteria, false).verdict;
        if no_roll {
            verdict = verdict.max(Verdict::Reinspect);
        }
        tx.execute("UPDATE cubes SET verdict = ?2 WHERE id = ?1", params![id, verdict])?;
    }
    tx.execute(
        "UPDATE cubes SET destination_reason = ?1 WHERE no_roll = 1 AND destination IS NOT NULL
           AND destination <> verdict AND destination_reason IS NULL",
        [Detour::NoRoll],
    )?;
    tx.execute(
        "UPDATE cubes SET destination_reason = ?1 WHERE state = ?2 AND destination_reason IS NULL",
        params![Detour::TakenOff, CubeState::Flagged],
    )?;
    Ok(())
}
