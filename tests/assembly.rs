//! The assembly tools end to end through the real binary: the Monte Carlo against the paper's
//! statements, and the planner on a batch results folder and on a station database.

use cubeqc::sim::dataset::{simulate, SimulateOptions};
use cubeqc::sim::SimConfig;
use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::process::Command;

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn rows(path: &Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records().map(|rec| header.iter().cloned().zip(rec.unwrap().iter().map(String::from)).collect()).collect()
}

/// `strategy S: F of N fibre lines pass (P %), cubes used U %` → (F, N, U).
fn mc(strategy: &str, lines: usize) -> (usize, usize, f64) {
    let out = cubeqc()
        .args(["assembly", "mc", "--strategy", strategy, "--lines", &lines.to_string(), "--seed", "2"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let prefix = format!("strategy {strategy}: ");
    let rest = text.strip_prefix(&prefix).unwrap_or_else(|| panic!("{text}"));
    let words: Vec<&str> = rest.split_whitespace().collect();
    let passed: usize = words[0].parse().unwrap();
    let of: usize = words[2].parse().unwrap();
    let used: f64 = words[words.len() - 2].parse().unwrap();
    assert_eq!(of, lines, "{text}");
    (passed, of, used)
}

#[test]
fn the_monte_carlo_reproduces_the_papers_statements() {
    // §1: without dimensional quality control more than half of the fibre holes are unusable.
    let (none, n, none_used) = mc("none", 300);
    assert!((none as f64) < 0.5 * n as f64, "without screening {none} of {n} lines pass");
    assert_eq!(none_used, 100.0);
    // §6.1: the prototype's cuts reject about 20 % of the cubes, the 48 categories 3.1 %.
    let (proto, _, proto_used) = mc("prototype", 300);
    let (cats, _, cats_used) = mc("categories", 300);
    assert!((75.0..=85.0).contains(&proto_used), "prototype uses {proto_used} %");
    assert!(cats_used >= 95.0, "categories use {cats_used} %");
    // Categories let the fibre through as well as the prototype's cuts (within 2 points).
    assert!(cats as f64 >= proto as f64 - 0.02 * 300.0, "categories {cats}, prototype {proto}");
    assert!(proto > 2 * none, "screening must matter: prototype {proto}, none {none}");
}

#[test]
fn a_bad_strategy_or_shape_is_refused_with_exit_2() {
    let out = cubeqc().args(["assembly", "mc", "--strategy", "all"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("none, prototype or categories"));
    let dir = tempfile::tempdir().unwrap();
    let out = cubeqc()
        .args(["assembly", "plan", "--plane", "10by10", "--inventory"])
        .arg(dir.path())
        .arg("--out")
        .arg(dir.path().join("plan"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("COLSxROWS"), "{}", String::from_utf8_lossy(&out.stderr));
    // A folder without faces.csv and cubes.csv is not an inventory.
    let out = cubeqc()
        .args(["assembly", "plan", "--plane", "10x10", "--inventory"])
        .arg(dir.path())
        .arg("--out")
        .arg(dir.path().join("plan"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a batch results folder"));
}

/// The plan's files agree with each other and with the inventory.
fn check_plan(
    out_dir: &Path,
    stdout: &str,
    verdicts: &HashMap<String, String>,
    planes: usize,
    cols: usize,
    rows_n: usize,
) {
    let placement = rows(&out_dir.join("placement.csv"));
    assert_eq!(placement.len(), planes * cols * rows_n);
    let mut cubes = HashSet::new();
    let mut positions = HashSet::new();
    for p in &placement {
        assert!(cubes.insert(p["cube_id"].clone()), "cube {} placed twice", p["cube_id"]);
        let pos: (usize, usize, usize) =
            (p["plane"].parse().unwrap(), p["row"].parse().unwrap(), p["col"].parse().unwrap());
        assert!(pos.0 < planes && pos.1 < rows_n && pos.2 < cols, "{pos:?}");
        assert!(positions.insert(pos), "position {pos:?} twice");
        let v = &verdicts[&p["cube_id"]];
        assert_ne!(v, "defective", "defective cube {} placed", p["cube_id"]);
        assert_eq!(&p["verdict"], v);
    }
    let fibres = rows(&out_dir.join("fibres.csv"));
    let z_lines = if planes > 1 { rows_n * cols } else { 0 };
    assert_eq!(fibres.len(), planes * rows_n + planes * cols + z_lines);
    let passing = fibres.iter().filter(|f| f["pass"] == "true").count();
    let summary = format!(
        "plan: {planes} planes, {} cubes placed, {passing} of {} fibre lines pass",
        placement.len(),
        fibres.len()
    );
    assert!(stdout.contains(&summary), "{stdout}\nexpected: {summary}");
    let random_line = stdout.lines().find(|l| l.starts_with("random fill: ")).expect("random fill line");
    let random_pass: usize = random_line["random fill: ".len()..].split_whitespace().next().unwrap().parse().unwrap();
    assert!(passing >= random_pass, "plan {passing}, random fill {random_pass}");
    // Every line that failed names its worst step; a passing one's step is within 0.5 mm + spread.
    for f in &fibres {
        let worst: f64 = f["worst_um"].parse().unwrap();
        if f["pass"] == "false" {
            assert!(worst > 400.0, "{f:?}");
        }
    }
    // Everything in the inventory is either placed or listed with a reason.
    let unplaced = rows(&out_dir.join("unplaced.csv"));
    for u in &unplaced {
        assert!(!u["reason"].is_empty());
        assert!(!cubes.contains(&u["cube_id"]), "{} placed and unplaced", u["cube_id"]);
        if verdicts.get(&u["cube_id"]).map(String::as_str) == Some("defective") {
            assert_eq!(u["reason"], "defective");
        }
    }
    assert_eq!(placement.len() + unplaced.len(), verdicts.len(), "every cube accounted for");
    for k in 0..planes {
        let pick = rows(&out_dir.join(format!("picking_plane_{k:02}.csv")));
        assert_eq!(pick.len(), cols * rows_n);
        assert_eq!(pick[0]["order"], "1");
        let map = image::open(out_dir.join(format!("plane_{k:02}.png"))).unwrap();
        assert!(map.width() >= cols as u32 && map.height() >= rows_n as u32);
    }
}

#[test]
fn a_plan_of_a_batch_folder_places_every_good_cube_once() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let mut cfg = SimConfig::default();
    cfg.camera.um_per_px = 25.0; // coarser than the station: the planner needs positions, not 0.3 µm
    let opts = SimulateOptions { cubes: 200, seed: 8, out: set.clone(), jpeg_quality: Some(92) };
    simulate(&opts, &cfg, &|| {}).unwrap();
    // Names that travel: cube folders named with commas, quotes, a line break and non-ASCII
    // letters keep their exact text through faces.csv, cubes.csv and every file of the plan.
    let odd = ["Würfel, \"A\" 1", "x\ny;z", " lead space, tail "];
    for (i, name) in odd.iter().enumerate() {
        std::fs::rename(set.join(format!("cube{:05}", i + 1)), set.join(name)).unwrap();
    }
    let manifest = set.join("manifest.csv");
    let mut r = csv::Reader::from_path(&manifest).unwrap();
    let header = r.headers().unwrap().clone();
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(&header).unwrap();
    for rec in r.records() {
        let mut rec: Vec<String> = rec.unwrap().iter().map(String::from).collect();
        if let Some(i) = (1..=odd.len()).find(|i| rec[0] == format!("cube{i:05}")) {
            rec[0] = odd[i - 1].to_string();
        }
        w.write_record(&rec).unwrap();
    }
    std::fs::write(&manifest, w.into_inner().unwrap()).unwrap();
    let results = dir.path().join("results");
    let out = cubeqc().arg("--batch").arg(&set).args(["--um-per-px", "25", "--out"]).arg(&results).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let verdicts: HashMap<String, String> =
        rows(&results.join("cubes.csv")).into_iter().map(|r| (r["cube_id"].clone(), r["verdict"].clone())).collect();
    assert_eq!(verdicts.len(), 200);
    for name in odd {
        assert!(
            verdicts.contains_key(name),
            "{name:?} in cubes.csv: {:?}",
            verdicts.keys().take(5).collect::<Vec<_>>()
        );
        let faces = rows(&results.join("faces.csv"));
        assert_eq!(faces.iter().filter(|f| f["cube_id"] == name).count(), 6, "{name:?} in faces.csv");
    }
    let plan_dir = dir.path().join("plan");
    let out = cubeqc()
        .args(["assembly", "plan", "--plane", "10x10", "--inventory"])
        .arg(&results)
        .arg("--out")
        .arg(&plan_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    check_plan(&plan_dir, &stdout, &verdicts, 1, 10, 10);
    let placed: Vec<String> = rows(&plan_dir.join("placement.csv")).into_iter().map(|r| r["cube_id"].clone()).collect();
    let listed: Vec<String> = rows(&plan_dir.join("unplaced.csv")).into_iter().map(|r| r["cube_id"].clone()).collect();
    let picked: Vec<String> =
        rows(&plan_dir.join("picking_plane_00.csv")).into_iter().map(|r| r["cube_id"].clone()).collect();
    for name in odd {
        assert!(placed.contains(&name.to_string()) || listed.contains(&name.to_string()), "{name:?} in the plan");
        assert_eq!(placed.contains(&name.to_string()), picked.contains(&name.to_string()), "{name:?} picked as placed");
    }

    // Two planes need 200 placeable cubes; the defective ones are not.
    let out = cubeqc()
        .args(["assembly", "plan", "--plane", "10x10", "--planes", "2", "--inventory"])
        .arg(&results)
        .arg("--out")
        .arg(dir.path().join("plan2"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("placeable cubes: 2 plane(s) of 10x10 need 200"), "{err}");
    // Two planes of 9x9 fit: Z lines appear.
    let out = cubeqc()
        .args(["assembly", "plan", "--plane", "9x9", "--planes", "2", "--inventory"])
        .arg(&results)
        .arg("--out")
        .arg(dir.path().join("plan3"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    check_plan(&dir.path().join("plan3"), &stdout, &verdicts, 2, 9, 9);
}

#[test]
fn a_plan_reads_a_station_database_and_names_each_cubes_box() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.sqlite");
    let out = cubeqc()
        .args(["run", "--sim", "--cubes", "24", "--speed", "8", "--seed", "4", "-q", "--db"])
        .arg(&db)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let conn = rusqlite::Connection::open(&db).unwrap();
    let mut st = conn.prepare("SELECT label, verdict FROM cubes WHERE state = 'sorted'").unwrap();
    let verdicts: HashMap<String, String> =
        st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).unwrap().map(|r| r.unwrap()).collect();
    let good = verdicts.values().filter(|v| *v != "defective").count();
    assert!(good >= 9, "{good} good cubes");
    let plan_dir = dir.path().join("plan");
    let out = cubeqc()
        .args(["assembly", "plan", "--plane", "3x3", "--planes", "1", "--inventory"])
        .arg(&db)
        .arg("--out")
        .arg(&plan_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    check_plan(&plan_dir, &stdout, &verdicts, 1, 3, 3);
    for p in rows(&plan_dir.join("picking_plane_00.csv")) {
        let expected = format!("box {}", verdicts[&p["cube_id"]]);
        assert!(p["from"].ends_with(&expected), "{p:?}: from {expected}");
    }
}
