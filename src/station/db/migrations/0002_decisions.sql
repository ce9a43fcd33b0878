-- Version 2: the shift lead's decisions on cubes in the reinspection queue.
CREATE TABLE decisions (
    id INTEGER PRIMARY KEY,
    cube_id INTEGER NOT NULL REFERENCES cubes(id),
    utc TEXT NOT NULL,
    user TEXT NOT NULL,
    decision TEXT NOT NULL,          -- remeasure, accept, reject
    note TEXT NOT NULL
);
CREATE INDEX decisions_cube ON decisions(cube_id);
