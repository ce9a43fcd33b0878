//! Unattended throughput at the paper's motion timings, and the time a 2 M-cube production needs.
//!
//! The simulated station runs in real time (`speed` 1: the stage's move times, the arms' speeds
//! and accelerations of `config/station.toml`) with both arms, the loading arm emptying an input
//! box in automatic mode. Each cycle's wall time splits into the loading arm's pick and place, the
//! capture (the simulated cameras render the faces: on a real station an exposure), the analysis
//! and commit before the turn, the turn (with point 1 analysed meanwhile), and the sorting arm's
//! pick and second half-turn with its place; what is left is waiting.
//!
//! `cargo bench --bench unattended [-- CUBES]` (default 12 cubes); under `cargo test` it runs 3
//! cubes at ×8 as a smoke test.

use cubeqc::sim::runner::{self, RunOptions};
use cubeqc::station::input_box::BoxShape;
use cubeqc::station::{CycleTiming, StationConfig};
use std::path::Path;

fn main() {
    let benching = std::env::args().any(|a| a == "--bench");
    let cubes: u32 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(if benching { 12 } else { 3 });
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).expect("crate root");
    let mut cfg = StationConfig::load(Path::new("config/station.toml")).expect("config/station.toml");
    cfg.sim.speed = if benching { 1.0 } else { 8.0 };
    cfg.robot.enabled = true;
    cfg.loader.enabled = true;
    cfg.loader.set_shape(BoxShape { columns: cubes, rows: 1, layers: 1 });
    let dir = tempfile::tempdir().expect("temporary folder");
    cfg.storage.images = dir.path().join("images");
    let opts = RunOptions {
        cubes: 0,
        db: dir.path().join("bench.sqlite"),
        inject: vec![],
        verbose: false,
        central: None,
        automatic: true,
    };
    let r = runner::run(&cfg, &opts).expect("the unattended run");
    assert_eq!(r.unaccounted(), 0, "{}", r.line());
    // The first cycles fill the carousel, the last ones empty it: the steady state is in between.
    let n = r.timings.len();
    let steady: Vec<&CycleTiming> = r.timings.iter().skip(3).take(n.saturating_sub(6)).collect();
    let all: Vec<&CycleTiming> = r.timings.iter().collect();
    let use_ = if steady.len() >= 2 { &steady } else { &all };
    let mean = |f: fn(&CycleTiming) -> f64| use_.iter().map(|t| f(t)).sum::<f64>() / use_.len().max(1) as f64;
    let speed = cfg.sim.speed;
    let cycle_s = mean(|t| t.cycle_ms) / 1000.0 * speed;
    let parts = [
        ("loading arm (pick from the box, place on the platform)", mean(|t| t.load_ms)),
        ("capture (simulated cameras render the faces)", mean(|t| t.capture_ms)),
        ("analysis, classification, commit, valve", mean(|t| t.capture_to_verdict_ms)),
        ("turn to the pick position (point 1 analysed meanwhile)", mean(|t| t.move_ms)),
        ("sorting arm: pick, second half-turn with the place", mean(|t| t.robot_ms)),
    ];
    let accounted: f64 = parts.iter().map(|p| p.1).sum();
    println!(
        "unattended throughput: {} cubes, {} steady cycles at ×{speed} (move times {:?} ms, arms {} mm/s)",
        r.counts.cubes,
        use_.len(),
        cfg.sim.move_ms,
        cfg.robot.speed_mm_s
    );
    for (name, ms) in parts {
        println!("  {:<58} {:>7.2} s  {:>5.1} %", name, ms / 1000.0 * speed, 100.0 * ms / mean(|t| t.cycle_ms));
    }
    let waiting = (mean(|t| t.cycle_ms) - accounted).max(0.0);
    println!(
        "  {:<58} {:>7.2} s  {:>5.1} %",
        "waiting",
        waiting / 1000.0 * speed,
        100.0 * waiting / mean(|t| t.cycle_ms)
    );
    let per_hour = 3600.0 / cycle_s;
    println!("  cycle {cycle_s:.2} s: {per_hour:.0} cubes/h per station, unattended around the clock");
    for stations in [1u32, 5, 20] {
        let hours = 2.0e6 / (per_hour * stations as f64);
        println!("  2 M cubes on {stations:>2} station(s): {hours:>8.0} h = {:>6.1} days", hours / 24.0);
    }
}
