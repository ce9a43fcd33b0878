//! A year of data: a station database with 2 000 000 cubes (12 M faces, the reinspection cubes a
//! year brings with their decisions, the runs, events and audit rows), then what an operator waits
//! for on it, each answer timed as the window's worker asks it: opening the record, the Live
//! screen's counters, the reinspection queue (first page, a filter), a cube's details, History
//! (the runs with their counts) and a run's export, the Calibration screen's control chart, the
//! slot counts and the assembly inventory; then the window itself on that record (opened as a
//! viewer, since the benchmark holds the record's lease): the time to open it and the frame time of
//! the Live, Reinspection and History screens once their data has arrived.
//!
//! `cargo bench --bench year [-- CUBES]` (default 2 000 000; the database is built once in
//! `target/year-CUBES.sqlite` and reused); under `cargo test` 20 000 cubes.

#[path = "common/year_db.rs"]
mod year_db;

use cubeqc::station::db::Database;
use std::path::Path;
use std::time::Instant;

fn frame(ctx: &egui::Context, app: &mut cubeqc::gui::CubeqcApp) {
    let input = egui::RawInput {
        screen_rect: Some(egui::Rect::from_min_size(egui::Pos2::ZERO, egui::vec2(1600.0, 1000.0))),
        ..Default::default()
    };
    let mut out = ctx.run_ui(input, |ui| app.show(ui));
    out.textures_delta.clear();
    std::hint::black_box(ctx.tessellate(out.shapes, out.pixels_per_point).len());
}

/// The window on the record: (open ms, [(screen, mean frame ms, worst frame ms)]).
fn window(path: &Path) -> (f64, Vec<(&'static str, f64, f64)>) {
    use cubeqc::gui::{AppOptions, CubeqcApp, Prefs, Screen};
    std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).expect("project folder");
    // Holding the lease makes the window a viewer of the record: no station starts on it.
    let _lease = cubeqc::station::lease::Lease::acquire(path).expect("the record's lease");
    let config = cubeqc::station::StationConfig::load(Path::new("config/station.toml")).expect("configuration");
    let opts =
        AppOptions { config, config_path: "config/station.toml".into(), db: path.to_path_buf(), sim_cubes: Some(0) };
    let ctx = egui::Context::default();
    let t = Instant::now();
    let mut app = CubeqcApp::new(opts, Prefs::default(), None);
    frame(&ctx, &mut app);
    let open_ms = t.elapsed().as_secs_f64() * 1000.0;
    assert!(app.read_only.is_some(), "opened as a viewer");
    let mut out = Vec::new();
    for (name, screen) in [("Live", Screen::Live), ("Reinspection", Screen::Reinspection), ("History", Screen::History)]
    {
        app.prefs.screen = screen;
        // Until the worker's answer is on screen.
        let deadline = Instant::now() + std::time::Duration::from_secs(30);
        while Instant::now() < deadline
            && match screen {
                Screen::Reinspection => app.review.rows.is_empty(),
                Screen::History => app.history.runs.is_empty(),
                _ => false,
            }
        {
            frame(&ctx, &mut app);
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let mut times = Vec::new();
        for _ in 0..40 {
            let t = Instant::now();
            frame(&ctx, &mut app);
            times.push(t.elapsed().as_secs_f64() * 1000.0);
        }
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        out.push((name, mean, times.iter().copied().fold(0.0, f64::max)));
    }
    (open_ms, out)
}

fn main() {
    let benching = std::env::args().any(|a| a == "--bench");
    let cubes: usize =
        std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(if benching { 2_000_000 } else { 20_000 });
    let tmp = tempfile::tempdir().expect("temporary folder");
    let path = year_db::year_database(cubes, benching, tmp.path());
    let size_mb = std::fs::metadata(&path).map(|m| m.len() as f64 / 1e6).unwrap_or(0.0);
    let (open_ms, db) = year_db::time(|| Database::open_read_only(&path).expect("open"));
    let last_run = db.last_run().expect("runs").expect("a run");
    let label = format!("{}-00777", last_run / 2);
    let export = tmp.path().join("run.csv");
    let mut rows: Vec<(&str, f64, String)> = vec![("open the record", open_ms, String::new())];
    let mut add = |what: &'static str, (ms, note): (f64, String)| rows.push((what, ms, note));
    add("Live counters (this run)", {
        let (ms, c) = year_db::time(|| db.counts(Some(last_run)).expect("counts"));
        (ms, format!("{} cubes", c.cubes))
    });
    add("counts of the whole record", {
        let (ms, c) = year_db::time(|| db.counts(None).expect("counts"));
        (ms, format!("{} cubes", c.cubes))
    });
    add("reinspection queue, first page", {
        let (ms, q) = year_db::time(|| db.reinspection_queue_page("", 0, 200).expect("queue"));
        (ms, format!("{} rows, counted to {}", q.0.len(), q.1))
    });
    add("reinspection queue, filter x_hole", {
        let (ms, q) = year_db::time(|| db.reinspection_queue_page("x_hole", 0, 200).expect("queue"));
        (ms, format!("{} rows, counted to {}", q.0.len(), q.1))
    });
    add("second-pass queue", {
        let (ms, q) = year_db::time(|| db.remeasure_queue().expect("queue"));
        (ms, format!("{} waiting", q.len()))
    });
    add("a cube's details", {
        let (ms, (f, d)) =
            year_db::time(|| (db.cube_faces(&label).expect("faces"), db.decisions(&label).expect("decisions")));
        (ms, format!("{} faces, {} decisions", f.len(), d.len()))
    });
    add("History: runs with counts", {
        let (ms, r) = year_db::time(|| db.runs().expect("runs"));
        (ms, format!("{} runs", r.len()))
    });
    add("History: export of a run", {
        let (ms, n) = year_db::time(|| db.export_run_csv(last_run, &export).expect("export"));
        (ms, format!("{n} rows"))
    });
    add("control chart (camera 1, 2000 values)", {
        let (ms, v) = year_db::time(|| db.camera_values(1, 2000).expect("values"));
        (ms, format!("{} values", v.len()))
    });
    add("slot counts", {
        let (ms, s) = year_db::time(|| db.slot_counts().expect("slots"));
        (ms, format!("{} slots", s.len()))
    });
    // What `assembly plan --inventory DB` builds, a cube at a time.
    let criteria = cubeqc::classify::Criteria::default();
    let (inv_ms, inv) = year_db::time(|| {
        cubeqc::assembly::inventory::load_station(&path, &criteria, None).expect("inventory").cubes.len()
    });
    let peak = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("VmHWM:")).map(|v| v.trim().to_string()))
        .unwrap_or_default();
    println!("year of data: {cubes} cubes, {} runs, database {size_mb:.0} MB", last_run);
    println!("| what the operator waits for | ms | |");
    println!("|---|---|---|");
    let mut slow = Vec::new();
    for (what, ms, note) in &rows {
        let mark = if *ms <= 200.0 { "" } else { " (over 200 ms)" };
        if *ms > 200.0 {
            slow.push(*what);
        }
        println!("| {what} | {ms:.1}{mark} | {note} |");
    }
    println!("| assembly inventory (`assembly plan --inventory DB`) | {inv_ms:.0} | {inv} cubes; peak memory {peak} |");
    drop(db);
    let (open_window_ms, frames) = window(&path);
    println!("| opening the window on the record (first frame) | {open_window_ms:.0} | |");
    for (screen, mean, worst) in frames {
        println!("| {screen} screen frame | {mean:.2} (worst {worst:.2}) | budget 5 ms |");
    }
    if benching && !slow.is_empty() {
        println!("over 200 ms: {}", slow.join(", "));
    }
}
