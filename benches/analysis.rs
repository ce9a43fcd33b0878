//! Face analysis speed on a 3264×2448 render: one face single-threaded (the budget is 20 ms, the
//! goal 10 ms), the same face seen through a distorting lens and measured through its lens file
//! (budget: at most 10 % slower), and the six faces of a cube on all cores.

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
    // The same face through a lens of −0.5 % at the corner, measured through that lens.
    let lens = cubeqc::lens::LensModel {
        k1: -0.0043,
        k2: -0.0007,
        p1: 5e-5,
        p2: -8e-5,
        ..cubeqc::lens::LensModel::ideal(3264, 2448)
    };
    let mut cfg_sim = SimConfig::default();
    cfg_sim.lens.enabled = true;
    let bent = {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let cube = CubeSpec::sample("bench".into(), &cfg_sim.population, &cfg_sim.defects, &mut rng);
        let mut sys = StationSystematics::draw(&cfg_sim, 9);
        sys.lenses = vec![lens; 6];
        let view = View { camera: 1, platform: 1, orientation: 1 };
        let seeds = ExposureSeeds { texture: mix_seed(&[1]), noise: mix_seed(&[1, 1]) };
        let scene = scene_for(&cube, 1, view, &cfg_sim, &sys, seeds, &mut rng);
        render_face(&scene, &cfg_sim.camera, RenderOptions::default())
    };
    let in_use = cubeqc::lens::LensInUse::known("bench", lens, 15.0, 3264, 2448);
    let through = AnalysisConfig::default().with_lens(Some(in_use));
    assert!(analyze_face(&bent, &through).is_ok(), "the bent face is measured");
    g.throughput(Throughput::Elements(1));
    g.bench_function("one face 3264x2448 through a lens, without its lens file, 1 thread", |b| {
        let cfg = AnalysisConfig::default();
        b.iter(|| one_thread.install(|| black_box(analyze_face(&bent, &cfg))))
    });
    g.bench_function("one face 3264x2448 through a lens, with its lens file, 1 thread", |b| {
        b.iter(|| one_thread.install(|| black_box(analyze_face(&bent, &through))))
    });
    let cfg = AnalysisConfig::default();
    g.throughput(Throughput::Elements(6));
    g.bench_function("six faces (one cube), all cores", |b| {
        b.iter(|| black_box(frames.par_iter().map(|f| analyze_face(f, &cfg)).collect::<Vec<_>>()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
