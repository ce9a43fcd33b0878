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
    init(
        &Central::parse(&pg.admin_url("cubeqc"), None).unwrap(),
        &["st1".into(), "st2".into()],
        &[],
        Some(&pass),
        &mut |_| {},
    )
    .unwrap();
    let version: i32 = c.query_one("SELECT version FROM cubeqc_schema", &[]).unwrap().get(0);
    assert_eq!(version, CENTRAL_SCHEMA);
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
    assert_eq!(claimed, vec![(instance.clone(), 4)]);
    // Claimed, its cubes got the uids the station's own migration gives cubes of before uids.
    let uids: Vec<(i64, String, String, String)> = c
        .query(
            "SELECT local_id, label, to_char(loaded AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'), uid
             FROM cubes WHERE station = 'st1' ORDER BY 1",
            &[],
        )
        .unwrap()
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
        .collect();
    for (id, label, loaded, uid) in &uids {
        assert_eq!(uid, &crate::station::db::legacy_cube_uid(&instance, *id, label, loaded));
    }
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

/// The server's legacy uid is the station's: the hand-worked case of the station's migration test
/// (SHA-256 of "0123456789abcdef 1 1-00001 2026-01-02T03:04:05Z", version 8).
#[test]
fn the_central_legacy_uid_is_the_stations() {
    let pg = throwaway::Cluster::start_new().unwrap();
    pg.central_at_schema("cubeqc", CENTRAL_SCHEMA as usize).unwrap();
    let mut c = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    let uid: String = c
        .query_one(
            "SELECT cubeqc_legacy_uid('0123456789abcdef', 1, '1-00001', '2026-01-02T03:04:05Z'::timestamptz)",
            &[],
        )
        .unwrap()
        .get(0);
    assert_eq!(uid, "35f6592e-d29b-8a9e-a27c-ea461a981cba");
    assert_eq!(uid, crate::station::db::legacy_cube_uid("0123456789abcdef", 1, "1-00001", "2026-01-02T03:04:05Z"));
}

/// A record of schema 3 with a station's cubes migrates: every cube gets its legacy uid, in
/// batches, the counts stay, and the station's database (forwarded by schema-3 software: no push
/// token yet) is continued by its own proof and gets a token at its first push.
#[test]
fn a_schema_3_record_migrates_to_uids_and_tokens_and_its_station_continues() {
    let pg = throwaway::Cluster::start_new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    pg.central_at_schema("cubeqc", 3).unwrap();
    let mut c = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    let path = dir.path().join("st1.sqlite");
    let st1 = station_database(&path, "st1", 5, 1);
    let instance = st1.instance().unwrap();
    // Its cubes as a database of schema 13 left them after migration 14: uids derived from
    // instance, id, label and load time.
    for i in 1..=5 {
        st1.give_legacy_uid_for_tests(&format!("1-{i:05}")).unwrap();
    }
    // What a schema-3 forwarder wrote: the rows under the instance, and its mark.
    let b = st1.changes_since(0, 10_000).unwrap();
    for k in &b.cubes {
        c.execute(
            "INSERT INTO cubes (station, instance, local_id, run_local_id, label, seq, platform, state, verdict,
               category, no_roll, loaded, criteria, effective_verdict)
             VALUES ('st1', $1, $2, $3, $4, $5, $6, $7, $8, $9, false, $10::text::timestamptz, $11, $12)",
            &[
                &instance,
                &k.id,
                &k.run,
                &k.label,
                &k.seq,
                &(k.platform as i16),
                &k.state.as_str(),
                &k.verdict.map(|v| v.as_str()),
                &k.category.map(i16::from),
                &k.loaded_utc,
                &k.criteria,
                &k.effective_verdict.map(|v| v.as_str()),
            ],
        )
        .unwrap();
    }
    c.batch_execute(&format!(
        "INSERT INTO instances (station, instance) VALUES ('st1', '{instance}');
         INSERT INTO stations (name, instance) VALUES ('st1', '{instance}');
         INSERT INTO sync_state (station, instance, last_seq) VALUES ('st1', '{instance}', {});",
        b.up_to
    ))
    .unwrap();
    let counts = |c: &mut Client| -> Vec<(String, i64)> {
        c.query("SELECT verdict, count FROM cube_counts WHERE station = 'st1' AND count <> 0 ORDER BY 1", &[])
            .unwrap()
            .iter()
            .map(|r| (r.get(0), r.get(1)))
            .collect()
    };
    let before = counts(&mut c);
    drop(st1);
    let pass = dir.path().join("pass");
    std::fs::write(&pass, "*:*:*:st1:one\n").unwrap();
    let mut lines = Vec::new();
    init(&Central::parse(&pg.admin_url("cubeqc"), None).unwrap(), &["st1".into()], &[], Some(&pass), &mut |l| {
        lines.push(l.to_string())
    })
    .unwrap();
    assert_eq!(lines.first().map(String::as_str), Some("central schema 3 → 4: migrating"), "{lines:?}");
    assert!(lines.iter().any(|l| l == "central schema 4: uids for 5 cubes; the unique index on them"), "{lines:?}");
    assert_eq!(counts(&mut c), before, "the counts stay");
    let without: i64 = c.query_one("SELECT count(*) FROM cubes WHERE uid IS NULL", &[]).unwrap().get(0);
    assert_eq!(without, 0);
    // The station re-sends a cube (a lead's decision): the central row is the same cube by uid.
    let mut db = Database::open(&path).unwrap();
    let lead = crate::station::access::Actor { name: "lead1".into(), role: crate::station::record::Role::Lead };
    db.record_decision_by(&lead, "1-00002", crate::station::record::Decision::Reject, "chipped").unwrap();
    let uid = db.cube_uid("1-00002").unwrap().unwrap();
    drop(db);
    let mut fw = Forwarder::new("st1", &path, Central::parse(&pg.url("st1", "one", "cubeqc"), None).unwrap()).unwrap();
    fw.sync(None).unwrap();
    let (central_uid, verdict): (String, String) = {
        let r = c
            .query_one("SELECT uid, effective_verdict FROM cubes WHERE station = 'st1' AND label = '1-00002'", &[])
            .unwrap();
        (r.get(0), r.get(1))
    };
    assert_eq!((central_uid, verdict.as_str()), (uid, "defective"));
    let token: Option<String> = c.query_one("SELECT token FROM sync_state WHERE station = 'st1'", &[]).unwrap().get(0);
    let held = Database::open_read_only(&path).unwrap().push_tokens().unwrap();
    assert_eq!(token.as_ref().map(String::len), Some(32));
    assert_eq!(held.committed, token, "the station holds the token of the push the server committed");
    assert_eq!(held.pending, None);
}

/// An upsert that meets another cube under the same (station, instance, local id) fails the
/// push naming the row, and nothing of that batch is written.
#[test]
fn a_push_that_meets_another_cube_under_its_key_writes_nothing() {
    let pg = throwaway::Cluster::start_new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let pass = dir.path().join("pass");
    std::fs::write(&pass, "*:*:*:st1:one\n").unwrap();
    init(&Central::parse(&pg.admin_url("cubeqc"), None).unwrap(), &["st1".into()], &[], Some(&pass), &mut |_| {})
        .unwrap();
    let path = dir.path().join("st1.sqlite");
    let db = station_database(&path, "st1", 3, 1);
    let central = Central::parse(&pg.url("st1", "one", "cubeqc"), None).unwrap();
    Forwarder::new("st1", &path, central.clone()).unwrap().sync(None).unwrap();
    let mut admin = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    let rows = |c: &mut Client| -> Vec<String> {
        c.query("SELECT row_to_json(x)::text FROM cubes x ORDER BY local_id", &[])
            .unwrap()
            .iter()
            .map(|r| r.get(0))
            .collect()
    };
    let before = rows(&mut admin);
    // Cube 2 of another history (another uid, another label), and a new cube 4, in one batch.
    let mut batch = db.changes_since(0, 10_000).unwrap();
    batch.runs.clear();
    batch.decisions.clear();
    batch.events.clear();
    batch.remeasurements.clear();
    batch.cubes.retain(|k| k.id == 2 || k.id == 3);
    batch.cubes[0].uid = "00000000-0000-7000-8000-000000000002".into();
    batch.cubes[0].label = "9-00002".into();
    batch.cubes[1].id = 4;
    batch.cubes[1].uid = "00000000-0000-7000-8000-000000000004".into();
    batch.cubes[1].label = "9-00004".into();
    let instance = db.instance().unwrap();
    let mut c = central.connect().unwrap();
    let mut tx = c.transaction().unwrap();
    let elsewhere = Default::default();
    let ids = super::forward::Ids { station: "st1", instance: &instance, elsewhere_cubes: &elsewhere };
    let e = super::forward::write_batch(&mut tx, &central, &ids, &batch).unwrap_err();
    drop(tx);
    assert!(matches!(e, FleetError::Conflict { table: "cubes", id: 2, .. }), "{e}");
    let text = e.to_string();
    assert!(
        text.starts_with(&format!("station st1: the central cubes row 2 of instance {instance} is another row"))
            && text.contains("1-00002 loaded")
            && text.contains("9-00002 loaded")
            && text.ends_with("nothing of this batch was written"),
        "{text}"
    );
    assert_eq!(rows(&mut admin), before, "not cube 2, not cube 4: nothing of the batch");
}

/// The server checks a criteria text against the category count it is sent with (schema 5): the
/// paper's criteria (48 categories) go in with 48 and are refused with 47, naming the fingerprint;
/// a text without its cut lists is refused too.
#[test]
fn the_server_refuses_criteria_whose_text_has_another_category_count() {
    let pg = throwaway::Cluster::start_new().unwrap();
    pg.central_at_schema("cubeqc", CENTRAL_SCHEMA as usize).unwrap();
    let mut c = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    let id = crate::classify::Criteria::default().identity();
    assert_eq!(id.categories, 48, "the paper's 48 hole-position categories");
    let insert = |c: &mut Client, fp: &str, n: i32, text: &str| {
        c.execute("INSERT INTO criteria (fingerprint, categories, text) VALUES ($1, $2, $3)", &[&fp, &n, &text])
    };
    let e = insert(&mut c, &id.fingerprint, 47, &id.text).unwrap_err();
    let msg = e.as_db_error().map(|d| d.message().to_string()).unwrap_or_default();
    assert_eq!(msg, format!("criteria {}: the text has 48 categories, not the 47 it was sent with", id.fingerprint));
    insert(&mut c, &id.fingerprint, 48, &id.text).unwrap();
    // A text without the cut lists: no count can be read from it (its fingerprint is its own).
    let text = "# cubeqc criteria 1\nhole.nominal_mm = 1.5\n";
    let fp: String =
        c.query_one("SELECT left(encode(sha256(convert_to($1, 'UTF8')), 'hex'), 12)", &[&text]).unwrap().get(0);
    let e = insert(&mut c, &fp, 48, text).unwrap_err();
    let msg = e.as_db_error().map(|d| d.message().to_string()).unwrap_or_default();
    assert!(msg.contains("the text has no readable count of categories"), "{msg}");
}

/// A record of schema 5 holding second looks of an adopted station migrates: each names the
/// instance of its cube — the writer's own where it had a cube of that id loaded by then, the
/// instance it was adopted from before that — and the cube a second look made is the writer's.
#[test]
fn a_schema_5_record_learns_which_instances_cubes_its_second_looks_name() {
    let pg = throwaway::Cluster::start_new().unwrap();
    pg.central_at_schema("cubeqc", 5).unwrap();
    let mut c = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    // Instance B was adopted from A on 1 March; both hold a cube of local id 1.
    c.batch_execute(
        "INSERT INTO instances (station, instance) VALUES ('st1', 'A');
         INSERT INTO instances (station, instance, parent, adopted_by) VALUES ('st1', 'B', 'A', 'lena');
         INSERT INTO cubes (station, instance, local_id, run_local_id, label, seq, platform, state, no_roll, loaded, uid)
           VALUES ('st1', 'A', 1, 1, '1-00001', 1, 1, 'flagged', false, '2026-01-01T08:00:00Z', 'uid-a1'),
                  ('st1', 'B', 1, 2, '2-00001', 1, 1, 'sorted', false, '2026-03-02T08:00:00Z', 'uid-b1'),
                  ('st1', 'B', 2, 2, '2-00002', 2, 2, 'sorted', false, '2026-03-10T08:00:00Z', 'uid-b2');
         INSERT INTO remeasurements (station, instance, local_id, cube_local_id, queued, queued_by, measured,
             verdict, new_cube_local_id)
           VALUES ('st1', 'A', 1, 1, '2026-01-02T08:00:00Z', 'lena', NULL, NULL, NULL),
                  ('st1', 'B', 1, 1, '2026-03-01T09:00:00Z', 'lena', '2026-03-10T08:00:00Z', 'acceptable', 2),
                  ('st1', 'B', 2, 1, '2026-03-05T09:00:00Z', 'lena', NULL, NULL, NULL);",
    )
    .unwrap();
    let mut lines = Vec::new();
    init(&Central::parse(&pg.admin_url("cubeqc"), None).unwrap(), &[], &[], None, &mut |l| lines.push(l.to_string()))
        .unwrap();
    assert_eq!(lines.first().map(String::as_str), Some("central schema 5 → 6: migrating"), "{lines:?}");
    let named: Vec<(String, i64, String, Option<String>)> = c
        .query("SELECT instance, local_id, cube_instance, new_cube_instance FROM remeasurements ORDER BY 1, 2", &[])
        .unwrap()
        .iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
        .collect();
    let row =
        |i: &str, id: i64, of: &str, made: Option<&str>| (i.to_string(), id, of.to_string(), made.map(String::from));
    assert_eq!(
        named,
        vec![
            row("A", 1, "A", None),
            // Queued on 1 March, before B loaded a cube 1 of its own: A's cube; it made B's cube 2.
            row("B", 1, "A", Some("B")),
            // Queued on 5 March: B's own cube 1.
            row("B", 2, "B", None),
        ]
    );
}

/// What awaits review centrally is what a lead has still to decide: cubes in the reinspect band
/// and cubes taken off, less those a lead accepted or rejected or a second look measured. Hand-
/// worked: of the seven cubes below, the reinspect one in a slot and the undecided taken-off one.
#[test]
fn awaiting_review_leaves_out_the_cubes_a_lead_or_a_second_look_decided() {
    let pg = throwaway::Cluster::start_new().unwrap();
    pg.central_at_schema("cubeqc", CENTRAL_SCHEMA as usize).unwrap();
    let mut c = Client::connect(&pg.admin_url("cubeqc"), NoTls).unwrap();
    c.batch_execute(
        "INSERT INTO instances (station, instance) VALUES ('st1', 'A'), ('st1', 'B');
         INSERT INTO cubes (station, instance, local_id, run_local_id, label, seq, platform, state, verdict,
             effective_verdict, category, no_roll, loaded, uid, criteria)
           VALUES
             -- available: sorted, acceptable, category 3
             ('st1', 'A', 1, 1, '1-00001', 1, 1, 'sorted', 'acceptable', 'acceptable', 3, false, now(), 'u1', 'fp'),
             -- awaiting: reinspect, in a slot
             ('st1', 'A', 2, 1, '1-00002', 2, 2, 'sorted', 'reinspect', 'reinspect', 4, false, now(), 'u2', 'fp'),
             -- decided: reinspect, accepted by a lead
             ('st1', 'A', 3, 1, '1-00003', 3, 3, 'sorted', 'reinspect', 'acceptable', 5, false, now(), 'u3', 'fp'),
             -- awaiting: taken off, classified acceptable, nobody decided
             ('st1', 'A', 4, 1, '1-00004', 4, 4, 'flagged', 'acceptable', 'acceptable', 6, false, now(), 'u4', 'fp'),
             -- decided: taken off, rejected by a lead
             ('st1', 'A', 5, 1, '1-00005', 5, 5, 'flagged', 'acceptable', 'defective', 7, false, now(), 'u5', 'fp'),
             -- decided: taken off, accepted by a lead of the adopted instance B
             ('st1', 'A', 6, 1, '1-00006', 6, 6, 'flagged', 'defective', 'acceptable', 8, false, now(), 'u6', 'fp'),
             -- decided: taken off, measured again from its images
             ('st1', 'A', 7, 1, '1-00007', 7, 7, 'flagged', 'acceptable', 'defective', 9, false, now(), 'u7', 'fp');
         INSERT INTO decisions (station, instance, local_id, cube_local_id, cube_instance, utc, by_user, decision, note)
           VALUES ('st1', 'A', 1, 3, 'A', now(), 'lena', 'accept', ''),
                  ('st1', 'A', 2, 5, 'A', now(), 'lena', 'reject', ''),
                  ('st1', 'B', 1, 6, 'A', now(), 'lena', 'accept', ''),
                  -- a second look queued for the undecided one decides nothing yet; nor does a
                  -- decision on B's cube 4
                  ('st1', 'A', 3, 4, 'A', now(), 'lena', 'remeasure', 'hole looks off'),
                  ('st1', 'B', 2, 4, 'B', now(), 'lena', 'reject', '');
         INSERT INTO remeasurements (station, instance, local_id, cube_local_id, cube_instance, queued, queued_by,
             measured, verdict)
           VALUES ('st1', 'A', 1, 7, 'A', now(), 'lena', now(), 'defective'),
                  ('st1', 'A', 2, 4, 'A', now(), 'lena', NULL, NULL);",
    )
    .unwrap();
    let blocks = super::watch::fleet_inventory(&Central::parse(&pg.admin_url("cubeqc"), None).unwrap(), None).unwrap();
    assert_eq!(blocks.len(), 1, "{blocks:?}");
    // Available: cube 1 (category 3), cube 3 (category 5).
    assert_eq!((blocks[0].cubes, blocks[0].awaiting_review), (2, 2), "{blocks:?}");
}
