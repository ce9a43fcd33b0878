//! Unattended throughput at the paper's motion timings, and the time a 2 M-cube production needs.
//!
//! The simulated station runs in real time (`speed` 1: the stage's move times, the arms' speeds
//! and accelerations of `config/station.toml`) with both arms, the loading arm emptying an input
//! box in automatic mode. The stage's chain of steps (load, capture, classify, first half-turn,
//! pick, second half-turn) is the cycle's critical path; beside it the loading arm fetches the next
//! cube and the sorting arm places the last one. The bench prints each step's mean, the time each
//! mover waits for another, and the bound the motion timings allow: the longest of the loading
//! arm's fetch + place, the sorting arm's cycle (hover, pick, place), and the stage's capture +
//! turns.
//!
//! `cargo bench --bench unattended [-- CUBES]` (default 16 cubes); under `cargo test` it runs 4
//! cubes at ×8 as a smoke test.

use cubeqc::sim::runner::{self, RunOptions};
use cubeqc::station::input_box::BoxShape;
use cubeqc::station::{CycleParts, CycleTiming, StationConfig};
use std::path::Path;

fn main() {
    let benching = std::env::args().any(|a| a == "--bench");
    let cubes: u32 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(if benching { 16 } else { 4 });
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
    assert_eq!(r.collisions, 0, "zone collisions in the unattended run");
    // The first cycles fill the carousel, the last ones empty it: the steady state is in between.
    let n = r.timings.len();
    let steady: Vec<&CycleTiming> = r.timings.iter().skip(4).take(n.saturating_sub(8)).collect();
    let all: Vec<&CycleTiming> = r.timings.iter().collect();
    let use_ = if steady.len() >= 2 { &steady } else { &all };
    let speed = cfg.sim.speed;
    // Station seconds: wall milliseconds × speed / 1000.
    let mean = |f: &dyn Fn(&CycleTiming) -> f64| {
        use_.iter().map(|t| f(t)).sum::<f64>() / use_.len().max(1) as f64 / 1000.0 * speed
    };
    let part = |f: fn(&CycleParts) -> f64| mean(&|t: &CycleTiming| f(&t.parts));
    let cycle_s = mean(&|t| t.cycle_ms);
    println!(
        "unattended throughput: {} cubes, {} steady cycles at ×{speed} (move times {:?} ms, arms {} mm/s)",
        r.counts.cubes,
        use_.len(),
        cfg.sim.move_ms,
        cfg.robot.speed_mm_s
    );
    let (place, load_wait) = (part(|p| p.place_ms), part(|p| p.stage_waits_for_loader_ms));
    let capture = mean(&|t| t.capture_ms);
    let classify = mean(&|t| t.capture_to_verdict_ms);
    let (turn1, turn1_wait) = (part(|p| p.turn1_ms), part(|p| p.turn1_wait_ms));
    let pick = part(|p| p.pick_ms);
    let (turn2, place_wait) = (part(|p| p.turn2_ms), part(|p| p.stage_waits_for_place_ms));
    let path = [
        ("load: the loading arm places the fetched cube", place),
        ("  waiting for the loading arm's fetch", load_wait),
        ("capture (simulated cameras render the faces)", capture),
        ("analysis, classification, commit, valve", classify),
        ("first half-turn", turn1),
        ("  waiting for point 1's analysis, images, the sorting arm's hover", turn1_wait),
        ("pick (the sorting arm from its hover pose)", pick),
        ("second half-turn", turn2),
        ("  waiting for the sorting arm's place", place_wait),
    ];
    println!("  critical path (the stage's chain), station seconds per cube:");
    for (name, s) in path {
        println!("    {:<66} {:>6.2} s  {:>5.1} %", name, s, 100.0 * s / cycle_s);
    }
    let on_path: f64 = path.iter().map(|p| p.1).sum();
    let rest = (cycle_s - on_path).max(0.0);
    println!(
        "    {:<66} {:>6.2} s  {:>5.1} %",
        "between the steps (records, events, the fetch's bookkeeping)",
        rest,
        100.0 * rest / cycle_s
    );
    println!("    {:<66} {:>6.2} s", "cycle", cycle_s);
    let (fetch, held) = (part(|p| p.fetch_ms), part(|p| p.fetch_held_ms));
    let (hover, sort_place) = (part(|p| p.hover_ms), part(|p| p.sort_place_ms));
    println!("  beside it:");
    println!("    loading arm: fetch {fetch:.2} s + place {place:.2} s; its cube waits at the hover pose {held:.2} s");
    println!(
        "    sorting arm: hover {hover:.2} s + pick {pick:.2} s + place {sort_place:.2} s; the stage waits for it {:.2} s",
        place_wait
    );
    println!(
        "    stage: capture {capture:.2} s + turns {:.2} s; it waits for the arms {:.2} s",
        turn1 + turn2,
        load_wait + place_wait
    );
    let bounds = [
        ("the loading arm's fetch + place", fetch + place),
        ("the sorting arm's cycle", hover + pick + sort_place),
        ("the stage's capture + turns", capture + turn1 + turn2),
    ];
    let (bound_name, bound) = bounds.iter().fold(("", 0.0f64), |a, b| if b.1 > a.1 { *b } else { a });
    println!(
        "  bound {bound:.2} s: {bound_name} (the longest of {})",
        bounds.map(|b| format!("{:.2} s", b.1)).join(", ")
    );
    let per_hour = 3600.0 / cycle_s;
    for stations in [1u32, 5, 20] {
        let hours = 2.0e6 / (per_hour * stations as f64);
        println!("  2 M cubes on {stations:>2} station(s): {hours:>8.0} h = {:>6.1} days", hours / 24.0);
    }
    println!("unattended: {cycle_s:.2} s per cube (bound {bound:.2} s), {per_hour:.0} cubes/h");
}
