//! Migration 12's Rust side: the database's instance id, the criteria of earlier runs where they
//! can be proven, and the effective verdicts and second looks of earlier cubes.

use crate::classify::{Criteria, Verdict, UNKNOWN_CRITERIA};
use crate::station::record::Decision;
use rusqlite::{params, OptionalExtension, Transaction};
use std::path::Path;

pub(super) fn identify(tx: &Transaction) -> rusqlite::Result<()> {
    let exists: Option<String> =
        tx.query_row("SELECT value FROM meta WHERE key = 'instance'", [], |r| r.get(0)).optional()?;
    if exists.is_none() {
        tx.execute("INSERT INTO meta (key, value) VALUES ('instance', ?1)", [crate::station::db::new_instance_id()])?;
    }
    criteria_of_earlier_runs(tx)?;
    effective_verdicts(tx)
}

/// The criteria file a run's recorded configuration names, when it proves what the run used: the
/// built-in criteria for an empty path, else a file that loads and was last modified before the
/// run started (so it held the same text then).
fn proven_criteria(config_json: &str, started_utc: &str) -> Option<Criteria> {
    let v: serde_json::Value = serde_json::from_str(config_json).ok()?;
    let path = v.get("analysis")?.get("criteria")?.as_str()?;
    if path.is_empty() {
        return Some(Criteria::default());
    }
    let modified = std::fs::metadata(Path::new(path)).ok()?.modified().ok()?;
    let secs = modified.duration_since(std::time::UNIX_EPOCH).ok()?.as_secs();
    // Second resolution on both sides: a file written in the run's first second proves nothing.
    (crate::calibration::utc_text(secs).as_str() < started_utc).then(|| Criteria::load(Path::new(path)).ok())?
}

fn criteria_of_earlier_runs(tx: &Transaction) -> rusqlite::Result<()> {
    let runs: Vec<(i64, String, String)> = {
        let mut st = tx.prepare("SELECT id, config, started_utc FROM runs ORDER BY id")?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        rows.collect::<Result<_, _>>()?
    };
    for (run, config, started) in runs {
        let fingerprint = match proven_criteria(&config, &started) {
            Some(c) => {
                let id = c.identity();
                tx.execute(
                    "INSERT OR IGNORE INTO criteria (fingerprint, categories, text, first_utc) VALUES (?1, ?2, ?3, ?4)",
                    params![id.fingerprint, id.categories as i64, id.text, started],
                )?;
                id.fingerprint
            }
            None => UNKNOWN_CRITERIA.to_string(),
        };
        tx.execute(
            "INSERT INTO run_criteria (run_id, utc, fingerprint, why) VALUES (?1, ?2, ?3, 'migrated')",
            params![run, started, fingerprint],
        )?;
        tx.execute(
            "UPDATE cubes SET criteria = ?2 WHERE run_id = ?1 AND verdict IS NOT NULL",
            params![run, fingerprint],
        )?;
    }
    Ok(())
}

/// Each cube's effective verdict from its history, in the order it happened: the classification,
/// then every accept or reject and every second look from stored images (whose verdict already
/// counts a cube still in doubt as defective); and the cube row of a
/// second look taken on the station supersedes the first.
fn effective_verdicts(tx: &Transaction) -> rusqlite::Result<()> {
    tx.execute("UPDATE cubes SET effective_verdict = verdict", [])?;
    let events: Vec<(i64, String, String)> = {
        let mut st = tx.prepare(
            "SELECT cube_id, utc, decision FROM decisions
             UNION ALL
             SELECT cube_id, measured_utc, 'second look ' || verdict FROM remeasurements
               WHERE measured_utc IS NOT NULL AND new_cube_id IS NULL AND verdict IS NOT NULL
             ORDER BY 2",
        )?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        rows.collect::<Result<_, _>>()?
    };
    for (cube, _, what) in events {
        let verdict = match what.strip_prefix("second look ") {
            Some(v) => v.parse::<Verdict>().ok(),
            None => what.parse::<Decision>().ok().and_then(Decision::verdict),
        };
        if let Some(v) = verdict {
            tx.execute("UPDATE cubes SET effective_verdict = ?2 WHERE id = ?1", params![cube, v.as_str()])?;
        }
    }
    tx.execute(
        "UPDATE cubes SET superseded_by = (SELECT r.new_cube_id FROM remeasurements r
           WHERE r.cube_id = cubes.id AND r.new_cube_id IS NOT NULL ORDER BY r.id DESC LIMIT 1)
         WHERE id IN (SELECT cube_id FROM remeasurements WHERE new_cube_id IS NOT NULL)",
        [],
    )?;
    Ok(())
}
