//! The emergency stop's latch in the record: every stop is written when it is reported, and later
//! who reset it and who recovered the station. A station that opens a database whose last stop is
//! not reset stays stopped (see `station::controller`), whatever happened to the process between.
//! Also the Unix logins station users act as at the service's sockets.

use super::*;
use crate::station::record::StopSource;

/// One row of `stops`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct StopRow {
    pub id: i64,
    pub utc: String,
    pub how: StopSource,
    pub unix_user: Option<String>,
    pub report: String,
    pub reset: Option<(String, String)>,
    pub recovered: Option<(String, String)>,
}

/// Where the record says the station stands.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub enum StopStatus {
    /// No stop, or the last one was reset and recovered.
    None,
    /// The last stop holds: nothing moves until a reset.
    Latched(StopRow),
    /// Reset, not recovered: only `recover` moves.
    ResetNotRecovered(StopRow),
}

impl StopStatus {
    /// `cubeqc status`'s line: `stop: latched since T (how)`, `stop: reset by NAME at T, recovery
    /// needed`, `stop: none`.
    pub fn line(&self) -> String {
        match self {
            StopStatus::None => "stop: none".into(),
            StopStatus::Latched(r) => {
                format!("stop: latched since {} ({})", r.utc, r.how.describe(r.unix_user.as_deref()))
            }
            StopStatus::ResetNotRecovered(r) => {
                let (at, by) = r.reset.clone().unwrap_or_default();
                format!("stop: reset by {by} at {at}, recovery needed")
            }
        }
    }

    pub fn is_none(&self) -> bool {
        matches!(self, StopStatus::None)
    }
}

impl Database {
    /// Writes a stop as it is reported; its id.
    pub fn record_stop(&self, how: StopSource, unix_user: Option<&str>, report: &str) -> Result<i64, DbError> {
        self.conn
            .execute(
                "INSERT INTO stops (utc, how, unix_user, report) VALUES (?1, ?2, ?3, ?4)",
                params![now_utc(), how, unix_user, report],
            )
            .map_err(self.err())?;
        Ok(self.conn.last_insert_rowid())
    }

    /// The last stop and where it stands.
    pub fn stop_status(&self) -> Result<StopStatus, DbError> {
        let row = self
            .conn
            .query_row(
                "SELECT id, utc, how, unix_user, report, reset_utc, reset_by, recovered_utc, recovered_by \
                 FROM stops ORDER BY id DESC LIMIT 1",
                [],
                |r| {
                    let pair = |a: Option<String>, b: Option<String>| a.map(|a| (a, b.unwrap_or_default()));
                    Ok(StopRow {
                        id: r.get(0)?,
                        utc: r.get(1)?,
                        how: r.get(2)?,
                        unix_user: r.get(3)?,
                        report: r.get(4)?,
                        reset: pair(r.get(5)?, r.get(6)?),
                        recovered: pair(r.get(7)?, r.get(8)?),
                    })
                },
            )
            .optional()
            .map_err(self.err())?;
        Ok(match row {
            None => StopStatus::None,
            Some(r) if r.reset.is_none() => StopStatus::Latched(r),
            Some(r) if r.recovered.is_none() => StopStatus::ResetNotRecovered(r),
            Some(_) => StopStatus::None,
        })
    }

    /// A person reset stop `id` (audited).
    pub fn reset_stop(&mut self, id: i64, by: &Actor, unix: Option<&str>) -> Result<(), DbError> {
        self.mark_stop(id, (by, unix), "reset", AuditAction::StopReset, ("latched", "reset"))
    }

    /// A person recovered the station after stop `id` (audited).
    pub fn recovered_stop(&mut self, id: i64, by: &Actor, unix: Option<&str>) -> Result<(), DbError> {
        self.mark_stop(id, (by, unix), "recovered", AuditAction::StopRecovered, ("reset", "recovered"))
    }

    /// Writes who did `act` (`reset`, `recovered`: the columns `act_utc`, `act_by`, `act_unix`) to
    /// stop `id` and the audit trail, in one transaction.
    fn mark_stop(
        &mut self,
        id: i64,
        (by, unix): (&Actor, Option<&str>),
        act: &str,
        action: AuditAction,
        (before, after): (&str, &str),
    ) -> Result<(), DbError> {
        let utc = now_utc();
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let tx = self.conn.transaction().map_err(&e)?;
        let sql = format!("UPDATE stops SET {act}_utc = ?1, {act}_by = ?2, {act}_unix = ?3 WHERE id = ?4");
        tx.execute(&sql, params![utc, by.name, unix, id]).map_err(&e)?;
        let after = match unix {
            Some(login) => format!("{after} (Unix user {login})"),
            None => after.to_string(),
        };
        append_audit(&tx, by, action, &format!("stop {id}"), before, &after).map_err(&e)?;
        tx.commit().map_err(&e)
    }

    /// Links station user `name` to Unix login `login` (audited): that login acts as that user at
    /// the service's sockets.
    pub fn link_unix(&mut self, name: &str, login: &str, by: &Actor) -> Result<(), DbError> {
        let path = self.path.clone();
        let e = |source| DbError::Sql { path: path.clone(), source };
        let users = |message: String| DbError::Users { path: path.clone(), message };
        let tx = self.conn.transaction().map_err(&e)?;
        let before: Option<Option<String>> = tx
            .query_row("SELECT unix_login FROM users WHERE name = ?1", [name], |r| r.get(0))
            .optional()
            .map_err(&e)?;
        let Some(before) = before else { return Err(users(format!("no user {name}"))) };
        tx.execute("UPDATE users SET unix_login = NULL WHERE unix_login = ?1", [login])
            .and_then(|_| tx.execute("UPDATE users SET unix_login = ?1 WHERE name = ?2", params![login, name]))
            .map_err(&e)?;
        append_audit(
            &tx,
            by,
            AuditAction::UnixLinked,
            &format!("user {name}"),
            before.as_deref().unwrap_or("none"),
            login,
        )
        .map_err(&e)?;
        tx.commit().map_err(&e)
    }

    /// The enabled station user linked to Unix login `login`.
    pub fn user_for_unix(&self, login: &str) -> Result<Option<Actor>, DbError> {
        self.conn
            .query_row("SELECT name, role FROM users WHERE unix_login = ?1 AND disabled = 0", [login], |r| {
                Ok(Actor { name: r.get(0)?, role: r.get(1)? })
            })
            .optional()
            .map_err(self.err())
    }
}
