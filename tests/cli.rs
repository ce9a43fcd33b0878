//! Integration tests that run the real `cubeqc` binary.

use std::path::Path;
use std::process::Command;

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

#[test]
fn help_lists_subcommands() {
    let out = cubeqc().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("simulate"), "{text}");
}

#[test]
fn unknown_option_is_a_usage_error() {
    let out = cubeqc().arg("--no-such-option").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--no-such-option"), "{err}");
}

#[test]
fn batch_options_without_batch_are_a_usage_error() {
    let out = cubeqc().args(["--out", "x"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--batch"));
}

#[test]
fn analyze_prints_a_measurement() {
    let dir = tempfile::tempdir().unwrap();
    let status = cubeqc().args(["simulate", "--cubes", "1", "--seed", "2", "--out"]).arg(dir.path()).status().unwrap();
    assert!(status.success());
    let out = cubeqc().arg("analyze").arg(dir.path().join("cube00001/face2.png")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let x = m["x_hole_mm"].as_f64().unwrap();
    assert!((x - 2.92).abs() < 0.4, "{m}");
    let out = cubeqc().arg("analyze").arg(dir.path().join("truth.csv")).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "an unreadable image is an unusable input");
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read"));
}

#[test]
fn bad_config_names_file_line_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[camera]\num_per_px = 15.0\nblur = 3\n").unwrap();
    let out = cubeqc()
        .args(["simulate", "--cubes", "1", "--out"])
        .arg(dir.path().join("o"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && err.contains("line 3") && err.contains("blur"), "{err}");
}

fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r.records().map(|rec| rec.unwrap().iter().map(String::from).collect()).collect();
    (header, rows)
}

#[test]
fn simulate_writes_the_batch_layout_with_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("set");
    let status = cubeqc()
        .args(["simulate", "--cubes", "3", "--seed", "11", "--jpeg", "90", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    for i in 1..=3 {
        for f in 1..=6 {
            let p = out.join(format!("cube{i:05}/face{f}.jpg"));
            assert!(p.is_file(), "missing {}", p.display());
        }
    }
    let img = image::open(out.join("cube00001/face1.jpg")).unwrap();
    assert_eq!((img.width(), img.height()), (3264, 2448));

    let (header, rows) = read_csv(&out.join("manifest.csv"));
    assert_eq!(header, ["cube_id", "face", "file", "camera", "platform", "orientation"]);
    assert_eq!(rows.len(), 18);
    for cube in rows.chunks(6) {
        let mut cams: Vec<u32> = cube.iter().map(|r| r[3].parse().unwrap()).collect();
        cams.sort();
        assert_eq!(cams, [1, 2, 3, 4, 5, 6], "each camera sees one face of each cube");
    }
    let (header, rows) = read_csv(&out.join("truth.csv"));
    assert_eq!(
        header,
        [
            "cube_id",
            "face",
            "file",
            "size_x_mm",
            "size_y_mm",
            "x_hole_mm",
            "y_hole_mm",
            "hole_d_mm",
            "tilt_deg",
            "bump",
            "dust"
        ]
    );
    assert_eq!(rows.len(), 18);
    for r in &rows {
        let v = |k: usize| r[k].parse::<f64>().unwrap();
        assert!((v(3) - 10.215).abs() < 0.15 && (v(4) - 10.215).abs() < 0.15);
        assert!((v(5) - 2.92).abs() < 0.4 && (v(6) - 2.92).abs() < 0.4);
        assert!(v(8).abs() <= 1.5);
    }
    assert!(out.join("cubes_truth.csv").is_file());
}

#[test]
fn simulate_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["a", "b"] {
        let status = cubeqc()
            .args(["simulate", "--cubes", "1", "--seed", "5", "--out"])
            .arg(dir.path().join(name))
            .status()
            .unwrap();
        assert!(status.success());
    }
    for f in ["cube00001/face3.png", "truth.csv", "manifest.csv"] {
        let a = std::fs::read(dir.path().join("a").join(f)).unwrap();
        let b = std::fs::read(dir.path().join("b").join(f)).unwrap();
        assert!(a == b, "{f} differs between runs with the same seed");
    }
}

#[test]
fn a_closed_pipe_ends_a_printing_command_quietly() {
    use std::os::unix::process::ExitStatusExt;
    // `cubeqc … | head -1` once head has gone: the reading end is closed before anything is printed.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let child = Command::new(env!("CARGO_BIN_EXE_cubeqc"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["cameras", "list"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    // Ended by SIGPIPE, as `ls | head -1` ends ls (status 141 in a shell).
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{:?} {stderr}", out.status);
}

/// `plate print` writes the chessboard at true scale: an SVG in mm whose squares measure what
/// the command says (checked on the file, with the numbers the user asked for), and a PDF.
#[test]
fn plate_print_writes_squares_of_their_stated_size() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("plate.svg");
    let out = cubeqc()
        .args(["plate", "print", "--cols", "11", "--rows", "8", "--square-mm", "4", "--out"])
        .arg(&svg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("11 x 8 squares of 4 mm, 10 x 7 inner corners") && said.contains("FILE,11,8,4"), "{said}");
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("width=\"") && text.contains("mm\" height=\""), "a page in mm");
    let squares = text
        .lines()
        .filter(|l| l.starts_with("<rect") && l.contains("#000000") && l.contains("width=\"4\" height=\"4\""))
        .count();
    assert_eq!(squares, 44, "11 × 8 squares, half of them black");
    let pdf = dir.path().join("plate.pdf");
    let out = cubeqc().args(["plate", "print", "--out"]).arg(&pdf).output().unwrap();
    assert!(out.status.success());
    assert!(std::fs::read(&pdf).unwrap().starts_with(b"%PDF-1.4"));
    let out = cubeqc().args(["plate", "print", "--out"]).arg(dir.path().join("plate.png")).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "a usage error names the file: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn board_check_passes_on_the_simulated_board_and_names_a_missing_port() {
    let out = cubeqc().args(["board", "check", "--sim", "--speed", "1.5"]).output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    assert!(said.ends_with("board check: 10 of 10 passed\n"), "{said}");
    // The firmware's protocol, the driver's steps per stored operation (250 per 45°, 125 per
    // 22.5° at 2000 per revolution) and a stop before the end of the move.
    assert!(said.contains("protocol 3"), "{said}");
    assert!(said.contains("operation 0: 250 steps") && said.contains("operation 1: 125 steps"), "{said}");
    let stopped: u64 = said
        .split("driver stopped after ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{said}"));
    assert!(stopped > 0 && stopped < 250, "stopped within the move: {stopped} steps");
    assert!(
        said.contains("MOVE refused (error 12); closed: reported, MOVE refused (latched), RESET released it"),
        "{said}"
    );
    assert!(said.contains("RESET released the board's latch (set by POWERUP)"), "{said}");

    let out = cubeqc().args(["board", "check", "--port", "/dev/cubeqc-no-such-port"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("/dev/cubeqc-no-such-port"), "{err}");
}
