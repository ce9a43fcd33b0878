//! Migration 5's Rust side: the change tracking of every replicated table (existing rows numbered
//! in id order, then a trigger per insert and update that takes the next number of `sync_counter`
//! inside the writing transaction).

/// Tables whose rows the fleet replicates, numbered by `change_seq` (migration 12 adds
/// `remeasurements`).
pub const REPLICATED_TABLES: [&str; 4] = ["runs", "cubes", "decisions", "events"];

pub(super) fn change_tracking_sql(tables: &[&str]) -> String {
    let mut sql = String::new();
    for t in tables {
        let bump = format!(
            "UPDATE sync_counter SET n = n + 1;
             UPDATE {t} SET change_seq = (SELECT n FROM sync_counter) WHERE id = NEW.id;"
        );
        sql.push_str(&format!(
            "ALTER TABLE {t} ADD COLUMN change_seq INTEGER;
             UPDATE {t} SET change_seq = id + (SELECT n FROM sync_counter);
             UPDATE sync_counter SET n = n + (SELECT COALESCE(MAX(id), 0) FROM {t});
             CREATE INDEX {t}_change_seq ON {t}(change_seq);
             CREATE TRIGGER {t}_seq_insert AFTER INSERT ON {t} BEGIN {bump} END;
             CREATE TRIGGER {t}_seq_update AFTER UPDATE ON {t} WHEN NEW.change_seq IS OLD.change_seq
               BEGIN {bump} END;"
        ));
    }
    sql
}
