-- Every cube gets a uid (a UUID): its key in the central record, the inventory, the detector plan
-- and every export; the label stays the human name. New cubes get a UUIDv7 when they are loaded;
-- cubes of earlier versions get theirs from the Rust side of this migration, derived from the
-- database's instance, the cube's id, label and load time, so that the central migration gives a
-- cube it already holds the same uid.
ALTER TABLE cubes ADD COLUMN uid TEXT;
