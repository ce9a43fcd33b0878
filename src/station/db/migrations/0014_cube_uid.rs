//! Migration 14's Rust side: a uid for every cube already recorded, without touching its change
//! number (the central record derives the same uid for the rows it holds, so nothing is sent
//! again).

use rusqlite::Transaction;

pub(super) fn give_uids(tx: &Transaction) -> rusqlite::Result<()> {
    let instance: String = tx.query_row("SELECT value FROM meta WHERE key = 'instance'", [], |r| r.get(0))?;
    tx.execute_batch("DROP TRIGGER IF EXISTS cubes_seq_update")?;
    {
        let mut read = tx.prepare("SELECT id, label, loaded_utc FROM cubes WHERE uid IS NULL")?;
        let mut write = tx.prepare("UPDATE cubes SET uid = ?2 WHERE id = ?1")?;
        let rows = read.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?)))?;
        for row in rows {
            let (id, label, loaded) = row?;
            write
                .execute(rusqlite::params![id, crate::station::db::legacy_cube_uid(&instance, id, &label, &loaded)])?;
        }
    }
    tx.execute_batch(
        "CREATE TRIGGER cubes_seq_update AFTER UPDATE ON cubes WHEN NEW.change_seq IS OLD.change_seq
           BEGIN UPDATE sync_counter SET n = n + 1;
                 UPDATE cubes SET change_seq = (SELECT n FROM sync_counter) WHERE id = NEW.id; END;
         CREATE UNIQUE INDEX cubes_uid ON cubes(uid);",
    )
}
