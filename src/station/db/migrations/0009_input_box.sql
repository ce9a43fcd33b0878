-- Version 9: the unattended station. Input boxes and what became of every position (the loading
-- arm writes `picking` before the grip, then `picked` in the same transaction as the cube's row,
-- or `empty` / `failed`); a slot that did not take its cube is blocked until a lead clears it.
CREATE TABLE input_boxes (
    id TEXT PRIMARY KEY,
    columns INTEGER NOT NULL,
    rows INTEGER NOT NULL,
    layers INTEGER NOT NULL,
    created_utc TEXT NOT NULL,
    replaced_utc TEXT                -- a lead put in a new box
);
CREATE TABLE input_positions (
    box TEXT NOT NULL REFERENCES input_boxes(id),
    layer INTEGER NOT NULL,
    row INTEGER NOT NULL,
    col INTEGER NOT NULL,
    state TEXT NOT NULL,             -- station::input_box::PositionState
    cube_id INTEGER REFERENCES cubes(id),
    note TEXT NOT NULL DEFAULT '',
    utc TEXT NOT NULL,
    PRIMARY KEY (box, layer, row, col)
);
CREATE UNIQUE INDEX input_positions_cube ON input_positions(cube_id) WHERE cube_id IS NOT NULL;
ALTER TABLE slots ADD COLUMN blocked TEXT;  -- why the slot takes no cube until a lead clears it
