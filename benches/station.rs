//! The software's own share of a station cycle, with the simulated board (firmware in simavr over a
//! pseudo-terminal) and cameras that hand out pre-rendered frames, so that neither rendering nor
//! motion is counted: trigger → motion command (point-2 analysis, classification, database commit,
//! valve command) and capture → verdict (the same without the valve command).

use criterion::{criterion_group, criterion_main, Criterion};
use cubeqc::hardware::camera::StillCamera;
use cubeqc::hardware::Camera;
use cubeqc::sim::station::{SimBoard, SimFaults, SimLoader, World};
use cubeqc::sim::{mix_seed, render_face, scene_for, CubeSpec, ExposureSeeds, RenderOptions, SimConfig};
use cubeqc::station::devices::Devices;
use cubeqc::station::{controller, Command, Event, StationConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::{Arc, Mutex};
use std::time::Duration;

fn station(dir: &std::path::Path) -> controller::Station {
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).expect("crate root");
    let mut cfg = StationConfig::load(std::path::Path::new("config/station.toml")).expect("station.toml");
    cfg.sim.speed = 4.0;
    cfg.storage.images = dir.join("images");
    cfg.storage.save_all_images = false;
    let sim = SimConfig::default();
    let mut world = World::new(sim.clone(), 1, 1, cfg.valve_geometry());
    world.no_roll_fraction = 0.0;
    let world = Arc::new(Mutex::new(world));
    // One good cube's six faces as the six cameras see them on platform 1.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut cube = CubeSpec::sample("bench".into(), &sim.population, &sim.defects, &mut rng);
    cube.bumps.clear();
    let views = cubeqc::sim::dataset::place_cube(1, &mut rng);
    let systematics = world.lock().map(|w| w.systematics.clone()).expect("world");
    let mut cameras: Vec<Box<dyn Camera>> = Vec::new();
    for camera in 1..=6usize {
        let face = (1..=6u8).find(|&f| views[f as usize - 1].camera == camera).expect("a face per camera");
        let seeds = ExposureSeeds { texture: mix_seed(&[face as u64]), noise: mix_seed(&[camera as u64]) };
        let scene = scene_for(&cube, face, views[face as usize - 1], &sim, &systematics, seeds, &mut rng);
        let frame = Arc::new(render_face(&scene, &sim.camera, RenderOptions::default()));
        cameras.push(Box::new(StillCamera::new(camera, vec![frame])));
    }
    let faults = Arc::new(SimFaults::default());
    // Short moves of few steps: the benchmark times the station's own work around them.
    world.lock().expect("world").steps_per_half_step = 10;
    cfg.board.op_steps = [20, 10, 20, 20];
    let board = SimBoard::start(world.clone(), faults.clone(), cfg.sim.speed, [20, 10, 20, 20], cfg.board.op_steps)
        .expect("simulated board");
    let clock = board.clock();
    let devices = Devices {
        board: Box::new(board),
        cameras,
        loader: Box::new(SimLoader { world: world.clone(), criteria: Default::default() }),
        clock,
        arm: None,
        interlock: Default::default(),
        sim: Some(Box::new(cubeqc::sim::station::SimHooks {
            faults,
            world,
            arm: None,
            loader_arm: None,
            criteria: Default::default(),
            db: None,
            db_lock_hold: Duration::ZERO,
            db_locker: Default::default(),
        })),
        mode: "simulated",
    };
    controller::spawn(cfg, devices, &dir.join("bench.sqlite")).expect("station")
}

fn cycle_timing(s: &controller::Station) -> cubeqc::station::CycleTiming {
    s.send(Command::Trigger { load: true });
    loop {
        match s.events.recv_timeout(Duration::from_secs(30)).expect("station event") {
            Event::CycleDone { timing, .. } => return timing,
            Event::Fault { text, .. } => panic!("fault during the benchmark: {text}"),
            _ => {}
        }
    }
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let s = station(dir.path());
    // Fill the carousel so that every cycle images and classifies a cube at point 2.
    for _ in 0..3 {
        cycle_timing(&s);
    }
    let mut g = c.benchmark_group("station_cycle");
    g.sample_size(20);
    g.bench_function("trigger_to_motion", |b| {
        b.iter_custom(|n| (0..n).map(|_| Duration::from_secs_f64(cycle_timing(&s).trigger_to_motion_ms / 1e3)).sum())
    });
    g.bench_function("capture_to_verdict", |b| {
        b.iter_custom(|n| (0..n).map(|_| Duration::from_secs_f64(cycle_timing(&s).capture_to_verdict_ms / 1e3)).sum())
    });
    g.finish();
    s.send(Command::Stop);
}

criterion_group!(benches, bench);
criterion_main!(benches);
