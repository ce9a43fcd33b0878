-- Version 5: change tracking for the central database (`fleet`): one counter, a `change_seq`
-- on every replicated row set by triggers in the writing transaction (the triggers are written by `0005_change_tracking.rs`);
-- the station's name.
CREATE TABLE sync_counter (n INTEGER NOT NULL);
INSERT INTO sync_counter VALUES (0);
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
