//! Cost of one frame of the Live screen: the UI built by `CubeqcApp::show` and tessellated, with
//! the simulated station running and every camera's image, overlays, readouts and histograms on
//! screen (the budget is 5 ms, so that the window keeps 60 frames/s with room for the painting).

use criterion::{criterion_group, criterion_main, Criterion};
use cubeqc::gui::{AppOptions, CubeqcApp, Prefs};
use cubeqc::station::StationConfig;
use std::path::Path;
use std::time::{Duration, Instant};

fn frame(ctx: &egui::Context, app: &mut CubeqcApp) -> usize {
    let input = egui::RawInput {
        screen_rect: Some(egui::Rect::from_min_size(egui::Pos2::ZERO, egui::vec2(1600.0, 1000.0))),
        ..Default::default()
    };
    let mut out = ctx.run_ui(input, |ui| app.show(ui));
    // No painter uploads the textures here: the image updates are dropped on purpose.
    out.textures_delta.clear();
    ctx.tessellate(out.shapes, out.pixels_per_point).len()
}

fn bench(c: &mut Criterion) {
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).expect("project folder");
    let dir = tempfile::tempdir().expect("temporary folder");
    let mut config = StationConfig::load(Path::new("config/station.toml")).expect("station configuration");
    config.sim.speed = 8.0;
    config.storage.images = dir.path().join("images");
    let opts = AppOptions {
        config,
        config_path: "config/station.toml".into(),
        db: dir.path().join("bench.sqlite"),
        sim_cubes: Some(40),
    };
    let prefs = Prefs { auto_trigger: true, ..Prefs::default() };
    let mut app = CubeqcApp::new(opts, prefs, None);
    assert!(app.start_error.is_none(), "{:?}", app.start_error);
    let ctx = egui::Context::default();
    // Run until a dozen cubes are classified and all six cameras have delivered.
    let deadline = Instant::now() + Duration::from_secs(180);
    while app.link.counts.acceptable + app.link.counts.reinspect + app.link.counts.defective < 12
        || app.link.frames.iter().any(|f| f.is_none())
    {
        assert!(Instant::now() < deadline, "the simulated station did not deliver 12 cubes");
        frame(&ctx, &mut app);
        std::thread::sleep(Duration::from_millis(10));
    }
    app.prefs.auto_trigger = false;
    for _ in 0..5 {
        frame(&ctx, &mut app);
    }
    let mut g = c.benchmark_group("gui");
    g.sample_size(50);
    g.bench_function("Live screen frame (build + tessellate), 1600x1000", |b| {
        b.iter(|| std::hint::black_box(frame(&ctx, &mut app)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
