//! The device layer against the simulated devices over real channels: the serial board client
//! through a real pseudo-terminal to the firmware in simavr, and the OpenCV camera on an MJPG file.

use cubeqc::analysis::{analyze_face, AnalysisConfig};
use cubeqc::cv::{self, Gray8};
use cubeqc::hardware::camera::OpenCvCamera;
use cubeqc::hardware::clock::Clock;
use cubeqc::hardware::{Board, BoardError, Camera, CameraError, CameraSource};
use cubeqc::sim::station::{SimBoard, SimFaults, ValveGeometry, World};
use cubeqc::sim::{render_face, scene_for, ExposureSeeds, RenderOptions, SimConfig, StationSystematics, View};
use cubeqc::station::hooks::Injection as FaultKind;
use rand::SeedableRng;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn valve() -> ValveGeometry {
    ValveGeometry { boxes: vec![("a".into(), 30), ("r".into(), 90), ("d".into(), 150)], capture_deg: 20.0 }
}

fn sim_board(speed: f64) -> (SimBoard, Arc<Mutex<World>>, Arc<SimFaults>) {
    let world = Arc::new(Mutex::new(World::new(SimConfig::default(), 1, 1, valve())));
    let faults = Arc::new(SimFaults::default());
    let mut board =
        SimBoard::start(world.clone(), faults.clone(), speed, [400, 250, 400, 400], [250, 125, 250, 250]).unwrap();
    // The board comes up latched; with the chain closed, RESET releases it (and moves nothing).
    assert_eq!(board.reset().unwrap(), "POWERUP");
    (board, world, faults)
}

#[test]
fn serial_board_drives_the_simulated_firmware_over_a_pty() {
    let (mut board, world, _) = sim_board(1.0);
    let v = board.version().unwrap();
    assert!(v.starts_with("cubeqc-fw 3.1.0"), "{v}");
    // The servo: the pulse the firmware generates is measured by the valve model (one pulse every
    // 200 ms of board time: wait for the board's own time, not the wall's).
    board.set_servo(150).unwrap();
    let clock = board.clock();
    clock.sleep(Duration::from_millis(450));
    let us = world.lock().unwrap().servo_pulse_us;
    assert!(us.abs_diff(2167) <= 5, "150° → {us} µs (expected 2167)");
    assert_eq!(valve().box_at(us).as_deref(), Some("d"));
    // A 45° move: the driver model takes 400 ms; the world turns one step.
    let t = Instant::now();
    let m = board.move_op(0, 3000).unwrap();
    let wall = t.elapsed();
    assert!((395..=430).contains(&m.board_ms), "board says {} ms", m.board_ms);
    assert_eq!((m.steps, m.moves), (250, 1), "{m:?}");
    assert!(wall >= Duration::from_millis(390), "{wall:?}");
    assert_eq!(world.lock().unwrap().moves(), 1);
    assert_eq!(world.lock().unwrap().platform_at(0), 8, "platform 8 now at the load position");
    // 22.5°: half a step.
    let m = board.move_op(1, 3000).unwrap();
    assert!((245..=280).contains(&m.board_ms) && m.steps == 125, "{m:?}");
    let inputs = board.inputs().unwrap();
    assert!(inputs.ready && !inputs.alarm && inputs.servo_deg == 150, "{inputs:?}");
    assert!(!inputs.chain_open && !inputs.at_index && inputs.moves == 2, "{inputs:?}");
    assert!(board.silent_for().unwrap() < Duration::from_secs(2), "heartbeats keep it fresh");
    // Back to the index: 16 − 3 half-steps of 125 steps.
    let m = board.home(10_000).unwrap();
    assert_eq!(m.steps, 13 * 125, "{m:?}");
    assert!(board.inputs().unwrap().at_index);
    assert_eq!(world.lock().unwrap().platform_at(0), 1, "platform 1 at the load position");
}

#[test]
fn simulated_board_faults_surface_as_errors_and_reconnect_recovers() {
    let (mut board, world, faults) = sim_board(4.0);
    // Stalled move: the firmware stops the driver at its limit and reports the timeout; the world
    // did not turn.
    faults.arm(FaultKind::Stall);
    match board.move_op(0, 1000) {
        Err(BoardError::Refused { code: 4, ref text, .. }) if text == "TIMEOUT 0" => {}
        other => panic!("expected a move timeout, got {other:?}"),
    }
    assert_eq!(world.lock().unwrap().moves(), 0);
    // Silent board.
    faults.arm(FaultKind::Silent);
    assert!(matches!(board.set_servo(30), Err(BoardError::Timeout { .. })));
    board.reconnect().unwrap();
    board.set_servo(30).unwrap();
    // Cable pulled just before a move: an I/O error, then a new port after reconnecting.
    faults.arm(FaultKind::Serial);
    match board.move_op(0, 1000) {
        Err(BoardError::Io(_)) => {}
        other => panic!("expected an I/O error, got {other:?}"),
    }
    assert!(matches!(board.inputs(), Err(BoardError::Io(_))), "the closed port fails fast");
    let v = board.reconnect().unwrap();
    assert!(v.contains("cubeqc-fw"), "{v}");
    board.move_op(0, 1000).unwrap();
    assert_eq!(world.lock().unwrap().moves(), 1);
    // A move whose reply is lost on the cable: the station gives up, the driver completes it, and
    // the board's count says so: no move until the stage is homed.
    faults.arm(FaultKind::MoveLost);
    assert!(matches!(board.move_op(0, 1000), Err(BoardError::Timeout { .. })));
    board.reconnect().unwrap();
    match board.move_op(0, 1000) {
        Err(BoardError::PositionLost { board: 2, station: 1 }) => {}
        other => panic!("expected the position lost, got {other:?}"),
    }
    assert_eq!(world.lock().unwrap().moves(), 2, "the refused move did not turn the stage");
    board.home(10_000).unwrap();
    board.move_op(0, 1000).unwrap();
}

#[test]
fn stop_mid_move_is_confirmed_with_the_steps_and_the_latch_refuses_moves() {
    let (mut board, world, _) = sim_board(2.0);
    let stopper = board.stopper();
    let clock = board.clock();
    let presser = std::thread::spawn(move || {
        // A third of the way into the 400 ms move (board time).
        clock.sleep(Duration::from_millis(140));
        stopper.stop(Duration::from_millis(1000))
    });
    let moved = board.move_op(0, 3000);
    let (op, stop) = presser.join().unwrap();
    assert_eq!(op, Some(Some(0)), "the press saw the move under way");
    let stop = stop.unwrap();
    assert!(stop.was_moving && (60..=200).contains(&stop.steps), "{stop:?}");
    match moved {
        Err(BoardError::Refused { code: 8, text, .. }) => assert_eq!(text, format!("STOPPED {}", stop.steps)),
        other => panic!("expected the move stopped, got {other:?}"),
    }
    let w = world.lock().unwrap();
    assert!(!w.aligned(), "the stage stands between platforms ({} steps)", w.stage_steps);
    assert_eq!(w.stage_steps, stop.steps, "the world turned what the board reports");
    drop(w);
    // The station's gate refuses, and behind it the board's own latch.
    assert!(matches!(board.move_op(0, 3000), Err(BoardError::Gate(_))));
    assert!(matches!(board.set_servo(30), Err(BoardError::Gate(_))));
    board.gate().clear();
    assert!(matches!(board.move_op(0, 3000), Err(BoardError::Latched { .. })));
    assert_eq!(board.reset().unwrap(), "COMMAND");
    board.home(10_000).unwrap();
    assert!(world.lock().unwrap().aligned());
}

#[test]
fn the_stop_chain_opening_stops_the_driver_and_is_reported() {
    let (mut board, _world, _) = sim_board(2.0);
    let (tx, rx) = std::sync::mpsc::channel();
    board.watch_chain(tx);
    board.set_chain(true);
    assert_eq!(rx.recv_timeout(Duration::from_secs(10)), Ok(true));
    assert!(board.inputs().unwrap().chain_open);
    match board.move_op(0, 3000) {
        Err(BoardError::Refused { code: 12, .. }) => {}
        other => panic!("expected the move refused while the chain is open, got {other:?}"),
    }
    board.set_chain(false);
    assert_eq!(rx.recv_timeout(Duration::from_secs(10)), Ok(false));
    // Closed again, the chain's stop still holds in the board until RESET.
    assert!(matches!(board.move_op(0, 3000), Err(BoardError::Latched { .. })));
    assert_eq!(board.reset().unwrap(), "CHAIN");
    board.move_op(0, 3000).unwrap();
}

fn rendered_face(seed: u64) -> (cubeqc::Frame, cubeqc::sim::FaceLayout) {
    let cfg = SimConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let cube = cubeqc::sim::CubeSpec::sample("c".into(), &cfg.population, &cfg.defects, &mut rng);
    let sys = StationSystematics::draw(&cfg, 1);
    let view = View { camera: 1, platform: 1, orientation: 1 };
    let scene = scene_for(&cube, 1, view, &cfg, &sys, ExposureSeeds { texture: seed, noise: seed + 1 }, &mut rng);
    (render_face(&scene, &cfg.camera, RenderOptions::default()), scene.layout)
}

#[test]
fn opencv_camera_reads_an_mjpg_file_and_the_frames_measure_right() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("camera1.avi");
    let mut layouts = Vec::new();
    let mut grays = Vec::new();
    for seed in [3u64, 4] {
        let (f, l) = rendered_face(seed);
        grays.push(Gray8 { width: f.width(), height: f.height(), data: f.as_gray8().unwrap().to_vec() });
        layouts.push(l);
    }
    cv::write_mjpg(&path, &grays, 5.0).unwrap();
    let src = CameraSource { source: path.display().to_string(), ..CameraSource::sim() };
    let mut cam = OpenCvCamera::open(1, &src, Duration::from_secs(5)).unwrap();
    let cfg = AnalysisConfig::default();
    // Two frames in order, then the file starts again.
    for l in layouts.iter().chain(layouts.iter().take(1)) {
        let frame = cam.capture(Duration::ZERO).unwrap().frame;
        assert_eq!((frame.width(), frame.height()), (3264, 2448));
        let m = analyze_face(&frame, &cfg).unwrap();
        // MJPG at OpenCV's default quality: a few µm.
        assert!((m.x_hole_mm - l.x_hole_mm()).abs() < 0.006, "{} vs {}", m.x_hole_mm, l.x_hole_mm());
        assert!((m.size_x_mm - l.size_x_mm).abs() < 0.006, "{} vs {}", m.size_x_mm, l.size_x_mm);
    }
    assert!(cam.describe().contains("camera1.avi"));
}

#[test]
fn camera_errors_name_the_camera_and_the_cause() {
    let missing = CameraSource { source: "/nonexistent/cam.avi".into(), ..CameraSource::sim() };
    let e = OpenCvCamera::open(3, &missing, Duration::from_secs(1)).err().unwrap().to_string();
    assert!(e.contains("camera 3") && e.contains("/nonexistent/cam.avi"), "{e}");
    // A black frame is refused.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("black.avi");
    cv::write_mjpg(&path, &[Gray8 { width: 640, height: 480, data: vec![0; 640 * 480] }], 5.0).unwrap();
    let src = CameraSource { source: path.display().to_string(), ..CameraSource::sim() };
    let mut cam = OpenCvCamera::open(5, &src, Duration::from_secs(5)).unwrap();
    match cam.capture(Duration::ZERO) {
        Err(CameraError::Black { camera: 5, .. }) => {}
        other => panic!("expected a black frame error, got {other:?}"),
    }
}

/// One gate for every mover: each command that can move something — the stage's MOVE and HOME,
/// the valve, either arm's enable, manual mode, linear and joint moves, the vacuum — is refused
/// while a stop is latched and between its reset and the recovery, whichever device it goes to;
/// nothing refused reaches a device or is counted; the recovery's motions pass.
#[test]
fn every_motion_path_is_refused_at_the_gate_while_latched_and_before_recovery() {
    use cubeqc::hardware::xarm::{ArmError, XArm};
    use cubeqc::hardware::{GateRefusal, GateState};
    let (mut board, world, _) = sim_board(2.0);
    let sim = cubeqc::sim::arm::SimArm::start(0, 0, 10.0, Arc::new(|_| true)).unwrap();
    let mut arm = XArm::connect("127.0.0.1", sim.control_port, None, Duration::from_secs(2)).unwrap();
    let gate = board.gate();
    arm.set_gate(gate.clone());
    type Path<'a> = (&'a str, Box<dyn Fn(&mut dyn Board, &mut XArm) -> Option<GateRefusal> + 'a>);
    let board_err = |e: BoardError| match e {
        BoardError::Gate(g) => Some(g),
        other => panic!("not refused at the gate: {other}"),
    };
    let arm_err = |e: ArmError| match e {
        ArmError::Gate(g) => Some(g),
        other => panic!("not refused at the gate: {other}"),
    };
    let pose = [250.0, 0.0, 150.0, std::f32::consts::PI, 0.0, 0.0];
    let paths: Vec<Path> = vec![
        ("stage MOVE", Box::new(|b, _| b.move_op(0, 3000).err().and_then(board_err))),
        ("stage HOME", Box::new(|b, _| b.home(5000).err().and_then(board_err))),
        ("sorting valve", Box::new(|b, _| b.set_servo(30).err().and_then(board_err))),
        ("arm enable", Box::new(|_, a| a.enable().err().and_then(arm_err))),
        ("arm manual mode", Box::new(|_, a| a.manual_mode(true).err().and_then(arm_err))),
        ("arm linear move", Box::new(move |_, a| a.move_line(pose, 100.0, 1000.0).err().and_then(arm_err))),
        ("arm joint move", Box::new(|_, a| a.move_joint([0.0; 6], 1.0, 10.0).err().and_then(arm_err))),
        ("arm vacuum", Box::new(|_, a| a.set_vacuum(true).err().and_then(arm_err))),
    ];
    gate.latch();
    for (name, path) in &paths {
        assert!(matches!(path(&mut board, &mut arm), Some(GateRefusal::Latched { .. })), "{name} while latched");
    }
    gate.reset();
    assert_eq!(gate.state(), GateState::ResetPending);
    for (name, path) in &paths {
        assert!(
            matches!(path(&mut board, &mut arm), Some(GateRefusal::NotRecovered { .. })),
            "{name} between reset and recovery"
        );
    }
    assert_eq!(gate.passed(), 0, "nothing refused was counted");
    assert_eq!(world.lock().unwrap().moves(), 0, "the stage never turned");
    assert_eq!(sim.moves(), 0, "the arm never moved");
    // The recovery's own motions pass, and are counted.
    let recovery = gate.recovering().unwrap();
    arm.enable().unwrap();
    board.set_servo(90).unwrap();
    recovery.complete();
    assert_eq!((gate.state(), gate.passed()), (GateState::Clear, 2));
}
