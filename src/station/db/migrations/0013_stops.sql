-- Version 13: the emergency stop's latch in the record (`stops`), and the Unix login a station
-- user acts as at the service's sockets.
CREATE TABLE stops (
    id INTEGER PRIMARY KEY,
    utc TEXT NOT NULL,               -- when the stop was reported
    how TEXT NOT NULL,               -- record::StopSource
    unix_user TEXT,                  -- who pressed it, when it came through the stop socket
    report TEXT NOT NULL,            -- the confirmations line
    reset_utc TEXT,
    reset_by TEXT,
    recovered_utc TEXT,
    recovered_by TEXT
);
ALTER TABLE users ADD COLUMN unix_login TEXT;
CREATE UNIQUE INDEX users_unix_login ON users (unix_login) WHERE unix_login IS NOT NULL;
