-- Version 12: one truth across stations and years.
-- The criteria in force, each text once, named by its fingerprint (classify::identity).
CREATE TABLE criteria (
    fingerprint TEXT PRIMARY KEY,    -- 12 hex digits of the text's SHA-256
    categories INTEGER NOT NULL,
    text TEXT NOT NULL,              -- the canonical text
    first_utc TEXT NOT NULL
);
-- The criteria each run started with and every change a reload made.
CREATE TABLE run_criteria (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    utc TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    why TEXT NOT NULL                -- start, reload, migrated
);
CREATE INDEX run_criteria_run ON run_criteria(run_id);
-- The fingerprint a cube was classified under ('unknown' where it cannot be proven), its
-- effective verdict (a lead's latest decision or a second look, else the classification) and the
-- cube row of the second look that supersedes it.
ALTER TABLE cubes ADD COLUMN criteria TEXT;
ALTER TABLE cubes ADD COLUMN effective_verdict TEXT;
ALTER TABLE cubes ADD COLUMN superseded_by INTEGER REFERENCES cubes(id);
-- Rows that the central record already holds under an earlier instance of this database (a
-- database restored from a backup and adopted): the forwarder leaves them where they are.
CREATE TABLE forwarded_elsewhere (
    tbl TEXT NOT NULL,
    local_id INTEGER NOT NULL,
    instance TEXT NOT NULL,
    PRIMARY KEY (tbl, local_id)
) WITHOUT ROWID;
