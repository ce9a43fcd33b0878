//! The central database: its URL and password, the schema, and the roles that keep each station
//! to its own rows.

use super::*;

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

/// Percent-decoding of a URL part (`p%40ss` is `p@ss`); none for a malformed escape or text that
/// is not UTF-8.
fn percent_decode(s: &str) -> Option<String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let hex = std::str::from_utf8(b.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// `postgres://user[:password]@host[:port]/database[?...]`, split by hand so that the password is
/// known to be there or not (for the pass file) and never ends up in a message. User, password and
/// database are percent-decoded (a password with `@`, `:` or `/` is written `%40`, `%3A`, `%2F`).
pub(super) fn split_url(url: &str) -> Option<(String, Option<String>, String, u16, String)> {
    let rest = url.strip_prefix("postgres://").or_else(|| url.strip_prefix("postgresql://"))?;
    let (auth, hostpart) = rest.rsplit_once('@')?;
    let (user, password) = match auth.split_once(':') {
        Some((u, p)) => (percent_decode(u)?, Some(percent_decode(p)?)),
        None => (percent_decode(auth)?, None),
    };
    let (hostport, db) = hostpart.split_once('/')?;
    let db = percent_decode(db.split('?').next().unwrap_or(""))?;
    let (host, port) = match hostport.rsplit_once(':') {
        Some((h, p)) => (h.to_string(), p.parse().ok()?),
        None => (hostport.to_string(), 5432),
    };
    (!user.is_empty() && !host.is_empty() && !db.is_empty()).then_some((user, password, host, port, db))
}

/// The password for (host, port, database, user) from a `PGPASSFILE`-style file
/// (`host:port:database:user:password`, `*` matches anything, `#` starts a comment).
pub(super) fn password_from_file(
    path: &Path,
    host: &str,
    port: u16,
    db: &str,
    user: &str,
) -> Result<Option<String>, FleetError> {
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
        let (user, password, host, port, db) = split_url(url).ok_or(FleetError::Url)?;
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
    pub(super) fn with_db(&self, db: &str) -> Self {
        let mut c = self.clone();
        c.config.dbname(db);
        c
    }

    /// A connection to a central database whose schema is this software's (see [`check_schema`]).
    pub fn connect(&self) -> Result<Client, FleetError> {
        let mut c = self.connect_unchecked()?;
        check_schema(&mut c, self)?;
        Ok(c)
    }

    /// A connection, whatever the schema (for `fleet init`, which migrates it).
    pub(super) fn connect_unchecked(&self) -> Result<Client, FleetError> {
        self.config.connect(NoTls).map_err(|e| self.err(&e))
    }

    pub(super) fn err(&self, e: &postgres::Error) -> FleetError {
        FleetError::Server { url: self.shown.clone(), message: pg_message(e) }
    }
}

/// The central schema's version, read first at every connect: an older one is migrated by
/// `fleet init` with an administrator's URL, a newer one needs newer software here.
pub fn check_schema(c: &mut Client, central: &Central) -> Result<(), FleetError> {
    let found: i32 = match c.query_opt("SELECT version FROM cubeqc_schema", &[]) {
        Ok(row) => row.map(|r| r.get(0)).unwrap_or(0),
        Err(x) if x.code() == Some(&postgres::error::SqlState::UNDEFINED_TABLE) => 0,
        Err(x) => return Err(central.err(&x)),
    };
    if found == CENTRAL_SCHEMA {
        Ok(())
    } else {
        Err(FleetError::Schema { url: central.shown.clone(), found, known: CENTRAL_SCHEMA })
    }
}

/// A URL for messages and records: without its password. Text that is not a postgres:// URL (a
/// key=value connection string, say) may hold a password anywhere, so none of it is shown.
pub fn redact(url: &str) -> String {
    match split_url(url) {
        Some((user, _, host, port, db)) => format!("postgres://{user}@{host}:{port}/{db}"),
        None if url.is_empty() => String::new(),
        None => "(not a postgres:// URL; not shown)".into(),
    }
}

pub(super) use super::schema::CENTRAL_MIGRATIONS;

/// The central schema this software writes and reads.
pub const CENTRAL_SCHEMA: i32 = CENTRAL_MIGRATIONS.len() as i32;

/// After migration 4's SQL: the uids of cubes it holds, in batches of this many (each its own
/// transaction, so that a year's record is neither held in one nor locked while it runs).
const UID_BATCH: i64 = 50_000;

/// Tables a station writes (all carry `station`).
pub(super) const STATION_TABLES: &[&str] = &[
    "stations",
    "sync_state",
    "runs",
    "cubes",
    "faces",
    "decisions",
    "events",
    "slots",
    "instances",
    "remeasurements",
    "refusals",
];

/// What a station's login may do with each of its tables (its own rows only, by row-level
/// security): append and update its record; its place in the record (`stations`, `sync_state`,
/// `instances`, `refusals`) it reads and changes only through the functions of migration 4.
const STATION_PRIVILEGES: &[(&str, &str)] = &[
    ("stations", "SELECT"),
    ("sync_state", "SELECT"),
    ("instances", "SELECT"),
    ("refusals", "SELECT"),
    ("runs", "SELECT, INSERT, UPDATE"),
    ("cubes", "SELECT, INSERT, UPDATE"),
    ("faces", "SELECT, INSERT, DELETE"),
    ("decisions", "SELECT, INSERT, UPDATE"),
    ("events", "SELECT, INSERT, UPDATE"),
    ("slots", "SELECT, INSERT, UPDATE"),
    ("remeasurements", "SELECT, INSERT, UPDATE"),
];

/// The functions a station calls (as their owner, checking `session_user`).
const STATION_FUNCTIONS: &[&str] = &[
    "cubeqc_connect(TEXT, TEXT, TEXT, TEXT)",
    "cubeqc_push(TEXT, TEXT, TEXT, BIGINT, BIGINT, TEXT, BIGINT, TEXT)",
    "cubeqc_adopt(TEXT, TEXT, TEXT, TEXT, TEXT)",
];

/// The group roles `init` makes; no station or reader may be named after them.
const GROUP_ROLES: [&str; 2] = ["cubeqc_station", "cubeqc_reader"];

/// What a role of the name a station or a reader is to get already is on the server.
#[derive(Debug, PartialEq, Eq)]
enum Existing {
    None,
    Station,
    Reader,
    /// Any other role: a superuser, an administrator, a group, a login of something else.
    Other,
}

fn existing_role(tx: &mut postgres::Transaction, name: &str) -> Result<Existing, postgres::Error> {
    let row = tx.query_opt(
        "SELECT r.rolsuper OR r.rolcreaterole OR r.rolcreatedb OR r.rolreplication OR r.rolbypassrls,
                EXISTS (SELECT 1 FROM pg_auth_members m JOIN pg_roles g ON g.oid = m.roleid
                        WHERE m.member = r.oid AND g.rolname = 'cubeqc_station'),
                EXISTS (SELECT 1 FROM pg_auth_members m JOIN pg_roles g ON g.oid = m.roleid
                        WHERE m.member = r.oid AND g.rolname = 'cubeqc_reader'),
                (SELECT count(*) FROM pg_auth_members m WHERE m.member = r.oid),
                EXISTS (SELECT 1 FROM pg_auth_members m WHERE m.roleid = r.oid)
         FROM pg_roles r WHERE r.rolname = $1",
        &[&name],
    )?;
    Ok(match row {
        None => Existing::None,
        Some(r) => {
            let (privileged, station, reader, groups, has_members): (bool, bool, bool, i64, bool) =
                (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4));
            match (privileged || has_members || groups != 1, station, reader) {
                (false, true, false) => Existing::Station,
                (false, false, true) => Existing::Reader,
                _ => Existing::Other,
            }
        }
    })
}

/// A SCRAM-SHA-256 verifier of `password` (salted and hashed here): what the server stores, so
/// that the password itself never travels in a statement (nor lands in a statement log).
pub(super) fn scram_verifier(password: &str) -> String {
    postgres_protocol::password::scram_sha_256(password.as_bytes())
}

/// Creates the fleet's database (if missing), migrates its schema, creates the group roles
/// `cubeqc_station` and `cubeqc_reader`, a login role per station with row-level security bound to
/// the login (`session_user`, which a `SET ROLE` does not change), and a login per dashboard
/// reader. Passwords come from `passfile` (its line for the role) and are sent as SCRAM verifiers.
/// A name that is a group role, or an existing role that is not already a station (or a reader,
/// for `readers`), is refused before anything is changed. Returns the grants.
pub fn init(
    central: &Central,
    stations: &[String],
    readers: &[String],
    passfile: Option<&Path>,
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<String>, FleetError> {
    for s in stations.iter().chain(readers) {
        check_station_name(s)?;
        if GROUP_ROLES.contains(&s.as_str()) || s.starts_with("pg_") {
            return Err(FleetError::RoleName { name: s.clone(), why: "the name of a group role".into() });
        }
    }
    if let Some(s) = stations.iter().find(|s| readers.contains(s)) {
        return Err(FleetError::RoleName { name: s.clone(), why: "given as both a station and a reader".into() });
    }
    let mut client = match central.connect_unchecked() {
        Ok(c) => c,
        Err(FleetError::Server { message, .. }) if message.contains("does not exist") => {
            let db = central.config.get_dbname().unwrap_or("cubeqc").to_string();
            let mut admin = central.with_db("postgres").connect_unchecked()?;
            admin.batch_execute(&format!("CREATE DATABASE {}", ident(&db))).map_err(|e| central.err(&e))?;
            central.connect_unchecked()?
        }
        Err(e) => return Err(e),
    };
    let e = |x: postgres::Error| central.err(&x);
    migrate(&mut client, central, progress)?;
    let mut tx = client.transaction().map_err(e)?;
    for (names, want) in [(stations, Existing::Station), (readers, Existing::Reader)] {
        for s in names {
            match existing_role(&mut tx, s).map_err(e)? {
                Existing::None => {}
                found if found == want => {}
                found => {
                    let why = match found {
                        Existing::Station => "already a station's role",
                        Existing::Reader => "already a dashboard reader's role",
                        _ => "an existing role of this server that is not one of the fleet's (an administrator, a group or another login)",
                    };
                    return Err(FleetError::RoleName { name: s.clone(), why: why.into() });
                }
            }
        }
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
    // What earlier versions granted goes first: a station no longer writes its place in the record.
    run(&mut tx, format!("REVOKE ALL ON {all} FROM cubeqc_station"), false)?;
    for (table, privileges) in STATION_PRIVILEGES {
        run(&mut tx, format!("GRANT {privileges} ON {table} TO cubeqc_station"), true)?;
    }
    for f in STATION_FUNCTIONS {
        run(&mut tx, format!("REVOKE ALL ON FUNCTION {f} FROM PUBLIC"), false)?;
        run(&mut tx, format!("GRANT EXECUTE ON FUNCTION {f} TO cubeqc_station"), true)?;
    }
    run(&mut tx, "REVOKE ALL ON FUNCTION cubeqc_refuse(TEXT, TEXT, TEXT) FROM PUBLIC".into(), false)?;
    run(&mut tx, format!("GRANT SELECT ON {all}, cubeqc_schema TO cubeqc_reader"), true)?;
    run(&mut tx, "GRANT SELECT ON cubeqc_schema TO cubeqc_station".into(), true)?;
    // Criteria texts are shared: any station may add one (the server checks its fingerprint),
    // none may change one.
    run(&mut tx, "GRANT SELECT, INSERT ON criteria TO cubeqc_station".into(), true)?;
    run(&mut tx, "GRANT SELECT ON criteria TO cubeqc_reader".into(), true)?;
    // Kept by the cubes' triggers (as the schema's owner); read, never written, by the logins.
    run(&mut tx, "REVOKE ALL ON cube_counts FROM PUBLIC".into(), false)?;
    run(&mut tx, "GRANT SELECT ON cube_counts TO cubeqc_reader, cubeqc_station".into(), true)?;
    run(&mut tx, "ALTER TABLE cube_counts ENABLE ROW LEVEL SECURITY".into(), false)?;
    run(&mut tx, "DROP POLICY IF EXISTS own_rows ON cube_counts".into(), false)?;
    run(&mut tx, "DROP POLICY IF EXISTS read_all ON cube_counts".into(), false)?;
    run(
        &mut tx,
        "CREATE POLICY own_rows ON cube_counts FOR SELECT TO cubeqc_station USING (station = session_user)".into(),
        true,
    )?;
    run(&mut tx, "CREATE POLICY read_all ON cube_counts FOR SELECT TO cubeqc_reader USING (true)".into(), true)?;
    run(&mut tx, "REVOKE ALL ON FUNCTION cubeqc_count_cubes() FROM PUBLIC".into(), false)?;
    for t in STATION_TABLES {
        let key = if *t == "stations" { "name" } else { "station" };
        run(&mut tx, format!("ALTER TABLE {t} ENABLE ROW LEVEL SECURITY"), false)?;
        run(&mut tx, format!("DROP POLICY IF EXISTS own_rows ON {t}"), false)?;
        run(&mut tx, format!("DROP POLICY IF EXISTS read_all ON {t}"), false)?;
        run(
            &mut tx,
            format!(
                "CREATE POLICY own_rows ON {t} TO cubeqc_station USING ({key} = session_user) WITH CHECK ({key} = session_user)"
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
    for (s, group) in stations.iter().map(|s| (s, "cubeqc_station")).chain(readers.iter().map(|r| (r, "cubeqc_reader")))
    {
        let password = match passfile {
            Some(f) => password_from_file(f, &host, port, &db, s)?,
            None => None,
        };
        let pw = password.map(|p| format!(" PASSWORD {}", literal(&scram_verifier(&p)))).unwrap_or_default();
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
        tx.batch_execute(&format!("ALTER ROLE {} LOGIN NOSUPERUSER NOCREATEDB NOCREATEROLE{pw}", ident(s)))
            .map_err(e)?;
        run(&mut tx, format!("GRANT {group} TO {}", ident(s)), true)?;
    }
    tx.commit().map_err(e)?;
    Ok(grants)
}

/// Takes the central schema to [`CENTRAL_SCHEMA`], version by version, printing its progress: each
/// migration's SQL in a transaction of its own, then (for version 4) the uids of the cubes it
/// holds in batches, each committed, and the version number last, so that an interrupted
/// migration is run again from where it stopped. A schema newer than this software is refused
/// before anything is changed.
fn migrate(client: &mut Client, central: &Central, progress: &mut dyn FnMut(&str)) -> Result<(), FleetError> {
    let e = |x: postgres::Error| central.err(&x);
    client.batch_execute("CREATE TABLE IF NOT EXISTS cubeqc_schema (version INTEGER NOT NULL)").map_err(e)?;
    loop {
        let mut tx = client.transaction().map_err(e)?;
        tx.batch_execute("LOCK TABLE cubeqc_schema IN EXCLUSIVE MODE").map_err(e)?;
        let version: i32 =
            tx.query_opt("SELECT version FROM cubeqc_schema", &[]).map_err(e)?.map(|r| r.get(0)).unwrap_or(0);
        if version > CENTRAL_SCHEMA {
            return Err(FleetError::Schema { url: central.shown.clone(), found: version, known: CENTRAL_SCHEMA });
        }
        if version == CENTRAL_SCHEMA {
            return Ok(());
        }
        let next = version + 1;
        let started = Instant::now();
        progress(&format!("central schema {version} → {next}: migrating"));
        tx.batch_execute(CENTRAL_MIGRATIONS[version as usize]).map_err(e)?;
        // Version 4's uids go in committed batches of their own, between its SQL and its number.
        let mut tx = if next == 4 {
            tx.commit().map_err(e)?;
            give_uids(client, central, progress)?;
            client.transaction().map_err(e)?
        } else {
            tx
        };
        tx.execute("DELETE FROM cubeqc_schema", &[]).map_err(e)?;
        tx.execute("INSERT INTO cubeqc_schema VALUES ($1)", &[&next]).map_err(e)?;
        tx.commit().map_err(e)?;
        progress(&format!("central schema {next}: done in {:.1} s", started.elapsed().as_secs_f64()));
    }
}

/// Migration 4's uids for the cubes the record holds (those sent before instances existed get
/// theirs when their database claims them), `UID_BATCH` at a time in primary-key order (each
/// batch starts where the last ended, by the key's index: a batch costs its own rows, not a scan
/// past the rows done before it), then the unique index.
fn give_uids(client: &mut Client, central: &Central, progress: &mut dyn FnMut(&str)) -> Result<(), FleetError> {
    let e = |x: postgres::Error| central.err(&x);
    let total: i64 =
        client.query_one("SELECT count(*) FROM cubes WHERE uid IS NULL AND instance <> ''", &[]).map_err(e)?.get(0);
    let mut done = 0i64;
    let mut after = (String::new(), String::new(), i64::MIN);
    let mut last_shown = Instant::now();
    loop {
        let Some(r) = client
            .query_opt(
                "WITH b AS (
                   SELECT station, instance, local_id FROM cubes WHERE (station, instance, local_id) > ($1, $2, $3)
                   ORDER BY station, instance, local_id LIMIT $4
                 ), u AS (
                   UPDATE cubes c SET uid = cubeqc_legacy_uid(c.instance, c.local_id, c.label, c.loaded) FROM b
                   WHERE c.station = b.station AND c.instance = b.instance AND c.local_id = b.local_id
                     AND c.uid IS NULL AND c.instance <> ''
                   RETURNING 1
                 )
                 SELECT station, instance, local_id, (SELECT count(*) FROM u) FROM b
                 ORDER BY station DESC, instance DESC, local_id DESC LIMIT 1",
                &[&after.0, &after.1, &after.2, &UID_BATCH],
            )
            .map_err(e)?
        else {
            break;
        };
        after = (r.get(0), r.get(1), r.get(2));
        done += r.get::<_, i64>(3);
        if last_shown.elapsed() >= Duration::from_secs(2) {
            progress(&format!("central schema 4: uids for {done} of {total} cubes"));
            last_shown = Instant::now();
        }
    }
    progress(&format!("central schema 4: uids for {done} cubes; the unique index on them"));
    client.batch_execute("CREATE UNIQUE INDEX IF NOT EXISTS cubes_uid ON cubes (uid)").map_err(e)?;
    Ok(())
}

pub(super) fn host_text(h: &postgres::config::Host) -> String {
    match h {
        postgres::config::Host::Tcp(s) => s.clone(),
        postgres::config::Host::Unix(p) => p.display().to_string(),
    }
}

/// A quoted SQL identifier.
pub(super) fn ident(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

/// A quoted SQL string literal.
pub(super) fn literal(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}
