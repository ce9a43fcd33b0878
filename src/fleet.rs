//! Many stations, one record: each station keeps writing its own SQLite database inside the cycle,
//! and a replication thread (`central-replicator`) forwards what it committed to a central
//! PostgreSQL server — in order, in batches, with idempotent upserts keyed by (station, local id),
//! so that a retry never duplicates a row. The cycle never waits for it: when the server cannot be
//! reached the thread backs off and tries again, and the number of rows still to send is shown.
//!
//! Change tracking: every row of `runs`, `cubes`, `decisions` and `events` carries a `change_seq`
//! from one counter, set by triggers in the same transaction that writes the row (SQLite has one
//! writer at a time, so sequence order is commit order). The central `sync_state` holds, per
//! station, the last sequence number it has; a batch and its new mark commit in one central
//! transaction. A cube's faces travel with the cube; slot counts travel as a snapshot.
//!
//! Least privilege: `cubeqc fleet init` makes a login role per station, member of
//! `cubeqc_station`, that may insert and update only rows whose `station` is its own name
//! (row-level security), and `cubeqc_reader`, which may read everything. Passwords come from the URL
//! or a `PGPASSFILE`-style file and are never printed: URLs are shown without them.

use crate::classify::{FaceRecord, Verdict};
use crate::station::db::{Database, DbError, SyncBatch};
use crate::station::{CubeState, Destination};
use postgres::{Client, NoTls};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum FleetError {
    #[error("central database {url}: {message}")]
    Server { url: String, message: String },
    #[error("central database URL {0:?}: not a postgres://user[:password]@host[:port]/database URL")]
    Url(String),
    #[error("{path}: {message}")]
    PassFile { path: String, message: String },
    #[error(
        "central database {url}: role {role} writes only rows of station {role}, but this station is {station}: \
         connect as {station} (or give the station the name of its role)"
    )]
    WrongRole { url: String, role: String, station: String },
    #[error("station name {0:?}: use letters, digits, '-' and '_' (it is also the station's database role)")]
    StationName(String),
    #[error("central database: {what}")]
    Data { what: String },
    #[error(transparent)]
    Local(#[from] DbError),
}

/// A station's name: also its PostgreSQL role, so it must be a plain identifier.
pub fn check_station_name(name: &str) -> Result<(), FleetError> {
    let ok = !name.is_empty()
        && name.len() <= 48
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        && name.chars().next().is_some_and(|c| c.is_ascii_alphabetic());
    if ok {
        Ok(())
    } else {
        Err(FleetError::StationName(name.to_string()))
    }
}

/// Where the central database is, with its credentials (never displayed).
#[derive(Clone)]
pub struct Central {
    config: postgres::Config,
    /// The URL without its password, for messages.
    pub shown: String,
    pub user: String,
}

impl std::fmt::Debug for Central {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.shown)
    }
}

/// `postgres://user[:password]@host[:port]/database[?...]`, split by hand so that the password is
/// known to be there or not (for the pass file) and never ends up in a message.
fn split_url(url: &str) -> Option<(String, Option<String>, String, u16, String)> {
    let rest = url.strip_prefix("postgres://").or_else(|| url.strip_prefix("postgresql://"))?;
    let (auth, hostpart) = rest.rsplit_once('@')?;
    let (user, password) = match auth.split_once(':') {
        Some((u, p)) => (u.to_string(), Some(p.to_string())),
        None => (auth.to_string(), None),
    };
    let (hostport, db) = hostpart.split_once('/')?;
    let db = db.split('?').next().unwrap_or("").to_string();
    let (host, port) = match hostport.rsplit_once(':') {
        Some((h, p)) => (h.to_string(), p.parse().ok()?),
        None => (hostport.to_string(), 5432),
    };
    (!user.is_empty() && !host.is_empty() && !db.is_empty()).then_some((user, password, host, port, db))
}

/// The password for (host, port, database, user) from a `PGPASSFILE`-style file
/// (`host:port:database:user:password`, `*` matches anything, `#` starts a comment).
fn password_from_file(path: &Path, host: &str, port: u16, db: &str, user: &str) -> Result<Option<String>, FleetError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| FleetError::PassFile { path: path.display().to_string(), message: e.to_string() })?;
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')) {
        let f: Vec<&str> = line.splitn(5, ':').collect();
        if f.len() != 5 {
            return Err(FleetError::PassFile {
                path: path.display().to_string(),
                message: "a line is host:port:database:user:password".into(),
            });
        }
        let port = port.to_string();
        let m = |pat: &str, v: &str| pat == "*" || pat == v;
        if m(f[0], host) && m(f[1], &port) && m(f[2], db) && m(f[3], user) {
            return Ok(Some(f[4].to_string()));
        }
    }
    Ok(None)
}

impl Central {
    /// From a URL; without a password in it, the pass file (`passfile`, else `$PGPASSFILE`)
    /// supplies one when it has a matching line.
    pub fn parse(url: &str, passfile: Option<&Path>) -> Result<Self, FleetError> {
        let (user, password, host, port, db) = split_url(url).ok_or_else(|| FleetError::Url(redact(url)))?;
        let password = match password {
            Some(p) => Some(p),
            None => {
                let file =
                    passfile.map(Path::to_path_buf).or_else(|| std::env::var_os("PGPASSFILE").map(PathBuf::from));
                match file {
                    Some(f) => password_from_file(&f, &host, port, &db, &user)?,
                    None => None,
                }
            }
        };
        let mut config = postgres::Config::new();
        config.user(&user).host(&host).port(port).dbname(&db).connect_timeout(Duration::from_secs(3));
        config.application_name("cubeqc");
        if let Some(p) = &password {
            config.password(p);
        }
        Ok(Self { config, shown: format!("postgres://{user}@{host}:{port}/{db}"), user })
    }

    /// The same server and credentials, another database (for creating the fleet's database).
    fn with_db(&self, db: &str) -> Self {
        let mut c = self.clone();
        c.config.dbname(db);
        c
    }

    pub fn connect(&self) -> Result<Client, FleetError> {
        self.config.connect(NoTls).map_err(|e| self.err(&e))
    }

    fn err(&self, e: &postgres::Error) -> FleetError {
        FleetError::Server { url: self.shown.clone(), message: pg_message(e) }
    }
}

/// A URL for messages: the password, if any, replaced.
pub fn redact(url: &str) -> String {
    match split_url(url) {
        Some((user, _, host, port, db)) => format!("postgres://{user}@{host}:{port}/{db}"),
        None => url.split('@').next_back().unwrap_or("").to_string(),
    }
}

/// The server's own words when it said something, else the client's.
fn pg_message(e: &postgres::Error) -> String {
    match e.as_db_error() {
        Some(d) => format!("{}: {}", d.severity(), d.message()),
        None => {
            let mut s = e.to_string();
            let mut src = std::error::Error::source(e);
            while let Some(x) = src {
                s.push_str(&format!(": {x}"));
                src = x.source();
            }
            s
        }
    }
}

/// The central schema, version by version.
const CENTRAL_MIGRATIONS: &[&str] = &["
    CREATE TABLE stations (
        name TEXT PRIMARY KEY,
        last_seen TIMESTAMPTZ NOT NULL DEFAULT now(),
        pending BIGINT NOT NULL DEFAULT 0,
        software TEXT NOT NULL DEFAULT ''
    );
    CREATE TABLE sync_state (station TEXT PRIMARY KEY, last_seq BIGINT NOT NULL);
    CREATE TABLE runs (
        station TEXT NOT NULL, local_id BIGINT NOT NULL,
        started TIMESTAMPTZ NOT NULL, ended TIMESTAMPTZ, status TEXT NOT NULL, mode TEXT NOT NULL,
        software TEXT NOT NULL, owner TEXT, config TEXT NOT NULL,
        PRIMARY KEY (station, local_id)
    );
    CREATE TABLE cubes (
        station TEXT NOT NULL, local_id BIGINT NOT NULL, run_local_id BIGINT NOT NULL,
        label TEXT NOT NULL, seq BIGINT NOT NULL, platform SMALLINT NOT NULL, tag TEXT,
        state TEXT NOT NULL, verdict TEXT, reasons TEXT, category SMALLINT, z_face SMALLINT,
        no_roll BOOLEAN NOT NULL, destination TEXT, destination_reason TEXT, note TEXT,
        loaded TIMESTAMPTZ NOT NULL, classified TIMESTAMPTZ, sorted TIMESTAMPTZ,
        PRIMARY KEY (station, local_id), UNIQUE (station, label)
    );
    CREATE TABLE faces (
        station TEXT NOT NULL, cube_local_id BIGINT NOT NULL, camera SMALLINT NOT NULL,
        face SMALLINT NOT NULL, platform SMALLINT NOT NULL, orientation SMALLINT, status TEXT NOT NULL,
        reason TEXT, x_hole_mm DOUBLE PRECISION, y_hole_mm DOUBLE PRECISION, size_x_mm DOUBLE PRECISION,
        size_y_mm DOUBLE PRECISION, raw_x_hole_mm DOUBLE PRECISION, raw_y_hole_mm DOUBLE PRECISION,
        raw_size_x_mm DOUBLE PRECISION, raw_size_y_mm DOUBLE PRECISION, p_bump DOUBLE PRECISION,
        hole_d_mm DOUBLE PRECISION, tilt_rad DOUBLE PRECISION,
        PRIMARY KEY (station, cube_local_id, camera)
    );
    CREATE TABLE decisions (
        station TEXT NOT NULL, local_id BIGINT NOT NULL, cube_local_id BIGINT NOT NULL,
        utc TIMESTAMPTZ NOT NULL, by_user TEXT NOT NULL, decision TEXT NOT NULL, note TEXT NOT NULL,
        PRIMARY KEY (station, local_id)
    );
    CREATE TABLE events (
        station TEXT NOT NULL, local_id BIGINT NOT NULL, run_local_id BIGINT,
        utc TIMESTAMPTZ NOT NULL, station_ms BIGINT NOT NULL, kind TEXT NOT NULL, text TEXT NOT NULL,
        PRIMARY KEY (station, local_id)
    );
    CREATE TABLE slots (
        station TEXT NOT NULL, category SMALLINT NOT NULL, count INTEGER NOT NULL,
        PRIMARY KEY (station, category)
    );
    CREATE INDEX cubes_category ON cubes (category) WHERE category IS NOT NULL;
"];

/// Tables a station writes (all carry `station`).
const STATION_TABLES: &[&str] = &["stations", "sync_state", "runs", "cubes", "faces", "decisions", "events", "slots"];

/// Creates the fleet's database (if missing), migrates its schema, creates the group roles
/// `cubeqc_station` and `cubeqc_reader` and a login role per station with row-level security.
/// Station passwords come from `passfile` (its line for the station's user). Returns the grants.
pub fn init(central: &Central, stations: &[String], passfile: Option<&Path>) -> Result<Vec<String>, FleetError> {
    for s in stations {
        check_station_name(s)?;
    }
    let mut client = match central.connect() {
        Ok(c) => c,
        Err(FleetError::Server { message, .. }) if message.contains("does not exist") => {
            let db = central.config.get_dbname().unwrap_or("cubeqc").to_string();
            let mut admin = central.with_db("postgres").connect()?;
            admin.batch_execute(&format!("CREATE DATABASE {}", ident(&db))).map_err(|e| central.err(&e))?;
            central.connect()?
        }
        Err(e) => return Err(e),
    };
    let e = |x: postgres::Error| central.err(&x);
    client.batch_execute("CREATE TABLE IF NOT EXISTS cubeqc_schema (version INTEGER NOT NULL)").map_err(e)?;
    let mut tx = client.transaction().map_err(e)?;
    tx.batch_execute("LOCK TABLE cubeqc_schema IN EXCLUSIVE MODE").map_err(e)?;
    let version: i32 =
        tx.query_opt("SELECT version FROM cubeqc_schema", &[]).map_err(e)?.map(|r| r.get(0)).unwrap_or(0);
    for (i, sql) in CENTRAL_MIGRATIONS.iter().enumerate().skip(version.max(0) as usize) {
        tx.batch_execute(sql).map_err(e)?;
        tx.execute("DELETE FROM cubeqc_schema", &[]).map_err(e)?;
        tx.execute("INSERT INTO cubeqc_schema VALUES ($1)", &[&(i as i32 + 1)]).map_err(e)?;
    }
    let mut grants = Vec::new();
    let mut run = |tx: &mut postgres::Transaction, sql: String, show: bool| -> Result<(), FleetError> {
        tx.batch_execute(&sql).map_err(e)?;
        if show {
            grants.push(sql);
        }
        Ok(())
    };
    run(
        &mut tx,
        "DO $$ BEGIN
           IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'cubeqc_station') THEN CREATE ROLE cubeqc_station NOLOGIN; END IF;
           IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'cubeqc_reader') THEN CREATE ROLE cubeqc_reader NOLOGIN; END IF;
         END $$"
            .into(),
        false,
    )?;
    let all = STATION_TABLES.join(", ");
    run(&mut tx, format!("GRANT SELECT, INSERT, UPDATE, DELETE ON {all} TO cubeqc_station"), true)?;
    run(&mut tx, format!("GRANT SELECT ON {all}, cubeqc_schema TO cubeqc_reader"), true)?;
    run(&mut tx, "GRANT SELECT ON cubeqc_schema TO cubeqc_station".into(), true)?;
    for t in STATION_TABLES {
        let key = if *t == "stations" { "name" } else { "station" };
        run(&mut tx, format!("ALTER TABLE {t} ENABLE ROW LEVEL SECURITY"), false)?;
        run(&mut tx, format!("DROP POLICY IF EXISTS own_rows ON {t}"), false)?;
        run(&mut tx, format!("DROP POLICY IF EXISTS read_all ON {t}"), false)?;
        run(
            &mut tx,
            format!(
                "CREATE POLICY own_rows ON {t} TO cubeqc_station USING ({key} = current_user) WITH CHECK ({key} = current_user)"
            ),
            true,
        )?;
        run(&mut tx, format!("CREATE POLICY read_all ON {t} FOR SELECT TO cubeqc_reader USING (true)"), true)?;
    }
    let (host, port, db) = (
        central.config.get_hosts().first().map(host_text).unwrap_or_default(),
        central.config.get_ports().first().copied().unwrap_or(5432),
        central.config.get_dbname().unwrap_or("").to_string(),
    );
    for s in stations {
        let password = match passfile {
            Some(f) => password_from_file(f, &host, port, &db, s)?,
            None => None,
        };
        let pw = password.map(|p| format!(" PASSWORD {}", literal(&p))).unwrap_or_default();
        run(
            &mut tx,
            format!(
                "DO $$ BEGIN
                   IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = {name}) THEN CREATE ROLE {role} LOGIN; END IF;
                 END $$",
                name = literal(s),
                role = ident(s)
            ),
            false,
        )?;
        tx.batch_execute(&format!("ALTER ROLE {} LOGIN{pw}", ident(s))).map_err(e)?;
        run(&mut tx, format!("GRANT cubeqc_station TO {}", ident(s)), true)?;
    }
    tx.commit().map_err(e)?;
    Ok(grants)
}

fn host_text(h: &postgres::config::Host) -> String {
    match h {
        postgres::config::Host::Tcp(s) => s.clone(),
        postgres::config::Host::Unix(p) => p.display().to_string(),
    }
}

/// A quoted SQL identifier.
fn ident(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

/// A quoted SQL string literal.
fn literal(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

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
    last_slots: Option<[u32; 48]>,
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
            batch: 500,
            last_push: None,
        })
    }

    /// Rows committed locally that the server does not have yet (all of them while the server's
    /// mark is unknown).
    pub fn pending(&mut self) -> Result<u64, FleetError> {
        let mark = self.mark.unwrap_or(0);
        Ok(self.local()?.changes_pending(mark)?)
    }

    fn local(&mut self) -> Result<&Database, FleetError> {
        if self.local.is_none() {
            self.local = Some(Database::open_read_only(&self.db_path)?);
        }
        self.local.as_ref().ok_or_else(|| FleetError::Url("unreachable".into()))
    }

    fn client(&mut self) -> Result<&mut Client, FleetError> {
        if self.client.is_none() {
            let mut c = self.central.connect()?;
            let role: String = c.query_one("SELECT current_user::text", &[]).map_err(|e| self.central.err(&e))?.get(0);
            if role != self.station {
                return Err(FleetError::WrongRole {
                    url: self.central.shown.clone(),
                    role,
                    station: self.station.clone(),
                });
            }
            let mark: Option<i64> = c
                .query_opt("SELECT last_seq FROM sync_state WHERE station = $1", &[&self.station])
                .map_err(|e| self.central.err(&e))?
                .map(|r| r.get(0));
            self.mark = Some(mark.unwrap_or(0));
            self.last_slots = None;
            self.client = Some(c);
        }
        self.client.as_mut().ok_or_else(|| FleetError::Url("unreachable".into()))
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

    fn push_inner(&mut self) -> Result<Pushed, FleetError> {
        self.client()?;
        let mark = self.mark.unwrap_or(0);
        let limit = self.batch;
        let batch = self.local()?.changes_since(mark, limit)?;
        let slots = self.local()?.slot_counts()?;
        let pending_after = self.local()?.changes_pending(batch.up_to)?;
        let send_slots = self.last_slots != Some(slots);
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
fn write_batch(tx: &mut postgres::Transaction, station: &str, b: &SyncBatch) -> Result<(), postgres::Error> {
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
    let cubes = tx.prepare(
        "INSERT INTO cubes (station, local_id, run_local_id, label, seq, platform, tag, state, verdict, reasons,
           category, z_face, no_roll, destination, destination_reason, note, loaded, classified, sorted)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16,
           ($17::text)::timestamptz, ($18::text)::timestamptz, ($19::text)::timestamptz)
         ON CONFLICT (station, local_id) DO UPDATE SET state = EXCLUDED.state, verdict = EXCLUDED.verdict,
           reasons = EXCLUDED.reasons, category = EXCLUDED.category, z_face = EXCLUDED.z_face,
           no_roll = EXCLUDED.no_roll, destination = EXCLUDED.destination,
           destination_reason = EXCLUDED.destination_reason, note = EXCLUDED.note,
           classified = EXCLUDED.classified, sorted = EXCLUDED.sorted",
    )?;
    let del_faces = tx.prepare("DELETE FROM faces WHERE station = $1 AND cube_local_id = $2")?;
    let faces = tx.prepare(
        "INSERT INTO faces (station, cube_local_id, camera, face, platform, orientation, status, reason,
           x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, raw_x_hole_mm, raw_y_hole_mm, raw_size_x_mm, raw_size_y_mm,
           p_bump, hole_d_mm, tilt_rad)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19)",
    )?;
    for c in &b.cubes {
        let state = c.state.as_str();
        let verdict = c.verdict.map(Verdict::as_str);
        let destination = c.destination.map(|d| d.to_string());
        let detour = c.detour.map(|d| d.as_str());
        let category = c.category.map(i16::from);
        let z_face = c.z_face.map(i16::from);
        tx.execute(
            &cubes,
            &[
                &station,
                &c.id,
                &c.run,
                &c.label,
                &c.seq,
                &(c.platform as i16),
                &c.tag,
                &state,
                &verdict,
                &c.reasons,
                &category,
                &z_face,
                &c.no_roll,
                &destination,
                &detour,
                &c.note,
                &c.loaded_utc,
                &c.classified_utc,
                &c.sorted_utc,
            ],
        )?;
        tx.execute(&del_faces, &[&station, &c.id])?;
        for f in &c.faces {
            let v = |i: usize| f.values_mm.map(|q| q[i]);
            let r = |i: usize| f.raw_mm.map(|q| q[i]);
            tx.execute(
                &faces,
                &[
                    &station,
                    &c.id,
                    &(f.camera as i16),
                    &i16::from(f.face),
                    &(f.platform as i16),
                    &f.orientation.map(i16::from),
                    &f.status,
                    &f.reason,
                    &v(0),
                    &v(1),
                    &v(2),
                    &v(3),
                    &r(0),
                    &r(1),
                    &r(2),
                    &r(3),
                    &f.p_bump,
                    &f.hole_d_mm,
                    &f.tilt_rad,
                ],
            )?;
        }
    }
    let decisions = tx.prepare(
        "INSERT INTO decisions (station, local_id, cube_local_id, utc, by_user, decision, note)
         VALUES ($1, $2, $3, ($4::text)::timestamptz, $5, $6, $7) ON CONFLICT (station, local_id) DO NOTHING",
    )?;
    for d in &b.decisions {
        tx.execute(&decisions, &[&station, &d.id, &d.cube, &d.utc, &d.user, &d.decision.as_str(), &d.note])?;
    }
    let events = tx.prepare(
        "INSERT INTO events (station, local_id, run_local_id, utc, station_ms, kind, text)
         VALUES ($1, $2, $3, ($4::text)::timestamptz, $5, $6, $7) ON CONFLICT (station, local_id) DO NOTHING",
    )?;
    for ev in &b.events {
        tx.execute(&events, &[&station, &ev.id, &ev.run, &ev.utc, &ev.station_ms, &ev.kind, &ev.text])?;
    }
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

/// One line of `cubeqc fleet status`.
#[derive(Clone, Debug, PartialEq)]
pub struct StationStatus {
    pub name: String,
    pub cubes: i64,
    pub acceptable: i64,
    pub reinspect: i64,
    pub defective: i64,
    pub last_seen: String,
    pub pending: i64,
}

/// Per station: cubes counted as the station counts them (sorted by verdict, flagged as reinspect).
pub fn fleet_status(central: &Central) -> Result<Vec<StationStatus>, FleetError> {
    let mut c = central.connect()?;
    let rows = c
        .query(
            "SELECT s.name, count(c.local_id),
               count(*) FILTER (WHERE c.state = $1 AND c.verdict = $3),
               count(*) FILTER (WHERE (c.state = $1 AND c.verdict = $4) OR c.state = $2),
               count(*) FILTER (WHERE c.state = $1 AND c.verdict = $5),
               to_char(s.last_seen AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'), s.pending
             FROM stations s LEFT JOIN cubes c ON c.station = s.name
             GROUP BY s.name, s.last_seen, s.pending ORDER BY s.name",
            &[
                &CubeState::Sorted.as_str(),
                &CubeState::Flagged.as_str(),
                &Verdict::Acceptable.as_str(),
                &Verdict::Reinspect.as_str(),
                &Verdict::Defective.as_str(),
            ],
        )
        .map_err(|e| central.err(&e))?;
    Ok(rows
        .iter()
        .map(|r| StationStatus {
            name: r.get(0),
            cubes: r.get(1),
            acceptable: r.get(2),
            reinspect: r.get(3),
            defective: r.get(4),
            last_seen: r.get(5),
            pending: r.get(6),
        })
        .collect())
}

/// Screened cubes available for assembly per category 1‥48 across the fleet: sorted, not
/// defective, with a category.
pub fn fleet_inventory(central: &Central) -> Result<[i64; 48], FleetError> {
    let mut c = central.connect()?;
    let rows = c
        .query(
            "SELECT category, count(*) FROM cubes WHERE state = $1 AND verdict <> $2 AND category BETWEEN 1 AND 48
             GROUP BY category",
            &[&CubeState::Sorted.as_str(), &Verdict::Defective.as_str()],
        )
        .map_err(|e| central.err(&e))?;
    let mut out = [0i64; 48];
    for r in rows {
        let cat: i16 = r.get(0);
        out[cat as usize - 1] = r.get(1);
    }
    Ok(out)
}

/// Every station's cubes waiting for assembly (sorted, with a verdict), with their faces, for the
/// assembly planner: station, label, verdict, category, destination, faces.
#[allow(clippy::type_complexity)]
pub fn inventory_faces(
    central: &Central,
) -> Result<Vec<(String, String, Verdict, Option<u8>, Option<Destination>, Vec<FaceRecord>)>, FleetError> {
    let mut c = central.connect()?;
    let rows = c
        .query(
            "SELECT c.station, c.label, c.verdict, c.category, c.destination, f.face, f.camera, f.status, f.reason,
               f.orientation, f.x_hole_mm, f.y_hole_mm, f.size_x_mm, f.size_y_mm, f.p_bump, f.hole_d_mm, c.local_id
             FROM cubes c JOIN faces f ON f.station = c.station AND f.cube_local_id = c.local_id
             WHERE c.state = $1 AND c.verdict IS NOT NULL ORDER BY c.station, c.local_id, f.camera",
            &[&CubeState::Sorted.as_str()],
        )
        .map_err(|e| central.err(&e))?;
    let mut out: Vec<(String, String, Verdict, Option<u8>, Option<Destination>, Vec<FaceRecord>)> = Vec::new();
    let mut last: Option<(String, i64)> = None;
    for r in rows {
        let key = (r.get::<_, String>(0), r.get::<_, i64>(16));
        if last.as_ref() != Some(&key) {
            let verdict_text: String = r.get(2);
            let verdict = verdict_text.parse::<Verdict>().map_err(|_| FleetError::Data {
                what: format!("cube {}/{}: verdict '{verdict_text}'", key.0, r.get::<_, String>(1)),
            })?;
            let destination = r.get::<_, Option<String>>(4).as_deref().and_then(parse_destination);
            out.push((
                key.0.clone(),
                r.get(1),
                verdict,
                r.get::<_, Option<i16>>(3).map(|v| v as u8),
                destination,
                Vec::new(),
            ));
            last = Some(key);
        }
        let quad = match [r.get(10), r.get(11), r.get(12), r.get(13)] {
            [Some(a), Some(b), Some(c), Some(d)] => Some([a, b, c, d]),
            _ => None,
        };
        let face = FaceRecord::from_stored(
            r.get::<_, i16>(5) as u8,
            Some(r.get::<_, i16>(6) as usize),
            &r.get::<_, String>(7),
            r.get::<_, Option<String>>(8).as_deref(),
            r.get::<_, Option<i16>>(9).map(|v| v as u8),
            quad,
            r.get(14),
            r.get(15),
        );
        if let Some(l) = out.last_mut() {
            l.5.push(face);
        }
    }
    Ok(out)
}

/// The destination text a central row holds, parsed (for tools reading the central database).
pub fn parse_destination(s: &str) -> Option<Destination> {
    s.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_keep_their_password_out_of_messages() {
        let c = Central::parse("postgres://st1:s3cret@127.0.0.1:5544/cubeqc", None).unwrap();
        assert_eq!(c.shown, "postgres://st1@127.0.0.1:5544/cubeqc");
        assert_eq!(format!("{c:?}"), c.shown);
        assert_eq!(redact("postgresql://a:b@h/db"), "postgres://a@h:5432/db");
        let e = Central::parse("postgres://s3cret@", None).unwrap_err().to_string();
        assert!(!e.contains("s3cret"), "{e}");
    }

    #[test]
    fn the_pass_file_supplies_a_missing_password() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("pass");
        std::fs::write(&f, "# fleet\n127.0.0.1:5544:cubeqc:st1:one\n*:*:*:st2:two\n").unwrap();
        assert_eq!(password_from_file(&f, "127.0.0.1", 5544, "cubeqc", "st1").unwrap().as_deref(), Some("one"));
        assert_eq!(password_from_file(&f, "10.1.1.1", 1, "x", "st2").unwrap().as_deref(), Some("two"));
        assert_eq!(password_from_file(&f, "127.0.0.1", 5544, "cubeqc", "st3").unwrap(), None);
        std::fs::write(&f, "broken line\n").unwrap();
        assert!(password_from_file(&f, "h", 1, "d", "u").is_err());
    }

    #[test]
    fn station_names_are_plain_identifiers() {
        for ok in ["st1", "kek-3", "Tokai_b"] {
            check_station_name(ok).unwrap();
        }
        for bad in ["", "1st", "a b", "x;drop", "é"] {
            assert!(check_station_name(bad).is_err(), "{bad}");
        }
    }
}

pub mod throwaway {
    //! A throwaway PostgreSQL cluster for the tests and benchmarks: Debian's server binaries,
    //! `initdb` into a temporary folder (as the `postgres` user when this process is root, since
    //! `initdb` refuses root), listening on a free port on 127.0.0.1 only, password (SCRAM)
    //! authentication over TCP; stopped and removed when dropped. `kill` stops it as a crash would
    //! (`pg_ctl -m immediate`), `start` brings it back on the same port.

    use std::path::{Path, PathBuf};
    use std::process::Command;

    pub struct Cluster {
        pub dir: tempfile::TempDir,
        pub port: u16,
        bin: PathBuf,
        as_postgres: bool,
        pub superuser_password: String,
    }

    fn server_bin() -> Result<PathBuf, String> {
        let mut found: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
            .map_err(|e| format!("/usr/lib/postgresql: {e} (install Debian's postgresql package: bash setup.sh)"))?
            .filter_map(|e| e.ok().map(|e| e.path().join("bin")))
            .filter(|p| p.join("initdb").is_file())
            .collect();
        found.sort();
        found.pop().ok_or_else(|| "no PostgreSQL server under /usr/lib/postgresql (bash setup.sh installs it)".into())
    }

    fn free_port() -> Result<u16, String> {
        let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
        l.local_addr().map(|a| a.port()).map_err(|e| e.to_string())
    }

    impl Cluster {
        pub fn start_new() -> Result<Self, String> {
            let bin = server_bin()?;
            let as_postgres = unsafe_root();
            let dir = tempfile::Builder::new().prefix("cubeqc-pg-").tempdir().map_err(|e| e.to_string())?;
            if as_postgres {
                run(Command::new("chown").args(["-R", "postgres:postgres"]).arg(dir.path()))?;
            }
            let superuser_password = "cubeqc-admin".to_string();
            let pwfile = dir.path().join("pw");
            std::fs::write(&pwfile, &superuser_password).map_err(|e| e.to_string())?;
            if as_postgres {
                run(Command::new("chown").args(["postgres:postgres"]).arg(&pwfile))?;
            }
            let c = Self { dir, port: free_port()?, bin, as_postgres, superuser_password };
            let data = c.data();
            c.pg(
                "initdb",
                &[
                    "-D",
                    &data,
                    "-U",
                    "postgres",
                    "--auth-local=trust",
                    "--auth-host=scram-sha-256",
                    "--pwfile",
                    &pwfile.display().to_string(),
                    "-E",
                    "UTF8",
                    "--no-sync",
                ],
            )?;
            c.start()?;
            Ok(c)
        }

        fn data(&self) -> String {
            self.dir.path().join("data").display().to_string()
        }

        fn pg(&self, tool: &str, args: &[&str]) -> Result<(), String> {
            let exe = self.bin.join(tool);
            let mut cmd = if self.as_postgres {
                let mut c = Command::new("runuser");
                c.args(["-u", "postgres", "--"]).arg(&exe);
                c
            } else {
                Command::new(&exe)
            };
            cmd.args(args);
            run(&mut cmd)
        }

        /// Starts (again) on the same port.
        pub fn start(&self) -> Result<(), String> {
            let opts = format!(
                "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=60",
                self.port,
                self.dir.path().display()
            );
            let log = self.dir.path().join("log").display().to_string();
            self.pg("pg_ctl", &["-D", &self.data(), "-o", &opts, "-l", &log, "-w", "start"])
        }

        /// Stops it as a crash would.
        pub fn kill(&self) -> Result<(), String> {
            self.pg("pg_ctl", &["-D", &self.data(), "-m", "immediate", "-w", "stop"])
        }

        /// `postgres://USER:PASSWORD@127.0.0.1:PORT/DB`.
        pub fn url(&self, user: &str, password: &str, db: &str) -> String {
            format!("postgres://{user}:{password}@127.0.0.1:{}/{db}", self.port)
        }

        pub fn admin_url(&self, db: &str) -> String {
            self.url("postgres", &self.superuser_password, db)
        }

        pub fn path(&self) -> &Path {
            self.dir.path()
        }
    }

    impl Drop for Cluster {
        fn drop(&mut self) {
            let _ = self.pg("pg_ctl", &["-D", &self.data(), "-m", "fast", "-w", "stop"]);
        }
    }

    fn run(cmd: &mut Command) -> Result<(), String> {
        let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
        if out.status.success() {
            Ok(())
        } else {
            Err(format!("{cmd:?}: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
        }
    }

    fn unsafe_root() -> bool {
        Command::new("id").arg("-u").output().map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0").unwrap_or(false)
    }
}

/// What a fleet overview shows, refreshed in the background.
#[derive(Clone, Debug, Default)]
pub struct FleetSnapshot {
    pub stations: Vec<StationStatus>,
    pub inventory: Vec<i64>,
    /// Cubes per hour per station between the last two refreshes.
    pub throughput_per_h: Vec<(String, f64)>,
    pub error: Option<String>,
    pub refreshed: Option<Instant>,
}

/// Polls the central database on a `fleet-view` thread (every `every`), for screens that must
/// never wait on it.
pub struct FleetWatch {
    snapshot: Arc<Mutex<FleetSnapshot>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FleetWatch {
    pub fn start(central: Central, every: Duration) -> std::io::Result<Self> {
        let snapshot = Arc::new(Mutex::new(FleetSnapshot::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (snap, sp) = (snapshot.clone(), stop.clone());
        let thread = std::thread::Builder::new().name("fleet-view".into()).spawn(move || {
            let mut last: Option<(Instant, Vec<StationStatus>)> = None;
            while !sp.load(Ordering::SeqCst) {
                let now = Instant::now();
                let r = fleet_status(&central).and_then(|s| fleet_inventory(&central).map(|i| (s, i)));
                let mut g = snap.lock().unwrap_or_else(|p| p.into_inner());
                match r {
                    Ok((stations, inventory)) => {
                        g.throughput_per_h = match &last {
                            Some((t, prev)) => stations
                                .iter()
                                .map(|s| {
                                    let before = prev.iter().find(|p| p.name == s.name).map(|p| p.cubes).unwrap_or(0);
                                    let h = now.duration_since(*t).as_secs_f64() / 3600.0;
                                    (s.name.clone(), (s.cubes - before) as f64 / h.max(1e-9))
                                })
                                .collect(),
                            None => Vec::new(),
                        };
                        last = Some((now, stations.clone()));
                        g.stations = stations;
                        g.inventory = inventory.to_vec();
                        g.error = None;
                    }
                    Err(e) => g.error = Some(e.to_string()),
                }
                g.refreshed = Some(now);
                drop(g);
                let until = now + every;
                while Instant::now() < until && !sp.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        })?;
        Ok(Self { snapshot, stop, thread: Some(thread) })
    }

    pub fn snapshot(&self) -> FleetSnapshot {
        self.snapshot.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

impl Drop for FleetWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
