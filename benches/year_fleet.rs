//! A year of data on the fleet: one station's year (the `year` benchmark's database, 2 000 000
//! cubes with their 12 M faces) forwarded to a central PostgreSQL from nothing (`fleet sync`
//! catch-up, as after a station's first connection or a long outage), then the central record
//! grown to 20 stations × 2 M cubes, and what a dashboard waits for on it: `fleet status` and
//! `fleet inventory`, each timed as the Fleet screen's thread asks it (best of three).
//!
//! The other 19 stations' cubes are copied on the server from the first one's (their cubes and
//! events, through the same triggers that keep the counts; not their faces: 228 M face rows would
//! need about 35 GB of disk, and neither `fleet status` nor `fleet inventory` reads a face).
//!
//! Then the push rate of new work before and after an adoption of that year-old database: a copy
//! of it sends new cubes; a backup of it, restored and run further, is refused, adopted as a new
//! instance (its whole year compared with the central record, both sides streamed), and sends its
//! new cubes at the rate before.
//!
//! Last, a record of schema 3 holding as many cubes (generated on the server) is migrated to this
//! schema by `fleet init`, and its time printed.
//!
//! `cargo bench --bench year_fleet [-- CUBES]` (default 2 000 000 per station, 20 stations; a
//! throwaway cluster on 127.0.0.1 with `fsync = off`); under `cargo test`, 3 stations × 3 000
//! cubes, and the counts `fleet status` reports are checked against a count of the cubes.

#[path = "common/year_db.rs"]
mod year_db;

use cubeqc::fleet::throwaway::Cluster;
use cubeqc::fleet::{fleet_inventory, fleet_status, Central, FleetError, Forwarder};
use std::path::Path;
use std::time::Instant;

/// `n` new cubes in a new run of the station database at `path`, as the station records them.
fn new_cubes(path: &Path, n: usize) {
    let db = cubeqc::station::db::Database::open(path).expect("the station database");
    db.claim_station("s01").expect("the station's name");
    let run = db.start_run("simulated", "{}", "bench").expect("a run");
    for i in 1..=n {
        db.insert_cube(run, i as u64, &format!("{run}-{i:05}"), i % 8 + 1, None, None).expect("a cube");
    }
}

/// A copy of the SQLite database at `from`, made by SQLite itself (with what its log holds).
fn copy_db(from: &Path, to: &Path) {
    let c = rusqlite::Connection::open(from).expect("open");
    c.execute("VACUUM INTO ?1", [to.display().to_string()]).expect("VACUUM INTO");
}

fn peak_memory() -> String {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("VmHWM:")).map(|v| v.trim().to_string()))
        .unwrap_or_default()
}

fn main() {
    let benching = std::env::args().any(|a| a == "--bench");
    let cubes: usize =
        std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(if benching { 2_000_000 } else { 3_000 });
    let stations = if benching { 20 } else { 3 };
    let tmp = tempfile::tempdir().expect("temporary folder");
    let db = year_db::year_database(cubes, benching, tmp.path());

    let pg = Cluster::start_new().expect("a throwaway PostgreSQL cluster");
    let admin = Central::parse(&pg.admin_url("cubeqc"), None).expect("url");
    let names: Vec<String> = (1..=stations).map(|k| format!("s{k:02}")).collect();
    let passfile = tmp.path().join("pgpass");
    let lines: String =
        names.iter().chain(["dash".to_string()].iter()).map(|n| format!("*:*:*:{n}:pw-{n}\n")).collect();
    std::fs::write(&passfile, lines).expect("pass file");
    cubeqc::fleet::init(&admin, &names, &["dash".to_string()], Some(&passfile), &mut |l| eprintln!("{l}"))
        .expect("fleet init");

    // Catch-up: the first station's whole year, from nothing.
    let central = Central::parse(&pg.url("s01", "pw-s01", "cubeqc"), None).expect("url");
    let mut f = Forwarder::new("s01", &db, central).expect("forwarder");
    let t = Instant::now();
    let rows = f.sync(None).expect("catch-up");
    let sync_s = t.elapsed().as_secs_f64();
    let sync_peak = peak_memory();
    assert_eq!(f.pending().expect("pending"), 0, "everything was sent");

    // The other stations, copied on the server (cubes and events; see above).
    let mut c = postgres::Client::connect(&pg.admin_url("cubeqc"), postgres::NoTls).expect("admin");
    let t = Instant::now();
    for name in &names[1..] {
        c.batch_execute(&format!(
            "BEGIN;
             INSERT INTO stations (name, pending, software) VALUES ('{name}', 0, 'cubeqc bench');
             INSERT INTO runs SELECT '{name}', local_id, started, ended, status, mode, software, owner, config,
               instance FROM runs WHERE station = 's01';
             INSERT INTO cubes SELECT '{name}', local_id, run_local_id, label, seq, platform, tag, state, verdict,
               reasons, category, z_face, no_roll, destination, destination_reason, note, loaded, classified, sorted,
               instance, criteria, effective_verdict, superseded
               FROM cubes WHERE station = 's01';
             INSERT INTO events SELECT '{name}', local_id, run_local_id, utc, station_ms, kind, text, instance
               FROM events WHERE station = 's01';
             COMMIT;"
        ))
        .expect("copy a station");
    }
    let copy_s = t.elapsed().as_secs_f64();
    c.batch_execute("VACUUM ANALYZE").expect("vacuum");
    let total: i64 = c.query_one("SELECT count(*) FROM cubes", &[]).expect("count").get(0);
    assert_eq!(total as usize, stations * cubes, "every station's cubes are in the central record");

    let dash = Central::parse(&pg.url("dash", "pw-dash", "cubeqc"), None).expect("url");
    let (status_ms, status) = year_db::time(|| fleet_status(&dash).expect("fleet status"));
    let (inventory_ms, blocks) = year_db::time(|| fleet_inventory(&dash, None).expect("fleet inventory"));
    let inventory: Vec<i64> = blocks.iter().flat_map(|b| b.per_category.iter().copied()).collect();
    // What the counts replace: a pass over every cube.
    let t = Instant::now();
    let counted: Vec<(String, i64, i64)> = c
        .query(
            "SELECT station, count(*), count(*) FILTER (WHERE state = 'sorted' AND verdict = 'acceptable')
             FROM cubes GROUP BY station ORDER BY station",
            &[],
        )
        .expect("count by station")
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2)))
        .collect();
    let scan_ms = t.elapsed().as_secs_f64() * 1000.0;
    let by_status: Vec<(String, i64, i64)> = status.iter().map(|s| (s.name.clone(), s.cubes, s.acceptable)).collect();
    assert_eq!(by_status, counted, "fleet status counts every cube, as a count of the cubes does");
    let good: i64 = c
        .query_one(
            "SELECT count(*) FROM cubes WHERE state = 'sorted' AND effective_verdict = 'acceptable' AND category >= 1",
            &[],
        )
        .expect("inventory count")
        .get(0);
    assert_eq!(inventory.iter().sum::<i64>(), good, "fleet inventory counts every good cube");
    let size: i64 = c.query_one("SELECT pg_database_size('cubeqc')", &[]).expect("size").get(0);

    println!(
        "fleet, a year of data: {stations} stations x {cubes} cubes = {total} cubes; central database {:.1} GB",
        size as f64 / 1e9
    );
    println!("| what | time | |");
    println!("|---|---|---|");
    println!(
        "| `fleet sync` catch-up of one station's year | {:.0} s | {rows} rows ({cubes} cubes with 6 faces each, runs, events, decisions) = {:.0} cubes/s; forwarder peak memory {sync_peak} |",
        sync_s,
        cubes as f64 / sync_s
    );
    println!(
        "| copying the other {} stations' cubes on the server | {:.0} s | {:.0} cubes/s through the counting triggers |",
        stations - 1,
        copy_s,
        ((stations - 1) * cubes) as f64 / copy_s
    );
    let mark = |ms: f64| if ms <= 200.0 { "" } else { " (over 200 ms)" };
    println!(
        "| `fleet status` ({} stations) | {status_ms:.1} ms{} | a count of every cube instead: {scan_ms:.0} ms |",
        status.len(),
        mark(status_ms)
    );
    println!(
        "| `fleet inventory` ({} criteria sets, {} categories, {} cubes) | {inventory_ms:.1} ms{} | |",
        blocks.len(),
        inventory.len(),
        inventory.iter().sum::<i64>(),
        mark(inventory_ms)
    );

    // New work at the central record's pace, before and after adopting the year-old database.
    drop(f);
    let new_work = if benching { 20_000 } else { 2_000 };
    let (live, backup) = (tmp.path().join("live.sqlite"), tmp.path().join("backup.sqlite"));
    copy_db(&db, &live);
    copy_db(&live, &backup);
    new_cubes(&live, new_work);
    let s01 = || Central::parse(&pg.url("s01", "pw-s01", "cubeqc"), None).expect("url");
    let mut f = Forwarder::new("s01", &live, s01()).expect("forwarder");
    let t = Instant::now();
    f.sync(None).expect("new work");
    let before_s = t.elapsed().as_secs_f64();
    drop(f);
    // The backup restored and run further (later than the lost work: its run starts another
    // second), refused at its first connect, then adopted by a lead.
    std::thread::sleep(std::time::Duration::from_millis(1100));
    new_cubes(&backup, new_work);
    let mut f = Forwarder::new("s01", &backup, s01()).expect("forwarder");
    assert!(matches!(f.sync(None), Err(FleetError::Instance { .. })), "a restored database is refused");
    drop(f);
    let lead = cubeqc::station::access::Actor { name: "lead".into(), role: cubeqc::station::record::Role::Lead };
    let t = Instant::now();
    let adopted = cubeqc::fleet::adopt(&backup, &s01(), &lead, "restored from a backup").expect("adoption");
    let adopt_s = t.elapsed().as_secs_f64();
    let adopt_peak = peak_memory();
    assert!(adopted.kept >= rows.min(cubes), "the year is kept where it is: {adopted:?}");
    let mut f = Forwarder::new("s01", &backup, s01()).expect("forwarder");
    let t = Instant::now();
    f.sync(None).expect("new work after the adoption");
    let after_s = t.elapsed().as_secs_f64();
    assert_eq!(f.pending().expect("pending"), 0);
    drop(f);
    println!(
        "| push of {new_work} new cubes before an adoption | {before_s:.1} s | {:.0} cubes/s |",
        new_work as f64 / before_s
    );
    println!(
        "| `fleet adopt` of the year-old database ({} rows kept, {} to send) | {adopt_s:.1} s | both sides streamed; process peak memory {adopt_peak} |",
        adopted.kept, adopted.to_send
    );
    println!(
        "| push of {new_work} new cubes after the adoption | {after_s:.1} s | {:.0} cubes/s |",
        new_work as f64 / after_s
    );

    // The migration of a year's record from schema 3 (before uids and tokens) to this schema: the
    // record made by schema-3 software, its cubes generated on the server, then `fleet init`.
    let year = stations * cubes;
    pg.central_at_schema("cubeqc_v3", 3).expect("a schema-3 record");
    let mut v3 = postgres::Client::connect(&pg.admin_url("cubeqc_v3"), postgres::NoTls).expect("admin");
    let t = Instant::now();
    v3.batch_execute(&format!(
        "INSERT INTO instances (station, instance) SELECT 's' || lpad(k::text, 2, '0'), 'i' || k FROM generate_series(1, {stations}) k;
         INSERT INTO cubes (station, instance, local_id, run_local_id, label, seq, platform, state, verdict, category,
           no_roll, loaded, criteria, effective_verdict, superseded)
         SELECT 's' || lpad((1 + n / {cubes})::text, 2, '0'), 'i' || (1 + n / {cubes}), n % {cubes} + 1, 1,
           '1-' || lpad((n % {cubes} + 1)::text, 7, '0'), n % {cubes} + 1, n % 8 + 1, 'sorted', 'acceptable', n % 48 + 1,
           false, timestamptz '2026-01-01' + (n % {cubes}) * interval '15 s', 'unknown', 'acceptable', false
         FROM generate_series(0, {year} - 1) n;"
    ))
    .expect("a year of schema-3 cubes");
    v3.batch_execute("VACUUM ANALYZE cubes").expect("vacuum");
    let fill_s = t.elapsed().as_secs_f64();
    let admin_v3 = Central::parse(&pg.admin_url("cubeqc_v3"), None).expect("url");
    let t = Instant::now();
    let mut progress = Vec::new();
    cubeqc::fleet::init(&admin_v3, &names, &[], Some(&passfile), &mut |l| progress.push(l.to_string()))
        .expect("migration 3 → 4");
    let migrate_s = t.elapsed().as_secs_f64();
    let without: i64 = v3.query_one("SELECT count(*) FROM cubes WHERE uid IS NULL", &[]).expect("count").get(0);
    assert_eq!(without, 0, "every cube got its uid: {progress:?}");
    println!(
        "| `fleet init`: central schema 3 → {} of {year} cubes | {migrate_s:.0} s | {:.0} cubes/s, uids in committed batches; filling the record took {fill_s:.0} s |",
        cubeqc::fleet::CENTRAL_SCHEMA,
        year as f64 / migrate_s.max(1e-9)
    );
}
