//! Real optics, through the binary: simulated cameras with distorting lenses, chessboard plate
//! images of each, `cubeqc lens fit` on them (with a blank, a cut-off and a blurred image among
//! them, made by ImageMagick), and faces measured through the fitted lenses against the renderer's
//! truth. Needs ImageMagick's `convert` (`bash setup.sh test` installs it).

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn run(c: &mut Command) -> (Option<i32>, String, String) {
    let o = c.output().unwrap();
    (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn convert(args: &[&str]) {
    let o = Command::new("convert").args(args).output().expect("ImageMagick's convert (bash setup.sh test)");
    assert!(o.status.success(), "convert {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

fn rows(path: &Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    r.deserialize().map(|x| x.unwrap()).collect()
}

/// Plate images of `camera` of the simulated station `station` (its lenses) into `dir`.
fn plates(dir: &Path, station: u64, camera: u8, count: usize) {
    let (code, out, err) = run(cubeqc()
        .args(["simulate", "--plate", "--lenses", "--station-seed", &station.to_string(), "--seed", "5"])
        .args(["--camera", &camera.to_string(), "--count", &count.to_string(), "--out"])
        .arg(dir));
    assert_eq!(code, Some(0), "{out}{err}");
}

/// (rms, worst) in µm of the measured hole positions (x, y) and sizes (x, y) against the truth,
/// and the number of faces measured.
fn errors(set: &Path, results: &Path) -> ([f64; 2], [f64; 2], usize, usize) {
    let truth: HashMap<(String, String), HashMap<String, String>> =
        rows(&set.join("truth.csv")).into_iter().map(|r| ((r["cube_id"].clone(), r["face"].clone()), r)).collect();
    let faces = rows(&results.join("faces.csv"));
    let (mut pos, mut size) = (Vec::new(), Vec::new());
    let mut ok = 0;
    for f in &faces {
        if f["status"] != "ok" {
            continue;
        }
        ok += 1;
        let t = &truth[&(f["cube_id"].clone(), f["face"].clone())];
        let d = |k: &str| 1000.0 * (f[k].parse::<f64>().unwrap() - t[k].parse::<f64>().unwrap());
        pos.extend([d("x_hole_mm"), d("y_hole_mm")]);
        size.extend([d("size_x_mm"), d("size_y_mm")]);
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let worst = |v: &[f64]| v.iter().map(|x| x.abs()).fold(0.0, f64::max);
    ([rms(&pos), worst(&pos)], [rms(&size), worst(&size)], ok, faces.len())
}

#[test]
fn lens_fit_finds_the_simulated_lens_and_refuses_unusable_images_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("plates");
    plates(&set, 11, 2, 6);
    // Three images that cannot serve, made outside the product: blank, cut off (the picture moved
    // 1500 px to the right, so that the board's right part leaves the frame), blurred.
    let p = |f: &str| set.join(f).display().to_string();
    convert(&["-size", "3264x2448", "xc:black", "-depth", "8", "-type", "Grayscale", &p("blank.png")]);
    convert(&[&p("plate-01.png"), "-blur", "0x6", &p("blurred.png")]);
    convert(&[
        &p("plate-02.png"),
        "-background",
        "black",
        "-gravity",
        "west",
        "-splice",
        "1500x0",
        "+gravity",
        "-crop",
        "3264x2448+0+0",
        "+repage",
        &p("cut-off.png"),
    ]);
    let mut targets = std::fs::read_to_string(set.join("targets.csv")).unwrap();
    for f in ["blank.png", "blurred.png", "cut-off.png"] {
        targets.push_str(&format!("{f},13,9,2.5\n"));
    }
    std::fs::write(set.join("targets.csv"), targets).unwrap();

    let lens = dir.path().join("lens-cam2.toml");
    let (code, out, err) = run(cubeqc().args(["lens", "fit"]).arg(&set).arg("--out").arg(&lens));
    assert_eq!(code, Some(0), "{out}{err}");
    let line = out.lines().next().unwrap_or("");
    assert!(line.starts_with("lens: reprojection rms ") && line.contains(" px on 6 images, scale "), "{out}");
    assert!(line.contains(" um/px, distortion at the corner "), "{line}");
    for (f, why) in [
        ("blank.png", "blank: "),
        ("cut-off.png", "cut off: the board runs over the frame's right border"),
        ("blurred.png", "blurred"),
    ] {
        assert!(err.lines().any(|l| l.starts_with(&format!("refused {f}: ")) && l.contains(why)), "{f}: {err}");
    }
    let fitted = cubeqc::lens::LensFile::load(&lens).unwrap();
    assert_eq!(fitted.fit.images_used.len(), 6);
    assert_eq!(fitted.fit.refused.len(), 3, "{:?}", fitted.fit.refused);
    assert!(fitted.fit.rms_px < 0.1, "{}", fitted.fit.rms_px);
    // Against the simulated camera's true lens: what a measurement sees is the map from the image
    // to the plane, up to where the plane's origin and axes are put (a similarity: the centre and
    // the tangential terms trade off against it). Over the part of the frame the plates covered,
    // the two maps agree to 0.06 px (0.9 µm; an ideal lens is 0.2 px off) after the best similarity
    // between them, and the
    // scale to 1e-4.
    let truth_text = std::fs::read_to_string(set.join("lens-truth.toml")).unwrap();
    #[derive(serde::Deserialize)]
    struct Truth {
        um_per_px: f64,
        lens: cubeqc::lens::LensModel,
    }
    let truth: Truth = toml::from_str(&truth_text).unwrap();
    assert!((fitted.um_per_px / truth.um_per_px - 1.0).abs() < 1e-4, "{} vs {}", fitted.um_per_px, truth.um_per_px);
    let mut a = Vec::new();
    let mut b = Vec::new();
    for j in 0..=10 {
        for i in 0..=10 {
            let q = [326.0 + i as f64 * 2611.0 / 10.0, 245.0 + j as f64 * 1958.0 / 10.0];
            a.push(fitted.lens.undistort(q));
            b.push(truth.lens.undistort(q));
        }
    }
    let mean = |v: &[[f64; 2]]| {
        let n = v.len() as f64;
        [v.iter().map(|p| p[0]).sum::<f64>() / n, v.iter().map(|p| p[1]).sum::<f64>() / n]
    };
    let (ma, mb) = (mean(&a), mean(&b));
    // b − mb ≈ z (a − ma) with z complex (rotation and scale).
    let (mut re, mut im, mut norm) = (0.0, 0.0, 0.0);
    for (p, q) in a.iter().zip(&b) {
        let (x, y) = (p[0] - ma[0], p[1] - ma[1]);
        let (u, v) = (q[0] - mb[0], q[1] - mb[1]);
        re += x * u + y * v;
        im += x * v - y * u;
        norm += x * x + y * y;
    }
    let (zr, zi) = (re / norm, im / norm);
    let worst = a
        .iter()
        .zip(&b)
        .map(|(p, q)| {
            let (x, y) = (p[0] - ma[0], p[1] - ma[1]);
            (mb[0] + zr * x - zi * y - q[0]).hypot(mb[1] + zi * x + zr * y - q[1])
        })
        .fold(0.0, f64::max);
    assert!(worst < 0.06, "fitted and true lens differ by {worst:.3} px somewhere on the covered frame");
    // The frame's corners lie beyond the plates' reach: the corner distortion is an extrapolation,
    // within 0.03 % (0.6 px at the corner) of the true lens's.
    let corner = truth.lens.corner_distortion_pct(3264, 2448);
    assert!(
        (fitted.fit.corner_distortion_pct - corner).abs() < 0.03,
        "{} vs {corner}",
        fitted.fit.corner_distortion_pct
    );

    // Fewer than three usable images: exit 1, each refusal named.
    std::fs::write(
        set.join("targets.csv"),
        "file,cols,rows,square_mm\nplate-03.png,13,9,2.5\nplate-04.png,13,9,2.5\nblank.png,13,9,2.5\nmissing.png,13,9,2.5\n",
    )
    .unwrap();
    let (code, out, err) = run(cubeqc().args(["lens", "fit"]).arg(&set).arg("--out").arg(dir.path().join("x.toml")));
    assert_eq!(code, Some(1), "{out}{err}");
    assert!(
        err.contains("2 usable plate images") && err.contains("blank.png (") && err.contains("missing.png ("),
        "{err}"
    );
    assert!(!dir.path().join("x.toml").exists());
}

#[test]
fn faces_measured_through_fitted_lenses_match_the_truth_wherever_the_face_lies() {
    let dir = tempfile::tempdir().unwrap();
    let station = 7u64;
    let mut lens_args = Vec::new();
    for camera in 1..=6u8 {
        let set = dir.path().join(format!("plates{camera}"));
        plates(&set, station, camera, 5);
        let lens = dir.path().join(format!("lens-cam{camera}.toml"));
        let (code, out, err) = run(cubeqc().args(["lens", "fit"]).arg(&set).arg("--out").arg(&lens));
        assert_eq!(code, Some(0), "camera {camera}: {out}{err}");
        lens_args.push(format!("{camera}={}", lens.display()));
    }
    // Faces 5 mm off the frame centre, where the lens moves an edge most.
    let set = dir.path().join("faces");
    let (code, out, err) = run(cubeqc()
        .args(["simulate", "--lenses", "--station-seed", &station.to_string(), "--cubes", "6", "--seed", "3"])
        .args(["--face-offset-mm", "5,0", "--out"])
        .arg(&set));
    assert_eq!(code, Some(0), "{out}{err}");
    let plain = dir.path().join("plain");
    let (code, out, err) = run(cubeqc().arg("--batch").arg(&set).arg("--out").arg(&plain));
    assert!(code == Some(0) || code == Some(1), "{out}{err}");
    let through = dir.path().join("through");
    let mut c = cubeqc();
    c.arg("--batch").arg(&set).arg("--out").arg(&through);
    for l in &lens_args {
        c.args(["--lens", l]);
    }
    let (code, out, err) = run(&mut c);
    assert!(code == Some(0) || code == Some(1), "{out}{err}");

    let (pos, size, ok, n) = errors(&set, &through);
    assert_eq!((ok, n), (36, 36), "every face measured through the lens");
    assert!(pos[0] <= 2.0 && size[0] <= 2.0, "through the lens: holes {pos:?} µm, sizes {size:?} µm (rms, worst)");
    let (pos_plain, size_plain, ok, n) = errors(&set, &plain);
    assert_eq!((ok, n), (36, 36), "every face measured without the lens file too");
    // Without it the bent, shrunk image of a face 5 mm off centre is measured several µm small.
    assert!(size_plain[0] > 2.0 * size[0] && size_plain[0] > 2.0, "sizes without {size_plain:?}, with {size:?}");
    eprintln!("5 mm off centre: holes {pos_plain:?} -> {pos:?} µm, sizes {size_plain:?} -> {size:?} µm (rms, worst)");
    // faces.csv says which lens each face went through.
    let faces = rows(&through.join("faces.csv"));
    for f in &faces {
        let cam = &f["camera"];
        assert!(f["lens"].ends_with(&format!("lens-cam{cam}.toml")), "{f:?}");
    }
    assert!(rows(&plain.join("faces.csv")).iter().all(|f| f["lens"].is_empty()));
    // A lens fitted on another frame size is refused by name, the face recorded as failed.
    let text = std::fs::read_to_string(dir.path().join("lens-cam1.toml")).unwrap();
    let wrong = dir.path().join("lens-wrong.toml");
    std::fs::write(&wrong, text.replace("width_px = 3264", "width_px = 4000")).unwrap();
    let face = set.join("cube00001/face1.png");
    let (code, out, err) = run(cubeqc().arg("analyze").arg(&face).arg("--lens").arg(&wrong));
    assert_ne!(code, Some(0), "{out}");
    assert!(err.contains("lens-wrong.toml") && err.contains("4000×2448") && err.contains("3264×2448"), "{err}");
    // And --um-per-px beside --lens is refused: the lens gives the scale.
    let (code, _, err) = run(cubeqc().arg("analyze").arg(&face).arg("--lens").arg(&wrong).args(["--um-per-px", "15"]));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("the lens file gives the scale"), "{err}");
}

/// Hand-held photographs of the plate, made outside the product from a simulated plate image:
/// 640 × 512, a perspective of the board held at a slant, light falling off across it and sensor
/// noise (ImageMagick, seeded). `findChessboardCorners` alone misses boards in such images;
/// `lens fit` tries `findChessboardCornersSB` too, and says why the others cannot serve.
#[test]
fn lens_fit_finds_boards_in_hand_held_photographs_and_names_a_wrong_size() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    plates(&src, 11, 1, 4);
    let set = dir.path().join("photos");
    std::fs::create_dir_all(&set).unwrap();
    let mut targets = String::from("file,cols,rows,square_mm\n");
    for k in 1..=3 {
        let f = format!("photo-{k}.png");
        let persp = format!("0,0 {},40  640,0 560,{}  0,512 20,490  640,512 630,{}", 40 + k * 10, 10 * k, 400 + k * 20);
        let rot = (k * 30).to_string();
        let (from, to) = (src.join(format!("plate-0{k}.png")), set.join(&f));
        let (from, to) = (from.display().to_string(), to.display().to_string());
        convert(&[
            "-seed",
            &k.to_string(),
            &from,
            "-resize",
            "640x512!",
            "-virtual-pixel",
            "white",
            "-distort",
            "Perspective",
            &persp,
            "(",
            "-size",
            "640x512",
            "gradient:gray99-gray40",
            "-rotate",
            &rot,
            "-resize",
            "640x512!",
            ")",
            "-compose",
            "multiply",
            "-composite",
            "-blur",
            "0x0.6",
            "-attenuate",
            "1.0",
            "+noise",
            "Gaussian",
            "-depth",
            "8",
            "-type",
            "Grayscale",
            &to,
        ]);
        targets.push_str(&format!("{f},13,9,2.5\n"));
    }
    // Inner corners where targets.csv wants squares: the search is for 11 × 7, the board has 12 × 8.
    std::fs::copy(src.join("plate-04.png"), set.join("counted-wrong.png")).unwrap();
    targets.push_str("counted-wrong.png,12,8,2.5\n");
    std::fs::write(set.join("targets.csv"), targets).unwrap();

    // The plane model keeps the plate in the measurement plane: at the default bounds every
    // slanted photograph is refused by name and no lens file is written.
    let lens_file = dir.path().join("l.toml");
    let (code, out, err) = run(cubeqc().args(["lens", "fit"]).arg(&set).arg("--out").arg(&lens_file));
    assert_eq!(code, Some(1), "{out}{err}");
    for k in 1..=3 {
        assert!(err.contains(&format!("photo-{k}.png (the plate is tilted ")), "{err}");
    }
    assert!(err.contains("out of the measurement plane (limit 12°): lay it flat at the imaging point"), "{err}");
    assert!(!lens_file.exists(), "a lens file was written");

    // With the bounds opened (`[lens]` of the analysis file) the boards are still found, the
    // second detector finding what the first misses, and a fit above max_rms_px is refused.
    let mut analysis = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/analysis.toml")).unwrap();
    analysis = analysis.replace("max_tilt_deg = 12.0", "max_tilt_deg = 30.0");
    let open = dir.path().join("analysis.toml");
    std::fs::write(&open, analysis).unwrap();
    let fit = |max_rms: &str| {
        run(cubeqc()
            .args(["lens", "fit"])
            .arg(&set)
            .arg("--out")
            .arg(&lens_file)
            .arg("--analysis")
            .arg(&open)
            .args(["--max-rms-px", max_rms]))
    };
    let (code, out, err) = fit("0.01");
    assert_eq!(code, Some(1), "{out}{err}");
    assert!(err.contains("exceeds max_rms_px 0.01 px") && err.contains("no lens file written"), "{err}");
    assert!(!lens_file.exists(), "a lens file was written above max_rms_px");
    let (code, out, err) = fit("1000");
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains(" px on 3 images"), "every photograph used: {out}{err}");
    let by_sb: usize = out
        .split(" only by findChessboardCornersSB")
        .next()
        .and_then(|t| t.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{out}"));
    assert!(by_sb >= 1, "at least one board only the second detector finds: {out}");
    assert!(
        err.contains("refused counted-wrong.png: a board of 12 × 8 inner corners, not 11 × 7: targets.csv counts squares, 13 × 9"),
        "{err}"
    );
}

/// A station configuration whose camera `camera` is a fake device (the others simulated), in `dir`.
fn fake_camera_config(dir: &Path, camera: usize) -> std::path::PathBuf {
    let mut cfg =
        cubeqc::station::StationConfig::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/station.toml")))
            .unwrap();
    let scenario = dir.join(format!("cam{camera}.toml"));
    std::fs::write(&scenario, format!("by_path = \"pci-0000:00:14.0-usb-0:{camera}.1:1.0-video-index0\"\n")).unwrap();
    cfg.cameras.sources[camera - 1].source = format!("fake:{}", scenario.display());
    // The ELP's automatic exposure off, as the shipped configuration's hardware block sets it.
    cfg.cameras.sources[camera - 1].controls =
        [("auto_exposure".to_string(), 1), ("exposure_time_absolute".to_string(), 156)].into();
    let path = dir.join("station.toml");
    std::fs::write(&path, toml::to_string(&cfg).unwrap()).unwrap();
    path
}

#[test]
fn lens_capture_checks_each_image_and_lens_fit_takes_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let config = fake_camera_config(dir.path(), 3);
    let plates = dir.path().join("plates");
    // The simulated hand puts the plate half out of the field at its second placement.
    let (code, out, err) = run(cubeqc()
        .args(["lens", "capture", "--camera", "3", "--count", "4", "--sim-miss", "2", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&plates));
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("placement 2: not kept, cut off: the board runs over the frame's right"), "{out}");
    assert!(out.ends_with("(5 placements)\n") && out.contains("lens capture: 4 of 4 images kept"), "{out}");
    // 13 × 9 squares: 12 × 8 = 96 inner corners in each image kept.
    assert_eq!(out.matches(": 96 corners (findChessboard").count(), 4, "{out}");
    let rows = rows(&plates.join("targets.csv"));
    assert_eq!(rows.len(), 4);
    assert!(rows.iter().all(|r| r["cols"] == "13" && r["rows"] == "9"), "{rows:?}");

    let (code, out, err) = run(cubeqc().args(["lens", "fit"]).arg(&plates).arg("--out").arg(dir.path().join("l.toml")));
    assert_eq!(code, Some(0), "{out}{err}");
    // The simulated camera's scale: 15 µm/px (config/sim.toml), an ideal lens.
    let um: f64 = out.split("scale ").nth(1).and_then(|t| t.split(' ').next()).and_then(|v| v.parse().ok()).unwrap();
    assert!((um - 15.0).abs() < 0.01, "{out}");
}

/// Photographs with no chessboard in them: a grid of 7 × 5 dots (which the sector detector's
/// search for any board takes for corners) and an empty grey frame, made by ImageMagick.
#[test]
fn a_circle_grid_and_an_empty_frame_are_no_chessboard() {
    let dir = tempfile::tempdir().unwrap();
    let mut draw = String::new();
    for r in 0..5 {
        for c in 0..7 {
            let (x, y) = (120 + c * 60, 120 + r * 60);
            draw.push_str(&format!(" circle {x},{y} {},{y}", x + 18));
        }
    }
    let (circles, empty) = (dir.path().join("circles.png"), dir.path().join("empty.png"));
    let shown = |p: &Path| p.display().to_string();
    convert(&["-size", "640x480", "xc:white", "-fill", "black", "-draw", &draw, "-blur", "0x1", &shown(&circles)]);
    // Seeded: unseeded noise is another image each run (and one of them in a clean CI run had a
    // 3 × 3 corner pattern findChessboardCornersSB took for a board cut off at the border).
    convert(&[
        "-seed",
        "1",
        "-size",
        "640x480",
        "xc:gray50",
        "+noise",
        "Gaussian",
        "-type",
        "Grayscale",
        &shown(&empty),
    ]);
    std::fs::write(
        dir.path().join("targets.csv"),
        "file,cols,rows,square_mm\ncircles.png,10,7,25\nempty.png,10,7,25\n",
    )
    .unwrap();
    let (code, out, err) =
        run(cubeqc().args(["lens", "fit"]).arg(dir.path()).arg("--out").arg(dir.path().join("l.toml")));
    assert_eq!(code, Some(1), "{out}{err}");
    assert!(err.contains("circles.png (no chessboard found: "), "{err}");
    assert!(err.contains("empty.png (no chessboard found: ") || err.contains("empty.png (blank: "), "{err}");
    assert!(!err.contains("only part of the board") && !err.contains("cut off"), "{err}");
}

/// OpenCV's own sample photographs (tests/data/opencv-left): every board is found (OpenCV's
/// calibration sample finds all twelve), each view tilted out of the measurement plane is refused
/// by name with its tilt, and no lens file is written — with the tilt bound opened, the plane
/// model's fit exceeds max_rms_px and is refused too.
#[test]
fn lens_fit_on_opencvs_sample_photographs_finds_every_board_and_writes_no_bad_lens_file() {
    let set = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/opencv-left");
    let dir = tempfile::tempdir().unwrap();
    let lens_file = dir.path().join("l.toml");
    let (code, out, err) = run(cubeqc().args(["lens", "fit"]).arg(&set).arg("--out").arg(&lens_file));
    assert_eq!(code, Some(1), "{out}{err}");
    let names: Vec<String> =
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13].iter().map(|k| format!("left{k:02}.jpg")).collect();
    for name in &names {
        let said = err.split(&format!("{name} (")).nth(1).unwrap_or_else(|| panic!("{name} not named: {err}"));
        let tilt: f64 = said
            .strip_prefix("the plate is tilted ")
            .and_then(|t| t.split('°').next())
            .and_then(|t| t.parse().ok())
            .unwrap_or_else(|| panic!("{name}: not refused for its tilt: {said}"));
        // The photographs are held at an angle: the plate model measures every one beyond 12°.
        assert!((12.0..60.0).contains(&tilt), "{name}: {tilt}°");
    }
    for wrong in ["no chessboard found", "cut off", "part of the board", "blurred"] {
        assert!(!err.contains(wrong), "a board OpenCV finds was missed ({wrong}): {err}");
    }
    assert!(!lens_file.exists(), "a lens file was written from tilted views");

    // The tilt bound opened: all twelve boards go into the fit, whose rms is far above
    // max_rms_px (a plane cannot model tilted views), and nothing is written.
    let analysis = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/analysis.toml")).unwrap();
    let open = dir.path().join("analysis.toml");
    std::fs::write(&open, analysis.replace("max_tilt_deg = 12.0", "max_tilt_deg = 60.0")).unwrap();
    let (code, out, err) =
        run(cubeqc().args(["lens", "fit"]).arg(&set).arg("--out").arg(&lens_file).arg("--analysis").arg(&open));
    assert_eq!(code, Some(1), "{out}{err}");
    let rms: f64 = err
        .split("reprojection rms ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("{err}"));
    assert!(rms > 1.0 && err.contains("exceeds max_rms_px 1.00 px"), "{err}");
    assert!(err.contains("no lens file written"), "{err}");
    assert!(!lens_file.exists(), "a lens file was written above max_rms_px");
}
