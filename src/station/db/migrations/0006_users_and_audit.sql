-- Version 6: users and roles, and the hash-chained, append-only audit trail (`access`).
CREATE TABLE users (
    name TEXT PRIMARY KEY,
    role TEXT NOT NULL,              -- record::Role
    password_phc TEXT NOT NULL,      -- Argon2id hash in PHC format, never the password
    disabled INTEGER NOT NULL DEFAULT 0,
    created_utc TEXT NOT NULL
);
CREATE TABLE audit (
    id INTEGER PRIMARY KEY,          -- 1, 2, 3, … without gaps
    utc TEXT NOT NULL,
    user TEXT NOT NULL,
    role TEXT NOT NULL,
    action TEXT NOT NULL,            -- record::AuditAction
    object TEXT NOT NULL,
    before TEXT NOT NULL,
    after TEXT NOT NULL,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL               -- SHA-256 over prev_hash and the fields (access::row_hash)
);
CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
  BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only'); END;
CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
  BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only'); END;
