//! The device layer against the simulated devices over real channels: the serial board client
//! through a real pseudo-terminal to the firmware in simavr, and the OpenCV camera on an MJPG file.

use cubeqc::analysis::cv::{self, Gray8};
use cubeqc::analysis::{analyze_face, AnalysisConfig};
use cubeqc::hardware::camera::OpenCvCamera;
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
    let board = SimBoard::start(world.clone(), faults.clone(), speed, [400, 250, 400, 400]).unwrap();
    (board, world, faults)
}

#[test]
fn serial_board_drives_the_simulated_firmware_over_a_pty() {
    let (mut board, world, _) = sim_board(1.0);
    let v = board.version().unwrap();
    assert!(v.starts_with("cubeqc-fw 1.0.0"), "{v}");
    // The servo: the pulse the firmware generates is measured by the valve model.
    board.set_servo(150).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let us = world.lock().unwrap().servo_pulse_us;
    assert!(us.abs_diff(2167) <= 5, "150° → {us} µs (expected 2167)");
    assert_eq!(valve().box_at(us).as_deref(), Some("d"));
    // A 45° move: the driver model takes 400 ms; the world turns one step.
    let t = Instant::now();
    let board_ms = board.move_op(0, 3000).unwrap();
    let wall = t.elapsed();
    assert!((395..=430).contains(&board_ms), "board says {board_ms} ms");
    assert!(wall >= Duration::from_millis(390), "{wall:?}");
    assert_eq!(world.lock().unwrap().moves(), 1);
    assert_eq!(world.lock().unwrap().platform_at(0), 8, "platform 8 now at the load position");
    // 22.5°: half a step.
    assert!((245..=280).contains(&board.move_op(1, 3000).unwrap()));
    let inputs = board.inputs().unwrap();
    assert!(inputs.ready && !inputs.alarm && inputs.servo_deg == 150, "{inputs:?}");
    assert!(board.silent_for().unwrap() < Duration::from_secs(2), "heartbeats keep it fresh");
}

#[test]
fn simulated_board_faults_surface_as_errors_and_reconnect_recovers() {
    let (mut board, world, faults) = sim_board(4.0);
    // Stalled move: the firmware reports its timeout; the world did not turn.
    faults.arm(FaultKind::Stall);
    match board.move_op(0, 1000) {
        Err(BoardError::Refused { code: 4, .. }) => {}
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
    // Wait for the stalled driver to give up (5 s of board time), then move normally.
    let deadline = Instant::now() + Duration::from_secs(5);
    while !board.inputs().unwrap().ready {
        assert!(Instant::now() < deadline, "driver never ready again");
        std::thread::sleep(Duration::from_millis(50));
    }
    board.move_op(0, 1000).unwrap();
    assert_eq!(world.lock().unwrap().moves(), 1);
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
        let frame = cam.capture().unwrap();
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
    match cam.capture() {
        Err(CameraError::Black { camera: 5, .. }) => {}
        other => panic!("expected a black frame error, got {other:?}"),
    }
}
