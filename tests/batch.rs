//! Batch mode end to end: the real binary on a simulated set (verdicts against the verdicts of the
//! true values) and on a folder of broken inputs (every problem flagged, nothing lost, no panic).

use cubeqc::analysis::FaceMeasurement;
use cubeqc::classify::{classify, Criteria, FaceRecord, Verdict};
use cubeqc::sim::dataset::{simulate, write_image, SimulateOptions};
use cubeqc::sim::SimConfig;
use image::{ImageBuffer, Luma, Rgb};
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn rows(path: &Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records().map(|rec| header.iter().cloned().zip(rec.unwrap().iter().map(String::from)).collect()).collect()
}

fn num(r: &HashMap<String, String>, k: &str) -> f64 {
    r[k].parse().unwrap_or_else(|_| panic!("{k} = {:?}", r[k]))
}

#[test]
fn verdicts_agree_with_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let mut cfg = SimConfig::default();
    cfg.defects.bump_cube_fraction = 0.2;
    let opts = SimulateOptions { cubes: 40, seed: 21, out: set.clone(), jpeg_quality: Some(92) };
    simulate(&opts, &cfg, &|| {}).unwrap();
    let out = cubeqc().args(["--batch"]).arg(&set).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let summary = String::from_utf8_lossy(&out.stderr);
    assert!(summary.contains("40 cubes"), "{summary}");

    // Verdicts the criteria give on the true values (a true protrusion of 30 µm or more counts as bright).
    let criteria = Criteria::default();
    let truth = rows(&set.join("truth.csv"));
    let mut per_cube: HashMap<String, Vec<FaceRecord>> = HashMap::new();
    for t in &truth {
        let m = FaceMeasurement {
            x_hole_mm: num(t, "x_hole_mm"),
            y_hole_mm: num(t, "y_hole_mm"),
            size_x_mm: num(t, "size_x_mm"),
            size_y_mm: num(t, "size_y_mm"),
            p_bump: if num(t, "bump") >= 0.03 { 1.0 } else { 0.0 },
            ..Default::default()
        };
        per_cube.entry(t["cube_id"].clone()).or_default().push(FaceRecord {
            face: t["face"].parse().unwrap(),
            camera: None,
            result: Ok(m),
        });
    }
    let measured = rows(&set.join("results/cubes.csv"));
    assert_eq!(measured.len(), 40);
    let mut agree = 0;
    let mut disagreements = Vec::new();
    for m in &measured {
        let t = classify(&m["cube_id"], &per_cube[&m["cube_id"]], &criteria, false);
        if t.verdict.as_str() == m["verdict"] {
            agree += 1;
        } else {
            disagreements.push((m["cube_id"].clone(), t.verdict, m["verdict"].clone(), m["reasons"].clone()));
        }
    }
    assert!(agree as f64 >= 0.97 * 40.0, "{agree}/40 agree: {disagreements:?}");
    // Any disagreement must sit within a few µm of a hole cut.
    for (id, _, _, _) in &disagreements {
        let near = truth.iter().filter(|t| &t["cube_id"] == id).any(|t| {
            ["x_hole_mm", "y_hole_mm"].iter().any(|k| {
                let d = (num(t, k) - 2.92).abs();
                (d - 0.19).abs() < 0.005 || (d - 0.21).abs() < 0.005
            })
        });
        assert!(near, "{id} disagrees away from any cut: {disagreements:?}");
    }
    let faces = rows(&set.join("results/faces.csv"));
    assert_eq!(faces.len(), 240);
    assert!(faces.iter().all(|f| f["status"] == "ok"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(set.join("results/summary.json")).unwrap()).unwrap();
    assert_eq!(json["cubes"], 40);
    assert!(json["settings"]["criteria"]["hole"]["defect_mm"].as_f64() == Some(0.21));
    assert_eq!(json["version"], env!("CARGO_PKG_VERSION"));
}

#[test]
fn broken_inputs_are_flagged_and_nothing_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    simulate(
        &SimulateOptions { cubes: 2, seed: 4, out: set.clone(), jpeg_quality: None },
        &SimConfig::default(),
        &|| {},
    )
    .unwrap();
    let good = image::open(set.join("cube00001/face1.png")).unwrap().to_luma8();
    let (w, h) = good.dimensions();

    // cube00002: six different broken faces, one missing.
    let c2 = set.join("cube00002");
    ImageBuffer::<Luma<u8>, _>::from_pixel(w, h, Luma([0])).save(c2.join("face1.png")).unwrap();
    std::fs::write(c2.join("face2.png"), "this is not an image\n").unwrap();
    let bytes = std::fs::read(c2.join("face3.png")).unwrap();
    std::fs::write(c2.join("face3.png"), &bytes[..bytes.len() / 3]).unwrap();
    ImageBuffer::<Luma<u8>, _>::from_pixel(10, 10, Luma([200])).save(c2.join("face4.png")).unwrap();
    let mut state = 99u64;
    ImageBuffer::<Luma<u8>, _>::from_fn(w, h, |_, _| {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        Luma([(state >> 56) as u8])
    })
    .save(c2.join("face5.png"))
    .unwrap();
    std::fs::remove_file(c2.join("face6.png")).unwrap();

    // cube00003: a face cut by the border, two cubes in one frame, a face without a hole, and good
    // faces as RGB JPEG and 16-bit PNG.
    let c3 = set.join("cube00003");
    std::fs::create_dir_all(&c3).unwrap();
    let shifted = ImageBuffer::<Luma<u8>, _>::from_fn(w, h, |x, y| *good.get_pixel((x + 1300).min(w - 1), y));
    shifted.save(c3.join("face1.png")).unwrap();
    let two = ImageBuffer::<Luma<u8>, _>::from_fn(w, h, |x, y| {
        let a = good.get_pixel((x + 800).min(w - 1), y)[0];
        let b = good.get_pixel(x.saturating_sub(800), y)[0];
        Luma([a.max(b)])
    });
    two.save(c3.join("face2.png")).unwrap();
    // A face rendered without its hole.
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let cfg = SimConfig::default();
    let cube = cubeqc::sim::CubeSpec::sample("x".into(), &cfg.population, &cfg.defects, &mut rng);
    let view = cubeqc::sim::View { camera: 1, platform: 1, orientation: 0 };
    let seeds = cubeqc::sim::ExposureSeeds { texture: 1, noise: 2 };
    let sys = cubeqc::sim::StationSystematics::draw(&cfg, 1);
    let mut scene = cubeqc::sim::scene_for(&cube, 1, view, &cfg, &sys, seeds, &mut rng);
    scene.layout.hole_d_mm = 0.0;
    let holeless = cubeqc::sim::render_face(&scene, &cfg.camera, cubeqc::sim::RenderOptions::default());
    write_image(&holeless, &c3.join("face3.png"), None).unwrap();
    let rgb = ImageBuffer::<Rgb<u8>, _>::from_fn(w, h, |x, y| {
        let v = good.get_pixel(x, y)[0];
        Rgb([v, v, v])
    });
    rgb.save_with_format(c3.join("face4.jpg"), image::ImageFormat::Jpeg).unwrap();
    let deep = ImageBuffer::<Luma<u16>, _>::from_fn(w, h, |x, y| Luma([good.get_pixel(x, y)[0] as u16 * 257]));
    deep.save(c3.join("face5.png")).unwrap();
    let frame = cubeqc::Frame::gray8(w as usize, h as usize, good.as_raw().clone()).unwrap();
    write_image(&frame, &c3.join("face6.png"), None).unwrap();

    let out = cubeqc().args(["batch"]).arg(&set).arg("--out").arg(dir.path().join("out")).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let faces = rows(&dir.path().join("out/faces.csv"));
    let face = |cube: &str, f: &str| {
        faces
            .iter()
            .find(|r| r["cube_id"] == cube && r["face"] == f)
            .unwrap_or_else(|| panic!("{cube} face {f} lost"))
            .clone()
    };
    let expect = [
        ("cube00002", "1", "no object"),
        ("cube00002", "2", "cannot read"),
        ("cube00002", "3", "cannot read"),
        ("cube00002", "4", "too small"),
        ("cube00002", "5", "no object"),
        ("cube00002", "6", "no face6"),
        ("cube00003", "1", "cut off"),
        ("cube00003", "2", "2 objects"),
        ("cube00003", "3", "no hole"),
    ];
    for (cube, f, text) in expect {
        let r = face(cube, f);
        assert_ne!(r["status"], "ok", "{cube} face {f}");
        assert!(r["reason"].contains(text), "{cube} face {f}: {:?}", r["reason"]);
        assert!(r["x_hole_mm"].is_empty(), "measurement fields stay empty on failure");
    }
    let reference = face("cube00003", "6");
    for f in ["4", "5"] {
        let r = face("cube00003", f);
        assert_eq!(r["status"], "ok", "face {f}: {:?}", r["reason"]);
        for k in ["x_hole_mm", "y_hole_mm", "size_x_mm", "size_y_mm"] {
            let d = (num(&r, k) - num(&reference, k)).abs();
            assert!(d < 0.002, "face {f} {k} differs by {d} mm from the 8-bit PNG");
        }
    }
    let cubes = rows(&dir.path().join("out/cubes.csv"));
    assert_eq!(cubes.len(), 3);
    for c in &cubes[1..] {
        assert_ne!(c["verdict"], Verdict::Acceptable.as_str(), "{c:?}");
        assert!(c["category"].is_empty());
    }
    let c2 = &cubes[1]["reasons"];
    for f in 1..=6 {
        assert!(c2.contains(&format!("face {f}:")), "{c2}");
    }
}

#[test]
fn bad_criteria_is_a_configuration_error() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("set")).unwrap();
    let bad = dir.path().join("criteria.toml");
    std::fs::write(&bad, "[hole]\nnominal_mm = 2.92\ndefect = 0.3\n").unwrap();
    let out = cubeqc().arg("--batch").arg(dir.path().join("set")).arg("--criteria").arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("criteria.toml") && err.contains("line 3") && err.contains("defect"), "{err}");
}

#[test]
fn cuts_fill_groups_evenly() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let mut cfg = SimConfig::default();
    cfg.defects.bump_cube_fraction = 0.0;
    simulate(&SimulateOptions { cubes: 24, seed: 8, out: set.clone(), jpeg_quality: Some(90) }, &cfg, &|| {}).unwrap();
    assert!(cubeqc().arg("--batch").arg(&set).status().unwrap().code().is_some());
    let out = cubeqc().args(["cuts", "--from"]).arg(set.join("results/faces.csv")).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("x_face_u_cuts_mm = [") && text.contains("group 3"), "{text}");
    assert!(text.contains("of 48 (3 axes × 4 × 4)"), "{text}");
    assert!(!text.contains("TOO WIDE"), "{text}");

    // Three groups per face axis: two cuts on each, 9 groups per face, 243 categories; the block it
    // prints is a criteria file the batch takes, and its categories go past 48.
    let out = cubeqc().args(["cuts", "--groups", "3", "--from"]).arg(set.join("results/faces.csv")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(text.contains("of 243 (3 axes × 9 × 9)") && text.contains("[3, 9, 9]"), "{text}");
    assert!(text.contains("group 8 (u 3, v 3)"), "{text}");
    let block = &text[text.find("[categories]").unwrap()..];
    let cuts_line = block.lines().find(|l| l.starts_with("x_face_u_cuts_mm")).unwrap();
    assert_eq!(cuts_line.matches(',').count(), 1, "two cuts: {cuts_line}");
    let base = std::fs::read_to_string("config/criteria.toml").unwrap();
    let criteria = dir.path().join("criteria-243.toml");
    std::fs::write(&criteria, format!("{}\n{block}", &base[..base.find("[categories]").unwrap()])).unwrap();
    let again = dir.path().join("again");
    let out =
        cubeqc().arg("--batch").arg(&set).arg("--criteria").arg(&criteria).arg("--out").arg(&again).output().unwrap();
    assert!(out.status.code().is_some_and(|c| c <= 1), "{}", String::from_utf8_lossy(&out.stderr));
    let cubes = std::fs::read_to_string(again.join("cubes.csv")).unwrap();
    let mut r = csv::Reader::from_reader(cubes.as_bytes());
    let col = r.headers().unwrap().iter().position(|h| h == "category").unwrap();
    let cats: Vec<u32> = r.records().filter_map(|x| x.unwrap().get(col).and_then(|v| v.parse().ok())).collect();
    assert!(!cats.is_empty() && cats.iter().all(|c| (1..=243).contains(c)), "{cats:?}");
    assert!(cats.iter().any(|c| *c > 48), "{cats:?}");

    // Four groups per axis would make 3 × 16 × 16 = 768 categories: refused with the numbers.
    let out = cubeqc().args(["cuts", "--groups", "4", "--from"]).arg(set.join("results/faces.csv")).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("3 axes × 16 × 16 groups = 768 categories") && err.contains("at most 255"), "{err}");
}
