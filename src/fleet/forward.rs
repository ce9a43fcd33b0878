//! Forwarding a station's record: batches complete up to their mark, upserted with the new mark in
//! one central transaction, and the `central-replicator` thread that keeps doing it.

use super::*;

/// What one push did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Pushed {
    pub rows: usize,
    /// Rows still waiting after it.
    pub pending: u64,
}

/// The station side of the replication: its local database, its name, the server.
pub struct Forwarder {
    pub station: String,
    db_path: PathBuf,
    central: Central,
    client: Option<Client>,
    local: Option<Database>,
    /// The server's mark for this station, once read.
    mark: Option<i64>,
    last_slots: Option<Vec<u32>>,
    batch: usize,
    /// When the server last heard from this station (an idle station reports every 5 s).
    last_push: Option<Instant>,
    /// The local database's instance, once the server accepted it.
    instance: Option<String>,
    /// Criteria texts the server has (sent or found there) on this connection.
    sent_criteria: std::collections::HashSet<String>,
    /// The push token the server holds for this database, as accepted at connect or set by the
    /// last push (none on a record of schema 3 until the first push).
    token: Option<String>,
    /// A writing connection to the station database, for its push tokens only.
    tokens: Option<Database>,
}

impl Forwarder {
    pub fn new(station: &str, db_path: &Path, central: Central) -> Result<Self, FleetError> {
        check_station_name(station)?;
        Ok(Self {
            station: station.to_string(),
            db_path: db_path.to_path_buf(),
            central,
            client: None,
            local: None,
            mark: None,
            last_slots: None,
            batch: 2000,
            last_push: None,
            instance: None,
            sent_criteria: Default::default(),
            token: None,
            tokens: None,
        })
    }

    /// Rows committed locally that the server does not have yet (all of them while the server's
    /// mark is unknown).
    pub fn pending(&mut self) -> Result<u64, FleetError> {
        let mark = self.mark.unwrap_or(0);
        Ok(self.local()?.changes_pending(mark)?)
    }

    pub(super) fn local(&mut self) -> Result<&Database, FleetError> {
        let db = match self.local.take() {
            Some(d) => d,
            None => Database::open_read_only(&self.db_path)?,
        };
        Ok(self.local.insert(db))
    }

    pub(super) fn client(&mut self) -> Result<&mut Client, FleetError> {
        if let Some(c) = self.client.take() {
            return Ok(self.client.insert(c));
        }
        let mut c = self.central.connect()?;
        let role: String = c.query_one("SELECT session_user::text", &[]).map_err(|e| self.central.err(&e))?.get(0);
        if role != self.station {
            return Err(FleetError::WrongRole { url: self.central.shown.clone(), role, station: self.station.clone() });
        }
        // One forwarder per station: the lock lives as long as this connection.
        let locked: bool = c
            .query_one("SELECT pg_try_advisory_lock(hashtextextended('cubeqc forwarder ' || $1, 0))", &[&self.station])
            .map_err(|e| self.central.err(&e))?
            .get(0);
        if !locked {
            return Err(FleetError::Busy { station: self.station.clone() });
        }
        let instance = self.local()?.instance()?;
        let counter = self.local()?.change_counter()?;
        let held = self.tokens()?.push_tokens()?;
        let central = self.central.clone();
        let accepted = continuation(&mut c, &central, &self.station, &instance, counter, &held, &mut |id| {
            self.local.as_ref().map(|d| d.cube_identity(id)).transpose().map(Option::flatten)
        })?;
        // The server holds the token of a push whose commit this database never heard of.
        if let Some(t) = accepted.token.as_deref().filter(|t| held.pending.as_deref() == Some(*t)) {
            self.tokens()?.commit_push_token(t)?;
        }
        // An adopted instance starts past what the central record holds under the earlier one.
        let start = self.local()?.adopted_start(&instance)?;
        self.instance = Some(instance);
        self.mark = Some(accepted.mark.max(start));
        self.token = accepted.token;
        self.last_slots = None;
        self.sent_criteria.clear();
        Ok(self.client.insert(c))
    }

    fn tokens(&mut self) -> Result<&mut Database, FleetError> {
        let db = match self.tokens.take() {
            Some(d) => d,
            None => Database::open(&self.db_path)?,
        };
        Ok(self.tokens.insert(db))
    }

    /// Sends one batch (or a heartbeat when nothing is new). On a server error the connection is
    /// dropped, to be made again by the next call.
    pub fn push_once(&mut self) -> Result<Pushed, FleetError> {
        let r = self.push_inner();
        if matches!(r, Err(FleetError::Server { .. } | FleetError::Conflict { .. } | FleetError::Instance { .. })) {
            self.client = None;
        }
        if matches!(r, Err(FleetError::Local(_))) {
            self.local = None;
            self.tokens = None;
        }
        r
    }

    pub(super) fn push_inner(&mut self) -> Result<Pushed, FleetError> {
        self.client()?;
        let mark = self.mark.unwrap_or(0);
        let instance = self.instance.clone().unwrap_or_default();
        let limit = self.batch;
        let local = self.local()?;
        let mut batch = local.changes_since(mark, limit)?;
        // Only this batch's ids are looked up: an adopted year holds millions of such rows.
        let elsewhere = local.elsewhere_in(&batch)?;
        let earlier = batch.split_elsewhere(&elsewhere.rows);
        let elsewhere_cubes = elsewhere.cubes;
        let slots = local.slot_counts()?;
        let pending_after = local.changes_pending(batch.up_to)?;
        let all_criteria = local.all_criteria()?;
        let box_criteria = local.current_criteria()?;
        let criteria: Vec<(String, usize, String)> =
            all_criteria.into_iter().filter(|(f, _, _)| !self.sent_criteria.contains(f)).collect();
        let last_cube =
            batch.cubes.iter().max_by_key(|c| c.id).map(|c| (c.id, format!("{} {}", c.label, c.loaded_utc)));
        let send_slots = self.last_slots.as_ref() != Some(&slots);
        let heartbeat_due = self.last_push.is_none_or(|t| t.elapsed() >= Duration::from_secs(5));
        let rows = batch.len() + earlier.values().map(SyncBatch::len).sum::<usize>();
        if rows == 0 && batch.up_to == mark && !send_slots && !heartbeat_due && criteria.is_empty() {
            return Ok(Pushed { rows: 0, pending: pending_after });
        }
        let station = self.station.clone();
        let central = self.central.clone();
        let e = |x: postgres::Error| central.err(&x);
        // The push's token is written here before it goes, and committed here after the server
        // committed it: whichever way a crash falls, the server holds one this database holds.
        let token = crate::station::db::new_push_token();
        self.tokens()?.set_pending_push_token(&token)?;
        let expected = self.token.clone();
        let client = self.client()?;
        let mut tx = client.transaction().map_err(e)?;
        for (fingerprint, categories, text) in &criteria {
            tx.execute(
                "INSERT INTO criteria (fingerprint, categories, text) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING",
                &[fingerprint, &(*categories as i32), text],
            )
            .map_err(e)?;
        }
        let ids = Ids { station: &station, instance: &instance, elsewhere_cubes: &elsewhere_cubes };
        write_batch(&mut tx, &central, &ids, &batch)?;
        for (held_by, rows) in &earlier {
            write_batch(&mut tx, &central, &Ids { instance: held_by, ..ids }, rows)?;
        }
        if send_slots {
            let st = tx
                .prepare(
                    "INSERT INTO slots (station, category, count, criteria) VALUES ($1, $2, $3, $4)
                     ON CONFLICT (station, category) DO UPDATE SET count = EXCLUDED.count, criteria = EXCLUDED.criteria",
                )
                .map_err(e)?;
            for (i, n) in slots.iter().enumerate() {
                tx.execute(&st, &[&station, &(i as i16 + 1), &(*n as i32), &box_criteria]).map_err(e)?;
            }
        }
        let pushed = tx.execute(
            "SELECT cubeqc_push($1, $2, $3, $4, $5, $6, $7, $8)",
            &[
                &instance,
                &expected,
                &token,
                &batch.up_to,
                &last_cube.as_ref().map(|c| c.0),
                &last_cube.as_ref().map(|c| c.1.clone()),
                &(pending_after as i64),
                &format!("cubeqc {}", crate::VERSION),
            ],
        );
        if let Err(x) = pushed {
            let refused =
                x.as_db_error().filter(|d| d.hint() == Some("cubeqc-refused")).map(|d| d.message().to_string());
            let Some(why) = refused else { return Err(e(x)) };
            // The batch is rolled back with the transaction; the counter is read only for the message.
            drop(tx);
            let counter = self.local()?.change_counter()?;
            return Err(FleetError::Instance {
                station: station.clone(),
                local: instance.clone(),
                counter,
                central: instance.clone(),
                mark,
                why,
            });
        }
        tx.commit().map_err(e)?;
        self.token = Some(token.clone());
        self.tokens()?.commit_push_token(&token)?;
        self.last_push = Some(Instant::now());
        self.mark = Some(batch.up_to);
        self.sent_criteria.extend(criteria.into_iter().map(|c| c.0));
        if send_slots {
            self.last_slots = Some(slots);
        }
        Ok(Pushed { rows, pending: pending_after })
    }

    /// Pushes until nothing is left (or `deadline`); Err when the server cannot be reached.
    pub fn sync(&mut self, deadline: Option<Instant>) -> Result<usize, FleetError> {
        let mut rows = 0;
        loop {
            let p = self.push_once()?;
            rows += p.rows;
            if p.pending == 0 || deadline.is_some_and(|d| Instant::now() >= d) {
                return Ok(rows);
            }
        }
    }
}

/// Whose rows a batch holds: the station, its database's instance, and the cubes the central
/// record holds under an earlier instance (a decision on one of those names that instance).
pub(super) struct Ids<'a> {
    pub station: &'a str,
    pub instance: &'a str,
    pub elsewhere_cubes: &'a std::collections::HashMap<i64, String>,
}

/// What the server answered at connect: where the record continues this database, and the push
/// token it holds for it.
pub(super) struct Accepted {
    pub mark: i64,
    pub token: Option<String>,
}

/// Where the central record continues this database, decided by the server before anything is
/// sent (`cubeqc_connect`): where it holds a push token for the instance, the database must hold
/// that token (committed, or pending from a push whose commit it never heard of); before tokens,
/// the database's own proof — its change counter reached the mark and the server's last cube of
/// the instance is this database's cube of that id. A station's first database is registered;
/// rows sent before instances existed are claimed by the database that continues them. Anything
/// else is refused, and the refusal recorded on the server: a database restored from a backup,
/// re-initialised, or a second machine with the station's name. `fleet adopt` continues it.
pub(super) fn continuation(
    c: &mut Client,
    central: &Central,
    station: &str,
    instance: &str,
    counter: i64,
    held: &crate::station::db::PushTokens,
    cube: &mut dyn FnMut(i64) -> Result<Option<(String, String)>, DbError>,
) -> Result<Accepted, FleetError> {
    let e = |x: postgres::Error| central.err(&x);
    let marks: Vec<(String, i64, Option<i64>, Option<String>)> = c
        .query("SELECT instance, last_seq, last_cube, last_cube_key FROM sync_state WHERE station = $1", &[&station])
        .map_err(e)?
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
        .collect();
    let mut proven = |mark: i64, last: &Option<i64>, key: &Option<String>| -> Result<Option<String>, FleetError> {
        if counter < mark {
            return Ok(Some(format!("its change counter ({counter}) is below the central mark ({mark})")));
        }
        if let (Some(id), Some(key)) = (last, key) {
            let here = cube(*id)?.map(|(label, loaded)| format!("{label} {loaded}"));
            if here.as_deref() != Some(key.as_str()) {
                return Ok(Some(format!(
                    "the central record's last cube from it, local id {id} ({key}), is {} here",
                    here.map(|h| format!("another cube ({h})")).unwrap_or_else(|| "missing".into())
                )));
            }
        }
        Ok(None)
    };
    let proof = match marks.iter().find(|m| m.0 == instance) {
        Some((_, mark, last, key)) => proven(*mark, last, key)?,
        None => match marks.as_slice() {
            [(legacy, mark, last, key)] if legacy.is_empty() => proven(*mark, last, key)?,
            _ => None,
        },
    };
    let r = c
        .query_one(
            "SELECT accepted, mark, token, central_instance, why FROM cubeqc_connect($1, $2, $3, $4)",
            &[&instance, &held.committed, &held.pending, &proof],
        )
        .map_err(e)?;
    let (accepted, mark, token, central_instance, why): (bool, Option<i64>, Option<String>, String, Option<String>) =
        (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4));
    if accepted {
        return Ok(Accepted { mark: mark.unwrap_or(0), token });
    }
    Err(FleetError::Instance {
        station: station.to_string(),
        local: instance.to_string(),
        counter,
        central: central_instance,
        mark: mark.unwrap_or(0),
        why: why.unwrap_or_default(),
    })
}

/// Upserts one batch of a station's rows (a cube's faces are replaced with the cube). Decisions,
/// events and second looks are rows of their own: a row sent again is the same row, updated.
pub(super) fn write_batch(
    tx: &mut postgres::Transaction,
    central: &Central,
    ids: &Ids,
    b: &SyncBatch,
) -> Result<(), FleetError> {
    let (station, instance) = (ids.station, ids.instance);
    let e = |x: postgres::Error| central.err(&x);
    // The instance a named cube is held under: an earlier one for a cube of the adopted history.
    let cube_instance = |cube: i64| ids.elsewhere_cubes.get(&cube).map(String::as_str).unwrap_or(instance);
    let runs = tx
        .prepare(
            "INSERT INTO runs (station, instance, local_id, started, ended, status, mode, software, owner, config)
         VALUES ($1, $2, $3, ($4::text)::timestamptz, ($5::text)::timestamptz, $6, $7, $8, $9, $10)
         ON CONFLICT (station, instance, local_id) DO UPDATE SET ended = EXCLUDED.ended, status = EXCLUDED.status,
           owner = EXCLUDED.owner
         WHERE runs.started = EXCLUDED.started
         RETURNING local_id",
        )
        .map_err(e)?;
    for r in &b.runs {
        let back = tx
            .query(
                &runs,
                &[
                    &station,
                    &instance,
                    &r.id,
                    &r.started_utc,
                    &r.ended_utc,
                    &r.status.as_str(),
                    &r.mode,
                    &r.software,
                    &r.owner,
                    &r.config,
                ],
            )
            .map_err(e)?;
        matched(
            tx,
            central,
            ids,
            "runs",
            &[r.id],
            &back,
            "to_char(started AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"')",
            &|_| format!("started {}", r.started_utc),
        )?;
    }
    if !b.cubes.is_empty() {
        write_cubes(tx, central, ids, &b.cubes)?;
    }
    if !b.decisions.is_empty() {
        let d = &b.decisions;
        let cube_instance: Vec<&str> = d.iter().map(|d| cube_instance(d.cube)).collect();
        let back = tx.query(
            "INSERT INTO decisions (station, instance, local_id, cube_local_id, cube_instance, utc, by_user, decision, note)
             SELECT $1, $2, id, cube, cube_instance, utc::timestamptz, by_user, decision, note
             FROM unnest($3::bigint[], $4::bigint[], $5::text[], $6::text[], $7::text[], $8::text[], $9::text[])
               AS u(id, cube, cube_instance, utc, by_user, decision, note)
             ON CONFLICT (station, instance, local_id) DO UPDATE SET decision = EXCLUDED.decision, note = EXCLUDED.note
             WHERE decisions.utc = EXCLUDED.utc AND decisions.by_user = EXCLUDED.by_user
               AND decisions.cube_local_id = EXCLUDED.cube_local_id
             RETURNING local_id",
            &[
                &station,
                &instance,
                &d.iter().map(|d| d.id).collect::<Vec<_>>(),
                &d.iter().map(|d| d.cube).collect::<Vec<_>>(),
                &cube_instance,
                &d.iter().map(|d| d.utc.as_str()).collect::<Vec<_>>(),
                &d.iter().map(|d| d.user.as_str()).collect::<Vec<_>>(),
                &d.iter().map(|d| d.decision.as_str()).collect::<Vec<_>>(),
                &d.iter().map(|d| d.note.as_str()).collect::<Vec<_>>(),
            ],
        ).map_err(e)?;
        let sent: Vec<i64> = d.iter().map(|d| d.id).collect();
        matched(
            tx,
            central,
            ids,
            "decisions",
            &sent,
            &back,
            "'on cube ' || cube_local_id || ' at ' || utc || ' by ' || by_user",
            &|id| {
                d.iter()
                    .find(|d| d.id == id)
                    .map(|d| format!("on cube {} at {} by {}", d.cube, d.utc, d.user))
                    .unwrap_or_default()
            },
        )?;
    }
    if !b.events.is_empty() {
        let v = &b.events;
        let back = tx
            .query(
                "INSERT INTO events (station, instance, local_id, run_local_id, utc, station_ms, kind, text)
             SELECT $1, $2, id, run, utc::timestamptz, ms, kind, text
             FROM unnest($3::bigint[], $4::bigint[], $5::text[], $6::bigint[], $7::text[], $8::text[])
               AS u(id, run, utc, ms, kind, text)
             ON CONFLICT (station, instance, local_id) DO UPDATE SET text = EXCLUDED.text
             WHERE events.utc = EXCLUDED.utc AND events.station_ms = EXCLUDED.station_ms AND events.kind = EXCLUDED.kind
             RETURNING local_id",
                &[
                    &station,
                    &instance,
                    &v.iter().map(|e| e.id).collect::<Vec<_>>(),
                    &v.iter().map(|e| e.run).collect::<Vec<_>>(),
                    &v.iter().map(|e| e.utc.as_str()).collect::<Vec<_>>(),
                    &v.iter().map(|e| e.station_ms).collect::<Vec<_>>(),
                    &v.iter().map(|e| e.kind.as_str()).collect::<Vec<_>>(),
                    &v.iter().map(|e| e.text.as_str()).collect::<Vec<_>>(),
                ],
            )
            .map_err(e)?;
        let sent: Vec<i64> = v.iter().map(|x| x.id).collect();
        matched(tx, central, ids, "events", &sent, &back, "kind || ' at ' || utc", &|id| {
            v.iter().find(|x| x.id == id).map(|x| format!("{} at {}", x.kind, x.utc)).unwrap_or_default()
        })?;
    }
    if !b.remeasurements.is_empty() {
        let m = &b.remeasurements;
        let back = tx
            .query(
                "INSERT INTO remeasurements (station, instance, local_id, cube_local_id, cube_instance, queued, queued_by,
               measured, verdict, reasons, new_cube_local_id, new_cube_instance)
             SELECT $1, $2, id, cube, cube_instance, queued::timestamptz, queued_by, measured::timestamptz, verdict,
               reasons, new_cube, new_cube_instance
             FROM unnest($3::bigint[], $4::bigint[], $5::text[], $6::text[], $7::text[], $8::text[], $9::text[],
               $10::bigint[], $11::text[], $12::text[])
               AS u(id, cube, queued, queued_by, measured, verdict, reasons, new_cube, cube_instance, new_cube_instance)
             ON CONFLICT (station, instance, local_id) DO UPDATE SET measured = EXCLUDED.measured,
               verdict = EXCLUDED.verdict, reasons = EXCLUDED.reasons, new_cube_local_id = EXCLUDED.new_cube_local_id,
               cube_instance = EXCLUDED.cube_instance, new_cube_instance = EXCLUDED.new_cube_instance
             WHERE remeasurements.queued = EXCLUDED.queued AND remeasurements.queued_by = EXCLUDED.queued_by
               AND remeasurements.cube_local_id = EXCLUDED.cube_local_id
             RETURNING local_id",
                &[
                    &station,
                    &instance,
                    &m.iter().map(|m| m.id).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.cube).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.queued_utc.as_str()).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.queued_by.as_str()).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.measured_utc.clone()).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.verdict.map(|v| v.as_str().to_string())).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.reasons.clone()).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.new_cube).collect::<Vec<_>>(),
                    &m.iter().map(|m| cube_instance(m.cube)).collect::<Vec<_>>(),
                    &m.iter().map(|m| m.new_cube.map(cube_instance)).collect::<Vec<_>>(),
                ],
            )
            .map_err(e)?;
        let sent: Vec<i64> = m.iter().map(|x| x.id).collect();
        matched(
            tx,
            central,
            ids,
            "remeasurements",
            &sent,
            &back,
            "'cube ' || cube_local_id || ' queued ' || queued || ' by ' || queued_by",
            &|id| {
                m.iter()
                    .find(|x| x.id == id)
                    .map(|x| format!("cube {} queued {} by {}", x.cube, x.queued_utc, x.queued_by))
                    .unwrap_or_default()
            },
        )?;
    }
    Ok(())
}

/// Every row an upsert sent came back: one that did not is a row of another history that the
/// server holds under the same (station, instance, local id) — the push fails, naming it, and
/// the transaction (the whole batch) is rolled back by the caller.
#[allow(clippy::too_many_arguments)]
fn matched(
    tx: &mut postgres::Transaction,
    central: &Central,
    ids: &Ids,
    table: &'static str,
    sent: &[i64],
    back: &[postgres::Row],
    central_key: &str,
    here: &dyn Fn(i64) -> String,
) -> Result<(), FleetError> {
    let got: std::collections::HashSet<i64> = back.iter().map(|r| r.get(0)).collect();
    let Some(&id) = sent.iter().find(|i| !got.contains(i)) else { return Ok(()) };
    let there: Option<String> = tx
        .query_opt(
            &format!(
                "SELECT ({central_key})::text FROM {table} WHERE station = $1 AND instance = $2 AND local_id = $3"
            ),
            &[&ids.station, &ids.instance, &id],
        )
        .map_err(|x| central.err(&x))?
        .map(|r| r.get(0));
    Err(FleetError::Conflict {
        station: ids.station.to_string(),
        instance: ids.instance.to_string(),
        table,
        id,
        central: there.unwrap_or_else(|| "(none)".into()),
        here: here(id),
    })
}

/// Upserts a batch's cubes and replaces their faces: one statement per table, each column sent
/// as an array (a round trip per batch, not per row: a year's backlog is 14 M rows).
fn write_cubes(
    tx: &mut postgres::Transaction,
    central: &Central,
    ids: &Ids,
    cubes: &[crate::station::db::SyncCube],
) -> Result<(), FleetError> {
    let (station, instance) = (ids.station, ids.instance);
    let e = |x: postgres::Error| central.err(&x);
    let col = |f: &dyn Fn(&crate::station::db::SyncCube) -> Option<String>| cubes.iter().map(f).collect::<Vec<_>>();
    let local_ids: Vec<i64> = cubes.iter().map(|c| c.id).collect();
    let back = tx.query(
        "INSERT INTO cubes (station, instance, local_id, run_local_id, label, seq, platform, tag, state, verdict, reasons,
           category, z_face, no_roll, destination, destination_reason, note, loaded, classified, sorted,
           criteria, effective_verdict, superseded, uid)
         SELECT $1, $2, id, run, label, seq, platform, tag, state, verdict, reasons, category, z_face, no_roll,
           destination, detour, note, loaded::timestamptz, classified::timestamptz, sorted::timestamptz,
           criteria, effective, superseded, uid
         FROM unnest($3::bigint[], $4::bigint[], $5::text[], $6::bigint[], $7::smallint[], $8::text[], $9::text[],
           $10::text[], $11::text[], $12::smallint[], $13::smallint[], $14::boolean[], $15::text[], $16::text[],
           $17::text[], $18::text[], $19::text[], $20::text[], $21::text[], $22::text[], $23::boolean[], $24::text[])
           AS u(id, run, label, seq, platform, tag, state, verdict, reasons, category, z_face, no_roll,
             destination, detour, note, loaded, classified, sorted, criteria, effective, superseded, uid)
         ON CONFLICT (station, instance, local_id) DO UPDATE SET state = EXCLUDED.state, verdict = EXCLUDED.verdict,
           reasons = EXCLUDED.reasons, category = EXCLUDED.category, z_face = EXCLUDED.z_face,
           no_roll = EXCLUDED.no_roll, destination = EXCLUDED.destination,
           destination_reason = EXCLUDED.destination_reason, note = EXCLUDED.note,
           classified = EXCLUDED.classified, sorted = EXCLUDED.sorted, criteria = EXCLUDED.criteria,
           effective_verdict = EXCLUDED.effective_verdict, superseded = EXCLUDED.superseded, uid = EXCLUDED.uid
         WHERE cubes.uid = EXCLUDED.uid
            OR (cubes.uid IS NULL AND cubes.label = EXCLUDED.label AND cubes.loaded = EXCLUDED.loaded)
         RETURNING local_id",
        &[
            &station,
            &instance,
            &local_ids,
            &cubes.iter().map(|c| c.run).collect::<Vec<_>>(),
            &cubes.iter().map(|c| c.label.as_str()).collect::<Vec<_>>(),
            &cubes.iter().map(|c| c.seq).collect::<Vec<_>>(),
            &cubes.iter().map(|c| c.platform as i16).collect::<Vec<_>>(),
            &col(&|c| c.tag.clone()),
            &cubes.iter().map(|c| c.state.as_str()).collect::<Vec<_>>(),
            &col(&|c| c.verdict.map(|v| v.as_str().to_string())),
            &col(&|c| c.reasons.clone()),
            &cubes.iter().map(|c| c.category.map(i16::from)).collect::<Vec<_>>(),
            &cubes.iter().map(|c| c.z_face.map(i16::from)).collect::<Vec<_>>(),
            &cubes.iter().map(|c| c.no_roll).collect::<Vec<_>>(),
            &col(&|c| c.destination.map(|d| d.to_string())),
            &col(&|c| c.detour.map(|d| d.as_str().to_string())),
            &col(&|c| c.note.clone()),
            &cubes.iter().map(|c| c.loaded_utc.as_str()).collect::<Vec<_>>(),
            &col(&|c| c.classified_utc.clone()),
            &col(&|c| c.sorted_utc.clone()),
            &col(&|c| c.criteria.clone()),
            &col(&|c| c.effective_verdict.map(|v| v.as_str().to_string())),
            &cubes.iter().map(|c| c.superseded).collect::<Vec<_>>(),
            &cubes.iter().map(|c| c.uid.as_str()).collect::<Vec<_>>(),
        ],
    ).map_err(e)?;
    matched(
        tx,
        central,
        ids,
        "cubes",
        &local_ids,
        &back,
        "label || ' loaded ' || loaded || ' uid ' || coalesce(uid, '-')",
        &|id| {
            cubes
                .iter()
                .find(|c| c.id == id)
                .map(|c| format!("{} loaded {} uid {}", c.label, c.loaded_utc, c.uid))
                .unwrap_or_default()
        },
    )?;
    tx.execute(
        "DELETE FROM faces WHERE station = $1 AND instance = $2 AND cube_local_id = ANY($3)",
        &[&station, &instance, &local_ids],
    )
    .map_err(e)?;
    let faces: Vec<(i64, &crate::station::db::FaceRow)> =
        cubes.iter().flat_map(|c| c.faces.iter().map(move |f| (c.id, f))).collect();
    if faces.is_empty() {
        return Ok(());
    }
    let v = |i: usize| faces.iter().map(|(_, f)| f.values_mm.map(|q| q[i])).collect::<Vec<_>>();
    let r = |i: usize| faces.iter().map(|(_, f)| f.raw_mm.map(|q| q[i])).collect::<Vec<_>>();
    tx.execute(
        "INSERT INTO faces (station, instance, cube_local_id, camera, face, platform, orientation, status, reason,
           x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm,
           p_bump, hole_d_mm, tilt_rad)
         SELECT $1, $2, u.* FROM unnest($3::bigint[], $4::smallint[], $5::smallint[], $6::smallint[], $7::smallint[],
           $8::text[], $9::text[], $10::float8[], $11::float8[], $12::float8[], $13::float8[], $14::float8[],
           $15::float8[], $16::float8[], $17::float8[], $18::float8[], $19::float8[], $20::float8[]) AS u",
        &[
            &station,
            &instance,
            &faces.iter().map(|(id, _)| *id).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.camera as i16).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| i16::from(f.face)).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.platform as i16).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.orientation.map(i16::from)).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.status.as_str()).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.reason.as_str()).collect::<Vec<_>>(),
            &v(0),
            &v(1),
            &v(2),
            &v(3),
            &r(0),
            &r(1),
            &r(2),
            &r(3),
            &faces.iter().map(|(_, f)| f.p_bump).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.hole_d_mm).collect::<Vec<_>>(),
            &faces.iter().map(|(_, f)| f.tilt_rad).collect::<Vec<_>>(),
        ],
    )
    .map_err(e)?;
    Ok(())
}

/// What the replication thread reports.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReplicationStatus {
    pub pending: u64,
    pub connected: bool,
    pub rows_sent: u64,
    pub last_error: Option<String>,
    /// The largest pending count seen (the queue during an outage).
    pub max_pending: u64,
    /// The server refuses this database (restored, copied, re-initialised): the refusal, until
    /// a lead adopts it. The thread then tries only every few minutes.
    pub refused: Option<String>,
    /// The central schema is not this software's: the thread stopped (until a restart).
    pub halted: Option<String>,
}

/// Waits between attempts: after a refusal this long at first, then twice as long up to
/// [`REFUSED_BACKOFF_MAX`] (a refused database stays refused until a lead acts).
pub const REFUSED_BACKOFF: Duration = Duration::from_secs(60);
pub const REFUSED_BACKOFF_MAX: Duration = Duration::from_secs(600);

/// A stop request that wakes a waiting thread at once.
#[derive(Default)]
struct StopSignal {
    stopped: Mutex<bool>,
    changed: std::sync::Condvar,
}

impl StopSignal {
    fn stop(&self) {
        *self.stopped.lock().unwrap_or_else(|p| p.into_inner()) = true;
        self.changed.notify_all();
    }

    fn is_stopped(&self) -> bool {
        *self.stopped.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits `d` or until stopped; true when stopped.
    fn wait(&self, d: Duration) -> bool {
        let g = self.stopped.lock().unwrap_or_else(|p| p.into_inner());
        let (g, _) = self.changed.wait_timeout_while(g, d, |s| !*s).unwrap_or_else(|p| p.into_inner());
        *g
    }
}

/// The `central-replicator` thread of a station.
pub struct Replication {
    status: Arc<Mutex<ReplicationStatus>>,
    stop: Arc<StopSignal>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Replication {
    /// Starts forwarding `db_path`'s committed rows. Backs off from 0.2 s to 2 s while the server
    /// cannot be reached, from one minute to ten while it refuses this database, and stops on a
    /// central schema of another version.
    pub fn start(mut forwarder: Forwarder) -> std::io::Result<Self> {
        let status = Arc::new(Mutex::new(ReplicationStatus::default()));
        let stop = Arc::new(StopSignal::default());
        let (st, sp) = (status.clone(), stop.clone());
        let thread = std::thread::Builder::new().name("central-replicator".into()).spawn(move || {
            let mut backoff = Duration::from_millis(200);
            let mut refused_backoff = REFUSED_BACKOFF;
            let mut stop_deadline: Option<Instant> = None;
            loop {
                if sp.is_stopped() && stop_deadline.is_none() {
                    // A last chance to send what the run committed.
                    stop_deadline = Some(Instant::now() + Duration::from_secs(3));
                }
                let r = forwarder.push_once();
                let pending = forwarder.pending().ok();
                let mut s = st.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(p) = pending {
                    s.pending = p;
                    s.max_pending = s.max_pending.max(p);
                }
                let wait = match &r {
                    Ok(p) => {
                        s.connected = true;
                        s.rows_sent += p.rows as u64;
                        s.last_error = None;
                        s.refused = None;
                        backoff = Duration::from_millis(200);
                        refused_backoff = REFUSED_BACKOFF;
                        (p.pending == 0).then_some(Duration::from_millis(200))
                    }
                    Err(e) => {
                        s.connected = false;
                        s.last_error = Some(e.to_string());
                        if e.is_schema() {
                            s.halted = Some(e.to_string());
                            break;
                        }
                        if matches!(e, FleetError::Instance { .. }) {
                            s.refused = Some(e.to_string());
                            let w = refused_backoff;
                            refused_backoff = (refused_backoff * 2).min(REFUSED_BACKOFF_MAX);
                            Some(w)
                        } else {
                            let w = backoff;
                            backoff = (backoff * 2).min(Duration::from_secs(2));
                            Some(w)
                        }
                    }
                };
                let done = s.pending == 0 || s.refused.is_some();
                drop(s);
                if let Some(d) = stop_deadline {
                    if done || Instant::now() >= d {
                        break;
                    }
                }
                match wait {
                    // Stopping: the last attempts, paced.
                    Some(w) if stop_deadline.is_some() => std::thread::sleep(w.min(Duration::from_millis(200))),
                    // A stop wakes the wait at once (for the last attempt above).
                    Some(w) => {
                        sp.wait(w);
                    }
                    None => {}
                }
            }
        })?;
        Ok(Self { status, stop, thread: Some(thread) })
    }

    pub fn status(&self) -> ReplicationStatus {
        self.status.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Stops after a last attempt (up to 3 s) to send what is pending; returns the final status.
    pub fn finish(mut self) -> ReplicationStatus {
        self.stop.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.status()
    }
}

impl Drop for Replication {
    fn drop(&mut self) {
        self.stop.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
