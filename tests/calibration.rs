//! Calibration on the simulated station: a campaign with systematics, the fit, the spread before and
//! after correction, agreement with truth, the drift check, and applying a calibration in batch mode.

use cubeqc::analysis::AnalysisConfig;
use cubeqc::calibration::campaign::{acquire, write_rows, AcquireOptions};
use cubeqc::calibration::{drift_check, fit, reproducibility, Calibration, ConfigKey, FitOptions};
use cubeqc::sim::SimConfig;
use std::process::Command;

fn station() -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.systematics.enabled = true;
    cfg
}

fn campaign(cubes: usize, seed: u64, configs_per_face: Option<usize>) -> Vec<cubeqc::calibration::CampaignRow> {
    let opts = AcquireOptions {
        lenses: Default::default(),
        cubes,
        seed,
        station_seed: 3,
        cameras: vec![1, 2],
        platforms: vec![1],
        configs_per_face,
        images_dir: None,
    };
    acquire(&opts, &station(), &AnalysisConfig::default(), &|| {}).unwrap()
}

fn fit_opts() -> FitOptions {
    FitOptions {
        reference: ConfigKey { camera: 1, platform: 1, orientation: 0 },
        station: "test".into(),
        cameras: 2,
        platforms: 1,
        min_points: 6,
        max_residual_um: 5.0,
        max_slope_dev: 0.05,
        reference_cube: Some("ref5".into()),
        reference_values: None,
    }
}

#[test]
fn correction_removes_the_station_systematics() {
    let rows = campaign(8, 5, None);
    assert!(rows.iter().all(|r| r.status == "ok"), "{:?}", rows.iter().find(|r| r.status != "ok"));
    // The measured orientation (hole corner) matches how the face was placed.
    assert!(rows.iter().all(|r| r.orientation == r.placed_orientation));
    let cal = fit(&rows, &fit_opts()).unwrap();
    assert_eq!(cal.configs.len(), 8, "problems: {:?}", cal.problems);
    assert!(cal.calibration.spread_before_um > 10.0, "before {}", cal.calibration.spread_before_um);
    assert!(cal.calibration.spread_after_um < 2.0, "after {}", cal.calibration.spread_after_um);
    // The per-face spreads behind the histogram: one pair per face of the campaign (8 cubes × 6),
    // every face tighter after correction than the 10 µm the systematics give it before.
    assert_eq!(cal.spread_per_face_um.len(), 48);
    assert!(cal.spread_per_face_um.iter().all(|[b, a]| *b > *a && *a < 2.0), "{:?}", cal.spread_per_face_um);
    // The control charts' baseline per camera: the corrected measurements agree with the true
    // geometry the simulation drew (its mean within 1 µm, its spread within 2 %).
    assert_eq!(cal.baseline.iter().map(|b| b.camera).collect::<Vec<_>>(), [1, 2]);
    for b in &cal.baseline {
        let truths: Vec<[f64; 4]> = rows.iter().filter(|r| r.camera == b.camera).filter_map(|r| r.truth()).collect();
        assert_eq!(b.measurements, truths.len(), "every face of camera {} in every configuration", b.camera);
        for q in 0..4 {
            let v: Vec<f64> = truths.iter().map(|t| t[q]).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
            assert!((b.mean_mm[q] - mean).abs() < 0.001, "camera {} quantity {q}: {b:?} vs {mean}", b.camera);
            assert!((b.sd_mm[q] / sd - 1.0).abs() < 0.02, "camera {} quantity {q}: {b:?} vs sd {sd}", b.camera);
        }
    }

    // Independent cubes measured in random configurations of the same station.
    let test_rows = campaign(4, 77, Some(5));
    let r = reproducibility(&test_rows, &cal);
    assert!(r.mean_before_um > 10.0 && r.mean_after_um < 2.0, "before {} after {}", r.mean_before_um, r.mean_after_um);
    let [hole_rms, size_rms] = r.corrected_rms_um.unwrap();
    assert!(hole_rms < 3.0 && size_rms < 3.0, "corrected vs truth: holes {hole_rms} µm, sizes {size_rms} µm");
    let [raw_hole, _] = r.raw_rms_um.unwrap();
    assert!(raw_hole > 3.0 * hole_rms, "raw {raw_hole} µm");

    // The reference cube measured again: the calibration holds.
    let again = campaign(1, 5, Some(4));
    let d = drift_check(&cal, &again, 3.0).unwrap();
    assert!(!d.recalibrate, "{}", d.text());
    // On another station (different systematics), recalibration is due.
    let opts = AcquireOptions {
        lenses: Default::default(),
        cubes: 1,
        seed: 5,
        station_seed: 4,
        cameras: vec![1, 2],
        platforms: vec![1],
        configs_per_face: Some(8),
        images_dir: None,
    };
    let elsewhere = acquire(&opts, &station(), &AnalysisConfig::default(), &|| {}).unwrap();
    let d = drift_check(&cal, &elsewhere, 3.0).unwrap();
    assert!(d.recalibrate, "{}", d.text());

    // Round trip of the file.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cal.toml");
    cal.save(&p).unwrap();
    assert_eq!(Calibration::load(&p, Some((2, 1))).unwrap(), cal);
}

#[test]
fn configurations_without_data_are_reported_not_kept() {
    let rows = campaign(3, 9, None);
    let opts = FitOptions { cameras: 3, reference_cube: None, min_points: 6, ..fit_opts() };
    let cal = fit(&rows, &opts).unwrap();
    // Camera 3 was never used; three cubes × six faces = 18 points for the others.
    assert_eq!(cal.configs.len(), 8);
    assert_eq!(cal.problems.len(), 4);
    assert!(cal.problems.iter().all(|p| p.camera == 3 && p.reason.contains("0 points")), "{:?}", cal.problems);
    let too_few = FitOptions { min_points: 40, ..opts };
    assert!(fit(&rows, &too_few).unwrap().configs.is_empty());
}

#[test]
fn cli_fit_and_reproducibility() {
    let dir = tempfile::tempdir().unwrap();
    let rows = campaign(6, 5, None);
    write_rows(&dir.path().join("campaign.csv"), &rows).unwrap();
    let exe = env!("CARGO_BIN_EXE_cubeqc");
    let cal = dir.path().join("cal.toml");
    let out = Command::new(exe)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["calibrate", "fit"])
        .arg(dir.path())
        .args(["--reference", "1,1,0", "--cameras", "2", "--platforms", "1", "--min-points", "6", "--out"])
        .arg(&cal)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&cal).unwrap();
    assert!(text.contains("reference") && text.contains("slope") && text.contains("software"));
    let out = Command::new(exe)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["reproducibility", "--calibration"])
        .arg(&cal)
        .arg("--campaign")
        .arg(dir.path().join("campaign.csv"))
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap();
    assert!(
        last.starts_with("hole-position sd: before ")
            && last.contains("um, after ")
            && last.contains("6 cubes, 8 configurations"),
        "{last}"
    );
    assert!(dir.path().join("reproducibility.png").is_file());

    // Certified values of the reference cube from a file (written here from its simulated truth).
    let mut csv = String::from("cube_id,face,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm\n");
    let mut seen = std::collections::BTreeSet::new();
    for r in rows.iter().filter(|r| r.cube_id == "ref5") {
        if seen.insert(r.face) {
            let q = cubeqc::calibration::to_face_frame(r.truth().unwrap(), r.orientation.unwrap());
            csv.push_str(&format!("ref5,{},{:.6},{:.6},{:.6},{:.6}\n", r.face, q[0], q[1], q[2], q[3]));
        }
    }
    let values = dir.path().join("cmm.csv");
    let fit_with = |file: &std::path::Path| {
        Command::new(exe)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .args(["calibrate", "fit"])
            .arg(dir.path())
            .args(["--cameras", "2", "--platforms", "1", "--min-points", "6", "--out"])
            .arg(&cal)
            .arg("--reference-values")
            .arg(file)
            .output()
            .unwrap()
    };
    let without_face_4: String = csv.lines().filter(|l| !l.starts_with("ref5,4,")).map(|l| format!("{l}\n")).collect();
    std::fs::write(&values, &without_face_4).unwrap();
    let out = fit_with(&values);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("cmm.csv") && err.contains("face 4 of cube ref5 is missing"), "{err}");
    std::fs::write(&values, &csv).unwrap();
    let out = fit_with(&values);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::read_to_string(&cal).unwrap().contains("values_sha256"));
    let check = |file: &std::path::Path| {
        Command::new(exe)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .args(["calibrate", "check", "--calibration"])
            .arg(&cal)
            .arg("--campaign")
            .arg(dir.path().join("campaign.csv"))
            .arg("--reference-values")
            .arg(file)
            .output()
            .unwrap()
    };
    let out = check(&values);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    // The same numbers written differently are another file: the check refuses it.
    let edited = dir.path().join("edited.csv");
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    lines[1].push('0');
    std::fs::write(&edited, lines.join("\n") + "\n").unwrap();
    let out = check(&edited);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("not the ones") && err.contains("was fitted with"), "{err}");

    // A malformed calibration is a configuration error naming the file.
    std::fs::write(&cal, "[calibration]\nversion = 1\nstation = 3\n").unwrap();
    let out = Command::new(exe).args(["reproducibility", "--calibration"]).arg(&cal).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cal.toml"));
}

#[test]
fn batch_applies_a_calibration_and_keeps_raw_values() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let opts = cubeqc::sim::dataset::SimulateOptions { cubes: 1, seed: 2, out: set.clone(), jpeg_quality: Some(90) };
    cubeqc::sim::dataset::simulate(&opts, &SimConfig::default(), &|| {}).unwrap();
    let cal = Calibration::identity(6, 8, ConfigKey { camera: 1, platform: 1, orientation: 0 });
    let cal_path = dir.path().join("identity.toml");
    cal.save(&cal_path).unwrap();
    let exe = env!("CARGO_BIN_EXE_cubeqc");
    let run = |extra: &[&str], out: &str| {
        let mut c = Command::new(exe);
        c.current_dir(env!("CARGO_MANIFEST_DIR")).arg("--batch").arg(&set).arg("--out").arg(dir.path().join(out));
        c.args(extra);
        c.status().unwrap()
    };
    assert!(run(&[], "plain").success());
    assert!(run(&["--calibration", cal_path.to_str().unwrap()], "identity").success());
    let read = |out: &str| -> Vec<csv::StringRecord> {
        csv::Reader::from_path(dir.path().join(out).join("faces.csv")).unwrap().records().map(|r| r.unwrap()).collect()
    };
    let header: Vec<String> = csv::Reader::from_path(dir.path().join("identity/faces.csv"))
        .unwrap()
        .headers()
        .unwrap()
        .iter()
        .map(String::from)
        .collect();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    for (a, b) in read("plain").iter().zip(read("identity")) {
        // The identity calibration changes nothing, and the raw values are stored beside.
        assert_eq!(a.get(col("x_hole_mm")), b.get(col("x_hole_mm")));
        assert_eq!(b.get(col("x_hole_mm")), b.get(col("x_hole_raw_mm")));
        assert_eq!(a.get(col("size_y_mm")), b.get(col("size_y_raw_mm")));
    }
    // Without a manifest the configuration is unknown: flagged, not silently uncorrected.
    std::fs::remove_file(set.join("manifest.csv")).unwrap();
    let status = run(&["--calibration", cal_path.to_str().unwrap()], "nomanifest");
    assert_eq!(status.code(), Some(1));
    let rows = read("nomanifest");
    assert!(rows.iter().all(|r| r.get(col("reason")).unwrap().contains("manifest")));
}

/// A real station's absolute calibration: the reference cube's certified values come from a file
/// (here written from the simulated truth, which stands in for a coordinate-measuring machine), and
/// the campaign's rows carry no truth at all.
#[test]
fn certified_reference_values_give_the_absolute_stage_without_any_truth() {
    use cubeqc::calibration::{load_reference_values, to_face_frame};
    let rows = campaign(8, 5, None);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ref5-cmm.csv");
    let mut csv = String::from("cube_id,face,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm\n");
    let mut seen = std::collections::BTreeSet::new();
    for r in rows.iter().filter(|r| r.cube_id == "ref5") {
        if seen.insert(r.face) {
            let q = to_face_frame(r.truth().unwrap(), r.orientation.unwrap());
            csv.push_str(&format!("ref5,{},{:.6},{:.6},{:.6},{:.6}\n", r.face, q[0], q[1], q[2], q[3]));
        }
    }
    std::fs::write(&file, &csv).unwrap();
    let values = load_reference_values(&file).unwrap();
    let blind: Vec<_> = rows
        .iter()
        .cloned()
        .map(|mut r| {
            (r.true_x_hole_mm, r.true_y_hole_mm, r.true_size_x_mm, r.true_size_y_mm) = (None, None, None, None);
            r
        })
        .collect();
    let opts = FitOptions { reference_values: Some(values.clone()), ..fit_opts() };
    let cal = fit(&blind, &opts).unwrap();
    let rc = cal.reference_cube.as_ref().unwrap();
    assert_eq!(rc.values_sha256.as_deref(), Some(values.sha256.as_str()));
    assert!(rc.values_file.as_deref().unwrap().ends_with("ref5-cmm.csv"));
    // Held-out cubes in random configurations: corrected values against their truth.
    let test_rows = campaign(4, 77, Some(5));
    let r = reproducibility(&test_rows, &cal);
    let [hole_rms, size_rms] = r.corrected_rms_um.unwrap();
    eprintln!(
        "certified values: corrected vs truth on held-out cubes: holes {hole_rms:.2} µm, sizes {size_rms:.2} µm RMS"
    );
    assert!(hole_rms < 2.0 && size_rms < 2.0, "corrected vs truth: holes {hole_rms} µm, sizes {size_rms} µm");
    // The drift check reads the same values from the calibration file.
    let d = drift_check(&cal, &rows, 3.0).unwrap();
    assert!(!d.recalibrate, "{}", d.text());
    // Values of another cube than the reference cube named.
    let other = FitOptions { reference_cube: Some("ref9".into()), reference_values: Some(values), ..fit_opts() };
    let e = fit(&blind, &other).unwrap_err().to_string();
    assert!(e.contains("the values are for cube ref5, but the reference cube is ref9"), "{e}");
}

/// A real station's path end to end: images on disk and their manifest (here rendered by the
/// simulated station), `calibrate measure` of the images, and `calibrate fit` with the reference
/// cube's certified values from a CSV — the truth never reaches the fit. Bad value files are refused.
#[test]
fn calibrate_measure_of_images_then_fit_with_certified_values() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let exe = env!("CARGO_BIN_EXE_cubeqc");
    let run = |args: &[&std::ffi::OsStr]| {
        Command::new(exe).current_dir(env!("CARGO_MANIFEST_DIR")).args(args).output().unwrap()
    };
    let os = |s: &str| std::ffi::OsString::from(s);
    let out = run(&[
        &os("calibrate"),
        &os("acquire"),
        &os("--cubes"),
        &os("6"),
        &os("--seed"),
        &os("5"),
        &os("--cameras"),
        &os("1"),
        &os("--platforms"),
        &os("1"),
        &os("--images"),
        &os("--out"),
        set.as_os_str(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(set.join("manifest.csv").is_file());
    // The certified values come from outside the campaign: here the renderer's truth of ref5, taken
    // before the campaign file is replaced by one measured from the images alone.
    let truth = cubeqc::calibration::campaign::read_rows(&set.join("campaign.csv")).unwrap();
    let mut cmm = String::from("cube_id,face,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm\n");
    let mut seen = std::collections::BTreeSet::new();
    for r in truth.iter().filter(|r| r.cube_id == "ref5") {
        if seen.insert(r.face) {
            let q = cubeqc::calibration::to_face_frame(r.truth().unwrap(), r.orientation.unwrap());
            cmm.push_str(&format!("ref5,{},{:.6},{:.6},{:.6},{:.6}\n", r.face, q[0], q[1], q[2], q[3]));
        }
    }
    assert_eq!(seen.len(), 6);
    let values = dir.path().join("ref5-cmm.csv");
    std::fs::write(&values, &cmm).unwrap();
    std::fs::remove_file(set.join("campaign.csv")).unwrap();
    let out = run(&[&os("calibrate"), &os("measure"), set.as_os_str()]);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let measured = cubeqc::calibration::campaign::read_rows(&set.join("campaign.csv")).unwrap();
    assert_eq!(measured.len(), 6 * 6 * 4, "every face in the four orientations of camera 1, platform 1");
    assert!(measured.iter().all(|r| r.truth().is_none()), "measured from images: no truth in the campaign");
    let cal = dir.path().join("cal.toml");
    let fit = |values: &std::path::Path| {
        run(&[
            &os("calibrate"),
            &os("fit"),
            set.as_os_str(),
            &os("--cameras"),
            &os("1"),
            &os("--platforms"),
            &os("1"),
            &os("--min-points"),
            &os("6"),
            &os("--reference-values"),
            values.as_os_str(),
            &os("--out"),
            cal.as_os_str(),
        ])
    };
    let out = fit(&values);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&cal).unwrap();
    assert!(text.contains("ref5-cmm.csv") && text.contains("values_sha256"), "{text}");
    // A file without face 4, with a malformed value, or for another cube: refused with exit 2.
    let without_4: String = cmm.lines().filter(|l| !l.starts_with("ref5,4,")).map(|l| format!("{l}\n")).collect();
    let malformed: String = cmm
        .lines()
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            if l.starts_with("ref5,2,") {
                f[2] = "2.9x1";
            }
            format!("{}\n", f.join(","))
        })
        .collect();
    let other_cube = cmm.replace("ref5,", "ref9,");
    for (name, body, expected) in
        [("no4.csv", without_4, "face 4"), ("bad.csv", malformed, "2.9x1"), ("ref9.csv", other_cube, "ref9")]
    {
        let p = dir.path().join(name);
        std::fs::write(&p, body).unwrap();
        let out = fit(&p);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(expected), "{name}: {err}");
    }
}

fn csv_rows(path: &std::path::Path) -> Vec<std::collections::HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    r.deserialize().map(|x| x.unwrap()).collect()
}

/// `calibrate capture` on the simulated station with six `fake:` cameras (devices opened through
/// the station's own camera code): the instructions name the platform the stage brings round (one
/// per load: platform 1, then 8, 7, …), every image lands in manifest.csv with its camera,
/// platform and orientation, and `calibrate measure` takes the folder.
#[test]
fn calibrate_capture_walks_the_campaign_and_calibrate_measure_takes_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = cubeqc::station::StationConfig::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/station.toml"
    )))
    .unwrap();
    cfg.sim.speed = 4.0;
    for (i, src) in cfg.cameras.sources.iter_mut().enumerate() {
        let by_path = format!("pci-0000:00:14.0-usb-0:{}.1:1.0-video-index0", i + 1);
        let scenario = dir.path().join(format!("cam{}.toml", i + 1));
        std::fs::write(&scenario, format!("by_path = \"{by_path}\"\nserial = \"ELP000{}\"\n", i + 1)).unwrap();
        src.source = format!("fake:{}", scenario.display());
        src.expect_path = Some(by_path);
        // The ELP's automatic exposure off, as the shipped configuration's hardware block sets it.
        src.controls = [("auto_exposure".to_string(), 1), ("exposure_time_absolute".to_string(), 156)].into();
    }
    let config = dir.path().join("station.toml");
    std::fs::write(&config, toml::to_string(&cfg).unwrap()).unwrap();
    let out = dir.path().join("campaign");
    let o = Command::new(env!("CARGO_BIN_EXE_cubeqc"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["calibrate", "capture", "--cubes", "ref1,cal02,cal03", "--loads", "9", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{said}{}", String::from_utf8_lossy(&o.stderr));
    assert!(said.contains("load 1 of 9: cube ref1 on platform 1, face 1 toward camera 1"), "{said}");
    assert!(said.contains("load 2 of 9: cube cal02 on platform 8,"), "{said}");
    assert!(said.contains("load 9 of 9: cube cal03 on platform 1, face 1 toward camera 1, face 2 toward camera 2, face 3 toward camera 3, turned 1 quarter (orientation 1)"), "{said}");
    assert!(said.contains("calibrate capture: 54 images of 9 loads"), "{said}");

    let manifest = csv_rows(&out.join("manifest.csv"));
    assert_eq!(manifest.len(), 54);
    let platforms: std::collections::BTreeSet<&str> = manifest.iter().map(|r| r["platform"].as_str()).collect();
    assert_eq!(platforms.len(), 8, "every platform: {platforms:?}");
    // Cameras 4‥6 see the faces opposite those of cameras 1‥3 (die faces sum to 7).
    for r in manifest.iter().filter(|r| r["cube_id"] == "cal02") {
        let want = ["1", "2", "3", "6", "5", "4"][r["camera"].parse::<usize>().unwrap() - 1];
        assert_eq!(r["face"], want, "{r:?}");
    }

    let o = Command::new(env!("CARGO_BIN_EXE_cubeqc"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["calibrate", "measure"])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("54 images measured, 0 failed"), "{err}");
    // Each face the manifest names is that face of the reference cube: its hole within 60 µm of
    // the certified value (the station's systematics are not corrected yet).
    let certified: std::collections::HashMap<String, (f64, f64)> = csv_rows(&out.join("reference-values.csv"))
        .into_iter()
        .map(|r| (r["face"].clone(), (r["x_hole_mm"].parse().unwrap(), r["y_hole_mm"].parse().unwrap())))
        .collect();
    let campaign = csv_rows(&out.join("campaign.csv"));
    let ref_rows: Vec<_> = campaign.iter().filter(|r| r["cube_id"] == "ref1" && r["orientation"] == "0").collect();
    assert!(ref_rows.len() >= 12, "{}", ref_rows.len());
    for r in ref_rows {
        let (x, y) = certified[&r["face"]];
        let (mx, my): (f64, f64) = (r["x_hole_mm"].parse().unwrap(), r["y_hole_mm"].parse().unwrap());
        assert!((mx - x).abs() < 0.06 && (my - y).abs() < 0.06, "face {}: {mx},{my} vs {x},{y}", r["face"]);
    }
}
