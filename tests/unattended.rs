//! The unattended station end to end: the real binary with both simulated arms (the loading arm
//! and the sorting arm) driven through the real xArm client over TCP, the firmware in simavr
//! behind a pseudo-terminal, and the record in SQLite. Needs the simulated board (`bash setup.sh
//! test` builds it first).

use cubeqc::station::db::Database;
use cubeqc::station::input_box::PositionState;
use cubeqc::station::{CubeState, Destination, Detour};
use std::collections::HashSet;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// `cubeqc run --sim --robot --loader` on a small box, fast.
fn unattended(db: &Path, extra: &[&str]) -> Command {
    let mut c = cubeqc();
    c.args(["run", "--sim", "--robot", "--loader", "--speed", "16", "-q", "--db"]).arg(db);
    c.arg("--images").arg(db.with_extension("images"));
    c.args(extra);
    c
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The numbers of the first line starting with `prefix`.
fn numbers(stdout: &str, prefix: &str) -> Vec<usize> {
    let line = stdout.lines().find(|l| l.starts_with(prefix)).unwrap_or_else(|| panic!("no {prefix:?} line: {stdout}"));
    line.split([' ', ',', ':']).filter_map(|w| w.parse().ok()).collect()
}

/// Waits until the record has `n` picked positions of box B1 (the run is under way).
fn wait_picked(db: &Path, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let picked = Database::open_read_only(db)
            .and_then(|d| d.input_positions("B1"))
            .map(|rows| rows.iter().filter(|r| r.state == PositionState::Picked).count())
            .unwrap_or(0);
        if picked >= n {
            return;
        }
        assert!(Instant::now() < deadline, "the run did not get going");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Every position of the box is in the record once, every picked one names a cube of its own, and
/// every cube loaded from the box is sorted or flagged.
fn check_box(db: &Path, positions: usize) -> (usize, usize, usize) {
    let d = Database::open_read_only(db).unwrap();
    let b = d.input_box().unwrap().expect("an input box in the record");
    assert_eq!(b.shape.len(), positions);
    let rows = d.input_positions(&b.id).unwrap();
    assert_eq!(rows.len(), positions, "every position accounted for: {rows:#?}");
    let distinct: HashSet<_> = rows.iter().map(|r| r.position).collect();
    assert_eq!(distinct.len(), positions, "no position twice");
    let cubes = d.cubes(None).unwrap();
    let mut labels = HashSet::new();
    for r in &rows {
        assert_ne!(r.state, PositionState::Picking, "{r:?}");
        if r.state == PositionState::Picked {
            let label = r.label.clone().expect("a picked position names its cube");
            assert!(labels.insert(label.clone()), "{label} from two positions");
            let c = cubes.iter().find(|c| c.label == label).unwrap();
            assert!(matches!(c.state, CubeState::Sorted | CubeState::Flagged), "{c:?}");
            let (bx, p) = d.cube_position(&label).unwrap().unwrap();
            assert_eq!((bx.as_str(), p), (b.id.as_str(), r.position));
        } else {
            assert!(r.label.is_none(), "{r:?}");
        }
    }
    assert_eq!(labels.len(), cubes.len(), "every cube came from a position of the box");
    let c = d.input_counts(&b.id, b.shape).unwrap();
    assert_eq!(c.to_go, 0);
    (c.picked, c.empty, c.failed)
}

#[test]
fn an_unattended_run_empties_the_input_box_and_accounts_for_every_position() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("u.sqlite");
    let args = ["--input-box", "4x3x2", "--empty", "0.3", "--uncatchable", "0.2", "--seed", "3"];
    let out = unattended(&db, &args).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let [picked, empty, failed] = numbers(&stdout, "input box: ")[..] else { panic!("{stdout}") };
    assert_eq!(picked + empty + failed, 24, "{stdout}");
    // With 30 % empty, all 24 positions full has a chance of 0.7^24 ≈ 2e-4; with 20 % of the cubes
    // unholdable, none failing 0.8^17 ≈ 2 %.
    assert!(empty >= 1 && failed >= 1, "{stdout}");
    assert_eq!(numbers(&stdout, "run ").last(), Some(&0), "0 unaccounted: {stdout}");
    // Both arms busy every cycle, and the interlock kept them apart.
    assert_eq!(numbers(&stdout, "zone over the carousel"), vec![0], "{stdout}");
    assert_eq!(check_box(&db, 24), (picked, empty, failed));
    let status = cubeqc().args(["input", "status", "--db"]).arg(&db).output().unwrap();
    let line = String::from_utf8_lossy(&status.stdout);
    assert_eq!(line.trim(), format!("input box B1: {picked} picked, {empty} empty, {failed} failed, 0 to go"));
}

#[test]
fn kill_minus_nine_and_a_restart_finish_the_box_with_no_position_twice() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("k.sqlite");
    let args = ["--input-box", "4x3x2", "--empty", "0.05"];
    let mut child = unattended(&db, &args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    wait_picked(&db, 7);
    child.kill().unwrap(); // SIGKILL, mid-run
    child.wait().unwrap();
    let mid = cubeqc().args(["input", "status", "--db"]).arg(&db).output().unwrap();
    assert!(!String::from_utf8_lossy(&mid.stdout).contains(" 0 to go"), "{}", text(&mid));

    let out = unattended(&db, &args).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert_eq!(numbers(&stdout, "run ").last(), Some(&0), "0 unaccounted: {stdout}");
    let (p, e, f) = check_box(&db, 24);
    assert_eq!(p + e + f, 24);
    // The first run's cubes that were on the carousel when it was killed are flagged, not lost.
    let d = Database::open_read_only(&db).unwrap();
    let first = d.cubes(Some(1)).unwrap();
    assert!(first.len() >= 7);
    assert!(first.iter().all(|c| matches!(c.state, CubeState::Sorted | CubeState::Flagged)), "{first:#?}");
    let status = cubeqc().args(["input", "status", "--db"]).arg(&db).output().unwrap();
    assert!(String::from_utf8_lossy(&status.stdout).trim().ends_with(", 0 to go"), "{}", text(&status));
}

#[test]
fn a_jammed_slot_sends_its_cube_to_reinspection_and_a_loader_miss_fails_its_position() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("j.sqlite");
    let out =
        unattended(&db, &["--input-box", "4x3x1", "--inject", "jam@5", "--inject", "loader-miss@3"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let (picked, _, failed) = check_box(&db, 12);
    assert_eq!(failed, 1, "the position the cup could not hold twice: {stdout}");
    let d = Database::open_read_only(&db).unwrap();
    let cubes = d.cubes(None).unwrap();
    assert_eq!(cubes.len(), picked);
    let jammed: Vec<_> = cubes.iter().filter(|c| c.detour == Some(Detour::SlotJammed)).collect();
    assert_eq!(jammed.len(), 1, "{cubes:#?}");
    assert_eq!(jammed[0].destination, Some(Destination::Box(cubeqc::classify::Verdict::Reinspect)));
    assert_eq!(jammed[0].state, CubeState::Sorted, "it is in the reinspection box");
    let blocked = d.blocked_slots().unwrap();
    assert_eq!(blocked.len(), 1, "the slot stays blocked until a lead clears it: {blocked:?}");
    // The run went on: the cubes after the jam were placed, none into the blocked slot.
    let later: Vec<_> = cubes.iter().filter(|c| c.label > jammed[0].label).collect();
    assert!(!later.is_empty());
    assert!(later.iter().all(|c| c.destination != Destination::slot(blocked[0].0)), "{later:#?}");
    assert_eq!(numbers(&stdout, "run ").last(), Some(&0), "{stdout}");
}

/// A configuration with a notify command, written beside the database.
fn config_with_notify(dir: &Path, command: &str, timeout_ms: u64) -> std::path::PathBuf {
    let base = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/station.toml")).unwrap();
    let mut doc: toml_edit::DocumentMut = base.parse().unwrap();
    doc["notify"]["command"] = toml_edit::value(command);
    doc["notify"]["timeout_ms"] = toml_edit::value(timeout_ms as i64);
    let path = dir.join("station.toml");
    std::fs::write(&path, doc.to_string()).unwrap();
    path
}

#[test]
fn a_stop_calls_the_notify_command_with_one_json_line_and_a_hanging_one_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    let calls = dir.path().join("calls.jsonl");
    let cfg = config_with_notify(dir.path(), &format!("cat >> '{}'", calls.display()), 5000);
    let db = dir.path().join("n.sqlite");
    let out = unattended(&db, &["--input-box", "3x2x1", "--config"]).arg(&cfg).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&calls)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    assert_eq!(lines.len(), 1, "one stop, one call: {lines:?}");
    assert_eq!(lines[0]["kind"], "input box done");
    assert_eq!(lines[0]["station"], "station1");
    assert_eq!(lines[0]["counts"]["input_to_go"], 0);
    assert!(lines[0]["message"].as_str().unwrap().contains("input box B1"), "{lines:?}");

    // A notify command that hangs is killed after its timeout; the station finishes regardless.
    let cfg = config_with_notify(dir.path(), "sleep 60", 400);
    let db = dir.path().join("h.sqlite");
    let t = Instant::now();
    let out = unattended(&db, &["--input-box", "3x2x1", "--config"]).arg(&cfg).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert!(t.elapsed() < Duration::from_secs(50), "the run waited for the hanging command");
    let conn = rusqlite::Connection::open(&db).unwrap();
    let recorded: String = conn
        .query_row("SELECT text FROM events WHERE kind = 'notify_failed'", [], |r| r.get(0))
        .expect("the failed call is recorded");
    assert_eq!(recorded, "notify for input box done: killed after 400 ms");
}

/// A configuration with some keys changed, written beside the database.
fn config_with(dir: &Path, name: &str, keys: &[(&str, &str, toml_edit::Item)]) -> std::path::PathBuf {
    let base = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/station.toml")).unwrap();
    let mut doc: toml_edit::DocumentMut = base.parse().unwrap();
    for (section, key, value) in keys {
        doc[section][key] = value.clone();
    }
    let path = dir.join(name);
    std::fs::write(&path, doc.to_string()).unwrap();
    path
}

#[test]
fn the_reference_cube_is_checked_periodically_and_a_drift_stops_the_station() {
    use toml_edit::value;
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drift.csv");
    let cfg = config_with(
        dir.path(),
        "ref.toml",
        &[("loader", "reference_every_cubes", value(5)), ("storage", "drift_log", value(log.display().to_string()))],
    );
    let db = dir.path().join("r.sqlite");
    let out = unattended(&db, &["--input-box", "4x3x2", "--config"]).arg(&cfg).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let (picked, ..) = check_box(&db, 24);
    // A check after every 5 production cubes: at 5, 10, 15 and 20 of the 24.
    let checks: Vec<String> = std::fs::read_to_string(&log).unwrap().lines().skip(1).map(String::from).collect();
    assert!(checks.len() >= 4, "{checks:#?}");
    assert!(checks.iter().all(|c| c.ends_with(",false")), "no drift on the simulated station: {checks:#?}");
    // Every face of the reference cube within the 3 µm limit of its calibrated values (the
    // calibration's 0.4 µm reproducibility, plus the cube's placement): each face compared with its
    // own die label, whatever way it lies.
    for c in &checks {
        let max_abs_um: f64 = c.split(',').nth(7).unwrap().parse().unwrap();
        assert!(max_abs_um < 3.0, "{c}");
    }
    // Never production: no row, no slot, no box.
    let d = Database::open_read_only(&db).unwrap();
    let cubes = d.cubes(None).unwrap();
    assert_eq!(cubes.len(), picked, "only the box's cubes are in the record");
    assert!(cubes.iter().all(|c| !c.label.starts_with("REF")));
    assert_eq!(numbers(&stdout, "run ").last(), Some(&0), "{stdout}");

    // A camera scale that creeps 60 000 ppm per 1000 cubes (600 ppm, 6 µm on a 10.2 mm face, after
    // 10 cubes) trips the 3 µm limit: the carousel is finished and the station stops.
    let cfg = config_with(
        dir.path(),
        "drift.toml",
        &[
            ("loader", "reference_every_cubes", value(5)),
            ("storage", "drift_log", value(log.display().to_string())),
            ("sim", "drift_ppm_per_1000_cubes", value(60_000.0)),
        ],
    );
    let db = dir.path().join("d.sqlite");
    let out = unattended(&db, &["--input-box", "4x3x2", "--config"]).arg(&cfg).output().unwrap();
    let all = text(&out);
    assert!(all.contains("recalibration due"), "{all}");
    assert!(all.contains("automatic mode off: recalibration due"), "{all}");
    let status = cubeqc().args(["input", "status", "--db"]).arg(&db).output().unwrap();
    let line = String::from_utf8_lossy(&status.stdout).to_string();
    assert!(!line.trim().ends_with(" 0 to go"), "the station stopped before the box was done: {line}");
    let checks = std::fs::read_to_string(&log).unwrap();
    assert!(checks.lines().last().unwrap().ends_with(",true"), "{checks}");
    assert_eq!(numbers(&String::from_utf8_lossy(&out.stdout), "run ").last(), Some(&0), "{all}");
}

/// `cubeqc service` on the simulated unattended station (a 6 × 4 box) at `speed`, writing `svc.sqlite`
/// in `dir`.
/// A running `cubeqc service`: a test that ends early (a failed assertion) stops it with SIGTERM
/// and waits, so that neither the service nor its simulated board outlives the test.
struct Service(Option<std::process::Child>);

impl Service {
    fn id(&self) -> u32 {
        self.0.as_ref().map(|c| c.id()).unwrap_or(0)
    }

    fn wait_with_output(mut self) -> std::process::Output {
        self.0.take().expect("the service").wait_with_output().unwrap()
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = Command::new("kill").args(["-TERM", &c.id().to_string()]).status();
            let _ = c.wait();
        }
    }
}

fn start_service(dir: &Path, speed: f64) -> (Service, std::path::PathBuf) {
    use toml_edit::value;
    let cfg = config_with(
        dir,
        "service.toml",
        &[
            ("loader", "enabled", value(true)),
            ("robot", "enabled", value(true)),
            ("loader", "columns", value(6)),
            ("loader", "rows", value(4)),
            ("sim", "speed", value(speed)),
        ],
    );
    let db = dir.join("svc.sqlite");
    (spawn_service(&cfg, &db, &dir.join("images")), db)
}

/// `cubeqc service --sim` on `cfg`, writing `db` and archiving into `images`.
fn spawn_service(cfg: &Path, db: &Path, images: &Path) -> Service {
    let child = cubeqc()
        .args(["service", "--sim", "--config"])
        .arg(cfg)
        .arg("--db")
        .arg(db)
        .arg("--images")
        .arg(images)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Service(Some(child))
}

#[test]
fn the_service_stops_cleanly_on_sigterm_with_nothing_left_on_the_carousel() {
    let dir = tempfile::tempdir().unwrap();
    let (child, db) = start_service(dir.path(), 16.0);
    wait_picked(&db, 5);
    let term = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(term.success());
    let t = Instant::now();
    let out = child.wait_with_output();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert!(t.elapsed() < Duration::from_secs(120));
    assert!(stdout.contains("SIGTERM: no more loading"), "{stdout}");
    assert_eq!(numbers(&stdout, "run 1: ").last(), Some(&0), "0 unaccounted: {stdout}");
    let d = Database::open_read_only(&db).unwrap();
    let runs = d.runs().unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].status, cubeqc::station::RunStatus::Ended, "the run was ended, not interrupted");
    let cubes = d.cubes(None).unwrap();
    assert!(cubes.iter().all(|c| c.state == CubeState::Sorted), "finished, not flagged: {cubes:#?}");
    let status = cubeqc().args(["input", "status", "--db"]).arg(&db).output().unwrap();
    assert!(!String::from_utf8_lossy(&status.stdout).contains(" 0 to go"), "stopped before the box was done");
    // The cube the loading arm had fetched ahead went back into its position: none left picking.
    assert!(picking(&db).is_empty(), "{:?}", picking(&db));
    let back = event_texts(&db).iter().any(|t| t.ends_with("the fetched cube is back in its position"));
    assert!(back, "{:#?}", event_texts(&db));
}

/// A station that stopped while the loading arm was taking a cube leaves that position `picking`
/// in the record (written before the grip). The next start asks where the cube is; the simulated
/// operator finds it back in its position, the answer is audited, and the position is picked later.
#[test]
fn a_position_left_being_picked_is_resolved_by_the_operators_answer() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("q.sqlite");
    let args = ["--input-box", "6x1x1"];
    let mut child = unattended(&db, &args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    wait_picked(&db, 2);
    child.kill().unwrap();
    child.wait().unwrap();
    // What a crash between the write-ahead and the grip leaves: the last position not yet
    // accounted for, recorded as being picked.
    let conn = rusqlite::Connection::open(&db).unwrap();
    conn.execute("DELETE FROM input_positions WHERE state = 'picking'", []).unwrap();
    conn.execute(
        "INSERT INTO input_positions (box, layer, row, col, state, note, utc) VALUES ('B1', 0, 0, 5, 'picking', '', 't')",
        [],
    )
    .unwrap();
    drop(conn);
    let out = unattended(&db, &args).output().unwrap();
    let all = text(&out);
    assert_eq!(out.status.code(), Some(0), "{all}");
    let (p, e, f) = check_box(&db, 6);
    assert_eq!(p + e + f, 6);
    let d = Database::open_read_only(&db).unwrap();
    let rows = d.input_positions("B1").unwrap();
    let last = rows.iter().find(|r| r.position.column == 5).unwrap();
    assert_eq!(last.state, PositionState::Picked, "back in the box, then picked: {rows:#?}");
    let audit = d.audit_rows().unwrap();
    assert!(
        audit.iter().any(|a| a.action == "loader cube answered" && a.after == "back in its position"),
        "{audit:#?}"
    );
}

/// The positions the record has `picking` (a cube the loading arm fetched, or was placing).
fn picking(db: &Path) -> Vec<String> {
    let d = Database::open_read_only(db).unwrap();
    let rows = d.input_positions("B1").unwrap();
    rows.iter().filter(|r| r.state == PositionState::Picking).map(|r| r.position.to_string()).collect()
}

/// The process killed (SIGKILL, as kill -9) while the loading arm holds a cube it fetched ahead,
/// then again while it places one: each time the record has that one position `picking`, the
/// restart asks where its cube is (the simulated lead finds it back in the box), and the box is
/// finished with every position once and every cube sorted or flagged.
#[test]
fn killed_while_the_loading_arm_holds_a_fetched_cube_or_places_it_nothing_is_lost() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("kf.sqlite");
    let args = ["--input-box", "4x3x2", "--empty", "0.05"];
    for inject in ["kill-fetch@5", "kill-place@4"] {
        let out = unattended(&db, &[&args[..], &["--inject", inject]].concat()).output().unwrap();
        assert_eq!(out.status.signal(), Some(9), "{inject}: killed by SIGKILL: {}", text(&out));
        assert_eq!(picking(&db).len(), 1, "{inject}: the cube in the cup is the one position picking");
    }
    let out = unattended(&db, &args).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert_eq!(numbers(&stdout, "run 3").last(), Some(&0), "0 unaccounted: {stdout}");
    assert_eq!(numbers(&stdout, "zone over the carousel"), vec![0], "{stdout}");
    assert!(picking(&db).is_empty());
    let (p, e, f) = check_box(&db, 24);
    assert_eq!(p + e + f, 24);
    // Each killed run's cube in the cup was asked about and found back in its position.
    let answers = event_texts(&db).iter().filter(|t| t.contains("back in its position")).count();
    assert_eq!(answers, 2, "{:#?}", event_texts(&db));
    let d = Database::open_read_only(&db).unwrap();
    let cubes = d.cubes(None).unwrap();
    assert!(cubes.iter().all(|c| matches!(c.state, CubeState::Sorted | CubeState::Flagged)), "{cubes:#?}");
}

/// The texts of the record's events, read as any SQLite client would.
fn event_texts(db: &Path) -> Vec<String> {
    let c = rusqlite::Connection::open_with_flags(db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY).unwrap();
    let mut q = c.prepare("SELECT text FROM events ORDER BY id").unwrap();
    q.query_map([], |r| r.get(0)).unwrap().map(|r| r.unwrap()).collect()
}

/// `emergency stop: stage stopped …, sorting arm stopped in N ms, loading arm stopped in N ms`:
/// three confirmed parts; the times of the parts (station time).
fn three_confirmed(line: &str) -> [f64; 3] {
    assert!(line.starts_with("emergency stop: stage stopped"), "{line}");
    assert!(!line.contains("NOT confirmed"), "{line}");
    let ms = |part: &str| -> f64 {
        let rest = line.split_once(part).unwrap_or_else(|| panic!("no {part:?} in {line}")).1;
        let n = rest.split(" ms").next().unwrap();
        n.rsplit(' ').next().unwrap().parse().unwrap_or_else(|_| panic!("{line}"))
    };
    [ms("stage stopped"), ms("sorting arm stopped in "), ms("loading arm stopped in ")]
}

/// EMERGENCY STOP at each moment of the unattended cycle (the stage turning, the loading arm over
/// the carousel, the loading arm holding a cube over the box, the loading arm holding a fetched
/// cube while the sorting arm carries one to its slot and the stage turns, between cycles): every mover
/// confirmed, every position of the box accounted for, nothing lost, and the stage never turned
/// under an arm (the simulated zone counts no collision).
#[test]
fn an_emergency_stop_at_any_moment_stops_every_mover_and_loses_nothing() {
    for (inject, stage) in
        [("estop-turn@3", " after "), ("estop-load@5", " at rest"), ("estop-pick@4", ""), ("estop-idle@2", " at rest")]
            .into_iter()
            .chain([("estop-fetch@4", " after ")])
    {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("e.sqlite");
        let out = unattended(&db, &["--input-box", "4x3x1", "--inject", inject]).output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        assert_eq!(out.status.code(), Some(0), "{inject}: {}", text(&out));
        let line =
            stdout.lines().find(|l| l.starts_with("emergency stop: ")).unwrap_or_else(|| panic!("{inject}: {stdout}"));
        three_confirmed(line);
        assert!(line.starts_with(&format!("emergency stop: stage stopped{stage}")), "{inject}: {line}");
        if inject.starts_with("estop-turn") {
            // Stopped part way through the 250 steps of a 45° turn.
            let s: Vec<u64> = line.split([' ', ',']).filter_map(|w| w.parse().ok()).collect();
            assert!(s[0] > 0 && s[0] < s[1] && s[1] == 125, "{line}");
        }
        assert_eq!(numbers(&stdout, "run 1: ").last(), Some(&0), "{inject}: 0 unaccounted: {stdout}");
        assert_eq!(numbers(&stdout, "zone over the carousel"), vec![0], "{inject}: {stdout}");
        let (picked, empty, failed) = check_box(&db, 12);
        assert_eq!(picked + empty + failed, 12, "{inject}");
        // The record keeps the same line.
        assert!(event_texts(&db).iter().any(|t| t == line), "{inject}: the record's event");
        if inject.starts_with("estop-fetch") {
            // The cube the loading arm held went back into its position, proved by its own cup.
            let back = event_texts(&db).iter().any(|t| t.ends_with("the fetched cube is back in its position"));
            assert!(back, "{inject}: {:#?}", event_texts(&db));
        }
    }
}

/// The board's replies lost during a move the driver completes: the station gives up on it, and
/// the board's move count, not a guess, puts the stage back: homed to its index, nothing misplaced.
#[test]
fn a_move_the_station_gave_up_on_is_found_by_the_move_count_and_nothing_is_misplaced() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("m.sqlite");
    let out = unattended(&db, &["--input-box", "4x3x1", "--inject", "move-lost@4"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert_eq!(numbers(&stdout, "run 1: ").last(), Some(&0), "0 unaccounted (and 0 misplaced): {stdout}");
    assert!(event_texts(&db).iter().any(|t| t.contains("stage at its index")), "homed after the lost move");
    let (picked, empty, failed) = check_box(&db, 12);
    assert_eq!(picked + empty + failed, 12);
}

/// `cubeqc estop --db` stops a running service, each mover confirmed within the board's
/// `stop_confirm_ms` (1 s) as the service measured it, and prints the service's line. (How long
/// the command itself takes to start is the machine's business, not the stop's: measured in the
/// benchmarks, not here.)
#[test]
fn the_service_stops_on_cubeqc_estop() {
    let dir = tempfile::tempdir().unwrap();
    let (child, db) = start_service(dir.path(), 4.0);
    wait_picked(&db, 3);
    let estop = cubeqc().args(["estop", "--db"]).arg(&db).output().unwrap();
    let line = String::from_utf8_lossy(&estop.stdout).trim().to_string();
    assert_eq!(estop.status.code(), Some(0), "{}", text(&estop));
    let confirmed_ms = three_confirmed(&line);
    assert!(confirmed_ms.iter().all(|ms| *ms < 1000.0), "every mover within stop_confirm_ms: {line}");
    let term = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(term.success());
    let out = child.wait_with_output();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert!(stdout.lines().any(|l| l == line), "the service prints the same line: {stdout}");
    assert_eq!(numbers(&stdout, "run 1: ").last(), Some(&0), "0 unaccounted: {stdout}");
    // No service: a clear refusal naming the database.
    let none = cubeqc().args(["estop", "--db"]).arg(dir.path().join("other.sqlite")).output().unwrap();
    assert_eq!(none.status.code(), Some(2), "{}", text(&none));
    assert!(text(&none).contains("no station service owns"), "{}", text(&none));
}

/// The loading arm reads its cup before and after the release: a cube stuck on the cup (seen by
/// the proximity sensor once the cup is lifted; the vacuum switch reads off with the vacuum off)
/// is a `loader held cube` fault with the stage state unknown and the operator's question (never
/// a cube riding away or a second one on the platform). A cube lost on the way down falls onto
/// the platform: it is recorded `dropped`, nothing more is loaded onto that platform, and imaging
/// point 1 sees it there (a fault until a person takes it off), then sees the platform empty.
#[test]
fn the_loading_arm_checks_its_cup_before_and_after_the_release() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("c.sqlite");
    let out = unattended(&db, &["--input-box", "4x3x1", "--inject", "loader-jam@4", "--inject", "loader-drop@8"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let d = Database::open_read_only(&db).unwrap();
    let faults = d.faults(1).unwrap();
    assert!(faults.iter().any(|f| f.1 == cubeqc::station::FaultKind::LoaderHeldCube), "{faults:?}");
    let rows = d.input_positions("B1").unwrap();
    let dropped = rows.iter().filter(|r| r.state == PositionState::Dropped).count();
    assert_eq!(dropped, 1, "{rows:?}");
    assert_eq!(numbers(&stdout, "run 1: ").last(), Some(&0), "0 unaccounted: {stdout}");
    assert_eq!(numbers(&stdout, "zone over the carousel"), vec![0], "{stdout}");
    let status = cubeqc().args(["input", "status", "--db"]).arg(&db).output().unwrap();
    let line = String::from_utf8_lossy(&status.stdout);
    assert!(line.contains(", 1 dropped, 0 to go"), "{line}");
    // The dropped cube lay on its platform: seen there by the cameras of point 1, once.
    let stray: Vec<_> = faults.iter().filter(|f| f.2.contains("holds a cube the station did not load")).collect();
    assert_eq!(stray.len(), 1, "{faults:?}");
    assert_eq!(stray[0].1, cubeqc::station::FaultKind::Loader);
    let events = event_texts(&db);
    let platform = stray[0].2.split(' ').nth(1).unwrap().to_string();
    assert!(
        events.iter().any(|e| e == &format!("platform {platform} is empty at imaging point 1: it is loaded again")),
        "{events:?}"
    );
}

/// A service whose configuration cannot run exits 78, which the unit does not restart
/// (`RestartPreventExitStatus=78`), naming the key to set: the shipped configuration is simulated.
#[test]
fn a_service_that_cannot_run_exits_78_naming_the_key() {
    let out = cubeqc().args(["service", "--config", "config/station.toml"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(78), "{err}");
    assert!(
        err.contains(
            "config/station.toml: simulate = true: the service runs the station's hardware; set simulate = false"
        ),
        "{err}"
    );
}

/// A station without the loading arm (here the valve only) runs headless too: each cycle is one
/// `cubeqc trigger`, whose answer says what the cycle sorted; SIGTERM ends it with exit 0.
#[test]
fn a_valve_station_runs_as_a_service_one_cycle_per_cubeqc_trigger() {
    use toml_edit::value;
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_with(dir.path(), "valve.toml", &[("sim", "speed", value(8.0))]);
    let db = dir.path().join("valve.sqlite");
    let trigger = |db: &Path| cubeqc().args(["trigger", "--db"]).arg(db).output().unwrap();
    // Nothing listens yet: no service owns the database.
    let none = trigger(&db);
    assert_eq!(none.status.code(), Some(2), "{}", text(&none));
    assert!(text(&none).contains("no station service owns"), "{}", text(&none));
    let service = spawn_service(&cfg, &db, &dir.path().join("images"));
    // The socket appears once the station is up (the service binds it before it reports ready).
    let socket = dir.path().join("valve.sqlite.sockets/trigger.sock");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while !socket.exists() {
        assert!(std::time::Instant::now() < deadline, "the service never listened on {}", socket.display());
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let mut answers = Vec::new();
    for _ in 0..4 {
        let o = trigger(&db);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        answers.push(String::from_utf8_lossy(&o.stdout).trim().to_string());
    }
    // A cube is sorted in the cycle that brings it from point 2 to the drop: the third after its load.
    assert!(answers[0].starts_with("cycle 1: no cube reached a box yet"), "{answers:?}");
    assert!(answers[2].starts_with("cycle 3: 1-00001 → "), "{answers:?}");
    assert!(answers[3].starts_with("cycle 4: 1-00002 → "), "{answers:?}");
    // Each trigger is in the record with who asked, as the kernel named them.
    let me = cubeqc::station::local_socket::user_name(cubeqc::station::local_socket::own_uid()).unwrap();
    let asked = format!("trigger by Unix user {me}, acting as {me} (service user)");
    assert_eq!(event_texts(&db).iter().filter(|t| **t == asked).count(), 4, "{:#?}", event_texts(&db));
    let _ = Command::new("kill").args(["-TERM", &service.id().to_string()]).status();
    let out = service.wait_with_output();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("trigger: load a cube, then `cubeqc trigger --db "), "{said}");
    assert!(said.lines().any(|l| l.starts_with("run ") && l.ends_with("0 unaccounted")), "{said}");
}

/// `cubeqc status --db`'s lines, once the service answers (not the record's "no service running").
fn service_status(db: &Path) -> String {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let o = cubeqc().args(["status", "--db"]).arg(db).output().unwrap();
        let said = String::from_utf8_lossy(&o.stdout).to_string();
        if o.status.success() && !said.contains("no service running") && !said.contains("not yet known") {
            return said;
        }
        assert!(Instant::now() < deadline, "the service never answered: {}", text(&o));
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The stop holds: stopped through the socket (past 20 silent connections), killed with -9 and
/// started again, the station comes up latched from its record and moves nothing; a reset by a
/// linked lead moves nothing either; only `recover` moves, and `start` resumes the box, with every
/// position accounted for.
#[test]
fn a_stop_holds_across_kill_minus_nine_and_only_recover_moves() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("svc.sqlite");
    // A lead of the station, acting as the Unix user `nobody` at the service's sockets.
    let mut add = cubeqc()
        .args(["user", "add", "lead1", "--role", "lead", "--password-stdin", "--db"])
        .arg(&db)
        .stdin(Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    add.stdin.take().unwrap().write_all(b"correct horse\n").unwrap();
    assert!(add.wait().unwrap().success());
    let link = cubeqc().args(["user", "link", "lead1", "--unix", "nobody", "--db"]).arg(&db).output().unwrap();
    assert!(link.status.success(), "{}", text(&link));

    let (child, _) = start_service(dir.path(), 4.0);
    wait_picked(&db, 3);
    // Twenty clients that connect and say nothing delay no stop.
    let socket = dir.path().join("svc.sqlite.sockets/estop.sock");
    let silent: Vec<_> = (0..20).map(|_| std::os::unix::net::UnixStream::connect(&socket).unwrap()).collect();
    let t0 = Instant::now();
    let estop = cubeqc().args(["estop", "--db"]).arg(&db).output().unwrap();
    let took = t0.elapsed();
    drop(silent);
    let line = String::from_utf8_lossy(&estop.stdout).trim().to_string();
    assert_eq!(estop.status.code(), Some(0), "{}", text(&estop));
    assert!(three_confirmed(&line).iter().all(|ms| *ms < 1000.0), "{line}");
    // A serial accept loop with a 2 s read timeout per silent client took 40 s here.
    assert!(took < Duration::from_secs(10), "estop behind 20 silent connections took {took:?}");

    // Killed at once: the service's memory is gone, the record keeps the stop.
    let kill = Command::new("kill").args(["-KILL", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let _ = child.wait_with_output();
    let picked_before = picking_counts(&db);
    let cfg = dir.path().join("service.toml");
    let service = spawn_service(&cfg, &db, &dir.path().join("images"));
    let said = service_status(&db);
    assert!(said.contains("stop: latched since ") && said.contains("stop through the stop socket by root"), "{said}");
    assert!(said.contains("motion since start: 0 commands"), "{said}");

    // Recover before reset: refused, nothing moves.
    let early = cubeqc().args(["recover", "--db"]).arg(&db).output().unwrap();
    assert_eq!(early.status.code(), Some(1), "{}", text(&early));
    assert!(text(&early).contains("recover refused: the emergency stop is not reset"), "{}", text(&early));
    // The lead resets, as the Unix user linked to them: released, and still nothing moved.
    let sockets = dir.path().join("svc.sqlite.sockets");
    let nogroup = Command::new("chgrp").arg("-R").arg("nogroup").arg(&sockets).status().unwrap();
    assert!(nogroup.success());
    let open_dir = Command::new("chmod").arg("o+x").arg(dir.path()).status().unwrap();
    assert!(open_dir.success());
    // The client as `nobody` runs from a copy it can reach, wherever the build lies.
    let client = dir.path().join("cubeqc-client");
    std::fs::copy(env!("CARGO_BIN_EXE_cubeqc"), &client).unwrap();
    let reset = Command::new("runuser")
        .args(["-u", "nobody", "--"])
        .arg(&client)
        .args(["reset", "--db"])
        .arg(&db)
        .output()
        .unwrap();
    assert_eq!(reset.status.code(), Some(0), "{}", text(&reset));
    let said = service_status(&db);
    assert!(said.contains("stop: reset by lead1 at ") && said.contains(", recovery needed"), "{said}");
    // The record keeps who asked as the kernel named them, beside the station user.
    let c = rusqlite::Connection::open_with_flags(&db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY).unwrap();
    let (by, unix): (String, String) = c
        .query_row("SELECT reset_by, reset_unix FROM stops ORDER BY id DESC LIMIT 1", [], |r| {
            Ok((r.get(0)?, r.get(1)?))
        })
        .unwrap();
    assert_eq!((by.as_str(), unix.as_str()), ("lead1", "nobody"));
    drop(c);
    assert!(said.contains("motion since start: 0 commands"), "{said}");
    assert_eq!(picking_counts(&db), picked_before, "nothing was loaded between the restart and the recovery");

    // Only recover moves: it says what first, then moves it.
    let recover = cubeqc().args(["recover", "--db"]).arg(&db).output().unwrap();
    let said = String::from_utf8_lossy(&recover.stdout).to_string();
    assert_eq!(recover.status.code(), Some(0), "{}", text(&recover));
    assert!(
        said.starts_with(
            "recover: the sorting arm goes to standby at 25 % speed, then the loading arm goes to standby at 25 % \
             speed, then the stage homes to its index\n"
        ),
        "{said}"
    );
    let status = service_status(&db);
    assert!(status.contains("stop: none"), "{status}");
    let moved: usize = numbers(&status, "motion since start: ")[0];
    assert!(moved > 0, "{status}");
    let start = cubeqc().args(["start", "--db"]).arg(&db).output().unwrap();
    assert_eq!(start.status.code(), Some(0), "{}", text(&start));
    // The cube the loading arm held when the service was killed: the lead says where it went.
    if !picking(&db).is_empty() {
        let answer = cubeqc().args(["input", "answer", "removed", "--db"]).arg(&db).output().unwrap();
        assert_eq!(answer.status.code(), Some(0), "{}", text(&answer));
    }
    // The box goes on: more cubes picked, then SIGTERM finishes the carousel.
    wait_picked(&db, picked_before + 2);
    let term = Command::new("kill").args(["-TERM", &service.id().to_string()]).status().unwrap();
    assert!(term.success());
    let out = service.wait_with_output();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    assert!(stdout.lines().any(|l| l.starts_with("stop: latched since ")), "the service says so too: {stdout}");
    assert_eq!(numbers(&stdout, "run 2: ").last(), Some(&0), "0 unaccounted: {stdout}");
}

/// Picked positions of box B1.
fn picking_counts(db: &Path) -> usize {
    Database::open_read_only(db)
        .and_then(|d| d.input_positions("B1"))
        .map(|rows| rows.iter().filter(|r| r.state == PositionState::Picked).count())
        .unwrap_or(0)
}
