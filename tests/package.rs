//! The Debian package: built with `cargo deb` from this build's binary, unpacked into a throwaway
//! root, and the station run from that root as the systemd unit would run it (from /etc/cubeqc,
//! with the installed configuration, calibration and simulated board). Needs cargo-deb, dpkg-deb
//! and readelf (`bash setup.sh test` installs them).
//!
//! The package of a release is built with `bash setup.sh package` (release profile); this test
//! packages the binary the test build already has, so that it costs seconds, not a second build.

use std::path::{Path, PathBuf};
use std::process::Command;

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{cmd:?} failed: {text}");
    text
}

/// Builds the package into `dir` and returns its path.
fn build_package(dir: &Path) -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let exe = Path::new(env!("CARGO_BIN_EXE_cubeqc"));
    let mut cmd = Command::new(cargo);
    cmd.current_dir(manifest).args(["deb", "--no-build", "--profile", "dev", "--fast", "--strip", "--output"]).arg(dir);
    // The binary under test, wherever the build folder is.
    if let Some(target) = exe.parent().and_then(Path::parent) {
        cmd.env("CARGO_TARGET_DIR", target);
    }
    let text = run(&mut cmd);
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "deb"))
        .unwrap_or_else(|| panic!("no .deb written: {text}"))
}

#[test]
fn the_package_installs_the_station_and_it_runs_from_etc_cubeqc() {
    let dir = tempfile::tempdir().unwrap();
    let deb = build_package(&dir.path().join("out"));
    let root = dir.path().join("root");
    run(Command::new("dpkg-deb").arg("-x").arg(&deb).arg(&root));

    // What the package holds.
    for file in [
        "usr/bin/cubeqc",
        "usr/bin/cubeqc-simboard",
        "etc/cubeqc/config/station.toml",
        "etc/cubeqc/config/analysis.toml",
        "etc/cubeqc/config/criteria.toml",
        "etc/cubeqc/config/sim.toml",
        "etc/cubeqc/calibration/sim-station-1.toml",
        "usr/share/applications/cubeqc.desktop",
        "usr/share/doc/cubeqc/README.md",
    ] {
        assert!(root.join(file).is_file(), "{file} is not in the package");
    }
    let unit = ["usr/lib/systemd/system/cubeqc.service", "lib/systemd/system/cubeqc.service"]
        .iter()
        .map(|u| root.join(u))
        .find(|p| p.is_file())
        .expect("the systemd unit is in the package");
    // The configuration is the administrator's: dpkg keeps local changes on an upgrade.
    let conffiles = run(Command::new("dpkg-deb").arg("-I").arg(&deb).arg("conffiles"));
    for f in ["station.toml", "analysis.toml", "criteria.toml", "sim.toml"] {
        assert!(conffiles.contains(&format!("/etc/cubeqc/config/{f}")), "{f} not a conffile: {conffiles}");
    }
    let depends = run(Command::new("dpkg-deb").args(["-f"]).arg(&deb).arg("Depends"));
    assert!(depends.contains("libopencv-core"), "the OpenCV libraries it links: {depends}");
    // Stripped: no line tables in the installed binary.
    let sections = run(Command::new("readelf").arg("-S").arg(root.join("usr/bin/cubeqc")));
    assert!(!sections.contains(".debug_line"), "the installed binary is not stripped");

    // The unit runs the installed binary from /etc/cubeqc on the installed configuration.
    let unit_text = std::fs::read_to_string(&unit).unwrap();
    let value = |key: &str| {
        unit_text
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{key}=")))
            .unwrap_or_else(|| panic!("no {key} in the unit"))
            .to_string()
    };
    assert_eq!(value("WorkingDirectory"), "/etc/cubeqc");
    let exec = value("ExecStart");
    let mut words = exec.split_whitespace();
    assert_eq!(words.next(), Some("/usr/bin/cubeqc"));
    assert_eq!(words.next(), Some("service"));
    let config = exec.split_whitespace().skip_while(|w| *w != "--config").nth(1).expect("--config in ExecStart");
    let etc = root.join("etc/cubeqc");
    assert!(etc.join(config).is_file(), "{config} under /etc/cubeqc");
    let desktop = std::fs::read_to_string(root.join("usr/share/applications/cubeqc.desktop")).unwrap();
    assert!(desktop.contains("cd /etc/cubeqc && exec /usr/bin/cubeqc gui --config config/station.toml"), "{desktop}");
    // One record for the station: the window opens the database the service writes.
    let arg = |text: &str, key: &str| {
        text.split_whitespace().skip_while(|w| *w != key).nth(1).map(|w| w.trim_end_matches('\'').to_string())
    };
    assert_eq!(arg(&exec, "--db").as_deref(), Some("/var/lib/cubeqc/station.sqlite"), "{exec}");
    assert_eq!(arg(&desktop, "--db"), arg(&exec, "--db"), "the window's record is the service's: {desktop}");
    assert_eq!(arg(&desktop, "--images"), arg(&exec, "--images"), "{desktop}");
    // The service runs as the station's system user, and a configuration that cannot run is not
    // restarted for ever.
    assert_eq!(value("User"), "cubeqc");
    assert_eq!(value("SupplementaryGroups"), "dialout video");
    assert_eq!(value("RestartPreventExitStatus"), "78");
    let control = dir.path().join("control");
    run(Command::new("dpkg-deb").arg("-e").arg(&deb).arg(&control));
    let postinst = std::fs::read_to_string(control.join("postinst")).expect("a postinst script");
    run(Command::new("sh").arg("-n").arg(control.join("postinst")));
    assert!(postinst.contains("useradd --system --user-group") && postinst.contains(" cubeqc\n"), "{postinst}");
    assert!(
        postinst.contains("for group in dialout video") && postinst.contains("usermod --append --groups"),
        "{postinst}"
    );
    assert!(postinst.contains("install -d -o cubeqc -g cubeqc -m 2770 /var/lib/cubeqc"), "{postinst}");
    assert!(!postinst.contains("#DEBHELPER#"), "the systemd snippets were put in: {postinst}");
    // The installed configuration is simulated: the service refuses it with 78, naming the key.
    let refused = Command::new(root.join("usr/bin/cubeqc"))
        .current_dir(root.join("etc/cubeqc"))
        .args(["service", "--config", config, "--db"])
        .arg(dir.path().join("refused.sqlite"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(78), "{err}");
    assert!(err.contains("simulate = true") && err.contains("set simulate = false"), "{err}");

    // The installed station, run as the unit runs it (from /etc/cubeqc, the installed board found
    // next to the installed binary), screens cubes: nothing of the source tree is needed.
    let var = dir.path().join("var");
    let out = Command::new(root.join("usr/bin/cubeqc"))
        .current_dir(&etc)
        .env_remove("CUBEQC_SIMBOARD")
        .args(["run", "--sim", "--cubes", "4", "--speed", "8", "-q", "--config", config, "--db"])
        .arg(var.join("station.sqlite"))
        .arg("--images")
        .arg(var.join("images"))
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(0), "{text}");
    let summary = text.lines().rfind(|l| l.starts_with("run ")).unwrap_or_else(|| panic!("no summary: {text}"));
    assert!(summary.contains("4 cubes") && summary.ends_with("0 unaccounted"), "{summary}");
}
