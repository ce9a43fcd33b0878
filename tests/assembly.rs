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

/// `cubeqc assembly plan ARGS --inventory SOURCE --out DIR`.
fn plan(args: &[&str], inventory: &Path, out: &Path) -> std::process::Output {
    cubeqc()
        .args(["assembly", "plan"])
        .args(args)
        .arg("--inventory")
        .arg(inventory)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn rows(path: &Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records().map(|rec| header.iter().cloned().zip(rec.unwrap().iter().map(String::from)).collect()).collect()
}

/// The Monte Carlo on two planes of 96 × 96 (seed 2): `strategy S: F of N fibre lines pass (X a/b,
/// Y c/d, Z e/f), smallest margin M um, cubes used U %` → ([(a, b), (c, d), (e, f)], M, U).
fn mc(strategy: &str, planner: bool) -> ([(usize, usize); 3], f64, f64) {
    let mut cmd = cubeqc();
    cmd.args(["assembly", "mc", "--strategy", strategy, "--plane", "96x96", "--planes", "2", "--seed", "2"]);
    if planner {
        cmd.arg("--planner");
    }
    let out = cmd.output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).lines().next().unwrap_or_default().to_string();
    let prefix = format!("strategy {strategy}{}: ", if planner { " + planner" } else { "" });
    assert!(text.starts_with(&prefix), "{text}");
    let axes = ["X ", "Y ", "Z "].map(|a| {
        let at = text.find(a).unwrap_or_else(|| panic!("{text}")) + 2;
        let frac = text[at..].split([',', ')']).next().unwrap();
        let (p, n) = frac.split_once('/').unwrap();
        (p.parse().unwrap(), n.parse().unwrap())
    });
    let words: Vec<&str> = text.split_whitespace().collect();
    let margin_at = words.iter().position(|w| *w == "margin").unwrap() + 1;
    let margin: f64 = words[margin_at].parse().unwrap();
    let used: f64 = words[words.len() - 2].parse().unwrap();
    (axes, margin, used)
}

#[test]
fn the_monte_carlo_reproduces_the_papers_statements_and_the_planner_earns_its_keep() {
    // 2 planes × 96 X lines, 2 × 96 Y lines, 96 × 96 Z lines.
    let (none, _, none_used) = mc("none", false);
    assert_eq!(none.map(|a| a.1), [192, 192, 9216]);
    assert_eq!(none_used, 100.0);
    // §1: without dimensional quality control more than half of the fibre holes are unusable —
    // of the long lines (the Z lines through two planes are two cubes long).
    let long = (none[0].0 + none[1].0, none[0].1 + none[1].1);
    assert!((long.0 as f64) < 0.5 * long.1 as f64, "without screening {long:?} X and Y lines pass");
    // §6.1: the prototype's cuts reject about 20 % of the cubes, the 48 categories 3.1 %.
    let (_, _, proto_used) = mc("prototype", false);
    let (_, _, cats_used) = mc("categories", false);
    assert!((75.0..=85.0).contains(&proto_used), "prototype uses {proto_used} %");
    assert!((95.0..=98.5).contains(&cats_used), "categories use {cats_used} %");
    // The planner lays the arm's cubes so that every line passes, and does at least three times
    // as well as a random fill on every cube.
    let (cats, margin, _) = mc("categories", true);
    assert!(cats.iter().all(|a| a.0 == a.1), "categories + planner: {cats:?}");
    assert!(margin > 0.0, "{margin}");
    let (planned, _, _) = mc("none", true);
    for axis in 0..2 {
        assert!(planned[axis].0 >= 3 * none[axis].0.max(1), "axis {axis}: plan {planned:?}, random {none:?}");
    }
}

#[test]
fn a_bad_strategy_or_shape_is_refused_with_exit_2() {
    let out = cubeqc().args(["assembly", "mc", "--strategy", "all"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("none, rods, prototype or categories"));
    let dir = tempfile::tempdir().unwrap();
    let out = plan(&["--plane", "10by10"], dir.path(), &dir.path().join("plan"));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("COLSxROWS"), "{}", String::from_utf8_lossy(&out.stderr));
    // A folder without faces.csv and cubes.csv is not an inventory.
    let out = plan(&["--plane", "10x10"], dir.path(), &dir.path().join("plan"));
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
    let after = random_line.split("cubes placed, ").nth(1).expect("the random fill's count");
    let random_pass: usize = after.split_whitespace().next().unwrap().parse().unwrap();
    assert!(passing >= random_pass, "plan {passing}, random fill {random_pass}");
    // Every line that failed names its worst step, or its row's excess over the box.
    for f in &fibres {
        let worst: f64 = f["worst_um"].parse().unwrap();
        let too_long: f64 = f["too_long_um"].parse().unwrap();
        if f["pass"] == "false" {
            assert!(worst > 400.0 || too_long > 0.0, "{f:?}");
        }
    }
    // Everything in the inventory is either placed or listed with a reason.
    let unplaced = rows(&out_dir.join("unplaced.csv"));
    for u in &unplaced {
        assert!(!u["reason"].is_empty());
        assert!(!cubes.contains(&u["cube_id"]), "{} placed and unplaced", u["cube_id"]);
        if verdicts.get(&u["cube_id"]).map(String::as_str) == Some("defective") {
            assert_eq!(u["reason"], "not acceptable (--use acceptable)");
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
    let out = plan(&["--plane", "10x10"], &results, &plan_dir);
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

    // Two planes need 200 acceptable cubes.
    let out = plan(&["--plane", "10x10", "--planes", "2"], &results, &dir.path().join("plan2"));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("usable cubes: 2 plane(s) of 10x10 need 200"), "{err}");
    // Two planes of 9x9 fit: Z lines appear.
    let out = plan(&["--plane", "9x9", "--planes", "2"], &results, &dir.path().join("plan3"));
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
    // The planner names a station's cubes by their uids (the label is in the `from` column).
    let mut st = conn.prepare("SELECT uid, verdict FROM cubes WHERE state = 'sorted'").unwrap();
    let verdicts: HashMap<String, String> =
        st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).unwrap().map(|r| r.unwrap()).collect();
    let good = verdicts.values().filter(|v| *v != "defective").count();
    assert!(good >= 9, "{good} good cubes");
    let plan_dir = dir.path().join("plan");
    let out = plan(&["--plane", "3x3", "--planes", "1"], &db, &plan_dir);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    check_plan(&plan_dir, &stdout, &verdicts, 1, 3, 3);
    for p in rows(&plan_dir.join("picking_plane_00.csv")) {
        let expected = format!("box {} label ", verdicts[&p["cube_id"]]);
        assert!(p["from"].contains(&expected), "{p:?}: from {expected}");
    }
}

/// A batch results folder written by hand: 16 cubes, every face nominal (hole 2.92 mm from both
/// edges, 10.215 mm sides), except that cube `bad`'s X pair (faces 2 and 5) has its hole 1.0 mm
/// further from the edge.
fn hand_made_folder(dir: &Path) {
    let mut faces = String::from(
        "cube_id,face,file,status,reason,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm,extent_x_mm,extent_y_mm,\
         p_bump,hole_d_mm,tilt_deg,orientation,camera,platform,edge_rms_px,circle_rms_px,x_hole_raw_mm,\
         y_hole_raw_mm,size_x_raw_mm,size_y_raw_mm,lens\n",
    );
    let mut cubes = String::from("cube_id,verdict,reasons,z_face,category\n");
    for i in 0..16 {
        let id = if i == 9 { "bad".to_string() } else { format!("c{i:02}") };
        for face in 1..=6 {
            let x = if id == "bad" && (face == 2 || face == 5) { 3.92 } else { 2.92 };
            faces.push_str(&format!(
                "{id},{face},{id}/face{face}.png,ok,,{x},2.92,10.215,10.215,10.215,10.215,0.01,1.5,0.1,0,{face},1,0.05,0.05,,,,,\n"
            ));
        }
        if id == "bad" {
            cubes.push_str("bad,defective,x_hole,1,\n");
        } else {
            cubes.push_str(&format!("{id},acceptable,,1,1\n"));
        }
    }
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("faces.csv"), faces).unwrap();
    std::fs::write(dir.join("cubes.csv"), cubes).unwrap();
}

#[test]
fn a_planted_bad_cube_is_found_on_the_line_the_picking_list_puts_it_on() {
    let dir = tempfile::tempdir().unwrap();
    let inventory = dir.path().join("inventory");
    hand_made_folder(&inventory);
    // Acceptable cubes only: 15, one short of a 4 × 4 plane.
    let out = plan(&["--plane", "4x4"], &inventory, &dir.path().join("refused"));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("15 usable cubes: 1 plane(s) of 4x4 need 16"));
    // Every cube: the bad one must be laid.
    let plan_dir = dir.path().join("plan");
    let out = plan(&["--plane", "4x4", "--use", "all"], &inventory, &plan_dir);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let pick = rows(&plan_dir.join("picking_plane_00.csv"));
    let bad = pick.iter().find(|p| p["cube_id"] == "bad").expect("the bad cube is laid");
    // Faces 1 and 6 tie at nominal, so the classifier's Z pair is 1/6 and its next pair, 2/5 (the
    // bad hole), goes along X.
    assert!(["2", "5"].contains(&bad["x_face"].as_str()), "{bad:?}");
    let failing: Vec<HashMap<String, String>> =
        rows(&plan_dir.join("fibres.csv")).into_iter().filter(|f| f["pass"] == "false").collect();
    assert_eq!(failing.len(), 1, "only the bad cube's X line fails: {failing:?}");
    let f = &failing[0];
    assert_eq!((f["axis"].as_str(), f["plane"].as_str(), f["row"].as_str()), ("x", "0", bad["row"].as_str()), "{f:?}");
    // The fibre is blocked entering the bad cube (1.0 mm off its neighbour or the box's wall).
    assert_eq!(f["blocked_at"], bad["col"], "{f:?} {bad:?}");
    let worst: f64 = f["worst_um"].parse().unwrap();
    assert!((worst - 1000.0).abs() < 1.0, "{worst}");
    assert!(
        stdout.contains("plan: 1 planes, 16 cubes placed, 7 of 8 fibre lines pass (X 3/4, Y 4/4, Z 0/0)"),
        "{stdout}"
    );
}
