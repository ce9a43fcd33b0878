//! `fleet adopt`: a station database that the central record refused (restored from a backup,
//! re-initialised, copied to a second machine) continues as a new instance of its station,
//! without overwriting anything: rows the central record already holds from it keep their rows
//! (and are not sent again), every other row is sent as a row of the new instance.

use super::forward::continuation;
use super::*;
use crate::station::access::Actor;
use crate::station::lease::Lease;
use postgres::fallible_iterator::FallibleIterator;

/// What an adoption did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Adopted {
    pub station: String,
    pub previous: String,
    pub new: String,
    /// Rows of this database the central record already held (left where they are).
    pub kept: usize,
    /// Rows still to send as the new instance's.
    pub to_send: usize,
}

/// The central record's rows of `table` from `station` as (local id, key, instance), streamed
/// from the server in local id order (never the whole table in memory); the key is the one
/// [`crate::station::db::ROW_KEYS`] gives.
fn central_key_sql(table: &str) -> Option<String> {
    const UTC: &str = "'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'";
    let key = match table {
        "runs" => format!("to_char(started AT TIME ZONE 'UTC', {UTC})"),
        "cubes" => format!("COALESCE(uid, label || ' ' || to_char(loaded AT TIME ZONE 'UTC', {UTC}))"),
        "decisions" => format!("to_char(utc AT TIME ZONE 'UTC', {UTC}) || ' ' || by_user || ' ' || decision"),
        "events" => format!("to_char(utc AT TIME ZONE 'UTC', {UTC}) || ' ' || station_ms || ' ' || kind"),
        "remeasurements" => format!("to_char(queued AT TIME ZONE 'UTC', {UTC}) || ' ' || queued_by"),
        _ => return None,
    };
    Some(format!("SELECT local_id, {key}, instance FROM {table} WHERE station = $1 ORDER BY local_id"))
}

/// Adopts the database at `db` as a new instance of its station (see the module). Refuses while
/// a station writes the database or a forwarder of the station is connected, and when the
/// central record accepts the database as it is (nothing to adopt). Audited in the station's
/// record, and in the central `instances` table (by whom, why, from which instance).
pub fn adopt(db: &Path, central: &Central, by: &Actor, reason: &str) -> Result<Adopted, FleetError> {
    let lease = Lease::acquire(db).map_err(|e| FleetError::Data { what: e.to_string() })?;
    let mut local = Database::open(db)?;
    let station = local.station_name()?.ok_or_else(|| FleetError::Data {
        what: format!("{}: no station has run on this database yet: nothing to adopt", db.display()),
    })?;
    check_station_name(&station)?;
    let e = |x: postgres::Error| central.err(&x);
    let mut c = central.connect()?;
    let role: String = c.query_one("SELECT session_user::text", &[]).map_err(e)?.get(0);
    if role != station {
        return Err(FleetError::WrongRole { url: central.shown.clone(), role, station });
    }
    let locked: bool = c
        .query_one("SELECT pg_try_advisory_lock(hashtextextended('cubeqc forwarder ' || $1, 0))", &[&station])
        .map_err(e)?
        .get(0);
    if !locked {
        return Err(FleetError::Busy { station });
    }
    let instance = local.instance()?;
    let counter = local.change_counter()?;
    let held = local.push_tokens()?;
    let previous =
        match continuation(&mut c, central, &station, &instance, counter, &held, &mut |id| local.cube_identity(id)) {
            Ok(accepted) => {
                return Err(FleetError::Data {
                    what: format!(
                        "station {station}: the central record continues this database (instance {instance}, mark {}): \
                         nothing to adopt; `cubeqc fleet sync` sends what it holds",
                        accepted.mark
                    ),
                })
            }
            Err(FleetError::Instance { central: previous, .. }) => previous,
            Err(other) => return Err(other),
        };
    // Both sides walked in id order, a row of each at a time: the central rows streamed from the
    // server, the station's read from its database, the kept ones recorded as they are found.
    let mut adoption = local.begin_adoption(by)?;
    for (table, _) in crate::station::db::ROW_KEYS {
        let sql =
            central_key_sql(table).ok_or_else(|| FleetError::Data { what: format!("no central table {table}") })?;
        let params: [&(dyn postgres::types::ToSql + Sync); 1] = [&station];
        let rows = c.query_raw(sql.as_str(), params).map_err(e)?;
        let mut failed: Option<postgres::Error> = None;
        let mut stream = rows.iterator().map_while(|r| match r {
            Ok(row) => Some((row.get::<_, i64>(0), row.get::<_, String>(1), row.get::<_, String>(2))),
            Err(x) => {
                failed = Some(x);
                None
            }
        });
        adoption.compare(table, &mut stream)?;
        drop(stream);
        if let Some(x) = failed {
            return Err(e(x));
        }
    }
    let (kept, to_send) = (adoption.kept, adoption.to_send);
    let new = crate::station::db::new_instance_id();
    let token = crate::station::db::new_push_token();
    // Here first, then on the server: a server that fails to record it refuses the new instance
    // at its next connect, and the adoption is made again.
    adoption.finish(by, &previous, &new, &token, reason)?;
    drop(local);
    drop(lease);
    c.query_one("SELECT cubeqc_adopt($1, $2, $3, $4, $5)", &[&instance, &new, &token, &by.name, &reason]).map_err(e)?;
    Ok(Adopted { station, previous, new, kept, to_send })
}
