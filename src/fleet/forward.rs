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
        let mark: Option<i64> = c
            .query_opt("SELECT last_seq FROM sync_state WHERE station = $1", &[&self.station])
            .map_err(|e| self.central.err(&e))?
            .map(|r| r.get(0));
        self.mark = Some(mark.unwrap_or(0));
        self.last_slots = None;
        Ok(self.client.insert(c))
    }

    /// Sends one batch (or a heartbeat when nothing is new). On a server error the connection is
    /// dropped, to be made again by the next call.
    pub fn push_once(&mut self) -> Result<Pushed, FleetError> {
        let r = self.push_inner();
        if matches!(r, Err(FleetError::Server { .. })) {
            self.client = None;
        }
        if matches!(r, Err(FleetError::Local(_))) {
            self.local = None;
        }
        r
    }

    pub(super) fn push_inner(&mut self) -> Result<Pushed, FleetError> {
        self.client()?;
        let mark = self.mark.unwrap_or(0);
        let limit = self.batch;
        let batch = self.local()?.changes_since(mark, limit)?;
        let slots = self.local()?.slot_counts()?;
        let pending_after = self.local()?.changes_pending(batch.up_to)?;
        let send_slots = self.last_slots.as_ref() != Some(&slots);
        let heartbeat_due = self.last_push.is_none_or(|t| t.elapsed() >= Duration::from_secs(5));
        if batch.is_empty() && !send_slots && !heartbeat_due {
            return Ok(Pushed { rows: 0, pending: pending_after });
        }
        let station = self.station.clone();
        let central = self.central.clone();
        let e = |x: postgres::Error| central.err(&x);
        let client = self.client()?;
        let mut tx = client.transaction().map_err(e)?;
        write_batch(&mut tx, &station, &batch).map_err(e)?;
        if send_slots {
            let st = tx
                .prepare(
                    "INSERT INTO slots (station, category, count) VALUES ($1, $2, $3)
                     ON CONFLICT (station, category) DO UPDATE SET count = EXCLUDED.count",
                )
                .map_err(e)?;
            for (i, n) in slots.iter().enumerate() {
                tx.execute(&st, &[&station, &(i as i16 + 1), &(*n as i32)]).map_err(e)?;
            }
        }
        tx.execute(
            "INSERT INTO sync_state (station, last_seq) VALUES ($1, $2)
             ON CONFLICT (station) DO UPDATE SET last_seq = GREATEST(sync_state.last_seq, EXCLUDED.last_seq)",
            &[&station, &batch.up_to],
        )
        .map_err(e)?;
        tx.execute(
            "INSERT INTO stations (name, last_seen, pending, software) VALUES ($1, now(), $2, $3)
             ON CONFLICT (name) DO UPDATE SET last_seen = now(), pending = EXCLUDED.pending, software = EXCLUDED.software",
            &[&station, &(pending_after as i64), &format!("cubeqc {}", crate::VERSION)],
        )
        .map_err(e)?;
        tx.commit().map_err(e)?;
        self.last_push = Some(Instant::now());
        self.mark = Some(batch.up_to);
        if send_slots {
            self.last_slots = Some(slots);
        }
        Ok(Pushed { rows: batch.len(), pending: pending_after })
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

/// Upserts one batch of a station's rows (a cube's faces are replaced with the cube).
pub(super) fn write_batch(tx: &mut postgres::Transaction, station: &str, b: &SyncBatch) -> Result<(), postgres::Error> {
    let runs = tx.prepare(
        "INSERT INTO runs (station, local_id, started, ended, status, mode, software, owner, config)
         VALUES ($1, $2, ($3::text)::timestamptz, ($4::text)::timestamptz, $5, $6, $7, $8, $9)
         ON CONFLICT (station, local_id) DO UPDATE SET ended = EXCLUDED.ended, status = EXCLUDED.status,
           owner = EXCLUDED.owner",
    )?;
    for r in &b.runs {
        tx.execute(
            &runs,
            &[
                &station,
                &r.id,
                &r.started_utc,
                &r.ended_utc,
                &r.status.as_str(),
                &r.mode,
                &r.software,
                &r.owner,
                &r.config,
            ],
        )?;
    }
    if !b.cubes.is_empty() {
        write_cubes(tx, station, &b.cubes)?;
    }
    if !b.decisions.is_empty() {
        let d = &b.decisions;
        tx.execute(
            "INSERT INTO decisions (station, local_id, cube_local_id, utc, by_user, decision, note)
             SELECT $1, id, cube, utc::timestamptz, by_user, decision, note
             FROM unnest($2::bigint[], $3::bigint[], $4::text[], $5::text[], $6::text[], $7::text[])
               AS u(id, cube, utc, by_user, decision, note)
             ON CONFLICT (station, local_id) DO NOTHING",
            &[
                &station,
                &d.iter().map(|d| d.id).collect::<Vec<_>>(),
                &d.iter().map(|d| d.cube).collect::<Vec<_>>(),
                &d.iter().map(|d| d.utc.as_str()).collect::<Vec<_>>(),
                &d.iter().map(|d| d.user.as_str()).collect::<Vec<_>>(),
                &d.iter().map(|d| d.decision.as_str()).collect::<Vec<_>>(),
                &d.iter().map(|d| d.note.as_str()).collect::<Vec<_>>(),
            ],
        )?;
    }
    if !b.events.is_empty() {
        let v = &b.events;
        tx.execute(
            "INSERT INTO events (station, local_id, run_local_id, utc, station_ms, kind, text)
             SELECT $1, id, run, utc::timestamptz, ms, kind, text
             FROM unnest($2::bigint[], $3::bigint[], $4::text[], $5::bigint[], $6::text[], $7::text[])
               AS u(id, run, utc, ms, kind, text)
             ON CONFLICT (station, local_id) DO NOTHING",
            &[
                &station,
                &v.iter().map(|e| e.id).collect::<Vec<_>>(),
                &v.iter().map(|e| e.run).collect::<Vec<_>>(),
                &v.iter().map(|e| e.utc.as_str()).collect::<Vec<_>>(),
                &v.iter().map(|e| e.station_ms).collect::<Vec<_>>(),
                &v.iter().map(|e| e.kind.as_str()).collect::<Vec<_>>(),
                &v.iter().map(|e| e.text.as_str()).collect::<Vec<_>>(),
            ],
        )?;
    }
    Ok(())
}

/// Upserts a batch's cubes and replaces their faces: one statement per table, each column sent
/// as an array (a round trip per batch, not per row: a year's backlog is 14 M rows).
fn write_cubes(
    tx: &mut postgres::Transaction,
    station: &str,
    cubes: &[crate::station::db::SyncCube],
) -> Result<(), postgres::Error> {
    let col = |f: &dyn Fn(&crate::station::db::SyncCube) -> Option<String>| cubes.iter().map(f).collect::<Vec<_>>();
    let ids: Vec<i64> = cubes.iter().map(|c| c.id).collect();
    tx.execute(
        "INSERT INTO cubes (station, local_id, run_local_id, label, seq, platform, tag, state, verdict, reasons,
           category, z_face, no_roll, destination, destination_reason, note, loaded, classified, sorted)
         SELECT $1, id, run, label, seq, platform, tag, state, verdict, reasons, category, z_face, no_roll,
           destination, detour, note, loaded::timestamptz, classified::timestamptz, sorted::timestamptz
         FROM unnest($2::bigint[], $3::bigint[], $4::text[], $5::bigint[], $6::smallint[], $7::text[], $8::text[],
           $9::text[], $10::text[], $11::smallint[], $12::smallint[], $13::boolean[], $14::text[], $15::text[],
           $16::text[], $17::text[], $18::text[], $19::text[])
           AS u(id, run, label, seq, platform, tag, state, verdict, reasons, category, z_face, no_roll,
             destination, detour, note, loaded, classified, sorted)
         ON CONFLICT (station, local_id) DO UPDATE SET state = EXCLUDED.state, verdict = EXCLUDED.verdict,
           reasons = EXCLUDED.reasons, category = EXCLUDED.category, z_face = EXCLUDED.z_face,
           no_roll = EXCLUDED.no_roll, destination = EXCLUDED.destination,
           destination_reason = EXCLUDED.destination_reason, note = EXCLUDED.note,
           classified = EXCLUDED.classified, sorted = EXCLUDED.sorted",
        &[
            &station,
            &ids,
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
        ],
    )?;
    tx.execute("DELETE FROM faces WHERE station = $1 AND cube_local_id = ANY($2)", &[&station, &ids])?;
    let faces: Vec<(i64, &crate::station::db::FaceRow)> =
        cubes.iter().flat_map(|c| c.faces.iter().map(move |f| (c.id, f))).collect();
    if faces.is_empty() {
        return Ok(());
    }
    let v = |i: usize| faces.iter().map(|(_, f)| f.values_mm.map(|q| q[i])).collect::<Vec<_>>();
    let r = |i: usize| faces.iter().map(|(_, f)| f.raw_mm.map(|q| q[i])).collect::<Vec<_>>();
    tx.execute(
        "INSERT INTO faces (station, cube_local_id, camera, face, platform, orientation, status, reason,
           x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm,
           p_bump, hole_d_mm, tilt_rad)
         SELECT $1, u.* FROM unnest($2::bigint[], $3::smallint[], $4::smallint[], $5::smallint[], $6::smallint[],
           $7::text[], $8::text[], $9::float8[], $10::float8[], $11::float8[], $12::float8[], $13::float8[],
           $14::float8[], $15::float8[], $16::float8[], $17::float8[], $18::float8[], $19::float8[]) AS u",
        &[
            &station,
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
    )?;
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
}

/// The `central-replicator` thread of a station.
pub struct Replication {
    status: Arc<Mutex<ReplicationStatus>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Replication {
    /// Starts forwarding `db_path`'s committed rows. Backs off from 0.2 s to 2 s while the server
    /// cannot be reached.
    pub fn start(mut forwarder: Forwarder) -> std::io::Result<Self> {
        let status = Arc::new(Mutex::new(ReplicationStatus::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (st, sp) = (status.clone(), stop.clone());
        let thread = std::thread::Builder::new().name("central-replicator".into()).spawn(move || {
            let mut backoff = Duration::from_millis(200);
            let mut stop_deadline: Option<Instant> = None;
            loop {
                if sp.load(Ordering::SeqCst) && stop_deadline.is_none() {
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
                let idle = match &r {
                    Ok(p) => {
                        s.connected = true;
                        s.rows_sent += p.rows as u64;
                        s.last_error = None;
                        backoff = Duration::from_millis(200);
                        p.pending == 0
                    }
                    Err(e) => {
                        s.connected = false;
                        s.last_error = Some(e.to_string());
                        true
                    }
                };
                let done = s.pending == 0;
                drop(s);
                if let Some(d) = stop_deadline {
                    if done || Instant::now() >= d {
                        break;
                    }
                }
                if r.is_err() {
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                } else if idle {
                    std::thread::sleep(Duration::from_millis(200));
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
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.status()
    }
}

impl Drop for Replication {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
