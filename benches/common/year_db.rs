//! The station database of a year (2 000 000 cubes by default): built once by the year benchmarks
//! (`year` and `year_fleet`) and kept in `target/year-CUBES.sqlite`, and their best-of-three timer.
//! Included with `#[path]`.

use cubeqc::station::db::Database;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Cubes per run: a shift of about 8 h at 15 s a cube.
const RUN_CUBES: usize = 2000;

pub fn build(path: &Path, cubes: usize) -> rusqlite::Result<()> {
    // The schema is the product's: created by opening the database.
    drop(Database::open(path).map_err(|e| rusqlite::Error::InvalidPath(PathBuf::from(e.to_string())))?);
    let mut c = rusqlite::Connection::open(path)?;
    c.execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = OFF;")?;
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let runs = cubes.div_ceil(RUN_CUBES);
    let mut cube_id: i64 = 0;
    // Every cube classified under the paper's criteria, as a station writes them.
    let criteria = cubeqc::classify::Criteria::default().identity();
    let fingerprint = criteria.fingerprint.as_str();
    c.execute(
        "INSERT OR IGNORE INTO criteria (fingerprint, categories, text, first_utc) VALUES (?1, 48, ?2, '2026-01-01T00:00:00Z')",
        rusqlite::params![fingerprint, criteria.text],
    )?;
    for run in 1..=runs as i64 {
        let tx = c.transaction()?;
        let day = run / 3;
        let started = format!("2026-{:02}-{:02}T{:02}:00:00Z", 1 + (day / 28) % 12, 1 + day % 28, 6 + 8 * (run % 3));
        tx.execute(
            "INSERT INTO runs (id, started_utc, ended_utc, status, mode, software, config, owner)
             VALUES (?1, ?2, ?2, 'ended', 'hardware', 'cubeqc bench', '{}', 'bench@station')",
            rusqlite::params![run, started],
        )?;
        {
            let mut cube = tx.prepare(
                "INSERT INTO cubes (id, run_id, seq, label, platform, state, verdict, reasons, category, z_face,
                   no_roll, destination, destination_reason, loaded_utc, classified_utc, sorted_utc,
                   effective_verdict, criteria, uid)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, 0, ?11, NULL, ?12, ?12, ?12, ?7, ?13, ?14)",
            )?;
            let mut face = tx.prepare(
                "INSERT INTO faces (cube_id, face, camera, platform, orientation, status, x_hole_mm, y_hole_mm,
                   size_x_mm, size_y_mm, p_bump, hole_d_mm, tilt_rad)
                 VALUES (?1, ?2, ?3, ?4, ?5, 'ok', ?6, ?7, ?8, ?9, ?10, 1.5, 0.001)",
            )?;
            let mut event =
                tx.prepare("INSERT INTO events (run_id, utc, station_ms, kind, text) VALUES (?1, ?2, ?3, 'cube', ?4)")?;
            let n = RUN_CUBES.min(cubes - (run as usize - 1) * RUN_CUBES);
            for seq in 1..=n as i64 {
                cube_id += 1;
                let label = format!("{run}-{seq:05}");
                let platform = seq % 8 + 1;
                // The paper's rates: about 80 % acceptable, 17 % reinspect, 3 % defective.
                let roll: f64 = rng.random();
                let (verdict, reasons, destination, category) = if roll < 0.80 {
                    ("acceptable", "", "acceptable", Some(rng.random_range(1..=48i64)))
                } else if roll < 0.97 {
                    ("reinspect", "face 3: x_hole 3.125 mm beyond ±0.19 mm", "reinspect", None)
                } else {
                    ("defective", "face 2: p_bump 0.81 above 0.7", "defective", None)
                };
                cube.execute(rusqlite::params![
                    cube_id,
                    run,
                    seq,
                    label,
                    platform,
                    "sorted",
                    verdict,
                    reasons,
                    category,
                    (seq % 6 + 1),
                    destination,
                    started,
                    fingerprint,
                    cubeqc::station::db::new_cube_uid(&label)
                ])?;
                for f in 1..=6i64 {
                    let v = |r: &mut ChaCha8Rng, nominal: f64| nominal + r.random_range(-0.1..0.1);
                    face.execute(rusqlite::params![
                        cube_id,
                        f,
                        f,
                        platform,
                        seq % 4,
                        v(&mut rng, 2.92),
                        v(&mut rng, 2.92),
                        v(&mut rng, 10.215),
                        v(&mut rng, 10.215),
                        rng.random_range(0.0..0.6)
                    ])?;
                }
                if seq % 50 == 0 {
                    event.execute(rusqlite::params![run, started, seq * 15_000, format!("{label}: {verdict}")])?;
                }
            }
        }
        tx.commit()?;
    }
    // A lead's decisions on a fifth of the year's reinspection cubes, and their audit rows.
    c.execute_batch(
        "INSERT INTO decisions (cube_id, utc, user, decision, note)
           SELECT id, loaded_utc, 'lead1', CASE id % 3 WHEN 0 THEN 'accept' WHEN 1 THEN 'reject' ELSE 'remeasure' END, 'reviewed'
           FROM cubes WHERE verdict = 'reinspect' AND id % 5 = 0;",
    )?;
    Ok(())
}

/// The year's database of `cubes` cubes: `target/year-CUBES.sqlite` when benchmarking (built
/// once, then reused), else a fresh one in `tmp`.
pub fn year_database(cubes: usize, benching: bool, tmp: &Path) -> PathBuf {
    let path = if benching {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("target/year-{cubes}.sqlite"))
    } else {
        tmp.join("year.sqlite")
    };
    if !path.is_file() {
        let t = Instant::now();
        let partial = path.with_extension("building");
        let _ = std::fs::remove_file(&partial);
        build(&partial, cubes).expect("the year's database");
        std::fs::rename(&partial, &path).expect("rename");
        eprintln!("built {} ({cubes} cubes) in {:.0} s", path.display(), t.elapsed().as_secs_f64());
    }
    path
}

/// Times `f` (best of three: the first also warms the page cache, as a window kept open does).
pub fn time<T>(f: impl Fn() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..3 {
        let t = Instant::now();
        let v = f();
        best = best.min(t.elapsed().as_secs_f64() * 1000.0);
        out = Some(v);
    }
    (best, out.expect("ran"))
}
