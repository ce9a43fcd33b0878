//! Planning at the detector's scale: a simulated screened inventory of `CUBEQC_BENCH_CUBES` non-defective cubes
//! (default 2 000 000) planned into `CUBEQC_BENCH_PLANES` planes (default 56) of 192 × 182, every
//! fibre line checked, the same cubes placed at random for comparison. Prints the time of each stage
//! and the process's peak resident memory; `cargo bench --bench assembly`.
//!
//! Not a criterion loop: one planning of 2 M cubes takes seconds to minutes, and what matters is
//! that it is done within a shift on the station's 2-core computer, with bounded memory.

use cubeqc::assembly::plan::{self, PlaneShape, Use};
use cubeqc::assembly::{mc, FibreModel};
use cubeqc::classify::Criteria;
use cubeqc::sim::config::PopulationConfig;
use std::time::Instant;

fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() {
    // `cargo bench` passes --bench; `cargo test --all-targets` runs the bench target once in test
    // mode: keep that to a small inventory.
    let test_mode = !std::env::args().any(|a| a == "--bench");
    let cubes = env_usize("CUBEQC_BENCH_CUBES", if test_mode { 40_000 } else { 2_000_000 });
    let planes = env_usize("CUBEQC_BENCH_PLANES", if test_mode { 1 } else { 56 });
    let shape = PlaneShape { cols: 192, rows: 182 };
    let model = FibreModel::default();
    let criteria = Criteria::default();
    let pop = PopulationConfig::paper_with_tails();

    let t = Instant::now();
    let inv = mc::simulated_inventory(cubes, 1, &pop, &criteria);
    let t_inventory = t.elapsed().as_secs_f64();
    let mem_inventory = peak_rss_mib().unwrap_or(f64::NAN);

    let t = Instant::now();
    let p = plan::plan(&inv, shape, planes, &model, Use::All).expect("enough cubes for the planes");
    let t_plan = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let lines = plan::check(&p, &inv, &model);
    let t_check = t.elapsed().as_secs_f64();
    let random = plan::random_fill(&p, 1);
    let random_lines = plan::check(&random, &inv, &model);
    let mem_peak = peak_rss_mib().unwrap_or(f64::NAN);

    println!(
        "assembly plan: an inventory of {} non-defective cubes, {planes} planes of 192x182 ({} cubes placed)",
        inv.len(),
        p.grid.len()
    );
    println!("  simulated inventory  {t_inventory:>7.1} s  (peak {mem_inventory:.0} MiB)");
    println!("  plan                 {t_plan:>7.1} s");
    println!("  check {:>8} lines {t_check:>7.1} s", lines.len());
    println!("  peak resident memory {mem_peak:>7.0} MiB");
    print!("{}", cubeqc::assembly::output::summary(&p, &lines, &random, &random_lines));
}
