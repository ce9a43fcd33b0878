//! Who may do what, and the audit trail that records it.
//!
//! Users live in the station database (`users`): a name, a [`Role`] and the password as an
//! Argon2id hash in PHC string format (`$argon2id$v=19$m=19456,t=2,p=1$salt$hash`, the crate's
//! defaults, about 19 MiB and 2 passes per check); the password itself is never stored or logged.
//! The window starts as an operator; a lead or an admin signs in for what their role allows.
//!
//! The audit trail (`audit`) is append-only — triggers refuse UPDATE and DELETE — and hash-chained:
//! each row's `hash` is SHA-256 over the previous row's hash and every field of the row, so a row
//! changed or removed behind the software's back (with the triggers dropped, or the file edited)
//! breaks the chain at that row, which [`verify_chain`] names. Removing the *last* rows leaves a
//! shorter valid chain: `cubeqc audit verify` prints the head hash so that it can be kept elsewhere.

use super::record::{AuditAction, Role};
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use rand::RngCore;
use sha2::{Digest, Sha256};

/// Someone acting: a signed-in user, or the command line (whoever can write the database file).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Actor {
    pub name: String,
    pub role: Role,
}

impl Actor {
    /// The command line acts as an administrator: it has the database file.
    pub fn command_line() -> Self {
        let who = std::env::var("USER").or_else(|_| std::env::var("LOGNAME")).unwrap_or_else(|_| "unknown".into());
        Actor { name: format!("{who} (command line)"), role: Role::Admin }
    }

    /// The simulated lead of the headless runner (who answers the arm's questions and replaces the box).
    pub fn simulated_lead() -> Self {
        Actor { name: "simulated lead".into(), role: Role::Lead }
    }

    /// The window before anyone signs in.
    pub fn operator() -> Self {
        Actor { name: "operator".into(), role: Role::Operator }
    }

    pub fn may(&self, needed: Role) -> bool {
        self.role >= needed
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum AccessError {
    /// The same message for an unknown name and a wrong password.
    #[error("unknown user or wrong password")]
    Refused,
    #[error("user {0} is disabled")]
    Disabled(String),
    #[error("{action} needs {} (or higher): sign in as one", with_article(*needed))]
    NotAllowed { action: String, needed: Role },
    #[error("password: {0}")]
    Password(String),
}

/// "a lead", "an admin".
pub fn with_article(role: Role) -> String {
    match role {
        Role::Admin | Role::Operator => format!("an {role}"),
        Role::Lead => format!("a {role}"),
    }
}

/// Refuses `action` unless `who` has at least `needed`.
pub fn require(who: &Actor, needed: Role, action: &str) -> Result<(), AccessError> {
    if who.may(needed) {
        Ok(())
    } else {
        Err(AccessError::NotAllowed { action: action.to_string(), needed })
    }
}

/// The PHC string of a new password (random 16-byte salt from the operating system's generator).
pub fn hash_password(password: &str) -> Result<String, AccessError> {
    if password.chars().count() < 8 {
        return Err(AccessError::Password("at least 8 characters".into()));
    }
    let mut salt = [0u8; 16];
    rand::rng().fill_bytes(&mut salt);
    let salt = SaltString::encode_b64(&salt).map_err(|e| AccessError::Password(e.to_string()))?;
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| AccessError::Password(e.to_string()))
}

/// Whether `password` matches the stored PHC string.
pub fn password_matches(password: &str, phc: &str) -> bool {
    PasswordHash::new(phc).is_ok_and(|h| Argon2::default().verify_password(password.as_bytes(), &h).is_ok())
}

/// One row of the audit trail.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct AuditRow {
    pub id: i64,
    pub utc: String,
    pub user: String,
    pub role: String,
    pub action: String,
    pub object: String,
    pub before: String,
    pub after: String,
    pub prev_hash: String,
    pub hash: String,
}

/// The hash of the chain's start.
pub const GENESIS: &str = "0000000000000000000000000000000000000000000000000000000000000000";

/// SHA-256 (hex) over the previous hash and the row's fields, each length-prefixed so that no two
/// different rows encode alike.
pub fn row_hash(prev_hash: &str, id: i64, fields: [&str; 7]) -> String {
    let mut h = Sha256::new();
    let mut put = |b: &[u8]| {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    };
    put(prev_hash.as_bytes());
    put(&id.to_le_bytes());
    for f in fields {
        put(f.as_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

impl AuditRow {
    fn fields(&self) -> [&str; 7] {
        [&self.utc, &self.user, &self.role, &self.action, &self.object, &self.before, &self.after]
    }

    /// The row as it would be appended after `prev` (its hash computed).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        prev: Option<(&i64, &str)>,
        utc: &str,
        who: &Actor,
        action: AuditAction,
        object: &str,
        before: &str,
        after: &str,
    ) -> Self {
        let (id, prev_hash) = match prev {
            Some((id, h)) => (id + 1, h.to_string()),
            None => (1, GENESIS.to_string()),
        };
        let mut row = AuditRow {
            id,
            utc: utc.to_string(),
            user: who.name.clone(),
            role: who.role.to_string(),
            action: action.to_string(),
            object: object.to_string(),
            before: before.to_string(),
            after: after.to_string(),
            prev_hash,
            hash: String::new(),
        };
        row.hash = row_hash(&row.prev_hash, row.id, row.fields());
        row
    }
}

/// Where the chain breaks.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("audit trail broken at row {id}: {why}")]
pub struct ChainBreak {
    pub id: i64,
    pub why: String,
}

/// Checks the rows in id order: ids consecutive from 1, each `prev_hash` the hash before, each hash
/// recomputed. Returns the number of rows and the head hash.
pub fn verify_chain(rows: &[AuditRow]) -> Result<(usize, String), ChainBreak> {
    let mut prev = GENESIS.to_string();
    for (k, r) in rows.iter().enumerate() {
        let expected_id = k as i64 + 1;
        if r.id != expected_id {
            return Err(ChainBreak { id: expected_id, why: format!("row missing (next row is {})", r.id) });
        }
        if r.prev_hash != prev {
            return Err(ChainBreak {
                id: r.id,
                why: "does not follow the row before (a row was changed or removed)".into(),
            });
        }
        if row_hash(&r.prev_hash, r.id, r.fields()) != r.hash {
            return Err(ChainBreak {
                id: r.id,
                why: "its content does not match its hash (the row was changed)".into(),
            });
        }
        prev = r.hash.clone();
    }
    Ok((rows.len(), prev))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lead() -> Actor {
        Actor { name: "lead1".into(), role: Role::Lead }
    }

    fn chain(n: usize) -> Vec<AuditRow> {
        let mut rows: Vec<AuditRow> = Vec::new();
        for k in 0..n {
            let prev = rows.last().map(|r| (&r.id, r.hash.as_str()));
            let row = AuditRow::new(
                prev,
                "2026-12-14T10:00:00Z",
                &lead(),
                AuditAction::Decision,
                &format!("1-{k:05}"),
                "",
                "accept",
            );
            rows.push(row);
        }
        rows
    }

    #[test]
    fn roles_are_ordered_and_refusals_name_who_may() {
        assert!(lead().may(Role::Operator) && lead().may(Role::Lead) && !lead().may(Role::Admin));
        let e = require(&Actor::operator(), Role::Lead, "Accept").unwrap_err();
        assert_eq!(e.to_string(), "Accept needs a lead (or higher): sign in as one");
    }

    #[test]
    fn passwords_are_stored_as_argon2id_and_checked() {
        let phc = hash_password("correct horse").unwrap();
        assert!(phc.starts_with("$argon2id$"), "{phc}");
        assert!(!phc.contains("correct horse"));
        assert!(password_matches("correct horse", &phc));
        assert!(!password_matches("correct hors", &phc));
        assert_ne!(phc, hash_password("correct horse").unwrap(), "a salt of its own each time");
        assert!(hash_password("short").is_err());
    }

    #[test]
    fn the_chain_verifies_and_names_the_first_row_changed_or_removed() {
        let rows = chain(5);
        assert_eq!(verify_chain(&rows).unwrap().0, 5);
        let mut changed = rows.clone();
        changed[2].after = "reject".into();
        assert_eq!(verify_chain(&changed).unwrap_err().id, 3);
        let mut removed = rows.clone();
        removed.remove(1);
        assert_eq!(verify_chain(&removed).unwrap_err().id, 2);
        // Re-hashing the changed row does not help: the next row no longer follows it.
        let mut rehashed = changed.clone();
        rehashed[2].hash = row_hash(&rehashed[2].prev_hash, 3, rehashed[2].fields());
        assert_eq!(verify_chain(&rehashed).unwrap_err().id, 4);
    }
}
