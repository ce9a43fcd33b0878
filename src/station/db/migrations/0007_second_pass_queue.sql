-- Version 7: the second-pass queue. A re-measure decision queues the cube; measuring its
-- stored images again fills the row, linked to the cube whose first result stays as it was.
CREATE TABLE remeasurements (
    id INTEGER PRIMARY KEY,
    cube_id INTEGER NOT NULL REFERENCES cubes(id),
    queued_utc TEXT NOT NULL,
    queued_by TEXT NOT NULL,
    measured_utc TEXT,
    verdict TEXT,                    -- the second look's verdict (reinspect counts as defective)
    reasons TEXT,
    faces INTEGER                    -- faces measured again
);
CREATE INDEX remeasurements_cube ON remeasurements(cube_id);
