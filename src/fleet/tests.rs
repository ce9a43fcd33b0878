use super::central::password_from_file;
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

#[test]
fn percent_encoded_parts_are_decoded_and_a_connection_string_is_never_echoed() {
    let c = Central::parse("postgres://st%31:p%40ss%3Aw%2Frd@127.0.0.1:5544/cube%71c", None).unwrap();
    assert_eq!(c.shown, "postgres://st1@127.0.0.1:5544/cubeqc");
    assert_eq!(c.user, "st1");
    let e = Central::parse("host=127.0.0.1 user=st1 password=secret-x dbname=cubeqc", None).unwrap_err().to_string();
    assert!(!e.contains("secret-x") && e.contains("not a postgres://ROLE"), "{e}");
    assert_eq!(redact("host=h password=secret-x"), "(not a postgres:// URL; not shown)");
    assert!(Central::parse("postgres://st1:bad%zz@h/db", None).is_err(), "a malformed escape");
}

#[test]
fn a_scram_verifier_is_what_reaches_the_server() {
    let v = super::central::scram_verifier("pw-one");
    // SCRAM-SHA-256$<iterations>:<salt>$<StoredKey>:<ServerKey> (RFC 5803), the password nowhere in it.
    assert!(v.starts_with("SCRAM-SHA-256$4096:"), "{v}");
    assert_eq!(v.matches('$').count(), 2);
    assert!(!v.contains("pw-one"));
    assert_ne!(v, super::central::scram_verifier("pw-one"), "a fresh salt each time");
}

/// A station database with `n` cubes classified and sorted, the first a reinspect cube that a
/// lead accepted.
fn station_database(path: &Path, station: &str, n: usize, run_prefix: u32) -> Database {
    use crate::station::access::Actor;
    use crate::station::db::Classification;
    use crate::station::record::{Decision, Role};
    let mut db = Database::open(path).unwrap();
    db.claim_station(station).unwrap();
    let run = db.start_run("simulated", "{}", "test").unwrap();
    for i in 0..n {
        let label = format!("{run_prefix}-{:05}", i + 1);
        let id = db.insert_cube(run, i as u64 + 1, &label, i % 8 + 1, None, None).unwrap();
        let verdict = if i == 0 { Verdict::Reinspect } else { Verdict::Acceptable };
        let c = Classification {
            verdict,
            reasons: String::new(),
            category: Some(5),
            z_face: Some(4),
            no_roll: false,
            destination: Destination::Box(verdict),
            detour: None,
            remeasures: None,
            criteria: crate::classify::Criteria::default().fingerprint(),
        };
        db.commit_classification(id, &[], &c).unwrap();
        db.mark_sorted(id).unwrap();
    }
    let lead = Actor { name: "lead1".into(), role: Role::Lead };
    db.record_decision_by(&lead, &format!("{run_prefix}-00001"), Decision::Accept, "").unwrap();
    db
}

/// The rows a schema-2 forwarder wrote for a station database: its run, cubes, decisions and mark.
fn legacy_rows(c: &mut Client, station: &str, db: &Database) {
    let b = db.changes_since(0, 10_000).unwrap();
    for r in &b.runs {
        c.execute(
            "INSERT INTO runs (station, local_id, started, status, mode, software, config)
             VALUES ($1, $2, $3::text::timestamptz, $4, $5, $6, $7)",
            &[&station, &r.id, &r.started_utc, &r.status.as_str(), &r.mode, &r.software, &r.config],
        )
        .unwrap();
    }
    for k in &b.cubes {
        c.execute(
            "INSERT INTO cubes (station, local_id, run_local_id, label, seq, platform, state, verdict, category,
               no_roll, loaded) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, false, $10::text::timestamptz)",
            &[
                &station,
                &k.id,
                &k.run,
                &k.label,
                &k.seq,
                &(k.platform as i16),
                &k.state.as_str(),
                &k.verdict.map(|v| v.as_str()),
                &k.category.map(i16::from),
                &k.loaded_utc,
            ],
        )
        .unwrap();
    }
    for d in &b.decisions {
        c.execute(
            "INSERT INTO decisions (station, local_id, cube_local_id, utc, by_user, decision, note)
             VALUES ($1, $2, $3, $4::text::timestamptz, $5, $6, $7)",
            &[&station, &d.id, &d.cube, &d.utc, &d.user, &d.decision.as_str(), &d.note],
        )
        .unwrap();
    }
    c.execute("INSERT INTO stations (name) VALUES ($1)", &[&station]).unwrap();
    c.execute("INSERT INTO sync_state (station, last_seq) VALUES ($1, $2)", &[&station, &b.up_to]).unwrap();
}

/// A central record of schema 2 (before criteria and instances) holding two stations' cubes and
/// a decision migrates: counts backfilled by effective verdict under `unknown` criteria; the
/// station whose database sent those rows claims them, and a database that did not is refused.
#[test]
fn a_schema_2_record_of_two_stations_migrates_and_each_database_claims_only_its_own_rows() {
    let pg = throwaway::Cluster::start_new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    {
        let mut admin = Client::connect(&pg.admin_url("postgres"), NoTls).unwrap();
        admin.batch_execute("CREATE DATABASE cubeqc").unwrap();
    }
    let mut c = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    c.batch_execute("CREATE TABLE cubeqc_schema (version INTEGER NOT NULL); INSERT INTO cubeqc_schema VALUES (2)")
        .unwrap();
    c.batch_execute(super::central::CENTRAL_MIGRATIONS[0]).unwrap();
    c.batch_execute(super::central::CENTRAL_MIGRATIONS[1]).unwrap();
    let st1 = station_database(&dir.path().join("st1.sqlite"), "st1", 4, 1);
    let st2 = station_database(&dir.path().join("st2.sqlite"), "st2", 3, 1);
    legacy_rows(&mut c, "st1", &st1);
    legacy_rows(&mut c, "st2", &st2);
    drop((st1, st2));
    let pass = dir.path().join("pass");
    std::fs::write(&pass, "*:*:*:st1:one\n*:*:*:st2:two\n").unwrap();
    init(&Central::parse(&pg.admin_url("cubeqc"), None).unwrap(), &["st1".into(), "st2".into()], &[], Some(&pass))
        .unwrap();
    let version: i32 = c.query_one("SELECT version FROM cubeqc_schema", &[]).unwrap().get(0);
    assert_eq!(version, 3);
    // st1's reinspect cube was accepted: it counts as acceptable, under criteria nobody proved.
    let counts: Vec<(String, String, String, i64)> = c
        .query("SELECT station, criteria, verdict, count FROM cube_counts WHERE count <> 0 ORDER BY 1, 2, 3", &[])
        .unwrap()
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
        .collect();
    assert_eq!(
        counts,
        vec![
            ("st1".into(), "unknown".into(), "acceptable".into(), 4),
            ("st2".into(), "unknown".into(), "acceptable".into(), 3)
        ]
    );
    // st1's own database continues its rows: they become its instance's.
    let central = |who: &str, pw: &str| Central::parse(&pg.url(who, pw, "cubeqc"), None).unwrap();
    let mut fw = Forwarder::new("st1", &dir.path().join("st1.sqlite"), central("st1", "one")).unwrap();
    fw.sync(None).unwrap();
    let instance = Database::open_read_only(&dir.path().join("st1.sqlite")).unwrap().instance().unwrap();
    let claimed: Vec<(String, i64)> = c
        .query("SELECT instance, count(*) FROM cubes WHERE station = 'st1' GROUP BY 1", &[])
        .unwrap()
        .iter()
        .map(|r| (r.get(0), r.get(1)))
        .collect();
    assert_eq!(claimed, vec![(instance, 4)]);
    // A new database under st2's name (a second machine, a re-initialised station) is refused:
    // its cube 3 is not the cube the central record has.
    for f in ["st2.sqlite", "st2.sqlite-wal", "st2.sqlite-shm"] {
        let _ = std::fs::remove_file(dir.path().join(f));
    }
    drop(station_database(&dir.path().join("st2.sqlite"), "st2", 3, 9));
    let mut fw = Forwarder::new("st2", &dir.path().join("st2.sqlite"), central("st2", "two")).unwrap();
    let e = fw.sync(None).unwrap_err();
    assert!(matches!(e, FleetError::Instance { .. }), "{e}");
    assert!(e.to_string().contains("the central record's last cube from it, local id 3"), "{e}");
    let unclaimed: i64 =
        c.query_one("SELECT count(*) FROM cubes WHERE station = 'st2' AND instance = ''", &[]).unwrap().get(0);
    assert_eq!(unclaimed, 3, "st2's rows stay as they were");
}
