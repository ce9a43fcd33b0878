-- Version 4: what a cube is and where it went are separate columns (robot mode used to write
-- the slot into `verdict`); runs name their owner. `fix_robot_verdicts` follows in the same
-- transaction.
ALTER TABLE cubes RENAME COLUMN box TO destination;
ALTER TABLE cubes ADD COLUMN destination_reason TEXT;  -- record::Detour, when it differs from the verdict
ALTER TABLE runs ADD COLUMN owner TEXT;                 -- pid@host of the process that ran it
