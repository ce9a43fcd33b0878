//! Face analysis speed on a 3264×2448 render: one face single-threaded (the budget is 20 ms, the
//! goal 10 ms), and the six faces of a cube on all cores.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use cubeqc::analysis::{analyze_face, AnalysisConfig, Method};
use cubeqc::sim::{
    mix_seed, render_face, scene_for, CubeSpec, ExposureSeeds, RenderOptions, SimConfig, StationSystematics, View,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::hint::black_box;

fn frames() -> Vec<cubeqc::Frame> {
    let cfg = SimConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let cube = CubeSpec::sample("bench".into(), &cfg.population, &cfg.defects, &mut rng);
    let sys = StationSystematics::draw(&cfg, 9);
    (1..=6u8)
        .map(|f| {
            let view = View { camera: f as usize, platform: 1, orientation: f % 4 };
            let scene = scene_for(
                &cube,
                f,
                view,
                &cfg,
                &sys,
                ExposureSeeds { texture: mix_seed(&[f as u64]), noise: mix_seed(&[f as u64, 1]) },
                &mut rng,
            );
            render_face(&scene, &cfg.camera, RenderOptions::default())
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let frames = frames();
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("thread pool");
    let mut g = c.benchmark_group("analysis");
    g.sample_size(20);
    for method in [Method::Subpixel, Method::Paper] {
        let cfg = AnalysisConfig { method, ..Default::default() };
        g.throughput(Throughput::Elements(1));
        g.bench_function(format!("one face 3264x2448, {method:?}, 1 thread"), |b| {
            b.iter(|| one_thread.install(|| black_box(analyze_face(&frames[0], &cfg))))
        });
    }
    let cfg = AnalysisConfig::default();
    g.throughput(Throughput::Elements(6));
    g.bench_function("six faces (one cube), all cores", |b| {
        b.iter(|| black_box(frames.par_iter().map(|f| analyze_face(f, &cfg)).collect::<Vec<_>>()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
