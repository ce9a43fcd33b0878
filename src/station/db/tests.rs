//! Tests of the results database.

use super::migrations::{migration_sql, MIGRATIONS};
use super::*;
use crate::classify::Criteria;

#[test]
fn concurrent_opens_of_a_new_database_migrate_once() {
    // Twenty new files, each opened by four threads at once: the WAL switch and the first reads
    // race (SQLITE_BUSY without the busy handler) about one time in ten.
    let dir = tempfile::tempdir().unwrap();
    for round in 0..20 {
        let path = dir.path().join(format!("race{round}.sqlite"));
        let handles: Vec<_> = (0..4)
            .map(|_| {
                let p = path.clone();
                std::thread::spawn(move || Database::open(&p).map(|d| d.schema_version().unwrap()))
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().unwrap().unwrap(), MIGRATIONS.len() as i64, "round {round}");
        }
    }
}

fn classification(verdict: Verdict, destination: Destination) -> Classification {
    Classification {
        verdict,
        reasons: String::new(),
        category: None,
        z_face: None,
        no_roll: false,
        destination,
        detour: None,
        remeasures: None,
        criteria: "0123456789ab".into(),
    }
}

#[test]
fn cube_lifecycle_counts_and_recovery() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub/station.sqlite");
    let lease = Lease::acquire(&path).unwrap();
    let mut db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let run = db.start_run("simulated", "{}", "pid 1 on test").unwrap();
    let a = db.insert_cube(run, 1, "1-00001", 3, Some("sim00001"), Some(Verdict::Acceptable)).unwrap();
    let b = db.insert_cube(run, 2, "1-00002", 2, None, None).unwrap();
    let c = db.insert_cube(run, 3, "1-00003", 1, None, None).unwrap();
    let d = db.insert_cube(run, 4, "1-00004", 4, None, None).unwrap();
    let face = FaceRow { face: 1, camera: 1, platform: 3, status: "ok".into(), ..Default::default() };
    let cls = classification(Verdict::Acceptable, Destination::Box(Verdict::Acceptable));
    db.commit_classification(a, std::slice::from_ref(&face), &cls).unwrap();
    db.commit_classification(a, &[face.clone(), face], &cls).unwrap(); // a retry replaces the faces
    assert_eq!(db.face_count(run).unwrap(), 2);
    db.mark_sorted(a).unwrap();
    db.commit_classification(b, &[], &classification(Verdict::Defective, Destination::Box(Verdict::Defective)))
        .unwrap();
    // Robot mode: a reinspect cube placed into slot 7 stays reinspect, and is counted so.
    db.commit_classification(d, &[], &classification(Verdict::Reinspect, Destination::Slot(7))).unwrap();
    db.sort_into_slot(d, 7).unwrap();
    assert_eq!(db.slot_count(7).unwrap(), 1);
    assert!(db.mark_sorted(999).is_err(), "no such cube is an error, not a silent no-op");
    drop(db);
    drop(lease);
    // A crash: b (classified) and c (on the carousel) were not sorted.
    let lease = Lease::acquire(&path).unwrap();
    let mut db = Database::open(&path).unwrap();
    let flagged = db.recover(&lease).unwrap();
    assert_eq!(flagged, ["1-00002", "1-00003"]);
    let counts = db.counts(Some(run)).unwrap();
    // One cube in slot 7: the counts reach as far as slot 7.
    let in_slot = vec![0, 0, 0, 0, 0, 0, 1];
    let expected = RunCounts {
        cubes: 4,
        acceptable: 1,
        reinspect: 3,
        defective: 0,
        unaccounted: 0,
        flagged: 2,
        in_box: [1, 0, 0],
        in_slot,
    };
    assert_eq!(counts, expected);
    assert_eq!(db.counts(None).unwrap(), expected, "one run: all runs count the same");
    let rows = db.cubes(Some(run)).unwrap();
    assert_eq!(rows[1].destination, Some(Destination::Box(Verdict::Defective)), "b keeps its committed box");
    assert_eq!(rows[2].destination, Some(Destination::Box(Verdict::Reinspect)));
    assert_eq!((rows[2].state, rows[2].detour), (CubeState::Flagged, Some(Detour::TakenOff)));
    assert_eq!((rows[3].verdict, rows[3].destination), (Some(Verdict::Reinspect), Some(Destination::Slot(7))));
    let _ = c;
    assert!(db.recover(&lease).unwrap().is_empty(), "recovery runs once");
    assert_eq!(db.runs().unwrap()[0].status, RunStatus::Interrupted);
    // The shift lead's queue and decisions.
    let q = db.reinspection_queue("").unwrap();
    assert_eq!(q.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(), ["1-00003", "1-00002"]);
    assert!(db.reinspection_queue("crash").unwrap().len() == 2 && db.reinspection_queue("bump").unwrap().is_empty());
    db.record_decision("1-00002", "lead", Decision::Accept, "edge chip only").unwrap();
    db.record_decision("1-00002", "lead", Decision::Reject, "second look: crack").unwrap();
    let e = db.record_decision("9-99999", "lead", Decision::Accept, "").unwrap_err().to_string();
    assert!(e.contains("no cube labelled 9-99999"), "{e}");
    let q = db.reinspection_queue("").unwrap();
    assert!(q[1].decision.as_deref().unwrap().starts_with("reject by lead"), "{q:?}");
    assert_eq!(db.decisions("1-00002").unwrap().len(), 2);
    assert_eq!(db.cubes(Some(run)).unwrap()[1].state, CubeState::Flagged, "the original result is kept");
    assert_eq!(db.cube_faces("1-00001").unwrap().len(), 2);
    let runs = db.runs().unwrap();
    assert_eq!((runs.len(), runs[0].counts.cubes), (1, 4));
    let csv = dir.path().join("run.csv");
    assert_eq!(db.export_run_csv(run, &csv).unwrap(), 5, "two face rows of a, one row each for b, c and d");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("label,platform,state,verdict,destination,destination_reason"), "{text}");
    assert!(text.contains("1-00004,4,sorted,reinspect,slot 7,"), "{text}");
}

#[test]
fn a_read_only_view_never_writes_and_says_why_it_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ro.sqlite");
    let db = Database::open(&path).unwrap();
    let run = db.start_run("simulated", "{}", "pid 1 on test").unwrap();
    let view = Database::open_read_only(&path).unwrap();
    assert!(view.is_read_only());
    assert_eq!(view.runs().unwrap().len(), 1);
    let e = view.insert_cube(run, 1, "1-00001", 1, None, None).unwrap_err();
    assert!(e.is_write_refused(), "{e}");
    assert!(e.to_string().contains("ro.sqlite") && e.to_string().contains("readonly"), "{e}");
    assert!(Database::open_read_only(&dir.path().join("none.sqlite")).is_err(), "a view creates nothing");
}

#[test]
fn a_write_waits_for_another_connections_lock_then_fails_with_database_locked() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("busy.sqlite");
    let db = Database::open_with_timeout(&path, std::time::Duration::from_millis(200)).unwrap();
    let other = Connection::open(&path).unwrap();
    other.execute_batch("BEGIN IMMEDIATE").unwrap();
    let t0 = std::time::Instant::now();
    let e = db.start_run("simulated", "{}", "me").unwrap_err().to_string();
    assert!(t0.elapsed() >= std::time::Duration::from_millis(190), "it waited the busy timeout");
    assert!(e.contains("busy.sqlite") && e.contains("locked"), "{e}");
    other.execute_batch("ROLLBACK").unwrap();
    db.start_run("simulated", "{}", "me").unwrap();
}

#[test]
fn a_full_disk_is_an_error_on_the_write_that_hit_it() {
    // SQLite's own limit on the file's pages stands in for a full file system here; the
    // station test fills a real (small) file system.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.sqlite");
    let db = Database::open(&path).unwrap();
    let run = db.start_run("simulated", "{}", "me").unwrap();
    let pages: i64 = db.conn.pragma_query_value(None, "page_count", |r| r.get(0)).unwrap();
    db.conn.pragma_update(None, "max_page_count", pages).unwrap();
    let mut err = None;
    for i in 0..10_000u64 {
        if let Err(e) = db.insert_cube(run, i + 1, &format!("1-{i:05}"), 1, None, None) {
            err = Some(e);
            break;
        }
    }
    let e = err.expect("the database filled up");
    assert!(e.is_write_refused() && e.to_string().contains("full"), "{e}");
}

/// A database as a release with schema `version` left it: its migrations' SQL only, none of
/// the later ones.
fn database_at_version(path: &Path, version: usize) -> Connection {
    let conn = Connection::open(path).unwrap();
    for i in 0..version {
        conn.execute_batch(&migration_sql(i)).unwrap();
    }
    conn.pragma_update(None, "user_version", version as i64).unwrap();
    conn
}

/// A database written by the version before the lifecycle enums (schema 3): robot mode stored
/// the slot as the verdict, and a cube that did not roll as defective.
#[test]
fn migration_4_separates_what_a_cube_is_from_where_it_went() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.sqlite");
    {
        let conn = database_at_version(&path, 3);
        conn.execute_batch(
            "INSERT INTO runs VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, category, no_roll, box, loaded_utc)
             VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'slot 47', 47, 0, 'slot 47', 't'),
                    (2, 1, 2, '1-00002', 2, 'sorted', 'slot 5', 5, 0, 'slot 5', 't'),
                    (3, 1, 3, '1-00003', 3, 'sorted', 'defective', NULL, 1, 'defective', 't');",
        )
        .unwrap();
        // Cube 1: every face nominal (acceptable). Cube 2: face 1's x hole 2.92 + 0.20 mm, in
        // the reinspection band (0.19 < 0.20 ≤ 0.21). Cube 3: nominal faces 1–3, no roll.
        let mut st = conn
            .prepare(
                "INSERT INTO faces (cube_id, face, camera, platform, orientation, status,
                   x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, p_bump) VALUES (?1, ?2, ?3, 1, 0, 'ok', ?4, 2.92, 10.215, 10.215, 0.0)",
            )
            .unwrap();
        for cube in 1..=3i64 {
            for camera in 1..=6i64 {
                let face = [0, 1, 2, 3, 6, 5, 4][camera as usize];
                let x = if cube == 2 && camera == 1 { 3.12 } else { 2.92 };
                if cube == 3 && camera > 3 {
                    continue;
                }
                st.execute(params![cube, face, camera, x]).unwrap();
            }
        }
    }
    let db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let rows = db.cubes(None).unwrap();
    let got: Vec<_> = rows.iter().map(|c| (c.verdict, c.destination, c.detour)).collect();
    assert_eq!(
        got,
        [
            (Some(Verdict::Acceptable), Some(Destination::Slot(47)), None),
            (Some(Verdict::Reinspect), Some(Destination::Slot(5)), None),
            (Some(Verdict::Reinspect), Some(Destination::Box(Verdict::Defective)), Some(Detour::NoRoll)),
        ]
    );
    let c = db.counts(Some(1)).unwrap();
    assert_eq!((c.acceptable, c.reinspect, c.defective, c.placed()), (1, 2, 0, 2));
}

/// A database of the release before the station's second look (schema 7) with a cube waiting
/// in the second-pass queue: migration 8 keeps the row, and the station can still take it.
#[test]
fn a_version_7_second_pass_queue_is_kept_and_can_be_measured_on_the_station() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v7.sqlite");
    {
        let conn = database_at_version(&path, 7);
        conn.execute_batch(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
               VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, tag, state, verdict, no_roll, destination, loaded_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sim00001', 'sorted', 'reinspect', 0, 'reinspect', 't');
             INSERT INTO remeasurements (id, cube_id, queued_utc, queued_by) VALUES (1, 1, 'q', 'lead1');",
        )
        .unwrap();
    }
    let mut db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64, "migrated to the latest");
    let looks = db.remeasurements("1-00001").unwrap();
    assert_eq!((looks.len(), looks[0].queued_by.as_str(), looks[0].measured_as.clone()), (1, "lead1", None));
    assert_eq!(db.waiting_second_look("1-00001").unwrap(), Some((1, Some("sim00001".to_string()))));
    // Loaded again under a new label: its verdict fills the old queue row.
    let run = db.start_run("simulated", "{}", "me").unwrap();
    let again = db.insert_cube(run, 1, "2-00001", 3, Some("sim00001"), None).unwrap();
    let c = Classification {
        remeasures: Some(1),
        ..classification(Verdict::Defective, Destination::Box(Verdict::Defective))
    };
    db.commit_classification(again, &[], &c).unwrap();
    let looks = db.remeasurements("1-00001").unwrap();
    assert_eq!((looks[0].verdict, looks[0].measured_as.as_deref()), (Some(Verdict::Defective), Some("2-00001")));
    assert_eq!(db.waiting_second_look("1-00001").unwrap(), None);
}

#[test]
fn a_version_5_database_gains_users_audit_and_the_second_pass_queue_and_keeps_its_cubes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v5.sqlite");
    {
        let conn = database_at_version(&path, 5);
        conn.execute_batch(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
               VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, no_roll, destination, loaded_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'reinspect', 0, 'reinspect', 't');",
        )
        .unwrap();
    }
    let mut db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    assert_eq!(db.cubes(None).unwrap()[0].verdict, Some(Verdict::Reinspect), "the old cube is kept");
    assert!(db.users().unwrap().is_empty() && db.audit_rows().unwrap().is_empty());
    // The old cube can be decided on: the decision is audited and queues a second look.
    let lead = Actor { name: "lead1".into(), role: Role::Lead };
    db.record_decision_by(&lead, "1-00001", Decision::Remeasure, "").unwrap();
    assert_eq!(db.remeasure_queue().unwrap(), vec![(1, "1-00001".to_string())]);
    let trail = db.audit_rows().unwrap();
    assert_eq!((trail.len(), trail[0].action.as_str(), trail[0].before.as_str()), (1, "decision", "reinspect sorted"));
}

#[test]
fn changes_are_numbered_in_commit_order_and_batches_are_complete_up_to_their_mark() {
    let db = Database::in_memory().unwrap();
    let run = db.start_run("simulated", "{}", "me").unwrap();
    let a = db.insert_cube(run, 1, "1-00001", 1, None, None).unwrap();
    let b = db.insert_cube(run, 2, "1-00002", 2, None, None).unwrap();
    db.event(Some(run), 5, "start", "hello").unwrap();
    // run, a, b, event: four changes.
    let all = db.changes_since(0, 100).unwrap();
    assert_eq!((all.runs.len(), all.cubes.len(), all.events.len(), all.up_to), (1, 2, 1, 4));
    assert_eq!(db.changes_pending(0).unwrap(), 4);
    assert_eq!(db.changes_pending(all.up_to).unwrap(), 0);
    // An update renumbers the row: it is pending again, once.
    db.flag(a, "test").unwrap();
    assert_eq!(db.changes_pending(4).unwrap(), 1);
    let next = db.changes_since(4, 100).unwrap();
    assert_eq!((next.cubes.len(), next.cubes[0].state, next.up_to), (1, CubeState::Flagged, 5));
    // With one row per table the batch stops at the smallest last number of a full table: the
    // run (1), so that nothing numbered ≤ up_to is left out.
    let small = db.changes_since(0, 1).unwrap();
    assert_eq!((small.up_to, small.runs.len(), small.cubes.len(), small.events.len()), (1, 1, 0, 0));
    let rest = db.changes_since(small.up_to, 1).unwrap();
    assert_eq!((rest.up_to, rest.cubes.len()), (3, 1), "b (3) comes before a's new number (5)");
    assert_eq!(rest.cubes[0].id, b);
    // The station's name is claimed once.
    db.claim_station("st1").unwrap();
    db.claim_station("st1").unwrap();
    let e = db.claim_station("st2").unwrap_err().to_string();
    assert!(e.contains("belongs to station st1, not st2"), "{e}");
}

/// A database of the release before the unattended station (schema 8) with a sorted cube in a slot:
/// migration 9 keeps the cube and the slot count, and the input box and blocked slots work on it.
#[test]
fn a_version_8_database_gains_the_input_box_and_keeps_its_cubes_and_slots() {
    use crate::station::input_box::{BoxShape, InputPosition};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v8.sqlite");
    {
        let conn = database_at_version(&path, 8);
        conn.execute_batch(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
               VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, no_roll, destination, loaded_utc, sorted_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'acceptable', 0, 'slot 7', 't', 't');
             INSERT INTO slots (category, count) VALUES (7, 1);",
        )
        .unwrap();
    }
    let mut db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    assert_eq!(db.cubes(None).unwrap().len(), 1);
    assert_eq!(db.slot_counts().unwrap()[6], 1);
    assert_eq!(db.input_box().unwrap(), None);
    let shape: BoxShape = "2x1x1".parse().unwrap();
    db.use_input_box("B1", shape).unwrap();
    let run = db.start_run("simulated", "{}", "test").unwrap();
    let cube = NewCube { run, seq: 1, label: "2-00001", platform: 1, tag: None, truth: None };
    db.insert_cube_from(&cube, ("B1", InputPosition { layer: 0, row: 0, column: 0 })).unwrap();
    let c = db.input_counts("B1", shape).unwrap();
    assert_eq!((c.picked, c.to_go), (1, 1));
    db.block_slot(7, "jammed").unwrap();
    assert_eq!(db.blocked_slots().unwrap(), vec![(7, "jammed".to_string())]);
    assert_eq!(db.slot_counts().unwrap()[6], 1, "blocking keeps the count");
}

/// Schema 9 → 10: the counts per run are backfilled from the cubes already recorded, then kept by
/// the triggers through inserts, updates and the queue's index.
#[test]
fn a_version_9_database_gains_counts_kept_as_it_goes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v9.sqlite");
    {
        let conn = database_at_version(&path, 9);
        conn.execute_batch(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
               VALUES (1, 't', NULL, 'running', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, no_roll, destination, loaded_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'acceptable', 0, 'acceptable', 't'),
                      (2, 1, 2, '1-00002', 2, 'sorted', 'reinspect', 0, 'reinspect', 't'),
                      (3, 1, 3, '1-00003', 3, 'sorted', 'defective', 0, 'defective', 't'),
                      (4, 1, 4, '1-00004', 4, 'on_carousel', NULL, 0, NULL, 't');",
        )
        .unwrap();
    }
    let mut db = Database::open(&path).unwrap();
    let c = db.counts(Some(1)).unwrap();
    // Hand count: 4 cubes, one of each verdict sorted, one still on the carousel (unaccounted).
    assert_eq!((c.cubes, c.acceptable, c.reinspect, c.defective, c.unaccounted), (4, 1, 1, 1, 1));
    assert_eq!(c.in_box, [1, 1, 1]);
    // A crash leaves cube 4 on the carousel: the restart flags it, and the counts follow.
    let lease = Lease::acquire(&path).unwrap();
    assert_eq!(db.recover(&lease).unwrap(), ["1-00004"]);
    let c = db.counts(Some(1)).unwrap();
    assert_eq!((c.cubes, c.reinspect, c.flagged, c.unaccounted), (4, 2, 1, 0));
    assert_eq!(db.counts(None).unwrap(), c, "one run: the record's counts are the run's");
    let run = db.start_run("simulated", "{}", "test").unwrap();
    db.insert_cube(run, 1, "2-00001", 1, None, None).unwrap();
    assert_eq!(db.counts(Some(run)).unwrap().cubes, 1);
    assert_eq!(db.counts(None).unwrap().cubes, 5);
    let history = db.runs().unwrap();
    assert_eq!(history.iter().map(|r| r.counts.cubes).collect::<Vec<_>>(), [1, 4], "newest first");
    // The queue: the reinspect box's cube and the flagged one, newest first, paged.
    let (page, total) = db.reinspection_queue_page("", 0, 1).unwrap();
    assert_eq!((page.len(), total), (1, 2));
    assert_eq!(page[0].label, "1-00004");
    let (page, _) = db.reinspection_queue_page("", 1, 10).unwrap();
    assert_eq!(page[0].label, "1-00002");
}

/// A database of schema 10 (before real cameras): its faces keep their values and gain the frame
/// they were measured on as unknown; runs gain their cameras' settings.
#[test]
fn a_version_10_database_gains_frames_and_camera_settings_and_keeps_its_faces() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v10.sqlite");
    {
        let conn = database_at_version(&path, 10);
        conn.execute_batch(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
               VALUES (1, 't', 't', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, no_roll, destination, loaded_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'acceptable', 0, 'acceptable', 't');
             INSERT INTO faces (cube_id, face, camera, platform, orientation, status, x_hole_mm, y_hole_mm, size_x_mm, size_y_mm, p_bump)
               VALUES (1, 1, 1, 1, 0, 'ok', 2.92, 2.95, 10.215, 10.21, 0.0);",
        )
        .unwrap();
    }
    let db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let rows = db.face_rows(1).unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0].values_mm, Some([2.92, 2.95, 10.215, 10.21]));
    assert_eq!((rows[0].frame_sequence, rows[0].exposed_after_ready_ms, rows[0].edge_sigma_px), (None, None, None));
    assert!(db.run_camera_hashes(1).unwrap().is_empty(), "an old run recorded no camera settings");
}

#[test]
fn a_version_11_database_learns_the_criteria_its_runs_can_prove_and_its_cubes_effective_verdicts() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v11.sqlite");
    // Run 1 named a criteria file that has not changed since before it started (proven); run 2
    // named one written after it started (it may have held anything then: unknown).
    let paper = dir.path().join("paper.toml");
    std::fs::write(&paper, "[hole]\nnominal_mm = 2.92\n").unwrap();
    let later = dir.path().join("later.toml");
    std::fs::write(&later, "[size]\nreinspect_mm = 0.2\n").unwrap();
    let config = |p: &Path| serde_json::json!({ "analysis": { "criteria": p.display().to_string() } }).to_string();
    {
        let conn = database_at_version(&path, 11);
        conn.execute(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config)
               VALUES (1, '2099-01-01T00:00:00Z', '2099-01-01T01:00:00Z', 'ended', 'simulated', 'cubeqc 0.1.0', ?1),
                      (2, '2000-01-01T00:00:00Z', '2000-01-01T01:00:00Z', 'ended', 'simulated', 'cubeqc 0.1.0', ?2)",
            rusqlite::params![config(&paper), config(&later)],
        )
        .unwrap();
        conn.execute_batch(
            "INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, category, no_roll, destination, loaded_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'reinspect', 7, 0, 'reinspect', 't'),
                      (2, 1, 2, '1-00002', 2, 'sorted', 'acceptable', 9, 0, 'acceptable', 't'),
                      (3, 1, 3, '1-00003', 3, 'sorted', 'reinspect', NULL, 0, 'reinspect', 't'),
                      (4, 2, 1, '2-00001', 1, 'sorted', 'defective', NULL, 0, 'defective', 't');
             INSERT INTO decisions (cube_id, utc, user, decision, note) VALUES
               (1, '2099-01-02T00:00:00Z', 'lead1', 'accept', ''),
               (2, '2099-01-02T00:00:01Z', 'lead1', 'reject', 'chipped'),
               (2, '2099-01-02T00:00:02Z', 'lead1', 'remeasure', ''),
               (3, '2099-01-02T00:00:03Z', 'lead1', 'remeasure', '');
             INSERT INTO remeasurements (cube_id, queued_utc, queued_by, measured_utc, verdict, new_cube_id)
               VALUES (3, '2099-01-02T00:00:03Z', 'lead1', '2099-01-03T00:00:00Z', 'acceptable', 4);",
        )
        .unwrap();
    }
    let db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let instance = db.instance().unwrap();
    assert_eq!(instance.len(), 16, "an instance id of 16 hex digits: {instance}");
    // The paper's criteria with the one key the file sets (the paper's value): the built-in
    // criteria's fingerprint, worked out here from the canonical text the criteria give.
    let proven = Criteria::default().fingerprint();
    type Row = (String, Option<String>, Option<String>, Option<i64>);
    let cubes: Vec<Row> = db
        .conn
        .prepare("SELECT label, criteria, effective_verdict, superseded_by FROM cubes ORDER BY id")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(
        cubes,
        vec![
            ("1-00001".into(), Some(proven.clone()), Some("acceptable".into()), None),
            // Rejected, then sent to be re-measured: the rejection stands until a second look.
            ("1-00002".into(), Some(proven.clone()), Some("defective".into()), None),
            // Its second look on the station is cube 4: superseded, counted once.
            ("1-00003".into(), Some(proven.clone()), Some("reinspect".into()), Some(4)),
            ("2-00001".into(), Some("unknown".into()), Some("defective".into()), None),
        ]
    );
    let runs: Vec<String> = [1, 2].iter().map(|r| db.run_criteria(*r).unwrap()[0].1.clone()).collect();
    assert_eq!(runs, vec![proven.clone(), "unknown".to_string()]);
    let (categories, text) = db.criteria_text(&proven).unwrap().unwrap();
    assert_eq!(categories, 48);
    assert_eq!(Criteria::from_canonical(&text).unwrap(), Criteria::default());
    // The counts by criteria: the superseded row is not counted.
    let counts = db.counts_by_criteria().unwrap();
    assert_eq!(counts.iter().map(|c| c.cubes).sum::<u64>(), 3, "{counts:?}");
    assert!(counts.iter().any(|c| c.criteria == "unknown" && c.verdict == Verdict::Defective), "{counts:?}");
}

/// A database of schema 13 holding cubes: each gets the uid derived from its instance, id, label
/// and load time (worked out by hand: the first 128 bits of SHA-256 of
/// "0123456789abcdef 1 1-00001 2026-01-02T03:04:05Z", version 8, RFC 9562 variant), its change
/// number stays (nothing is sent again), and a cube loaded afterwards gets a UUIDv7.
#[test]
fn a_version_13_database_gives_its_cubes_uids_without_sending_them_again() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v13.sqlite");
    {
        let conn = database_at_version(&path, 13);
        conn.execute_batch(
            "INSERT INTO meta (key, value) VALUES ('instance', '0123456789abcdef');
             INSERT INTO runs (id, started_utc, status, mode, software, config)
               VALUES (1, '2026-01-02T03:00:00Z', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, no_roll, destination, loaded_utc)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'acceptable', 0, 'acceptable', '2026-01-02T03:04:05Z'),
                      (2, 1, 2, '1-00002', 2, 'sorted', 'acceptable', 0, 'acceptable', '2026-01-02T03:04:09Z');",
        )
        .unwrap();
    }
    let seqs = |db: &Database| -> Vec<(i64, i64)> {
        db.conn
            .prepare("SELECT id, change_seq FROM cubes ORDER BY id")
            .unwrap()
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .unwrap()
            .map(Result::unwrap)
            .collect()
    };
    let before = {
        let conn = Connection::open(&path).unwrap();
        let mut st = conn.prepare("SELECT id, change_seq FROM cubes ORDER BY id").unwrap();
        st.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?)))
            .unwrap()
            .map(Result::unwrap)
            .collect::<Vec<_>>()
    };
    let db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    assert_eq!(db.cube_uid("1-00001").unwrap().as_deref(), Some("35f6592e-d29b-8a9e-a27c-ea461a981cba"));
    let second = db.cube_uid("1-00002").unwrap().unwrap();
    assert_ne!(second, "35f6592e-d29b-8a9e-a27c-ea461a981cba");
    assert_eq!(seqs(&db), before, "no change number moved");
    // A change after the migration still moves the cube's number.
    db.conn.execute("UPDATE cubes SET note = 'x' WHERE id = 1", []).unwrap();
    assert!(seqs(&db)[0].1 > before[0].1);
    let id = db.insert_cube(1, 3, "1-00003", 3, None, None).unwrap();
    let uid: String = db.conn.query_row("SELECT uid FROM cubes WHERE id = ?1", [id], |r| r.get(0)).unwrap();
    let (hex, parts): (String, Vec<usize>) = (uid.replace('-', ""), uid.split('-').map(str::len).collect());
    assert_eq!(parts, vec![8, 4, 4, 4, 12], "{uid}");
    assert_eq!(&hex[12..13], "7", "a UUIDv7: {uid}");
    let ms = u64::from_str_radix(&hex[..12], 16).unwrap();
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64;
    assert!(now.abs_diff(ms) < 60_000, "its first 48 bits are the time it was loaded: {uid}");
}

/// One count: a sorted reinspect cube that a lead accepts is counted as acceptable from then on
/// (it still lies in the reinspection box), one a lead rejects as defective; the run's cube count
/// stays. Worked by hand: 3 acceptable + 2 reinspect, one accepted and one rejected → 4, 0, 1.
#[test]
fn a_leads_decision_moves_the_run_counts_to_the_effective_verdict() {
    use crate::station::access::Actor;
    use crate::station::record::{Decision, Role};
    let dir = tempfile::tempdir().unwrap();
    let mut db = Database::open(&dir.path().join("s.sqlite")).unwrap();
    let run = db.start_run("simulated", "{}", "test").unwrap();
    for (i, v) in
        [Verdict::Acceptable, Verdict::Acceptable, Verdict::Acceptable, Verdict::Reinspect, Verdict::Reinspect]
            .into_iter()
            .enumerate()
    {
        let id = db.insert_cube(run, i as u64 + 1, &format!("1-{:05}", i + 1), i + 1, None, None).unwrap();
        db.commit_classification(id, &[], &classification(v, Destination::Box(v))).unwrap();
        db.mark_sorted(id).unwrap();
    }
    let before = db.counts(Some(run)).unwrap();
    assert_eq!((before.cubes, before.acceptable, before.reinspect, before.defective), (5, 3, 2, 0));
    let lead = Actor { name: "lead1".into(), role: Role::Lead };
    db.record_decision_by(&lead, "1-00004", Decision::Accept, "").unwrap();
    db.record_decision_by(&lead, "1-00005", Decision::Reject, "chipped").unwrap();
    let after = db.counts(Some(run)).unwrap();
    assert_eq!((after.cubes, after.acceptable, after.reinspect, after.defective), (5, 4, 0, 1));
    assert_eq!(after.in_box, before.in_box, "the cubes stay where they lie");
    assert_eq!(db.counts(None).unwrap(), after);
}

/// A database of schema 14 holding a run whose reinspect cube a lead accepted and a cube a second
/// look stands for: migration 15 counts them again by effective verdict, the superseded cube not
/// at all. Worked by hand: cubes 1 (acceptable), 2 (reinspect, accepted → acceptable), 3
/// (reinspect, superseded by 4), 4 (acceptable) → 3 cubes, 3 acceptable, 0 reinspect.
#[test]
fn a_version_14_database_counts_its_runs_again_by_effective_verdict() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v14.sqlite");
    {
        let conn = database_at_version(&path, 14);
        conn.execute_batch(
            "INSERT INTO meta (key, value) VALUES ('instance', '0123456789abcdef');
             INSERT INTO runs (id, started_utc, status, mode, software, config)
               VALUES (1, '2026-01-02T03:00:00Z', 'ended', 'simulated', 'cubeqc 0.1.0', '{}');
             INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, effective_verdict, no_roll,
                 destination, loaded_utc, uid)
               VALUES (1, 1, 1, '1-00001', 1, 'sorted', 'acceptable', 'acceptable', 0, 'acceptable', 't', 'u1'),
                      (2, 1, 2, '1-00002', 2, 'sorted', 'reinspect', 'acceptable', 0, 'reinspect', 't', 'u2'),
                      (3, 1, 3, '1-00003', 3, 'sorted', 'reinspect', 'reinspect', 0, 'reinspect', 't', 'u3'),
                      (4, 1, 4, '1-00004', 3, 'sorted', 'acceptable', 'acceptable', 0, 'acceptable', 't', 'u4');
             UPDATE cubes SET superseded_by = 4 WHERE id = 3;",
        )
        .unwrap();
    }
    let db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let c = db.counts(Some(1)).unwrap();
    assert_eq!((c.cubes, c.acceptable, c.reinspect, c.defective), (3, 3, 0, 0), "{c:?}");
    assert_eq!(c.in_box, [2, 1, 0], "the accepted cube still lies in the reinspection box");
}

/// An adoption walks the station's rows beside the central record's in id order: a row is kept
/// where the central record holds its id with its key (under whichever instance holds it, one id
/// possibly under two), sent otherwise; afterwards a batch's lookup finds exactly the kept rows
/// and the earlier instance of a cube a decision names.
#[test]
fn an_adoption_keeps_the_rows_the_central_record_holds_by_id_and_key_and_a_batch_finds_them() {
    let mut db = Database::in_memory().unwrap();
    let run = db.start_run("simulated", "{}", "me").unwrap();
    for i in 1..=5u64 {
        db.insert_cube(run, i, &format!("1-{i:05}"), i as usize, None, None).unwrap();
    }
    db.record_decision("1-00002", "lena", Decision::Accept, "fine").unwrap();
    // A cube's key is its uid; a run's its start.
    let key = |id: i64| db.cube_uid(&format!("1-{id:05}")).unwrap().unwrap();
    let started = db.changes_since(0, 100).unwrap().runs[0].started_utc.clone();
    let central_cubes = vec![
        (1, key(1), "A".to_string()),
        // Id 2 twice: another history's cube under A, this one under B.
        (2, "0190a0b0-0000-7000-8000-000000000000".to_string(), "A".to_string()),
        (2, key(2), "B".to_string()),
        // Id 3 with another cube's key: not this cube.
        (3, key(4), "A".to_string()),
        (4, key(4), "A".to_string()),
        (9, "0190a0b0-0000-7000-8000-000000000009".to_string(), "A".to_string()),
    ];
    let by = crate::station::access::Actor { name: "lena".into(), role: Role::Lead };
    let refused = db.begin_adoption(&crate::station::access::Actor::operator()).err().unwrap();
    assert!(refused.to_string().contains("needs a lead"), "{refused}");
    let mut a = db.begin_adoption(&by).unwrap();
    a.compare("cubes", &mut central_cubes.into_iter()).unwrap();
    a.compare("runs", &mut vec![(run, started, "A".to_string())].into_iter()).unwrap();
    a.compare("decisions", &mut std::iter::empty()).unwrap();
    assert_eq!((a.kept, a.to_send), (4, 3), "the run and cubes 1, 2, 4 kept; cubes 3, 5 and the decision sent");
    a.finish(&by, "old", "new1", "tok", "restored").unwrap();
    assert_eq!(db.instance().unwrap(), "new1");
    // Changes 1‥6 are the run and cubes 1‥5 in their insert order: forwarding starts before
    // cube 3's change, number 4.
    assert_eq!(db.adopted_start("new1").unwrap(), 3);
    assert_eq!(db.adopted_start("old").unwrap(), 0, "only for the instance the adoption made");

    let batch = db.changes_since(0, 100).unwrap();
    let found = db.elsewhere_in(&batch).unwrap();
    let rows: std::collections::BTreeMap<_, _> = found.rows.iter().map(|(k, v)| (k.clone(), v.as_str())).collect();
    let want: std::collections::BTreeMap<_, _> = [
        (("cubes".to_string(), 1), "A"),
        (("cubes".to_string(), 2), "B"),
        (("cubes".to_string(), 4), "A"),
        (("runs".to_string(), run), "A"),
    ]
    .into_iter()
    .collect();
    assert_eq!(rows, want, "each kept row with the instance that holds it");
    assert_eq!(found.cubes.get(&2).map(String::as_str), Some("B"), "the decision names cube 2 of instance B");
    assert_eq!(found.cubes.len(), 1);
    let mut left = batch.clone();
    let earlier = left.split_elsewhere(&found.rows);
    let ids = |b: &SyncBatch| b.cubes.iter().map(|c| c.id).collect::<Vec<_>>();
    assert_eq!(earlier.keys().collect::<Vec<_>>(), ["A", "B"]);
    assert_eq!((ids(&earlier["A"]), earlier["A"].runs.len(), ids(&earlier["B"])), (vec![1, 4], 1, vec![2]));
    assert!(earlier.values().all(|b| b.up_to == batch.up_to));
    assert_eq!(left.decisions.len(), 1, "the decision is this instance's own row");
    assert_eq!(left.cubes.iter().map(|c| c.id).collect::<Vec<_>>(), vec![3, 5]);
}

/// A version-15 database keeps its stops through migration 16, the latched one still latched; its
/// reset then records the Unix login beside the station user, and the audit trail says it too.
#[test]
fn a_version_15_database_keeps_its_latched_stop_and_records_who_reset_it_by_unix_login() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v15.sqlite");
    {
        let conn = database_at_version(&path, 15);
        conn.execute_batch(
            "INSERT INTO stops (id, utc, how, unix_user, report, reset_utc, reset_by, recovered_utc, recovered_by)
               VALUES (1, '2026-12-01T08:00:00Z', 'socket', 'nobody', 'emergency stop: stage stopped at rest in 9 ms',
                       '2026-12-01T08:05:00Z', 'lead1', '2026-12-01T08:06:00Z', 'lead1'),
                      (2, '2026-12-02T09:00:00Z', 'button', NULL, 'emergency stop: stage stopped at rest in 8 ms',
                       NULL, NULL, NULL, NULL);",
        )
        .unwrap();
    }
    let mut db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let status = db.stop_status().unwrap();
    assert_eq!(status.line(), "stop: latched since 2026-12-02T09:00:00Z (emergency stop from the button)");
    let lead = crate::station::access::Actor { name: "lena".into(), role: Role::Lead };
    db.reset_stop(2, &lead, Some("lena-login")).unwrap();
    let row: (String, String, Option<String>) = db
        .conn
        .query_row("SELECT reset_by, reset_unix, recovered_unix FROM stops WHERE id = 2", [], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?))
        })
        .unwrap();
    assert_eq!(row, ("lena".to_string(), "lena-login".to_string(), None));
    let earlier: Option<String> =
        db.conn.query_row("SELECT reset_unix FROM stops WHERE id = 1", [], |r| r.get(0)).unwrap();
    assert_eq!(earlier, None, "not known for a reset before migration 16");
    let last = db.audit_rows().unwrap().pop().unwrap();
    assert_eq!((last.user.as_str(), last.after.as_str()), ("lena", "reset (Unix user lena-login)"));
}

/// A version-12 database with its users migrates to 13: the users keep their roles and
/// passwords, no stop is on record, a user can be linked to a Unix login (one login names one
/// user: linking it again moves it), and a stop is recorded and latched.
#[test]
fn a_version_12_database_keeps_its_users_and_gains_stops_and_unix_logins() {
    use crate::station::access::{hash_password, Actor};
    use crate::station::record::StopSource;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v12.sqlite");
    {
        let conn = database_at_version(&path, 12);
        // What migration 12's own step left in such a database: its instance.
        conn.execute("INSERT INTO meta (key, value) VALUES ('instance', '0123456789abcdef')", []).unwrap();
        let phc = hash_password("correct horse").unwrap();
        conn.execute(
            "INSERT INTO users (name, role, password_phc, disabled, created_utc) VALUES
               ('lena', 'lead', ?1, 0, '2026-10-01T08:00:00Z'),
               ('otto', 'operator', ?1, 0, '2026-10-01T08:00:00Z'),
               ('gone', 'operator', ?1, 1, '2026-10-01T08:00:00Z')",
            [&phc],
        )
        .unwrap();
    }
    let mut db = Database::open(&path).unwrap();
    assert_eq!(db.schema_version().unwrap(), MIGRATIONS.len() as i64);
    let users: Vec<(String, Role, bool)> = db.users().unwrap().into_iter().map(|(n, r, d, _)| (n, r, d)).collect();
    assert_eq!(
        users,
        vec![
            ("gone".to_string(), Role::Operator, true),
            ("lena".to_string(), Role::Lead, false),
            ("otto".to_string(), Role::Operator, false)
        ]
    );
    let lena = db.sign_in("lena", "correct horse").unwrap().unwrap();
    assert_eq!((lena.name.as_str(), lena.role), ("lena", Role::Lead));
    assert!(db.stop_status().unwrap().is_none());
    let admin = Actor::command_line();
    assert_eq!(db.user_for_unix("lpiet").unwrap(), None, "no login is linked by the migration");
    db.link_unix("lena", "lpiet", &admin).unwrap();
    assert_eq!(db.user_for_unix("lpiet").unwrap().map(|a| a.name), Some("lena".to_string()));
    db.link_unix("otto", "lpiet", &admin).unwrap();
    assert_eq!(db.user_for_unix("lpiet").unwrap().map(|a| a.name), Some("otto".to_string()), "moved, not shared");
    db.link_unix("gone", "old", &admin).unwrap();
    assert_eq!(db.user_for_unix("old").unwrap(), None, "a disabled user acts for nobody");
    db.record_stop(StopSource::Socket, Some("lpiet"), "emergency stop: stage stopped at rest in 9 ms").unwrap();
    let line = db.stop_status().unwrap().line();
    assert!(line.starts_with("stop: latched since 20") && line.contains("lpiet"), "{line}");
}
