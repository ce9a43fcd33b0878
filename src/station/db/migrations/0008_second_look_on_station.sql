-- Version 8: a second look taken on the station (the cube loaded again and triggered) is a
-- cube row of its own; the queue row links to it.
ALTER TABLE remeasurements ADD COLUMN new_cube_id INTEGER REFERENCES cubes(id);
