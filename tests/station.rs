//! The station end to end on the simulated devices: the real binary and the library's runner over
//! the firmware in simavr behind a real pseudo-terminal, rendered cameras and a SQLite database.
//! Needs the simulated board (`bash setup.sh test` builds it first).

use cubeqc::classify::Verdict;
use cubeqc::sim::runner::{self, RunInjection, RunOptions};
use cubeqc::station::db::Database;
use cubeqc::station::hooks::{ArmFault, Injection};
use cubeqc::station::{CubeState, Decision, Destination, Detour, FaultKind, StationConfig};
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

/// Valve station: every cube of the run is either sorted into the box of its committed verdict or
/// flagged.
fn check_database(db: &Path, run: i64, cubes: usize) {
    let db = Database::open_read_only(db).unwrap();
    let rows = db.cubes(Some(run)).unwrap();
    assert_eq!(rows.len(), cubes);
    for c in &rows {
        match c.state {
            CubeState::Sorted => assert_eq!(c.destination, c.verdict.map(Destination::Box), "{c:?}"),
            CubeState::Flagged => assert!(c.note.is_some() && c.detour == Some(Detour::TakenOff), "{c:?}"),
            _ => panic!("cube neither sorted nor flagged: {c:?}"),
        }
    }
}

fn device(i: Injection, cycle: u64) -> (RunInjection, u64) {
    (RunInjection::Device(i), cycle)
}

/// The numbers of the summary line `run R: N cubes, A acceptable, S reinspect, D defective, L unaccounted`.
fn summary(stdout: &str) -> Vec<usize> {
    let last = stdout.lines().rfind(|l| l.starts_with("run ")).unwrap_or_else(|| panic!("no summary: {stdout}"));
    last.split([' ', ',', ':']).filter_map(|w| w.parse().ok()).collect()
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
    assert_eq!(stdout.lines().filter(|l| l.ends_with(" box")).count(), 24, "{stdout}");
    let nums: Vec<usize> = last.split([' ', ',']).filter_map(|w| w.parse().ok()).collect();
    assert_eq!(nums[1] + nums[2] + nums[3], 24, "{last}");

    check_database(&db, 1, 24);
    let d = Database::open_read_only(&db).unwrap();
    let rows = d.cubes(Some(1)).unwrap();
    // Verdicts against the simulated truth (cubes that rolled).
    let judged: Vec<_> = rows.iter().filter(|c| !c.no_roll).collect();
    let agree = judged.iter().filter(|c| c.verdict == c.truth_verdict).count();
    assert!(agree as f64 >= 0.9 * judged.len() as f64, "{agree}/{}: {rows:?}", judged.len());
    assert_eq!(d.face_count(1).unwrap(), 6 * 24, "every face of every cube is stored");
    // Images of every non-acceptable cube, six per cube, with their paths in the database.
    for c in rows.iter().filter(|c| c.verdict != Some(Verdict::Acceptable)) {
        let folder = images.join("run-1").join(&c.label);
        let n = std::fs::read_dir(&folder).map(|d| d.count()).unwrap_or(0);
        assert_eq!(n, 6, "{}: {n} images in {}", c.label, folder.display());
    }
    assert!(stderr.contains("trigger to motion"), "{stderr}");
}

#[test]
fn every_fault_stops_safely_and_no_cube_is_lost_or_missorted() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = station_config();
    // The `db` fault: another connection holds the write lock until the station has met it and
    // raised its database fault; each write waits this busy timeout first.
    cfg.storage.busy_timeout_ms = 1000;
    let inject = vec![
        device(Injection::Serial, 5),
        device(Injection::Silent, 8),
        device(Injection::Stall, 11),
        device(Injection::CameraTimeout, 14),
        device(Injection::BlackFrame, 17),
        device(Injection::DatabaseLocked, 20),
    ];
    let opts = RunOptions {
        cubes: 22,
        db: dir.path().join("s.sqlite"),
        inject,
        verbose: false,
        central: None,
        automatic: false,
    };
    let r = runner::run(&cfg, &opts).unwrap();
    assert_eq!(r.faults.len(), 6, "{:#?}", r.faults);
    for (k, word) in [
        ("board", "serial"),
        ("board", "no reply"),
        ("move", "TIMEOUT"),
        ("camera", "no frame"),
        ("black", "black frame"),
        ("database", "database is locked"),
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
    let d = Database::open_read_only(&opts.db).unwrap();
    let flagged = d.cubes(Some(r.run)).unwrap().into_iter().filter(|c| c.state == CubeState::Flagged).count();
    assert!((2..=8).contains(&flagged), "{flagged} flagged");
    // The faults table has every fault but perhaps the database's own (written only if the other
    // connection let go of the lock by then).
    let kinds: Vec<FaultKind> = d.faults(r.run).unwrap().into_iter().map(|f| f.1).collect();
    assert_eq!(
        kinds[..5],
        [FaultKind::Board, FaultKind::Board, FaultKind::Move, FaultKind::Camera, FaultKind::BlackFrame],
        "{kinds:?}"
    );
}

#[test]
fn cubes_that_do_not_roll_are_found_and_sent_to_reinspection() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = station_config();
    cfg.sim.no_roll_fraction = 0.3;
    cfg.sim.seed = 9;
    let opts = RunOptions {
        cubes: 16,
        db: dir.path().join("s.sqlite"),
        inject: vec![],
        verbose: false,
        central: None,
        automatic: false,
    };
    let r = runner::run(&cfg, &opts).unwrap();
    assert!(r.no_roll_truth.len() >= 2, "{:?}", r.no_roll_truth);
    assert_eq!(r.no_roll_detected, r.no_roll_truth, "detected vs true");
    let d = Database::open_read_only(&opts.db).unwrap();
    for c in d.cubes(Some(r.run)).unwrap().iter().filter(|c| c.no_roll) {
        assert_ne!(c.verdict, Some(Verdict::Acceptable), "{c:?}");
        assert_ne!(c.destination, Some(Destination::Box(Verdict::Acceptable)), "{c:?}");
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
        if let Ok(d) = Database::open_read_only(&db) {
            let rows = d.cubes(Some(1)).unwrap_or_default();
            let sorted: Vec<String> =
                rows.iter().filter(|c| c.state == CubeState::Sorted).map(|c| c.label.clone()).collect();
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

    let d = Database::open_read_only(&db).unwrap();
    let rows = d.cubes(Some(1)).unwrap();
    for label in &sorted_before {
        let c = rows.iter().find(|c| &c.label == label).unwrap();
        assert_eq!(c.state, CubeState::Sorted, "a committed sort was lost: {c:?}");
    }
    let flagged: Vec<_> = rows.iter().filter(|c| c.state == CubeState::Flagged).collect();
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
    let inject = vec![
        device(Injection::Arm(ArmFault::Collision), 6),
        device(Injection::Arm(ArmFault::SuctionFail), 9),
        device(Injection::Arm(ArmFault::Drop), 12),
    ];
    let opts = RunOptions {
        cubes: 16,
        db: dir.path().join("s.sqlite"),
        inject,
        verbose: false,
        central: None,
        automatic: false,
    };
    let r = runner::run(&cfg, &opts).unwrap();
    assert!(r.faults.iter().any(|f| f.contains("arm error 31")), "{:#?}", r.faults);
    assert!(r.faults.iter().any(|f| f.contains("arm connection")), "the dropped connection: {:#?}", r.faults);
    assert!(r.misplaced.is_empty(), "{:#?}", r.misplaced);
    assert_eq!(r.unaccounted(), 0, "{}", r.line());
    assert!(r.slots.iter().sum::<usize>() >= 5, "{:?}", r.slots);
    let d = Database::open_read_only(&opts.db).unwrap();
    for c in d.cubes(Some(r.run)).unwrap() {
        match (c.state, c.destination, c.detour) {
            (CubeState::Sorted, Some(Destination::Slot(n)), None) => {
                assert_ne!(c.verdict, Some(Verdict::Defective), "{c:?}");
                assert_eq!(c.category, Some(n), "the slot is the category: {c:?}");
            }
            (CubeState::Sorted, Some(Destination::Box(Verdict::Defective)), Some(Detour::SuctionNotReached)) => {
                assert_ne!(c.verdict, Some(Verdict::Defective), "{c:?}");
            }
            (CubeState::Sorted, Some(Destination::Box(Verdict::Defective)), _) | (CubeState::Flagged, _, _) => {}
            other => panic!("{other:?}: {c:?}"),
        }
    }
}

/// The case: a robot run whose record says what each cube is and, separately, where it went,
/// with EMERGENCY STOP pressed while the arm moves, and cubes that do not roll.
#[test]
fn a_robot_run_records_verdicts_and_destinations_and_survives_an_emergency_stop() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("r.sqlite");
    let out = cubeqc()
        .args(["run", "--sim", "--robot", "--cubes", "40", "--speed", "8", "--seed", "3", "--no-roll", "0.08"])
        .args(["--inject", "estop@12", "--db"])
        .arg(&db)
        .arg("--images")
        .arg(dir.path().join("img"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    let estop = stdout.lines().find(|l| l.starts_with("emergency stop: ")).unwrap_or_else(|| panic!("{stdout}"));
    // Both movers confirmed, each with its time (station time).
    assert!(estop.starts_with("emergency stop: stage stopped "), "{estop}");
    let ms: f64 = estop
        .split_once(", sorting arm stopped in ")
        .and_then(|(_, r)| r.strip_suffix(" ms"))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{estop}"));
    assert!(ms < 1000.0, "{estop}");
    assert!(!estop.contains("NOT confirmed"), "{estop}");
    let n = summary(&stdout);
    assert_eq!((n[1], n[5]), (40, 0), "40 cubes, 0 unaccounted: {stdout}");
    assert_eq!(n[2] + n[3] + n[4], 40);

    let d = Database::open_read_only(&db).unwrap();
    // Reading every row through the typed columns: a verdict column holding `slot 47` would fail.
    let rows = d.cubes(Some(1)).unwrap();
    let faults = d.faults(1).unwrap();
    // Pressed during the first arm move at or after cycle 12 (cycles whose cube is defective or did
    // not roll have no arm move).
    assert!(faults.iter().any(|f| f.0 >= 12 && f.1 == FaultKind::EmergencyStop), "{faults:?}");
    let sorted_acceptable =
        rows.iter().filter(|c| c.state == CubeState::Sorted && c.verdict == Some(Verdict::Acceptable));
    assert_eq!(sorted_acceptable.count(), n[2], "the summary counts verdicts, not slot placements");
    let mut no_roll = 0;
    let mut placed_reinspect = 0;
    for c in &rows {
        if c.no_roll && c.state == CubeState::Sorted {
            no_roll += 1;
            // At least reinspect (defective when its point-1 faces already show a defect); never
            // picked; the reason says why a reinspect cube is in the defective box.
            assert_ne!(c.verdict, Some(Verdict::Acceptable), "{c:?}");
            assert_eq!(c.destination, Some(Destination::Box(Verdict::Defective)), "{c:?}");
            let why = (c.verdict == Some(Verdict::Reinspect)).then_some(Detour::NoRoll);
            assert_eq!(c.detour, why, "{c:?}");
        }
        if let (CubeState::Sorted, Some(Destination::Slot(_))) = (c.state, c.destination) {
            placed_reinspect += usize::from(c.verdict == Some(Verdict::Reinspect));
        }
    }
    assert!(no_roll >= 1, "seed 3 with 8 % no-roll gives cubes that did not roll: {rows:?}");
    // The cubes on the carousel and in the gripper at the stop went to reinspection.
    let flagged = rows.iter().filter(|c| c.state == CubeState::Flagged).count();
    assert!((1..=5).contains(&flagged), "{flagged} flagged");
    let _ = placed_reinspect;
}

/// One writer per database: a second station on a database in use is refused and names the owner;
/// the first run is not disturbed.
#[test]
fn a_second_station_on_a_database_in_use_is_refused_and_the_first_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("x.sqlite");
    let first = cubeqc()
        .args(["run", "--sim", "--cubes", "14", "--speed", "4", "-q", "--db"])
        .arg(&db)
        .arg("--images")
        .arg(dir.path().join("img"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = first.id();
    // Wait until the first run has cubes on its carousel.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        std::thread::sleep(Duration::from_millis(200));
        let n = Database::open_read_only(&db).and_then(|d| d.cubes(Some(1))).map(|r| r.len()).unwrap_or(0);
        if n >= 3 {
            break;
        }
        assert!(Instant::now() < deadline, "the first run did not get going");
    }
    let second = cubeqc().args(["run", "--sim", "--cubes", "5", "--db"]).arg(&db).output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{err}");
    assert!(err.contains("x.sqlite is in use by") && err.contains(&format!("pid {pid} on ")), "{err}");
    let out = first.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.trim_end().ends_with("14 cubes, ") || stdout.contains(", 0 unaccounted"), "{stdout}");
    let n = summary(&stdout);
    assert_eq!((n[1], n[5]), (14, 0), "{stdout}");
    let d = Database::open_read_only(&db).unwrap();
    assert_eq!(d.runs().unwrap().len(), 1, "the refused station started no run");
    assert!(d.cubes(Some(1)).unwrap().iter().all(|c| c.note.as_deref().is_none_or(|n| !n.contains("crash"))));
}

/// Runs a command when dropped (undoes what a test did to the machine, whatever the test did).
struct OnDrop(Command);

impl Drop for OnDrop {
    fn drop(&mut self) {
        let _ = self.0.status();
    }
}

/// Runs `cmd`; on success, returns the command that undoes it.
fn undoable(mut cmd: Command, undo: Command) -> Option<OnDrop> {
    cmd.status().map(|s| s.success()).unwrap_or(false).then_some(OnDrop(undo))
}

fn command(program: &str, args: &[&std::ffi::OsStr]) -> Command {
    let mut c = Command::new(program);
    c.args(args);
    c
}

/// A database file that cannot be written (immutable, so that root cannot write it either): the
/// station refuses to start and says why.
#[test]
fn a_database_file_that_cannot_be_written_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("ro.sqlite");
    let out = cubeqc().args(["run", "--sim", "--cubes", "0", "--db"]).arg(&db).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let immutable = undoable(
        command("chattr", &["+i".as_ref(), db.as_os_str()]),
        command("chattr", &["-i".as_ref(), db.as_os_str()]),
    );
    let guard = match immutable {
        Some(g) => g,
        None => {
            // Without chattr (another file system, no capability) a plain user's read-only bit does.
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&db, std::fs::Permissions::from_mode(0o444)).unwrap();
            if unsafe_is_root() {
                eprintln!("skipped: neither chattr nor permissions can make the file read-only for root here");
                return;
            }
            OnDrop(command("true", &[]))
        }
    };
    let out = cubeqc().args(["run", "--sim", "--cubes", "2", "--db"]).arg(&db).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("ro.sqlite") && err.contains("readonly"), "{err}");
    drop(guard);
}

fn unsafe_is_root() -> bool {
    Command::new("id").arg("-u").output().map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0").unwrap_or(false)
}

/// The disk fills up in the middle of a run: the station faults on the database error, stops in a
/// safe state and says why; after space is freed, the next station flags what was on the carousel
/// and no cube of the first run is left unaccounted.
#[test]
fn a_full_disk_stops_the_station_and_nothing_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    // A small file system, mounted for the test and unmounted after it.
    let small = dir.path().join("small");
    std::fs::create_dir_all(&small).unwrap();
    let mount = command(
        "mount",
        &["-t".as_ref(), "tmpfs".as_ref(), "-o".as_ref(), "size=2m".as_ref(), "tmpfs".as_ref(), small.as_os_str()],
    );
    let Some(fs) = undoable(mount, command("umount", &["-l".as_ref(), small.as_os_str()])) else {
        eprintln!("skipped: mounting a small file system needs root");
        return;
    };
    let db = small.join("full.sqlite");
    // Leave about 256 kB free: enough for the schema and a few cubes' rows (each cube's row, its
    // uid's index entry and six faces, through the write-ahead log), far from 40 cubes' worth.
    let filler = small.join("filler");
    let out = cubeqc().args(["run", "--sim", "--cubes", "0", "--db"]).arg(&db).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let used: u64 = std::fs::read_dir(&small).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
    std::fs::write(&filler, vec![0u8; (2 * 1024 * 1024usize).saturating_sub(256 * 1024 + used as usize)]).unwrap();
    let out = cubeqc()
        .args(["run", "--sim", "--cubes", "40", "--speed", "4", "--db"])
        .arg(&db)
        .arg("--images")
        .arg(dir.path().join("img"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "the disk never filled: {stdout}");
    assert!(stdout.contains("database fault") || stdout.contains(": database: "), "{stdout}");
    assert!(stdout.contains("full"), "the fault says the disk is full: {stdout}\n{stderr}");
    // The operator frees space; the next station recovers the carousel.
    std::fs::remove_file(&filler).unwrap();
    let out = cubeqc().args(["run", "--sim", "--cubes", "0", "--db"]).arg(&db).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let d = Database::open_read_only(&db).unwrap();
    let c = d.counts(Some(2)).unwrap();
    assert!(c.cubes >= 3, "some cubes were recorded before the disk filled: {c:?}");
    assert_eq!(c.unaccounted, 0, "every recorded cube is sorted or flagged: {c:?}");
    drop(d);
    drop(fs);
}

/// The second look: a lead sends a non-acceptable cube to re-measure; `cubeqc remeasure` measures
/// its stored images again (second-pass rules) and links the result to the cube, whose first result
/// stays; a cube whose images were not stored stays in the queue with the reason (exit 1).
#[test]
fn remeasure_measures_the_stored_images_again_and_links_the_result() {
    use cubeqc::station::access::Actor;
    use cubeqc::station::record::Role;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("r.sqlite");
    let out = cubeqc()
        .args(["run", "--sim", "--cubes", "24", "--speed", "8", "--seed", "5", "-q", "--db"])
        .arg(&db)
        .arg("--images")
        .arg(dir.path().join("img"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let mut d = Database::open(&db).unwrap();
    let cubes = d.cubes(None).unwrap();
    let archived = cubes
        .iter()
        .find(|c| c.verdict.is_some_and(|v| v != Verdict::Acceptable) && !c.no_roll)
        .expect("a non-acceptable cube (its images are archived)")
        .label
        .clone();
    let acceptable = cubes.iter().find(|c| c.verdict == Some(Verdict::Acceptable)).unwrap().label.clone();
    let lead = Actor { name: "lead1".into(), role: Role::Lead };
    d.record_decision_by(&lead, &archived, Decision::Remeasure, "second look").unwrap();
    d.record_decision_by(&lead, &acceptable, Decision::Remeasure, "").unwrap();
    assert_eq!(d.remeasure_queue().unwrap().len(), 2);
    drop(d);
    let out = cubeqc().args(["remeasure", "--db"]).arg(&db).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains(&format!("{acceptable}: left in the queue: no stored image for camera")), "{stdout}");
    assert!(stdout.trim_end().ends_with("1 left in the queue"), "{stdout}");
    let d = Database::open_read_only(&db).unwrap();
    let second = d.remeasurements(&archived).unwrap();
    assert_eq!(second.len(), 1);
    let (by, measured, verdict) = (&second[0].queued_by, &second[0].measured_utc, &second[0].verdict);
    assert_eq!(by, "lead1");
    assert!(measured.is_some(), "measured again");
    assert_eq!(second[0].measured_as, None, "from its stored images, not on the station");
    // The second pass has no reinspect: what still needs it counts as defective.
    assert!(matches!(verdict, Some(Verdict::Acceptable) | Some(Verdict::Defective)), "{verdict:?}");
    let first = d.cubes(None).unwrap().into_iter().find(|c| c.label == archived).unwrap();
    assert_ne!(first.verdict, Some(Verdict::Acceptable), "the first result is kept");
    assert_eq!(d.remeasure_queue().unwrap().len(), 1, "the cube without images waits");
}

/// Two cuts per face axis: 3 × 9 × 9 = 243 categories. The paper's 3 × 4 × 4 box cannot hold them
/// and the station refuses to start with the numbers; a 3 × 9 × 9 box takes them, and every cube
/// the arm picks lies (in the simulated world) in the slot of its category, slots past 48 too.
#[test]
fn more_cuts_give_more_categories_and_a_box_that_cannot_hold_them_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let criteria = dir.path().join("criteria.toml");
    let text = std::fs::read_to_string("config/criteria.toml").unwrap();
    let mut doc: toml_edit::DocumentMut = text.parse().unwrap();
    for key in ["x_face_u_cuts_mm", "x_face_v_cuts_mm", "y_face_u_cuts_mm", "y_face_v_cuts_mm"] {
        doc["categories"][key] = toml_edit::value(toml_edit::Array::from_iter([2.90, 2.94]));
    }
    std::fs::write(&criteria, doc.to_string()).unwrap();
    let mut cfg = station_config();
    cfg.robot.enabled = true;
    cfg.sim.seed = 11;
    cfg.sim.speed = 8.0;
    cfg.analysis.criteria = criteria;
    let opts = |name: &str| RunOptions {
        cubes: 14,
        db: dir.path().join(name),
        inject: vec![],
        verbose: false,
        central: None,
        automatic: false,
    };
    let e = runner::run(&cfg, &opts("small.sqlite")).expect_err("the default box is too small").to_string();
    assert!(e.contains("robot.box_layout = [3, 4, 4] has 3 blocks of 16 slots"), "{e}");
    assert!(e.contains("3 axes × 9 × 9 = 243 categories"), "{e}");

    cfg.robot.box_layout = [3, 9, 9];
    let o = opts("large.sqlite");
    let r = runner::run(&cfg, &o).unwrap();
    assert!(r.misplaced.is_empty(), "every cube where the record says: {:#?}", r.misplaced);
    assert_eq!(r.unaccounted(), 0, "{}", r.line());
    let d = Database::open_read_only(&o.db).unwrap();
    let slots: Vec<u8> = d
        .cubes(Some(r.run))
        .unwrap()
        .iter()
        .filter_map(|c| match c.destination {
            Some(Destination::Slot(n)) => {
                assert_eq!(c.category, Some(n), "the slot is the category: {c:?}");
                Some(n)
            }
            _ => None,
        })
        .collect();
    assert!(slots.len() >= 5, "{slots:?}");
    assert!(slots.iter().all(|n| (1..=243).contains(n)), "{slots:?}");
    assert!(slots.iter().any(|n| *n > 48), "categories past the paper's 48 are used: {slots:?}");
}

/// A reload that changes the categories would put cubes of two definitions under one slot
/// number: refused with the numbers while the sorting box holds cubes. A reload that keeps the
/// categories but changes a limit is taken on and recorded with the run.
#[test]
fn a_reload_that_changes_the_categories_waits_for_an_empty_box_and_every_change_is_recorded() {
    use cubeqc::station::{Command as StationCommand, Event};
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = station_config();
    cfg.robot.enabled = true;
    cfg.sim.speed = 8.0;
    cfg.sim.seed = 11;
    let db = dir.path().join("reload.sqlite");
    let station = in_process(&cfg, &db);
    let next = |what: &str, want: &mut dyn FnMut(&Event) -> bool| next_event(&station, what, want);
    // Cycles until a cube is in a slot of the box.
    let mut in_slot = false;
    for _ in 0..12 {
        station.send(StationCommand::Trigger { load: true });
        next("the cycle's end", &mut |e| {
            if let Event::CubeSorted { destination: Destination::Slot(_), .. } = e {
                in_slot = true;
            }
            matches!(e, Event::CycleDone { .. } | Event::Fault { .. })
        });
        if in_slot {
            break;
        }
    }
    assert!(in_slot, "a cube went into a slot");
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    // Other cuts, the same number of categories.
    let mut moved = cfg.clone();
    moved.analysis.criteria = write(
        "moved.toml",
        "[categories]\nx_face_u_cuts_mm = [2.8]\nx_face_v_cuts_mm = [2.8]\ny_face_u_cuts_mm = [2.8]\ny_face_v_cuts_mm = [2.8]\n",
    );
    station.send(StationCommand::Reload(Box::new(moved)));
    let refused = next("the refusal", &mut |e| matches!(e, Event::Refused { .. } | Event::Reloaded { .. }));
    let Event::Refused { why } = refused else { panic!("the reload was taken on: {refused:?}") };
    assert!(why.contains("the categories change") && why.contains("48 categories"), "{why}");
    assert!(why.contains("the sorting box holds 1 cubes in 1 slots: replace or empty the box first"), "{why}");
    // A limit, the paper's categories: taken on, and recorded.
    let mut stricter = cfg.clone();
    stricter.analysis.criteria = write("stricter.toml", "[size]\nreinspect_mm = 0.1\n");
    station.send(StationCommand::Reload(Box::new(stricter)));
    let done = next("the reload", &mut |e| matches!(e, Event::Refused { .. } | Event::Reloaded { .. }));
    assert!(matches!(done, Event::Reloaded { .. }), "{done:?}");
    station.send(StationCommand::Stop);
    next("the stop", &mut |e| matches!(e, Event::Stopped { .. }));
    let d = Database::open_read_only(&db).unwrap();
    let changes = d.run_criteria(1).unwrap();
    let whys: Vec<&str> = changes.iter().map(|c| c.2.as_str()).collect();
    assert_eq!(whys, vec!["start", "reload"], "{changes:?}");
    assert_ne!(changes[0].1, changes[1].1, "the stricter criteria have a fingerprint of their own");
    assert_eq!(d.all_criteria().unwrap().len(), 2);
}

/// Leaving an emergency stop: Reset releases it and moves nothing; Recover moves. When the
/// sorting arm cannot be enabled during the recovery (the safety relay still cuts its own
/// emergency-stop input), the stop stays reset — never latched for good — and the station stays
/// stopped naming the arm; a second Recover, once the input is restored, brings it back.
#[test]
fn a_recovery_whose_arm_cannot_be_enabled_stays_reset_and_a_second_recover_succeeds() {
    use cubeqc::hardware::GateState;
    use cubeqc::station::access::Actor;
    use cubeqc::station::{Command as StationCommand, Event, Mode};
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = station_config();
    cfg.robot.enabled = true;
    cfg.sim.speed = 8.0;
    let db = dir.path().join("recover.sqlite");
    let (station, world) = in_process_with_world(&cfg, &db);
    let zone = world.lock().unwrap().zone.clone().expect("the simulated zone");
    let next = |what: &str, want: &mut dyn FnMut(&Event) -> bool| next_event(&station, what, want);
    let gate_is = |want: GateState| move |e: &Event| matches!(e, Event::Stop(v) if v.gate == want);
    for _ in 0..2 {
        station.send(StationCommand::Trigger { load: true });
        next("the cycle's end", &mut |e| matches!(e, Event::CycleDone { .. }));
    }
    let report = station.emergency_stop();
    assert!(report.all_confirmed(), "{}", report.line());
    next("the latch", &mut gate_is(GateState::Latched));
    let lead = Actor { name: "lead1".into(), role: cubeqc::station::record::Role::Lead };
    // An operator may not reset; a recover before the reset is refused.
    station.send(StationCommand::ResetStop { by: Actor::operator(), unix: None });
    let Event::Refused { why } = next("the operator's refusal", &mut |e| matches!(e, Event::Refused { .. })) else {
        unreachable!()
    };
    assert_eq!(why, "reset refused: resetting an emergency stop needs a lead (or higher): sign in as one");
    station.send(StationCommand::Recover { by: lead.clone(), unix: None });
    let Event::Refused { why } = next("the early recover", &mut |e| matches!(e, Event::Refused { .. })) else {
        unreachable!()
    };
    assert!(why.starts_with("recover refused: the emergency stop is not reset"), "{why}");
    // The relay still cuts the sorting arm's own stop input.
    station.send(StationCommand::Inject(Injection::Arm(ArmFault::EstopCut)));
    station.send(StationCommand::ResetStop { by: lead.clone(), unix: None });
    next("the reset", &mut gate_is(GateState::ResetPending));
    station.send(StationCommand::Recover { by: lead.clone(), unix: None });
    let Event::Fault { kind, text, .. } = next("the failed recovery", &mut |e| matches!(e, Event::Fault { .. })) else {
        unreachable!()
    };
    assert_eq!(kind, FaultKind::EmergencyStop);
    assert!(text.starts_with("recovery stopped: sorting arm: arm error 1"), "{text}");
    assert!(text.ends_with("the stop stays reset: recover again once it is fixed"), "{text}");
    next("still reset", &mut gate_is(GateState::ResetPending));
    station.send(StationCommand::Inject(Injection::Arm(ArmFault::EstopRestored)));
    let before = zone.line_speeds(0).len();
    station.send(StationCommand::Recover { by: lead.clone(), unix: None });
    next("the recovery", &mut gate_is(GateState::Clear));
    next("ready", &mut |e| matches!(e, Event::Status { mode: Mode::Ready, .. }));
    // The arm's own record of what it was told: the recovery's moves at 25 % of the configured
    // 400 mm/s (`[stop] recovery_speed_fraction` = 0.25, `[robot] speed_mm_s` = 400).
    let recovery: Vec<f32> = zone.line_speeds(0)[before..].to_vec();
    assert!(!recovery.is_empty(), "the sorting arm went to standby");
    assert!(recovery.iter().all(|v| (v - 100.0).abs() < 1e-3), "{recovery:?}");
    let before = zone.line_speeds(0).len();
    station.send(StationCommand::Trigger { load: true });
    next("a cycle after the recovery", &mut |e| matches!(e, Event::CycleDone { .. }));
    let cycle: Vec<f32> = zone.line_speeds(0)[before..].to_vec();
    assert!(cycle.iter().all(|v| (v - 400.0).abs() < 1e-3), "full speed again after the recovery: {cycle:?}");
    station.send(StationCommand::Stop);
    next("the stop", &mut |e| matches!(e, Event::Stopped { .. }));
    let d = Database::open_read_only(&db).unwrap();
    let trail: Vec<String> = d.audit_rows().unwrap().into_iter().map(|r| format!("{} {}", r.action, r.user)).collect();
    assert_eq!(trail, ["emergency stop reset lead1", "emergency stop recovered lead1"], "{trail:?}");
}

/// The simulated station of `cfg` on `db` in this process (six cubes), its controller spawned.
fn in_process(cfg: &StationConfig, db: &Path) -> cubeqc::station::Station {
    in_process_with_world(cfg, db).0
}

/// [`in_process`], with the simulated world (the arms' zone and what they were told).
fn in_process_with_world(
    cfg: &StationConfig,
    db: &Path,
) -> (cubeqc::station::Station, cubeqc::sim::station::SharedWorld) {
    let opts = cubeqc::sim::station::SimOptions { cubes: Some(6), db: Some(db.to_path_buf()) };
    let (devices, world) = cubeqc::sim::station::open_devices(cfg, &opts).unwrap();
    (cubeqc::station::controller::spawn(cfg.clone(), devices, db).unwrap(), world.expect("a simulated world"))
}

/// The next event that `want` takes, at most a minute away (`what` names it when none comes).
fn next_event(
    station: &cubeqc::station::Station,
    what: &str,
    want: &mut dyn FnMut(&cubeqc::station::Event) -> bool,
) -> cubeqc::station::Event {
    loop {
        let ev = station.events.recv_timeout(Duration::from_secs(60)).unwrap_or_else(|_| panic!("no event: {what}"));
        if want(&ev) {
            return ev;
        }
    }
}
