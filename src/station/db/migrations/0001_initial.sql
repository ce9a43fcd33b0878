-- Version 1: runs, cubes (one row per loaded cube), faces, events and faults.
CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    started_utc TEXT NOT NULL,
    ended_utc TEXT,
    status TEXT NOT NULL,            -- running, ended, interrupted
    mode TEXT NOT NULL,              -- simulated or hardware
    software TEXT NOT NULL,
    config TEXT NOT NULL             -- the station configuration as JSON
);
CREATE TABLE cubes (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    seq INTEGER NOT NULL,
    label TEXT NOT NULL UNIQUE,      -- R-SSSSS
    platform INTEGER NOT NULL,
    tag TEXT,                        -- physical cube id when known (simulation)
    truth_verdict TEXT,              -- simulation only
    state TEXT NOT NULL,             -- on_carousel, classified, sorted, flagged
    verdict TEXT,
    reasons TEXT,
    category INTEGER,
    z_face INTEGER,
    no_roll INTEGER NOT NULL DEFAULT 0,
    box TEXT,                        -- where it went (or goes)
    note TEXT,
    loaded_utc TEXT NOT NULL,
    classified_utc TEXT,
    sorted_utc TEXT,
    UNIQUE (run_id, seq)
);
CREATE TABLE faces (
    id INTEGER PRIMARY KEY,
    cube_id INTEGER NOT NULL REFERENCES cubes(id),
    face INTEGER NOT NULL,
    camera INTEGER NOT NULL,
    platform INTEGER NOT NULL,
    orientation INTEGER,
    status TEXT NOT NULL,            -- ok or the error kind
    reason TEXT,
    x_hole_mm REAL, y_hole_mm REAL, size_x_mm REAL, size_y_mm REAL,
    raw_x_hole_mm REAL, raw_y_hole_mm REAL, raw_size_x_mm REAL, raw_size_y_mm REAL,
    p_bump REAL, hole_d_mm REAL, tilt_rad REAL,
    image TEXT
);
CREATE INDEX faces_cube ON faces(cube_id);
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    run_id INTEGER,
    utc TEXT NOT NULL,
    station_ms INTEGER NOT NULL,
    kind TEXT NOT NULL,
    text TEXT NOT NULL
);
CREATE TABLE faults (
    id INTEGER PRIMARY KEY,
    run_id INTEGER,
    utc TEXT NOT NULL,
    cycle INTEGER NOT NULL,
    kind TEXT NOT NULL,
    text TEXT NOT NULL,
    state_known INTEGER NOT NULL,
    acknowledged_utc TEXT
);
