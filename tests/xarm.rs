//! The xArm client against the simulated arm over 127.0.0.1: version, enable, moves, vacuum and
//! suction sensor, report stream, every injected fault; `cubeqc arm check` against `cubeqc sim-arm`;
//! and the official Python SDK against the simulated arm.

use cubeqc::hardware::xarm::{protocol, ArmError, XArm};
use cubeqc::sim::arm::{ArmFault, SimArm, HOME_POSE};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

fn arm(speed: f64) -> (SimArm, XArm) {
    let sim = SimArm::start(0, 0, speed, Arc::new(|_| true)).unwrap();
    let client = XArm::connect("127.0.0.1", sim.control_port, Some(sim.report_port), Duration::from_secs(2)).unwrap();
    (sim, client)
}

#[test]
fn client_enables_moves_grips_and_reads_reports() {
    let (sim, mut a) = arm(4.0);
    assert!(a.version.contains("v2.5.0"), "{}", a.version);
    assert_eq!(a.state().unwrap(), protocol::state::STOPPED, "a fresh arm is not enabled");
    assert!(
        matches!(a.move_line(HOME_POSE, 100.0, 1000.0), Err(ArmError::NotReady { .. })),
        "moves need enabling first"
    );
    a.enable().unwrap();
    let target = [300.0, 50.0, 120.0, std::f32::consts::PI, 0.0, 0.0];
    let t = std::time::Instant::now();
    a.move_line(target, 200.0, 2000.0).unwrap();
    assert_eq!(a.state().unwrap(), protocol::state::MOVING);
    a.wait_motion(Duration::from_secs(10)).unwrap();
    // 106 mm at 200 mm/s is 0.53 s of arm time, 0.13 s at ×4.
    assert!(t.elapsed() >= Duration::from_millis(120), "{:?}", t.elapsed());
    let p = a.pose().unwrap();
    assert!((p[0] - 300.0).abs() < 1e-3 && (p[1] - 50.0).abs() < 1e-3, "{p:?}");
    a.grip(Duration::from_secs(1)).unwrap();
    assert!(sim.suction_on() && a.suction().unwrap());
    a.set_vacuum(false).unwrap();
    assert!(!a.suction().unwrap());
    std::thread::sleep(Duration::from_millis(250));
    let (r, age) = a.report().expect("report frames arrive");
    assert!(age < Duration::from_millis(500) && r.state == protocol::state::READY && r.error == 0, "{r:?}");
    assert!((r.pose[0] - 300.0).abs() < 1e-3);
}

#[test]
fn every_arm_fault_is_an_error_with_its_code_and_recovers() {
    let (sim, mut a) = arm(10.0);
    a.enable().unwrap();
    for (fault, code) in [(ArmFault::Collision, 31u8), (ArmFault::EmergencyStop, 1)] {
        sim.inject(fault);
        a.move_line([250.0, 0.0, 150.0, 3.0, 0.0, 0.0], 200.0, 2000.0).ok();
        match a.wait_motion(Duration::from_secs(5)) {
            Err(ArmError::Controller { code: c, text }) => assert_eq!(c, code, "{text}"),
            other => panic!("{fault:?}: expected error {code}, got {other:?}"),
        }
        assert!(matches!(a.move_line(HOME_POSE, 100.0, 1000.0), Err(ArmError::Controller { .. })));
        a.clean_error().unwrap();
        a.enable().unwrap();
        a.move_line(HOME_POSE, 200.0, 2000.0).unwrap();
        a.wait_motion(Duration::from_secs(5)).unwrap();
    }
    sim.inject(ArmFault::JointLimit);
    a.move_joint([0.0, 0.5, 0.0, 0.0, 0.0, 0.0], 1.0, 10.0).ok();
    assert!(matches!(a.wait_motion(Duration::from_secs(5)), Err(ArmError::Controller { code: 23, .. })));
    a.clean_error().unwrap();
    a.enable().unwrap();
    sim.inject(ArmFault::SuctionFail);
    let g = a.grip(Duration::from_millis(300));
    assert!(matches!(g, Err(ArmError::Suction(300))), "{g:?}");
    a.set_vacuum(false).unwrap();
    a.emergency_stop().unwrap();
    assert_eq!(a.state().unwrap(), protocol::state::STOPPED);
    sim.inject(ArmFault::Drop);
    assert!(
        matches!(a.state(), Err(ArmError::Io(_)) | Err(ArmError::Timeout { .. })),
        "a dropped connection is an error, not a hang"
    );
}

/// Two enabled simulated arms in zones `which` of one set of zones, each zone over (300, 0) below
/// z = 100 mm in its arm's frame.
fn two_arms_in_zones(which: [usize; 2]) -> (Arc<cubeqc::sim::arm::SharedZone>, [(SimArm, XArm); 2]) {
    let zone = Arc::new(cubeqc::sim::arm::SharedZone::default());
    let over = |p: [f32; 6]| (p[0] - 300.0).hypot(p[1]) < 60.0 && p[2] < 100.0;
    let arms = which.map(|k| {
        let (sim, mut client) = arm(20.0);
        sim.join_zone(zone.clone(), k, Arc::new(over));
        client.enable().unwrap();
        (sim, client)
    });
    (zone, arms)
}

/// Two simulated arms that share the zone over the carousel, each over it below z = 100 mm near
/// (300, 0): the second arm that moves in while the first is there collides (error 31), and the
/// stage turning under an arm hits it; outside the zone both move freely.
#[test]
fn two_arms_in_the_shared_zone_collide_and_the_stage_hits_an_arm_in_it() {
    let (zone, [(_sa, mut a), (_sb, mut b)]) = two_arms_in_zones([0, 0]);
    let pi = std::f32::consts::PI;
    let (inside, outside) = ([300.0, 0.0, 60.0, pi, 0.0, 0.0], [100.0, 250.0, 200.0, pi, 0.0, 0.0]);
    for arm in [&mut a, &mut b] {
        arm.move_line(outside, 400.0, 4000.0).unwrap();
        arm.wait_motion(Duration::from_secs(10)).unwrap();
    }
    a.move_line(inside, 400.0, 4000.0).unwrap();
    a.wait_motion(Duration::from_secs(10)).unwrap();
    assert!(zone.occupied());
    b.move_line(inside, 400.0, 4000.0).ok();
    match b.wait_motion(Duration::from_secs(5)) {
        Err(ArmError::Controller { code, .. }) => assert_eq!(code, 31),
        other => panic!("the second arm into the occupied zone: expected error 31, got {other:?}"),
    }
    assert_eq!(zone.collisions(), 1);
    // A leaves, B (recovered) may enter; the stage turning now hits B.
    a.move_line(outside, 400.0, 4000.0).unwrap();
    a.wait_motion(Duration::from_secs(10)).unwrap();
    b.clean_error().unwrap();
    b.enable().unwrap();
    b.move_line(inside, 400.0, 4000.0).unwrap();
    b.wait_motion(Duration::from_secs(10)).unwrap();
    assert_eq!(zone.collisions(), 1);
    zone.stage_turns();
    assert_eq!(zone.collisions(), 2);
    b.move_line(outside, 400.0, 4000.0).ok();
    assert!(matches!(b.wait_motion(Duration::from_secs(5)), Err(ArmError::Controller { code: 31, .. })));
}

/// The same two arms in zones of their own (the load zone and the pick zone lying apart): both may
/// be in their zones at once, and the stage turning hits each arm still in its zone.
#[test]
fn arms_in_separate_zones_do_not_collide_but_the_stage_hits_both() {
    let (zone, [(_sa, mut a), (_sb, mut b)]) = two_arms_in_zones([0, 1]);
    let pi = std::f32::consts::PI;
    let inside = [300.0, 0.0, 60.0, pi, 0.0, 0.0];
    for arm in [&mut a, &mut b] {
        arm.move_line(inside, 400.0, 4000.0).unwrap();
        arm.wait_motion(Duration::from_secs(10)).unwrap();
    }
    assert!(zone.arm_inside(0) && zone.arm_inside(1));
    assert_eq!(zone.collisions(), 0, "each arm in its own zone");
    zone.stage_turns();
    assert_eq!(zone.collisions(), 2, "the turn hits both");
}

/// The zone is watched through the whole turn: an arm that moves into it after the turn began is
/// hit (error 31), one that waits for the turn's end is not.
#[test]
fn an_arm_entering_the_zone_during_a_turn_is_hit() {
    let (zone, [(_sa, mut a), (_sb, _b)]) = two_arms_in_zones([0, 1]);
    let pi = std::f32::consts::PI;
    let (inside, outside) = ([300.0, 0.0, 60.0, pi, 0.0, 0.0], [100.0, 250.0, 200.0, pi, 0.0, 0.0]);
    a.move_line(outside, 400.0, 4000.0).unwrap();
    a.wait_motion(Duration::from_secs(10)).unwrap();
    zone.stage_turns();
    assert_eq!(zone.collisions(), 0, "nothing in the zone as the turn starts");
    a.move_line(inside, 400.0, 4000.0).ok();
    assert!(matches!(a.wait_motion(Duration::from_secs(5)), Err(ArmError::Controller { code: 31, .. })));
    assert_eq!(zone.collisions(), 1, "into the zone while the stage turns");
    zone.stage_stopped();
    a.clean_error().unwrap();
    a.enable().unwrap();
    a.move_line(inside, 400.0, 4000.0).unwrap();
    a.wait_motion(Duration::from_secs(10)).unwrap();
    assert_eq!(zone.collisions(), 1, "after the turn's end the zone is free");
}

/// The cup's proximity sensor sees a cube the suction cannot hold; a jammed release leaves the
/// cube on the cup, where the proximity sensor sees it once the world under the cup is out of its
/// range, while the vacuum switch reads off as a real one does with the vacuum off; the next
/// release lets it go.
#[test]
fn the_cup_senses_what_it_cannot_hold_and_a_jam_keeps_the_cube_on_the_cup() {
    let (sim, mut a) = arm(20.0);
    let under_cup = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let seen = under_cup.clone();
    sim.set_proximity(Arc::new(move |_| seen.load(std::sync::atomic::Ordering::SeqCst)));
    a.enable().unwrap();
    assert!(a.proximity().unwrap());
    sim.fail_suction(2);
    for _ in 0..2 {
        assert!(matches!(a.grip(Duration::from_millis(300)), Err(ArmError::Suction(_))));
        a.set_vacuum(false).unwrap();
    }
    a.grip(Duration::from_secs(1)).unwrap();
    assert!(a.vacuum_switch().unwrap() && a.suction().unwrap(), "held under vacuum");
    // Lifted away from the box: nothing of the world is under the cup any more.
    under_cup.store(false, std::sync::atomic::Ordering::SeqCst);
    assert!(a.proximity().unwrap(), "the held cube is on the cup");
    sim.inject(ArmFault::Jam);
    a.set_vacuum(false).unwrap();
    assert!(!a.vacuum_switch().unwrap(), "no vacuum, no vacuum switch, whatever stays on the cup");
    assert!(a.proximity().unwrap(), "the jammed cube is still on the cup");
    a.set_vacuum(true).unwrap();
    a.set_vacuum(false).unwrap();
    assert!(!a.proximity().unwrap(), "let go of the second time");
    assert!(!a.vacuum_switch().unwrap());
}

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn sim_arm(control: u16, report: u16) -> Killed {
    let child = cubeqc()
        .args(["sim-arm", "--control-port", &control.to_string(), "--report-port", &report.to_string(), "--speed", "5"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until it listens.
    for _ in 0..100 {
        if std::net::TcpStream::connect(("127.0.0.1", control)).is_ok() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Killed(child)
}

#[test]
fn arm_check_passes_against_the_simulated_arm_and_fails_without_one() {
    let _arm = sim_arm(5041, 30041);
    let out = cubeqc().args(["arm", "check", "--control-port", "5041", "--report-port", "30041"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{text}");
    for step in [
        "connect",
        "enable",
        "move to home",
        "move back",
        "vacuum on: suction sensor on",
        "vacuum off",
        "report stream",
    ] {
        assert!(text.contains(&format!("ok    {step}")), "{step}: {text}");
    }
    let out = cubeqc().args(["arm", "check", "--control-port", "5049", "--report-port", "30049"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stdout).contains("FAIL  connect"));
}

#[test]
fn the_official_python_sdk_drives_the_simulated_arm() {
    let python = std::env::var("CUBEQC_XARM_PYTHON")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/.venv-xarm/bin/python").to_string());
    assert!(
        Path::new(&python).exists(),
        "{python} missing: `bash setup.sh test` creates the venv with xarm-python-sdk"
    );
    // The SDK reads its report stream from port 30002.
    let _arm = sim_arm(5020, 30002);
    let out = Command::new(&python)
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/sdk/xarm_sdk_check.py"))
        .arg("5020")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("ok    vacuum sensor holds"), "{text}");
}

use std::path::Path;

/// `cubeqc arm teach`: the arm is moved (here by a client, as a hand would in manual mode), the
/// command writes its pose under the key and every other line of the configuration stays.
#[test]
fn arm_teach_writes_the_pose_under_its_key_and_keeps_the_comments() {
    use std::io::Write as _;
    let (sim, mut hand) = arm(8.0);
    hand.enable().unwrap();
    let target = [312.5, -101.25, 58.0, std::f32::consts::PI, 0.0, 0.25];
    hand.move_line(target, 400.0, 4000.0).unwrap();
    hand.wait_motion(Duration::from_secs(10)).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/station.toml")).unwrap();
    let text = shipped
        .replace(
            "control_port = 502             # the simulated arm uses a free port of its own",
            &format!("control_port = {}             # the simulated arm uses a free port of its own", sim.control_port),
        )
        .replacen("report_port = 30002", &format!("report_port = {}", sim.report_port), 1);
    assert_ne!(text, shipped, "the [robot] ports were found");
    let config = dir.path().join("station.toml");
    std::fs::write(&config, &text).unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_cubeqc"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["arm", "teach", "robot.pick_pose", "--config"])
        .arg(&config)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(b"\n").unwrap();
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stderr.contains("robot.pick_pose: move the arm by hand"), "{stderr}");
    assert!(
        stdout.starts_with("robot.pick_pose = [312.50, -101.25, 58.00, 3.14, 0.00, 0.25] written to ")
            && stdout.contains("(was [330.0, -120.0, 60.0, 3.14159265, 0.0, 0.0])"),
        "{stdout}"
    );
    let taught = std::fs::read_to_string(&config).unwrap();
    let want = "pick_pose = [312.5, -101.25, 58.0, 3.1416, 0.0, 0.25]   # over the cube at the pick position (22.5 deg after point 2)\n";
    assert!(taught.contains(want), "{taught}");
    // Every other line as it was.
    let others = |t: &str| t.lines().filter(|l| !l.starts_with("pick_pose")).map(str::to_string).collect::<Vec<_>>();
    assert_eq!(others(&taught), others(&text));
    let cfg = cubeqc::station::StationConfig::load(&config).unwrap();
    assert_eq!(cfg.robot.pick_pose[1], -101.25);
    // The arm is back in position mode (0), out of manual mode (2).
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(hand.report().map(|(r, _)| r.mode), Some(0));
}

/// An arm's stop is confirmed by stillness, not by the state echoing the command: the simulated
/// arm says "stopped" at once but brakes for 120 ms along its path, and `stop_now` confirms only
/// when two joint readings 50 ms apart agree within 0.01°; an arm that no longer answers is
/// "no answer within 1000 ms", within that bound.
#[test]
fn a_stop_is_confirmed_by_two_joint_readings_that_agree_not_by_the_state_echo() {
    let (sim, mut a) = arm(1.0);
    a.enable().unwrap();
    // 300 mm at 100 mm/s: three seconds of motion.
    a.move_line([207.0, 300.0, 112.0, std::f32::consts::PI, 0.0, 0.0], 100.0, 1000.0).unwrap();
    while a.pose().unwrap()[1] < 20.0 {
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut stop = a.second_connection().unwrap();
    let clock = cubeqc::hardware::clock::SystemClock::new();
    let took = stop.stop_now(Duration::from_millis(1000), &clock).unwrap();
    // The braking (120 ms) and then two readings 50 ms apart: never sooner.
    assert!(took >= Duration::from_millis(160), "confirmed after {took:?}, before the arm stood still");
    let (p0, j0) = (a.pose().unwrap(), a.joints().unwrap());
    std::thread::sleep(Duration::from_millis(60));
    assert_eq!((a.pose().unwrap(), a.joints().unwrap()), (p0, j0), "still after the confirmation");
    sim.inject(ArmFault::Drop);
    let e = stop.stop_now(Duration::from_millis(1000), &clock).unwrap_err();
    assert_eq!(e.to_string(), "no answer within 1000 ms");
}
