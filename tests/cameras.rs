//! Cameras through the binary with fake devices (`fake:SCENARIO.toml`): `cubeqc cameras check`
//! names each misbehaving camera and its cause, alone and in pairs; a swapped replug, two sources
//! on one device and a bus beyond its streams are caught; `per_capture` streaming runs six cameras
//! on a bus limited to two; a run whose cameras hold queued frames measures none of them.
//! The expected texts are the product's own words, written out here by hand.

use cubeqc::station::StationConfig;
use std::path::{Path, PathBuf};
use std::process::Command;

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// The by-path link of the camera plugged into port `i` of the hub.
fn port(i: usize) -> String {
    format!("pci-0000:00:14.0-usb-0:{i}.1:1.0-video-index0")
}

/// Six fake cameras and a station configuration naming them.
struct Rig {
    dir: tempfile::TempDir,
    cfg: StationConfig,
}

impl Rig {
    /// Camera `i` is at port `i`, on bus 3-1 (cameras 1‥3) or 3-2, with `extra(i)` appended to its
    /// scenario; the configuration expects each at its port and sets the ELP's automatic modes off.
    fn new(extra: impl Fn(usize) -> String) -> Self {
        std::env::set_current_dir(env!("CARGO_MANIFEST_DIR")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = StationConfig::load(Path::new("config/station.toml")).unwrap();
        cfg.sim.speed = 4.0;
        for i in 1..=6 {
            let bus = if i <= 3 { "3-1" } else { "3-2" };
            let text = format!("by_path = \"{}\"\nserial = \"ELP000{i}\"\nbus = \"{bus}\"\n{}\n", port(i), extra(i));
            let path = dir.path().join(format!("cam{i}.toml"));
            std::fs::write(&path, text).unwrap();
            let src = &mut cfg.cameras.sources[i - 1];
            src.source = format!("fake:{}", path.display());
            src.expect_path = Some(port(i));
            src.controls = [
                ("auto_exposure", 1),
                ("exposure_time_absolute", 150),
                ("white_balance_automatic", 0),
                ("white_balance_temperature", 4600),
                ("sharpness", 0),
            ]
            .into_iter()
            .map(|(n, v)| (n.to_string(), v))
            .collect();
        }
        Self { dir, cfg }
    }

    fn scenario(&self, i: usize) -> PathBuf {
        self.dir.path().join(format!("cam{i}.toml"))
    }

    fn write(&self) -> PathBuf {
        let path = self.dir.path().join("station.toml");
        std::fs::write(&path, toml::to_string(&self.cfg).unwrap()).unwrap();
        path
    }

    /// `cubeqc cameras check`: its lines and exit code.
    fn check(&self) -> (Vec<String>, i32) {
        let out = cubeqc().args(["cameras", "check", "--config"]).arg(self.write()).output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(out.stderr.is_empty() || out.status.code() != Some(2), "{}", String::from_utf8_lossy(&out.stderr));
        (stdout.lines().map(str::to_string).collect(), out.status.code().unwrap_or(-1))
    }

    /// A copy of the station's calibration in use, stamped by `cameras check --stamp`; its path
    /// and what check printed.
    fn stamped_calibration(&mut self) -> (PathBuf, String) {
        let calibration = self.dir.path().join("calibration.toml");
        std::fs::copy("calibration/sim-station-1.toml", &calibration).unwrap();
        self.cfg.analysis.calibration = calibration.clone();
        let out = cubeqc()
            .args(["cameras", "check", "--config"])
            .arg(self.write())
            .arg("--stamp")
            .arg(&calibration)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
        (calibration, String::from_utf8_lossy(&out.stdout).to_string())
    }

    fn run(&self, cubes: usize) -> (String, i32) {
        let db = self.dir.path().join("station.sqlite");
        let out = cubeqc()
            .args(["run", "--sim", "--cubes", &cubes.to_string(), "--speed", "4", "--config"])
            .arg(self.write())
            .arg("--db")
            .arg(&db)
            .arg("--images")
            .arg(self.dir.path().join("images"))
            .output()
            .unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        (text, out.status.code().unwrap_or(-1))
    }
}

fn line(lines: &[String], camera: usize) -> &str {
    let prefix = format!("camera {camera}: ");
    lines.iter().find(|l| l.starts_with(&prefix)).unwrap_or_else(|| panic!("no line for camera {camera}: {lines:#?}"))
}

fn assert_fails(lines: &[String], camera: usize, cause: &str) {
    let l = line(lines, camera);
    assert!(
        l.starts_with(&format!("camera {camera}: FAIL ")) && l.contains(cause),
        "camera {camera}: expected `{cause}` in `{l}`"
    );
}

fn assert_ready(lines: &[String], camera: usize) {
    let l = line(lines, camera);
    assert!(l.starts_with(&format!("camera {camera}: ready ")), "{l}");
}

#[test]
fn six_good_cameras_are_ready_and_three_bad_ones_are_named_with_their_causes() {
    let rig = Rig::new(|_| String::new());
    let (lines, code) = rig.check();
    for c in 1..=6 {
        assert_ready(&lines, c);
        assert!(
            line(&lines, c).contains(&port(c)) && line(&lines, c).contains("MJPG 3264×2448 at 15 fps"),
            "{lines:#?}"
        );
    }
    assert_eq!(lines.last().map(String::as_str), Some("cameras: 6 of 6 ready"));
    assert_eq!(code, 0);

    // Camera 2 drops its exposure write, camera 3 falls back to 1600 × 1200, camera 5's port
    // holds camera 6 (its scenario says so).
    let rig = Rig::new(|i| match i {
        2 => "ignores = [\"exposure_time_absolute\"]".into(),
        3 => "delivers = \"MJPG 1600x1200 30\"".into(),
        _ => String::new(),
    });
    let text = std::fs::read_to_string(rig.scenario(5)).unwrap().replace(&port(5), &port(6));
    std::fs::write(rig.scenario(5), text).unwrap();
    let (lines, code) = rig.check();
    // The fake's exposure stays at its power-up value, 156 (100 µs units).
    assert_fails(&lines, 2, "control exposure_time_absolute: asked 150, got 156");
    assert_fails(&lines, 3, "mode: asked MJPG 3264×2448 at 15 fps, the camera delivers MJPG 1600×1200 at 30 fps");
    assert_fails(&lines, 5, &format!("identity: expected path {}, this device is at {}", port(5), port(6)));
    for c in [1, 4, 6] {
        assert_ready(&lines, c);
    }
    assert_eq!(lines.last().map(String::as_str), Some("cameras: 3 of 6 ready"));
    assert_eq!(code, 1);
}

#[test]
fn each_misbehaviour_alone_gives_its_named_refusal() {
    let rig = Rig::new(|i| match i {
        1 => "capture = false".into(),
        2 => "clamps = { exposure_time_absolute = [1, 100] }".into(),
        // A camera that reads its controls back live (not through uvcvideo's cache).
        3 => "auto_exposure_after_streamon = true\nreadback = \"live\"".into(),
        4 => "frozen_timestamps = true".into(),
        5 => "formats = [\"MJPG 1600x1200 30\", \"YUYV 640x480 30\"]".into(),
        _ => String::new(),
    });
    let mut rig = rig;
    rig.cfg.cameras.sources[5].controls.insert("focus_absolute".into(), 3);
    let (lines, code) = rig.check();
    assert_fails(&lines, 1, "is not a video-capture node");
    assert_fails(&lines, 2, "control exposure_time_absolute: asked 150, got 100");
    assert_fails(&lines, 3, "control auto_exposure: asked 1, got 3 after streaming started");
    assert_fails(&lines, 4, "frame timestamps do not advance");
    assert_fails(&lines, 5, "the camera delivers MJPG 1600×1200");
    // The list the device offers, in its own names.
    assert_fails(&lines, 6, "no control `focus_absolute`; this camera offers: auto_exposure, backlight_compensation");
    assert_eq!(lines.last().map(String::as_str), Some("cameras: 0 of 6 ready"));
    assert_eq!(code, 1);

    // A serial other than the one expected, a scenario key the format does not have.
    let mut rig = Rig::new(|i| if i == 2 { "queued_frame = 3".into() } else { String::new() });
    rig.cfg.cameras.sources[0].expect_serial = Some("ELP0009".into());
    let (lines, _) = rig.check();
    assert_fails(&lines, 1, "identity: expected serial ELP0009, this device has ELP0001");
    assert_fails(&lines, 2, "unknown field `queued_frame`");
    assert_eq!(lines.last().map(String::as_str), Some("cameras: 4 of 6 ready"));
}

#[test]
fn misbehaviours_in_pairs_give_the_first_cause_the_station_meets() {
    let rig = Rig::new(|i| match i {
        // Mode before controls.
        1 => "ignores = [\"exposure_time_absolute\"]\ndelivers = \"MJPG 1600x1200 30\"".into(),
        // Controls read back before streaming starts.
        2 => "clamps = { exposure_time_absolute = [1, 100] }\nauto_exposure_after_streamon = true\nreadback = \"live\""
            .into(),
        // Queued frames do not hide timestamps that never advance.
        3 => "queued_frames = 3\nfrozen_timestamps = true".into(),
        // A metadata node is refused before its path is compared.
        4 => "capture = false\nby_id = \"usb-ELP_HD_USB_Camera-video-index1\"".into(),
        _ => String::new(),
    });
    let (lines, code) = rig.check();
    assert_fails(&lines, 1, "the camera delivers MJPG 1600×1200");
    assert_fails(&lines, 2, "control exposure_time_absolute: asked 150, got 100");
    assert_fails(&lines, 3, "frame timestamps do not advance");
    assert_fails(&lines, 4, "is not a video-capture node");
    assert_ready(&lines, 5);
    assert_ready(&lines, 6);
    assert_eq!(code, 1);
}

#[test]
fn a_swapped_replug_and_two_sources_on_one_device_are_caught() {
    let rig = Rig::new(|_| String::new());
    // Cameras 1 and 2 were plugged into each other's ports.
    let (one, two) =
        (std::fs::read_to_string(rig.scenario(1)).unwrap(), std::fs::read_to_string(rig.scenario(2)).unwrap());
    std::fs::write(rig.scenario(1), one.replace(&port(1), &port(2))).unwrap();
    std::fs::write(rig.scenario(2), two.replace(&port(2), &port(1))).unwrap();
    let (lines, code) = rig.check();
    assert_fails(&lines, 1, &format!("expected path {}, this device is at {}", port(1), port(2)));
    assert_fails(&lines, 2, &format!("expected path {}, this device is at {}", port(2), port(1)));
    assert_eq!(code, 1);

    // Camera 4's source names camera 3's device, with no expected path to catch it.
    let mut rig = Rig::new(|_| String::new());
    rig.cfg.cameras.sources[3].source = rig.cfg.cameras.sources[2].source.clone();
    rig.cfg.cameras.sources[3].expect_path = None;
    let (lines, code) = rig.check();
    assert_ready(&lines, 3);
    assert_fails(&lines, 4, &format!("resolves to the same device as camera 3 ({})", port(3)));
    assert_eq!(code, 1);
}

#[test]
fn a_bus_beyond_its_streams_is_named_and_per_capture_streaming_shares_it() {
    // Six cameras below two cascaded hubs, 3-1.1 (cameras 1‥3) and 3-1.2 (cameras 4‥6), both on
    // hub 3-1 at the root port, whose link carries two 8 MP streams: the link is what they share,
    // not their own hubs (per hub the station would let four streams run at once). Every stream's
    // first frame is garbage.
    let mut rig = Rig::new(|i| {
        let hub = if i <= 3 { "3-1/3-1.1" } else { "3-1/3-1.2" };
        format!("hub = \"{hub}\"\nbus_streams_max = 2\nfirst_frame_bad = true")
    });
    let (lines, code) = rig.check();
    assert_ready(&lines, 1);
    assert_ready(&lines, 2);
    for c in 3..=6 {
        assert_fails(&lines, c, "USB bandwidth exhausted (stream refused), shares bus 3-1 with cameras 1, 2");
    }
    assert_eq!(code, 1);

    rig.cfg.cameras.streaming = cubeqc::hardware::camera::streamed::Streaming::PerCapture;
    rig.cfg.cameras.streams_per_bus = 2;
    let (lines, code) = rig.check();
    assert_eq!(lines.last().map(String::as_str), Some("cameras: 6 of 6 ready"), "{lines:#?}");
    assert_eq!(code, 0);
    // The first frame after each stream start is never measured: every verdict as the truth says.
    let (text, code) = rig.run(3);
    assert!(text.contains(", 0 exposed before the stop"), "{text}");
    assert!(text.contains("run 1: 3 cubes") && text.contains(" 0 unaccounted"), "{text}");
    assert!(text.contains("verdicts agree with the simulated truth for 3/3 cubes"), "{text}");
    assert_eq!(code, 0, "{text}");
}

/// `cameras: F frames measured, S stale frames discarded, M moving frames discarded, D damaged
/// frames skipped, E exposed before the stop (simulation truth)`.
fn cameras_line(text: &str) -> [u64; 5] {
    let l = text.lines().find(|l| l.starts_with("cameras: ")).unwrap_or_else(|| panic!("no cameras line: {text}"));
    assert!(l.ends_with(" exposed before the stop (simulation truth)"), "{l}");
    let n: Vec<u64> = l.split([' ', ',']).filter_map(|w| w.parse().ok()).collect();
    [n[0], n[1], n[2], n[3], n[4]]
}

/// The verdict of every cube of a run's database, by the simulated cube it was.
fn verdicts(db: &Path) -> std::collections::BTreeMap<String, Option<cubeqc::classify::Verdict>> {
    let db = cubeqc::station::db::Database::open_read_only(db).unwrap();
    db.cubes(None).unwrap().into_iter().map(|c| (c.tag.unwrap_or(c.label), c.verdict)).collect()
}

#[test]
fn cameras_that_stamp_the_first_packet_late_and_answer_from_a_cache_measure_only_frames_exposed_at_rest() {
    // uvcvideo's stamp: the first packet's arrival, 90 ms after the exposure; three buffers
    // filled while the stage turns; controls read back from the cache.
    let rig =
        Rig::new(|_| "stamp = \"first_packet\"\nstamp_lag_ms = 90\nqueued_frames = 3\nreadback = \"cached\"".into());
    let (text, code) = rig.run(20);
    assert_eq!(code, 0, "{text}");
    let [measured, stale, _moving, damaged, before] = cameras_line(&text);
    println!("{}", text.lines().find(|l| l.starts_with("cameras: ")).unwrap_or_default());
    assert_eq!(measured, 20 * 6, "{text}");
    assert!(stale >= 3 * measured, "the queued buffers are stale by their stamps: {text}");
    assert_eq!((damaged, before), (0, 0), "{text}");
    assert!(text.contains("run 1: 20 cubes") && text.contains(" 0 unaccounted"), "{text}");
    // The same cubes through the simulation's own cameras: the same verdicts.
    let fakes = verdicts(&rig.dir.path().join("station.sqlite"));
    let mut sim = Rig::new(|_| String::new());
    for s in sim.cfg.cameras.sources.iter_mut() {
        *s = cubeqc::hardware::camera::CameraSource::sim();
    }
    let (text, code) = sim.run(20);
    assert_eq!(code, 0, "{text}");
    assert_eq!(fakes, verdicts(&sim.dir.path().join("station.sqlite")));
}

#[test]
fn a_stamp_later_than_the_station_assumes_measures_no_frame_exposed_before_the_stop() {
    // A lag of 150 ms, 80 ms beyond what the station assumes without a measured latency, and no
    // queued buffers: when a capture starts within a frame of the stop, the frame being exposed
    // has a stamp after READY + settle, and only its image (displaced along the platform's path)
    // refuses it. How often that happens depends on when the capture starts; that no frame
    // exposed before the stop is measured does not (the exact case is the fake camera's unit
    // test `a_frame_exposed_over_the_end_of_the_move_…`, on a clock the test moves).
    let rig = Rig::new(|_| "stamp_lag_ms = 150".into());
    let (text, code) = rig.run(4);
    assert_eq!(code, 0, "{text}");
    println!("{}", text.lines().find(|l| l.starts_with("cameras: ")).unwrap_or_default());
    let [measured, _, _, _, before] = cameras_line(&text);
    assert_eq!(measured, 4 * 6, "{text}");
    assert_eq!(before, 0, "{text}");
}

#[test]
fn damaged_frames_are_skipped_and_counted_and_the_run_completes() {
    // Camera 2 truncates every 7th JPEG, camera 5 flags every 11th buffer in error (every
    // second of them empty).
    let rig = Rig::new(|i| match i {
        2 => "corrupt_every = 7".into(),
        5 => "error_every = 11".into(),
        _ => String::new(),
    });
    let (text, code) = rig.run(6);
    assert_eq!(code, 0, "{text}");
    let [measured, _, _, damaged, before] = cameras_line(&text);
    assert_eq!(measured, 6 * 6, "{text}");
    assert!(damaged > 0 && before == 0, "{text}");
    assert!(text.contains("run 1: 6 cubes") && text.contains(" 0 unaccounted"), "{text}");

    // A camera whose every frame is damaged faults after `max_damaged_in_row`.
    let mut rig = Rig::new(|i| if i == 3 { "error_every = 1".into() } else { String::new() });
    rig.cfg.cameras.max_damaged_in_row = 4;
    let (lines, code) = rig.check();
    assert_fails(&lines, 3, "4 damaged frames in a row (cameras.max_damaged_in_row), the last frame ");
    assert_eq!(code, 1);
}

#[test]
fn frames_queued_before_the_stop_are_discarded_never_measured() {
    let rig = Rig::new(|_| "queued_frames = 3".into());
    let (text, code) = rig.run(4);
    let [measured, discarded, _, _, before] = cameras_line(&text);
    // 4 cubes, 6 faces each.
    assert_eq!(measured, 24, "{text}");
    // Each capture finds at least the three buffers the driver filled while the stage turned.
    assert!(discarded >= 3 * measured, "{text}");
    assert_eq!(before, 0, "{text}");
    assert!(text.contains("run 1: 4 cubes") && text.contains(" 0 unaccounted"), "{text}");
    assert_eq!(code, 0, "{text}");
}

#[test]
fn a_camera_that_turns_automatic_exposure_back_on_stops_the_run_before_a_face_is_measured_with_it() {
    // Read back live, the control itself shows it.
    let mut rig = Rig::new(|i| {
        if i == 4 {
            "auto_exposure_after_streamon = true\nreadback = \"live\"".into()
        } else {
            String::new()
        }
    });
    rig.cfg.cameras.streaming = cubeqc::hardware::camera::streamed::Streaming::PerCapture;
    let (text, code) = rig.run(2);
    assert!(
        text.contains("camera settings: camera 4 (fake:")
            && text.contains("control auto_exposure: asked 1, got 3 after streaming started"),
        "{text}"
    );
    assert_ne!(code, 0, "{text}");
    let no_verdicts = |rig: &Rig| {
        let db = cubeqc::station::db::Database::open_read_only(&rig.dir.path().join("station.sqlite")).unwrap();
        for c in db.cubes(None).unwrap() {
            assert!(c.verdict.is_none(), "a cube was classified with camera 4's faces: {c:?}");
        }
    };
    no_verdicts(&rig);

    // Through uvcvideo's cache the control reads back 1 whatever the camera does: the image
    // level, stamped at commissioning, shows the camera's own exposure.
    let mut rig = Rig::new(|_| String::new());
    rig.stamped_calibration();
    let scenario = std::fs::read_to_string(rig.scenario(4)).unwrap() + "firmware_sets = { auto_exposure = 3 }\n";
    std::fs::write(rig.scenario(4), scenario).unwrap();
    let (text, code) = rig.run(2);
    assert!(
        text.contains("camera settings: camera 4 (fake:")
            && text.contains("image level moved from ")
            && text.contains("automatic exposure on again?"),
        "{text}"
    );
    assert!(!text.contains("control auto_exposure: asked 1, got 3"), "the cache answered 1: {text}");
    assert_ne!(code, 0, "{text}");
    no_verdicts(&rig);
}

#[test]
fn two_cameras_of_one_serial_plugged_into_each_others_cables_are_caught_by_their_views() {
    // Identical cameras: one serial, each at its port (the by-path links are right).
    let mut rig = Rig::new(|_| String::new());
    rig.stamped_calibration();
    for (i, sees) in [(2, 5), (5, 2)] {
        let text = std::fs::read_to_string(rig.scenario(i)).unwrap().replace(&format!("ELP000{i}"), "ELP0000");
        std::fs::write(rig.scenario(i), format!("{text}sees = {sees}\n")).unwrap();
    }
    let (lines, code) = rig.check();
    assert_fails(&lines, 2, "sees camera 5's view (score ");
    assert_fails(&lines, 5, "sees camera 2's view (score ");
    assert!(line(&lines, 2).ends_with("for its own): cables swapped?"), "{lines:#?}");
    for c in [1, 3, 4, 6] {
        assert_ready(&lines, c);
    }
    assert_eq!(code, 1);
    // A run's first cycle, with both imaging points empty, compares the views too: nothing is
    // measured through swapped cables.
    let (text, code) = rig.run(2);
    assert!(text.contains("camera settings: camera 2: sees camera 5's view (score "), "{text}");
    assert_ne!(code, 0, "{text}");
}

#[test]
fn a_clipped_face_sends_its_cube_to_reinspection_with_the_reason() {
    // Camera 1's light rises 5 % per frame: its frames clip within a few cubes.
    let rig = Rig::new(|i| if i == 1 { "exposure_drift_per_frame = 0.05".into() } else { String::new() });
    let (text, _) = rig.run(5);
    assert!(text.contains("clipped: ") && text.contains("% of the frame at full scale"), "{text}");
    let db = cubeqc::station::db::Database::open_read_only(&rig.dir.path().join("station.sqlite")).unwrap();
    let cubes = db.cubes(None).unwrap();
    let clipped: Vec<_> =
        cubes.iter().filter(|c| c.reasons.as_deref().is_some_and(|n| n.contains("clipped"))).collect();
    assert!(!clipped.is_empty(), "{cubes:#?}");
    for c in clipped {
        assert_ne!(c.verdict, Some(cubeqc::classify::Verdict::Acceptable), "{c:?}");
    }
}

#[test]
fn a_node_that_is_no_camera_is_refused_by_name() {
    let mut rig = Rig::new(|_| String::new());
    rig.cfg.cameras.sources[0].source = "/dev/null".into();
    let (lines, code) = rig.check();
    assert_fails(&lines, 1, "/dev/null is not a video-capture node (it does not answer VIDIOC_QUERYCAP");
    assert_eq!(code, 1);
}

#[test]
fn the_settings_travel_with_the_run_and_a_calibration_taken_with_other_settings_is_refused() {
    let mut rig = Rig::new(|_| String::new());
    let (calibration, stdout) = rig.stamped_calibration();
    let printed: Vec<String> = stdout
        .lines()
        .filter(|l| l.contains(": ready "))
        .map(|l| l.rsplit("settings ").next().unwrap().to_string())
        .collect();
    assert_eq!(printed.len(), 6);
    assert!(printed.iter().all(|h| h.len() == 12 && h.chars().all(|c| c.is_ascii_hexdigit())), "{printed:?}");
    let stamped = std::fs::read_to_string(&calibration).unwrap();
    assert!(stamped.contains("[camera_settings]") && stamped.contains(&format!("1 = \"{}\"", printed[0])), "{stamped}");

    rig.cfg.cameras.require_calibrated_settings = true;
    let (text, code) = rig.run(1);
    assert_eq!(code, 0, "{text}");
    let db = cubeqc::station::db::Database::open_read_only(&rig.dir.path().join("station.sqlite")).unwrap();
    let recorded: Vec<String> = db.run_camera_hashes(1).unwrap().into_iter().map(|(_, h)| h).collect();
    assert_eq!(recorded, printed, "the run records the settings check proved");
    drop(db);

    // Camera 2's exposure changed since the calibration: refused with both hashes.
    rig.cfg.cameras.sources[1].controls.insert("exposure_time_absolute".into(), 140);
    let (text, code) = rig.run(1);
    assert!(
        text.contains("camera 2: settings ")
            && text.contains(&format!("differ from those its calibration was taken with ({}", printed[1])),
        "{text}"
    );
    assert!(text.contains("(cameras.require_calibrated_settings)"), "{text}");
    assert_eq!(code, 2, "{text}");
}

#[test]
fn list_groups_the_nodes_by_bus_identify_names_the_covered_camera_and_focus_holds_the_best_width() {
    let rig = Rig::new(|i| if i == 5 { "covered_after_frames = 12".into() } else { String::new() });
    let out = cubeqc().args(["cameras", "list", "--config"]).arg(rig.write()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(text.contains("bus 3-1: 3 nodes") && text.contains("bus 3-2: 3 nodes"), "{text}");
    assert!(
        text.contains("captures; MJPG 3264×2448 at 15 fps") && text.contains(&format!("by-path {}", port(4))),
        "{text}"
    );

    let out =
        cubeqc().args(["cameras", "identify", "--timeout-s", "20", "--config"]).arg(rig.write()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(text.contains("camera 5 went dark") && text.contains(&port(5)), "{text}");
    assert_eq!(out.status.code(), Some(0));
    // Nobody covers a lens: nothing goes dark, exit 1.
    let rig = Rig::new(|_| String::new());
    let out = cubeqc().args(["cameras", "identify", "--timeout-s", "1", "--config"]).arg(rig.write()).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("no camera went dark within 1 s"));
    assert_eq!(out.status.code(), Some(1));

    let out = cubeqc().args(["cameras", "focus", "2", "--frames", "3", "--config"]).arg(rig.write()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let widths: Vec<(f64, f64)> = text
        .lines()
        .map(|l| {
            let n: Vec<f64> = l.split([' ', '(']).filter_map(|w| w.parse().ok()).collect();
            (n[0], n[1])
        })
        .collect();
    assert_eq!(widths.len(), 3, "{text}");
    let mut best = f64::INFINITY;
    for (w, b) in widths {
        best = best.min(w);
        // The simulated lens blurs its edges by about 1–3 px (sigma); the best is held.
        assert!((0.5..4.0).contains(&w) && (b - best).abs() < 0.006, "{text}");
    }
}

/// `cameras focus N --frames K --stamp CAL` writes camera N's focus band from its sharpest frame
/// and leaves every other stamp as `cameras check --stamp` wrote it; the station then measures
/// through that band.
#[test]
fn focus_stamps_the_cameras_focus_band_and_nothing_else() {
    let mut rig = Rig::new(|_| String::new());
    let (calibration, _) = rig.stamped_calibration();
    let before = cubeqc::calibration::Calibration::load(&calibration, None).unwrap().camera_stamps;
    let focus = |extra: &[&str]| {
        cubeqc()
            .args(["cameras", "focus", "2"])
            .args(extra)
            .arg("--config")
            .arg(rig.write())
            .arg("--stamp")
            .arg(&calibration)
            .output()
            .unwrap()
    };
    let refused = focus(&[]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--stamp needs --frames N"));
    let out = focus(&["--frames", "4"]);
    let said = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{said}{}", String::from_utf8_lossy(&out.stderr));
    let line = said.lines().last().unwrap();
    assert!(
        line.starts_with("camera 2: focus band ") && line.ends_with(&format!("stamped into {}", calibration.display())),
        "{line}"
    );
    let after = cubeqc::calibration::Calibration::load(&calibration, None).unwrap().camera_stamps;
    for c in ["1", "3", "4", "5", "6"] {
        assert_eq!(after[c], before[c], "camera {c}'s stamp unchanged");
    }
    let (two, was) = (&after["2"], &before["2"]);
    assert_eq!((&two.levels, &two.view, two.latency_ms), (&was.levels, &was.view, was.latency_ms));
    let [lo, hi] = two.edge_px.expect("a focus band");
    assert!(0.0 < lo && lo < hi, "{lo}‥{hi}");
    // The station's own captures of camera 2 lie inside the band focus stamped.
    let (text, code) = rig.run(3);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("run 1: 3 cubes") && text.contains(" 0 unaccounted"), "{text}");
}

#[test]
fn a_camera_whose_image_level_left_the_band_around_its_stamp_stops_the_station() {
    let mut rig = Rig::new(|_| String::new());
    let (calibration, _) = rig.stamped_calibration();
    let stamped = std::fs::read_to_string(&calibration).unwrap();
    assert!(stamped.contains("[camera_levels]") && stamped.contains("[camera_stamps.2]"), "{stamped}");
    // Camera 2's exposure is shortened by 30 % after the calibration: its faces are darker.
    rig.cfg.cameras.sources[1].controls.insert("exposure_time_absolute".into(), 110);
    let (text, code) = rig.run(3);
    assert!(text.contains("camera 2: settings "), "the changed settings are warned of: {text}");
    assert!(
        text.contains("camera settings: camera 2 (fake:") && text.contains("face image level moved from "),
        "{text}"
    );
    assert!(text.contains("(band ±25): automatic exposure on again?"), "{text}");
    assert_ne!(code, 0, "{text}");
}

#[test]
fn a_camera_unplugged_mid_run_is_reopened_at_its_port_when_it_returns_and_the_run_completes() {
    // Camera 4 is gone after 30 frames (ENODEV), about its tenth capture of 14, and back 2 s later
    // under a new node.
    let rig =
        Rig::new(|i| if i == 4 { "unplug_after_frames = 30\nreplug_after_ms = 2000".into() } else { String::new() });
    let (text, code) = rig.run(14);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("camera fault") || text.contains(": camera: "), "the unplug faults the station: {text}");
    assert!(text.contains(&format!("gone from {} (ENODEV: unplugged)", port(4))), "{text}");
    let back = format!("camera 4: back at {} (fake:", port(4));
    assert!(text.contains(&back) && text.contains("(video"), "{text}");
    assert!(text.contains("), proven"), "{text}");
    assert!(text.contains("run 1: 14 cubes") && text.contains(" 0 unaccounted"), "no restart, every cube: {text}");

    // EIO (the camera stopped answering) is the same fault; one that never returns stays one.
    let rig =
        Rig::new(|i| if i == 4 { "unplug_after_frames = 12\nunplug_error = \"eio\"".into() } else { String::new() });
    let (text, code) = rig.run(8);
    assert!(text.contains("(EIO: the camera stopped answering)"), "{text}");
    assert_ne!(code, 0, "{text}");
}

#[test]
fn latency_is_measured_with_the_boards_led_and_written_into_the_calibration() {
    // Cameras 1 and 2 stamp their first packet 40 and 90 ms after their exposures.
    let mut rig = Rig::new(|i| match i {
        1 => "stamp_lag_ms = 40".into(),
        2 => "stamp_lag_ms = 90".into(),
        _ => String::new(),
    });
    let calibration = rig.dir.path().join("calibration.toml");
    std::fs::copy("calibration/sim-station-1.toml", &calibration).unwrap();
    rig.cfg.analysis.calibration = calibration.clone();
    for i in 3..=6 {
        rig.cfg.cameras.sources[i - 1] = cubeqc::hardware::camera::CameraSource::sim();
    }
    let out = cubeqc().args(["cameras", "latency", "--flashes", "40", "--config"]).arg(rig.write()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{text}{}", String::from_utf8_lossy(&out.stderr));
    let latency = |camera: usize| -> f64 {
        let l = line(&text.lines().map(str::to_string).collect::<Vec<_>>(), camera).to_string();
        assert!(l.contains(" ms (± ") && l.contains(" flashes), exposure 15.0 ms"), "{l}");
        l.split_whitespace().nth(3).unwrap().parse().unwrap()
    };
    let (l1, l2) = (latency(1), latency(2));
    println!("{text}");
    // The configured exposure is 150 (15 ms): the latency is the exposure plus the lag.
    assert!((l2 - l1 - 50.0).abs() <= 5.0, "{l1} and {l2} ms differ by {} ms, not 50", l2 - l1);
    assert!((l1 - 55.0).abs() <= 10.0, "{l1}");
    let cal = cubeqc::calibration::Calibration::load(&calibration, None).unwrap();
    for (c, l) in [(1, l1), (2, l2)] {
        let st = &cal.camera_stamps[&c.to_string()];
        assert!((st.latency_ms.unwrap() - l).abs() < 0.6, "{st:?}");
        assert_eq!(st.latency_settings.as_ref().map(String::len), Some(12));
    }
}

/// A JPEG without its Huffman tables (`DHT` segments removed), as UVC cameras send MJPG.
fn without_dht(jpeg: &[u8]) -> Vec<u8> {
    let mut out = jpeg[..2].to_vec();
    let mut i = 2;
    while i + 4 <= jpeg.len() {
        assert_eq!(jpeg[i], 0xFF, "a marker at byte {i}");
        let marker = jpeg[i + 1];
        if marker == 0xDA {
            // Start of scan: the entropy-coded data and the end follow.
            out.extend_from_slice(&jpeg[i..]);
            return out;
        }
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        if marker != 0xC4 {
            out.extend_from_slice(&jpeg[i..i + 2 + len]);
        }
        i += 2 + len;
    }
    panic!("no start of scan");
}

#[test]
fn mjpg_frames_without_huffman_tables_decode_in_422_and_420() {
    // A colour test picture: a bright square on a dark platform with a hole, as a camera sees it.
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (320usize, 240usize);
    let mut ppm = format!("P6\n{w} {h}\n255\n").into_bytes();
    let mut luma = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let inside = (80..240).contains(&x) && (40..200).contains(&y);
            let hole = (x as i64 - 160).pow(2) + (y as i64 - 120).pow(2) < 400;
            let (r, g, b) = if inside && !hole { (200u8, 190u8, 170u8) } else { (14, 12, 12) };
            ppm.extend_from_slice(&[r, g, b]);
            luma.push(0.299 * r as f64 + 0.587 * g as f64 + 0.114 * b as f64);
        }
    }
    let src = dir.path().join("face.ppm");
    std::fs::write(&src, &ppm).unwrap();
    for (name, factor) in [("4:2:2", "2x1"), ("4:2:0", "2x2")] {
        let jpg = dir.path().join(format!("face-{factor}.jpg"));
        // ImageMagick's encoder is libjpeg: baseline, the standard Huffman tables (UVC cameras use
        // them and leave them out of the stream).
        let status = Command::new("convert")
            .arg(&src)
            .args(["-sampling-factor", factor, "-quality", "92", "-define", "jpeg:optimize-coding=false"])
            .arg(&jpg)
            .status()
            .expect("ImageMagick's convert (setup.sh installs imagemagick)");
        assert!(status.success());
        let full = std::fs::read(&jpg).unwrap();
        let bare = without_dht(&full);
        assert!(bare.len() < full.len() && !bare.windows(2).any(|p| p == [0xFF, 0xC4]), "{name}: DHT left in");
        let frame = cubeqc::codec::decode_jpeg_gray(&bare, "mjpg", &Default::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((frame.width(), frame.height()), (w, h));
        let got = frame.as_gray8().unwrap();
        let worst = got.iter().zip(&luma).map(|(&g, &l)| (g as f64 - l).abs()).fold(0.0, f64::max);
        let mean = got.iter().zip(&luma).map(|(&g, &l)| (g as f64 - l).abs()).sum::<f64>() / luma.len() as f64;
        // Quality 92: the luma within a few grey levels (the worst at the square's edges).
        assert!(mean < 2.0 && worst < 40.0, "{name}: mean error {mean:.2}, worst {worst:.0}");
    }
}
