//! Soak: an unattended station, its loading arm fetching ahead while the stage and the sorting
//! arm work, empties a large input box through random faults on about 1 % of its cycles — a
//! loading miss, a jammed slot, a camera timeout, a pulled serial cable, an arm collision — and
//! SIGKILL of the process followed by a restart on the same database (the real binary, the same
//! flags). The kills alternate between `kill -9` from outside at a random moment, the run killed
//! while the loading arm holds a fetched cube (`kill-fetch`), and while it places one
//! (`kill-place`). At the end every position of the box and every cube is accounted for exactly
//! once.
//!
//! `cargo bench --bench soak [-- POSITIONS | -- COLSxROWSxLAYERS]` (default 2000 positions in 20
//! columns, ×32; `-- 8x6x2` for the 96-position box); under `cargo test` 40 positions with one kill
//! of each kind.

use cubeqc::station::db::Database;
use cubeqc::station::input_box::{BoxShape, PositionState};
use cubeqc::station::CubeState;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const FAULTS: [&str; 5] = ["loader-miss", "jam", "camera", "serial", "arm-collision"];

fn picked(db: &Path) -> usize {
    Database::open_read_only(db)
        .and_then(|d| d.input_positions("B1"))
        .map(|rows| rows.iter().filter(|r| r.state.is_final()).count())
        .unwrap_or(0)
}

fn main() {
    let benching = std::env::args().any(|a| a == "--bench");
    // A number of positions (20 columns), or a box's shape COLSxROWSxLAYERS.
    let arg = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let shape: BoxShape = match arg.as_deref().map(|a| (a.parse::<u32>(), a.parse::<BoxShape>())) {
        Some((_, Ok(shape))) => shape,
        Some((Ok(n), _)) => BoxShape { columns: 20.min(n), rows: n.div_ceil(20.min(n)), layers: 1 },
        _ if benching => BoxShape { columns: 20, rows: 100, layers: 1 },
        _ => BoxShape { columns: 20, rows: 2, layers: 1 },
    };
    let total = shape.len();
    let shape = shape.to_string();
    let dir = tempfile::tempdir().expect("temporary folder");
    let db = dir.path().join("soak.sqlite");
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    // About 1 % of the cycles get a fault (each kind equally often), and about as many kills.
    let faults = (total / 100).max(FAULTS.len());
    let kills = (total / 200).max(3);
    let mut kill_at: Vec<usize> = (0..kills).map(|_| rng.random_range(total / 10..total * 9 / 10)).collect();
    kill_at.sort_unstable();
    let started = Instant::now();
    let mut segments = 0;
    let mut killed = 0;
    loop {
        segments += 1;
        // The faults of this segment, spread over the cycles it may still run.
        let left = total.saturating_sub(picked(&db)).max(1);
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
        cmd.current_dir(env!("CARGO_MANIFEST_DIR"));
        cmd.args(["run", "--sim", "--robot", "--loader", "--input-box", &shape, "--empty", "0.02"]);
        cmd.args(["--uncatchable", "0.005", "--speed", "32", "-q", "--db"]).arg(&db);
        cmd.arg("--images").arg(dir.path().join("images"));
        // This segment's share of the faults, the kinds in turn.
        let share = faults.div_ceil(kills + 1);
        for k in 0..share {
            let at = rng.random_range(2..left as u64 + 3);
            let kind = FAULTS[(k + segments * share) % FAULTS.len()];
            cmd.args(["--inject", &format!("{kind}@{at}")]);
        }
        let next_kill = kill_at.get(killed).copied();
        // Every third kill from outside; the others at the loading arm's moments, from inside.
        let inside = ["kill-fetch", "kill-place"].get(killed % 3).filter(|_| next_kill.is_some());
        if let Some(k) = inside {
            let at = rng.random_range(2..(left as u64).clamp(3, 12));
            cmd.args(["--inject", &format!("{k}@{at}")]);
        }
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::null()).spawn().expect("the binary");
        if inside.is_none() {
            if let Some(at) = next_kill {
                while picked(&db) < at {
                    std::thread::sleep(Duration::from_millis(100));
                    if child.try_wait().ok().flatten().is_some() {
                        break;
                    }
                }
                if child.try_wait().ok().flatten().is_none() {
                    child.kill().expect("kill -9"); // SIGKILL
                    child.wait().ok();
                    killed += 1;
                    println!("  kill -9 at {} of {total} positions accounted for", picked(&db));
                    continue;
                }
            }
        }
        let out = child.wait_with_output().expect("the run");
        if let Some(k) = inside {
            use std::os::unix::process::ExitStatusExt;
            killed += 1;
            if out.status.signal() == Some(9) {
                println!("  {k}: killed at {} of {total} positions accounted for", picked(&db));
                continue;
            }
            // Otherwise the box ran out before the moment came, and the run ended by itself.
        }
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(0), "segment {segments}: {stdout}");
        assert!(stdout.contains(" 0 unaccounted"), "{stdout}");
        if picked(&db) >= total {
            break;
        }
        assert!(segments < kills + 20, "the box does not get done: {stdout}");
    }
    let wall = started.elapsed();
    let d = Database::open_read_only(&db).expect("the record");
    let rows = d.input_positions("B1").expect("positions");
    let distinct: HashSet<_> = rows.iter().map(|r| r.position).collect();
    assert_eq!((rows.len(), distinct.len()), (total, total), "every position once");
    assert!(rows.iter().all(|r| r.state != PositionState::Picking));
    let cubes = d.cubes(None).expect("cubes");
    let labels: HashSet<_> = rows.iter().filter_map(|r| r.label.clone()).collect();
    assert_eq!(labels.len(), cubes.len(), "every cube from one position, every picked position one cube");
    let unaccounted = cubes.iter().filter(|c| !matches!(c.state, CubeState::Sorted | CubeState::Flagged)).count();
    assert_eq!(unaccounted, 0);
    let count = |s: PositionState| rows.iter().filter(|r| r.state == s).count();
    let faults_seen: usize = Database::open_read_only(&db)
        .ok()
        .and_then(|d| d.runs().ok())
        .map(|runs| runs.iter().map(|r| d.faults(r.id).map(|f| f.len()).unwrap_or(0)).sum())
        .unwrap_or(0);
    let flagged = cubes.iter().filter(|c| c.state == CubeState::Flagged).count();
    println!(
        "soak: {total} positions ({} picked, {} empty, {} failed) in {segments} runs, {killed} kill -9, {faults_seen} faults, \
         {} cubes: {} sorted, {flagged} flagged, 0 unaccounted; {:.1} min wall at ×32",
        count(PositionState::Picked),
        count(PositionState::Empty),
        count(PositionState::Failed),
        cubes.len(),
        cubes.len() - flagged,
        wall.as_secs_f64() / 60.0
    );
}
