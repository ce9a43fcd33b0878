//! Users, sign-in and the hash-chained audit trail.

use super::*;

/// An Argon2id hash nobody knows the password of: checked against when a name is unknown.
pub(super) fn dummy_phc() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| access::hash_password("no such user here").unwrap_or_default())
}

/// Appends an audit row inside `tx`, chained to the last one.
pub(super) fn append_audit(
    tx: &Transaction,
    by: &Actor,
    action: AuditAction,
    object: &str,
    before: &str,
    after: &str,
) -> rusqlite::Result<()> {
    let last: Option<(i64, String)> = tx
        .query_row("SELECT id, hash FROM audit ORDER BY id DESC LIMIT 1", [], |r| Ok((r.get(0)?, r.get(1)?)))
        .optional()?;
    let row = access::AuditRow::new(
        last.as_ref().map(|(id, h)| (id, h.as_str())),
        &now_utc(),
        by,
        action,
        object,
        before,
        after,
    );
    tx.execute(
        "INSERT INTO audit (id, utc, user, role, action, object, before, after, prev_hash, hash)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
        params![
            row.id,
            row.utc,
            row.user,
            row.role,
            row.action,
            row.object,
            row.before,
            row.after,
            row.prev_hash,
            row.hash
        ],
    )?;
    Ok(())
}

impl Database {
    /// Adds a user (the command line or an admin); the password arrives hashed.
    pub fn add_user(&mut self, by: &Actor, name: &str, role: Role, password_phc: &str) -> Result<(), DbError> {
        self.users_change(by, |tx, e| {
            let exists: bool =
                tx.query_row("SELECT count(*) > 0 FROM users WHERE name = ?1", [name], |r| r.get(0)).map_err(e)?;
            if exists {
                return Ok(Err(format!("user {name} exists")));
            }
            tx.execute(
                "INSERT INTO users (name, role, password_phc, created_utc) VALUES (?1, ?2, ?3, ?4)",
                params![name, role, password_phc, now_utc()],
            )
            .map_err(e)?;
            append_audit(tx, by, AuditAction::UserAdded, name, "", role.as_str()).map_err(e)?;
            Ok(Ok(()))
        })
    }

    /// Disables or enables a user.
    pub fn set_user_disabled(&mut self, by: &Actor, name: &str, disabled: bool) -> Result<(), DbError> {
        self.users_change(by, |tx, e| {
            let n = tx.execute("UPDATE users SET disabled = ?2 WHERE name = ?1", params![name, disabled]).map_err(e)?;
            if n == 0 {
                return Ok(Err(format!("no user {name}")));
            }
            let (action, before, after) = if disabled {
                (AuditAction::UserDisabled, "enabled", "disabled")
            } else {
                (AuditAction::UserEnabled, "disabled", "enabled")
            };
            append_audit(tx, by, action, name, before, after).map_err(e)?;
            Ok(Ok(()))
        })
    }

    /// Gives a user another role.
    pub fn set_user_role(&mut self, by: &Actor, name: &str, role: Role) -> Result<(), DbError> {
        self.users_change(by, |tx, e| {
            let before: Option<Role> =
                tx.query_row("SELECT role FROM users WHERE name = ?1", [name], |r| r.get(0)).optional().map_err(e)?;
            let Some(before) = before else { return Ok(Err(format!("no user {name}"))) };
            tx.execute("UPDATE users SET role = ?2 WHERE name = ?1", params![name, role]).map_err(e)?;
            append_audit(tx, by, AuditAction::RoleChanged, name, before.as_str(), role.as_str()).map_err(e)?;
            Ok(Ok(()))
        })
    }

    #[allow(clippy::type_complexity)]
    pub(super) fn users_change(
        &mut self,
        by: &Actor,
        f: impl FnOnce(&Transaction, &dyn Fn(rusqlite::Error) -> DbError) -> Result<Result<(), String>, DbError>,
    ) -> Result<(), DbError> {
        let path = self.path.clone();
        access::require(by, Role::Admin, "changing users")
            .map_err(|e| DbError::Users { path: path.clone(), message: e.to_string() })?;
        let p2 = self.path.clone();
        let e = move |source| DbError::Sql { path: p2.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        match f(&tx, &e)? {
            Ok(()) => tx.commit().map_err(&e),
            Err(message) => Err(DbError::Users { path, message }),
        }
    }

    /// Every user: (name, role, disabled, created).
    pub fn users(&self) -> Result<Vec<(String, Role, bool, String)>, DbError> {
        let mut st = self
            .conn
            .prepare("SELECT name, role, disabled, created_utc FROM users ORDER BY name")
            .map_err(self.err())?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))).map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }

    /// Checks a password; the sign-in (or the refusal) goes into the audit trail when the database
    /// is writable. The same refusal for an unknown name and a wrong password.
    pub fn sign_in(&mut self, name: &str, password: &str) -> Result<Result<Actor, access::AccessError>, DbError> {
        let row: Option<(Role, String, bool)> = self
            .conn
            .query_row("SELECT role, password_phc, disabled FROM users WHERE name = ?1", [name], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .optional()
            .map_err(self.err())?;
        let outcome = match row {
            Some((_, phc, _)) if !access::password_matches(password, &phc) => Err(access::AccessError::Refused),
            Some((_, _, true)) => Err(access::AccessError::Disabled(name.to_string())),
            Some((role, _, false)) => Ok(Actor { name: name.to_string(), role }),
            None => {
                // The same work as a real check, so that timing does not tell names apart.
                let _same_work = access::password_matches(password, dummy_phc());
                Err(access::AccessError::Refused)
            }
        };
        if !self.is_read_only() {
            let (who, action, after) = match &outcome {
                Ok(a) => (a.clone(), AuditAction::SignIn, a.role.to_string()),
                Err(e) => {
                    (Actor { name: name.to_string(), role: Role::Operator }, AuditAction::SignInRefused, e.to_string())
                }
            };
            let p2 = self.path.clone();
            let e = move |source| DbError::Sql { path: p2.clone(), source };
            let tx = self.conn.transaction().map_err(&e)?;
            append_audit(&tx, &who, action, name, "", &after).map_err(&e)?;
            tx.commit().map_err(&e)?;
        }
        Ok(outcome)
    }

    /// Appends one audit row on its own (sign-out, box replacement, …).
    pub fn audit(
        &mut self,
        by: &Actor,
        action: AuditAction,
        object: &str,
        before: &str,
        after: &str,
    ) -> Result<(), DbError> {
        let p2 = self.path.clone();
        let e = move |source| DbError::Sql { path: p2.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        append_audit(&tx, by, action, object, before, after).map_err(&e)?;
        tx.commit().map_err(&e)
    }

    /// The audit trail in id order.
    pub fn audit_rows(&self) -> Result<Vec<access::AuditRow>, DbError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT id, utc, user, role, action, object, before, after, prev_hash, hash FROM audit ORDER BY id",
            )
            .map_err(self.err())?;
        let rows = st
            .query_map([], |r| {
                Ok(access::AuditRow {
                    id: r.get(0)?,
                    utc: r.get(1)?,
                    user: r.get(2)?,
                    role: r.get(3)?,
                    action: r.get(4)?,
                    object: r.get(5)?,
                    before: r.get(6)?,
                    after: r.get(7)?,
                    prev_hash: r.get(8)?,
                    hash: r.get(9)?,
                })
            })
            .map_err(self.err())?;
        rows.collect::<Result<_, _>>().map_err(self.err())
    }
}
