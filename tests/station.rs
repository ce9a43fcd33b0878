//! The station end to end on the simulated devices: the real binary and the library's runner over
//! the firmware in simavr behind a real pseudo-terminal, rendered cameras and a SQLite database.
//! Needs the simulated board (`bash setup.sh test` builds it first).

use cubeqc::sim::station::FaultKind;
use cubeqc::station::db::Database;
use cubeqc::station::runner::{self, RunOptions};
use cubeqc::station::StationConfig;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn station_config() -> StationConfig {
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
    let mut cfg = StationConfig::load(Path::new("config/station.toml")).unwrap();
    cfg.sim.speed = 4.0;
    cfg
}

/// Every cube of the run is either sorted into the box of its committed verdict or flagged.
fn check_database(db: &Path, run: i64, cubes: usize) {
    let db = Database::open(db).unwrap();
    let rows = db.cubes(Some(run)).unwrap();
    assert_eq!(rows.len(), cubes);
    for c in &rows {
        match c.state.as_str() {
            "sorted" => assert_eq!(c.box_name, c.verdict, "{c:?}"),
            "flagged" => assert!(c.note.is_some(), "{c:?}"),
            _ => panic!("cube neither sorted nor flagged: {c:?}"),
        }
    }
}

#[test]
fn a_run_sorts_every_cube_as_its_truth_says() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.sqlite");
    let images = dir.path().join("images");
    let out = cubeqc()
        .args(["run", "--sim", "--cubes", "24", "--speed", "4", "--seed", "5", "--db"])
        .arg(&db)
        .arg("--images")
        .arg(&images)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    let last = stdout.lines().last().unwrap();
    assert!(last.starts_with("run 1: 24 cubes, ") && last.ends_with(", 0 unaccounted"), "{last}");
    // A line per cube: its verdict and its box.
    assert_eq!(stdout.lines().filter(|l| l.contains(" box")).count(), 24, "{stdout}");
    let nums: Vec<usize> = last.split([' ', ',']).filter_map(|w| w.parse().ok()).collect();
    assert_eq!(nums[1] + nums[2] + nums[3], 24, "{last}");

    check_database(&db, 1, 24);
    let d = Database::open(&db).unwrap();
    let rows = d.cubes(Some(1)).unwrap();
    // Verdicts against the simulated truth (cubes that rolled).
    let judged: Vec<_> = rows.iter().filter(|c| !c.no_roll).collect();
    let agree = judged.iter().filter(|c| c.verdict == c.truth_verdict).count();
    assert!(agree as f64 >= 0.9 * judged.len() as f64, "{agree}/{}: {rows:?}", judged.len());
    assert_eq!(d.face_count(1).unwrap(), 6 * 24, "every face of every cube is stored");
    // Images of every non-acceptable cube, six per cube, with their paths in the database.
    for c in rows.iter().filter(|c| c.verdict.as_deref() != Some("acceptable")) {
        let folder = images.join("run-1").join(&c.label);
        let n = std::fs::read_dir(&folder).map(|d| d.count()).unwrap_or(0);
        assert_eq!(n, 6, "{}: {n} images in {}", c.label, folder.display());
    }
    assert!(stderr.contains("trigger to motion"), "{stderr}");
}

#[test]
fn every_fault_stops_safely_and_no_cube_is_lost_or_missorted() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = station_config();
    let inject = vec![
        (FaultKind::Serial, 5),
        (FaultKind::Silent, 8),
        (FaultKind::Stall, 11),
        (FaultKind::CameraTimeout, 14),
        (FaultKind::BlackFrame, 17),
        (FaultKind::Database, 20),
    ];
    let opts = RunOptions { cubes: 22, db: dir.path().join("s.sqlite"), inject, inject_arm: vec![], verbose: false };
    let r = runner::run(&cfg, &opts).unwrap();
    assert_eq!(r.faults.len(), 6, "{:#?}", r.faults);
    for (k, word) in [
        ("board", "serial"),
        ("board", "no reply"),
        ("move", "TIMEOUT"),
        ("camera", "no frame"),
        ("black", "black frame"),
        ("database", "readonly"),
    ] {
        assert!(r.faults.iter().any(|f| f.contains(k) && f.contains(word)), "{k}/{word} missing: {:#?}", r.faults);
    }
    // Physical boxes agree with the database; nothing unaccounted.
    assert!(r.misplaced.is_empty(), "{:#?}", r.misplaced);
    assert_eq!(r.unaccounted(), 0, "{}", r.line());
    assert_eq!(r.counts.cubes, 22);
    check_database(&opts.db, r.run, 22);
    // The two faults that leave the stage position unknown flag the cubes on the carousel; the
    // others lose nothing: the retried cycle sorts them.
    let d = Database::open(&opts.db).unwrap();
    let flagged = d.cubes(Some(r.run)).unwrap().into_iter().filter(|c| c.state == "flagged").count();
    assert!((2..=8).contains(&flagged), "{flagged} flagged");
}

#[test]
fn cubes_that_do_not_roll_are_found_and_sent_to_reinspection() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = station_config();
    cfg.sim.no_roll_fraction = 0.3;
    cfg.sim.seed = 9;
    let opts =
        RunOptions { cubes: 16, db: dir.path().join("s.sqlite"), inject: vec![], inject_arm: vec![], verbose: false };
    let r = runner::run(&cfg, &opts).unwrap();
    assert!(r.no_roll_truth.len() >= 2, "{:?}", r.no_roll_truth);
    assert_eq!(r.no_roll_detected, r.no_roll_truth, "detected vs true");
    let d = Database::open(&opts.db).unwrap();
    for c in d.cubes(Some(r.run)).unwrap().iter().filter(|c| c.no_roll) {
        assert_ne!(c.box_name.as_deref(), Some("acceptable"), "{c:?}");
        assert!(c.reasons.as_deref().unwrap_or("").contains("did not roll"), "{c:?}");
    }
    assert!(r.misplaced.is_empty() && r.unaccounted() == 0, "{}", r.line());
}

#[test]
fn kill_minus_nine_loses_nothing_committed_and_restart_flags_the_carousel() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("s.sqlite");
    let mut child = cubeqc()
        .args(["run", "--sim", "--cubes", "60", "--speed", "4", "-q", "--db"])
        .arg(&db)
        .arg("--images")
        .arg(dir.path().join("img"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait until some cubes are sorted, then kill it mid-run.
    let deadline = Instant::now() + Duration::from_secs(300);
    let sorted_before = loop {
        std::thread::sleep(Duration::from_millis(300));
        if let Ok(d) = Database::open(&db) {
            let rows = d.cubes(Some(1)).unwrap_or_default();
            let sorted: Vec<String> = rows.iter().filter(|c| c.state == "sorted").map(|c| c.label.clone()).collect();
            if sorted.len() >= 6 {
                break sorted;
            }
        }
        assert!(Instant::now() < deadline, "the run did not get going");
    };
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    let out = cubeqc().args(["run", "--sim", "--cubes", "0", "--db"]).arg(&db).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("recovered: "), "{stdout}");

    let d = Database::open(&db).unwrap();
    let rows = d.cubes(Some(1)).unwrap();
    for label in &sorted_before {
        let c = rows.iter().find(|c| &c.label == label).unwrap();
        assert_eq!(c.state, "sorted", "a committed sort was lost: {c:?}");
    }
    let flagged: Vec<_> = rows.iter().filter(|c| c.state == "flagged").collect();
    assert!((1..=4).contains(&flagged.len()), "{flagged:?}");
    assert!(flagged.iter().all(|c| c.note.as_deref().unwrap_or("").contains("crash")), "{flagged:?}");
    check_database(&db, 1, rows.len());
}

#[test]
fn the_robot_puts_every_picked_cube_into_the_slot_of_its_category_through_arm_faults() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = station_config();
    cfg.robot.enabled = true;
    cfg.sim.seed = 4;
    let inject_arm = vec![
        (cubeqc::sim::arm::ArmFault::Collision, 6),
        (cubeqc::sim::arm::ArmFault::SuctionFail, 9),
        (cubeqc::sim::arm::ArmFault::Drop, 12),
    ];
    let opts = RunOptions { cubes: 16, db: dir.path().join("s.sqlite"), inject: vec![], inject_arm, verbose: false };
    let r = runner::run(&cfg, &opts).unwrap();
    assert!(r.faults.iter().any(|f| f.contains("arm error 31")), "{:#?}", r.faults);
    assert!(r.faults.iter().any(|f| f.contains("arm connection")), "the dropped connection: {:#?}", r.faults);
    assert!(r.misplaced.is_empty(), "{:#?}", r.misplaced);
    assert_eq!(r.unaccounted(), 0, "{}", r.line());
    assert!(r.slots.iter().sum::<u32>() >= 5, "{:?}", r.slots);
    let d = Database::open(&opts.db).unwrap();
    for c in d.cubes(Some(r.run)).unwrap() {
        match (c.state.as_str(), c.box_name.as_deref()) {
            ("sorted", Some(b)) if b.starts_with("slot ") => {
                assert_ne!(c.verdict.as_deref(), Some("defective"), "{c:?}")
            }
            ("sorted", Some("defective")) | ("flagged", _) => {}
            other => panic!("{other:?}: {c:?}"),
        }
    }
}
