//! Renderer speed: one 3264×2448 face, and the six faces of a station cycle rendered in parallel.

use criterion::{criterion_group, criterion_main, Criterion};
use cubeqc::sim::{
    mix_seed, render_face, scene_for, CubeSpec, ExposureSeeds, RenderOptions, SimConfig, StationSystematics, View,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::hint::black_box;

fn scenes(cfg: &SimConfig) -> Vec<cubeqc::sim::FaceScene> {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let cube = CubeSpec::sample("bench".into(), &cfg.population, &cfg.defects, &mut rng);
    let sys = StationSystematics::draw(cfg, 5);
    (1..=6u8)
        .map(|f| {
            let view = View { camera: f as usize, platform: 1, orientation: f % 4 };
            scene_for(
                &cube,
                f,
                view,
                cfg,
                &sys,
                ExposureSeeds { texture: mix_seed(&[f as u64]), noise: mix_seed(&[f as u64, 1]) },
                &mut rng,
            )
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut cfg = SimConfig::default();
    cfg.systematics.enabled = true;
    let scenes = scenes(&cfg);
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("thread pool");
    c.bench_function("render one face 3264x2448, 1 thread", |b| {
        b.iter(|| one_thread.install(|| black_box(render_face(&scenes[0], &cfg.camera, RenderOptions::default()))))
    });
    c.bench_function("render six faces (one cube), all cores", |b| {
        b.iter(|| {
            let frames: Vec<_> =
                scenes.par_iter().map(|s| render_face(s, &cfg.camera, RenderOptions::default())).collect();
            black_box(frames)
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
