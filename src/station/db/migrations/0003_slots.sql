-- Version 3: the robot's sorting box, one count per slot.
CREATE TABLE slots (
    category INTEGER PRIMARY KEY,    -- 1..48: the slot of the sorting box
    count INTEGER NOT NULL
);
