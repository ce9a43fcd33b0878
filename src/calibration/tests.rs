use super::*;

#[test]
fn reference_values_are_checked_with_the_line_that_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("ref.csv");
    let head = "cube_id,face,x_hole_mm,y_hole_mm,size_x_mm,size_y_mm\n";
    let face = |k: u8| format!("ref1,{k},2.93,2.91,10.21,10.22\n");
    let all: String = (1..=6).map(face).collect();
    std::fs::write(&f, format!("{head}{all}")).unwrap();
    let v = load_reference_values(&f).unwrap();
    assert_eq!((v.cube_id.as_str(), v.known_mm.len(), v.known_mm[&3]), ("ref1", 6, [2.93, 2.91, 10.21, 10.22]));
    assert_eq!(v.sha256.len(), 64);
    let cases = [
        ((1..=5).map(face).collect::<String>(), "face 6 of cube ref1 is missing"),
        (all.replace("ref1,4,2.93", "ref1,4,2.9x3"), "line 5: x_hole_mm = \"2.9x3\" is not a number"),
        (all.replace("ref1,2,", "ref2,2,"), "line 3: cube ref2, but the file is for cube ref1"),
        (
            all.replace("ref1,5,2.93,2.91,10.21", "ref1,5,2.93,2.91,12.21"),
            "line 6: size_x_mm = 12.21 mm is not plausible",
        ),
        (format!("{all}{}", face(2)), "line 8: face 2 is given twice"),
        (all.replace("ref1,6,", "ref1,7,"), "line 7: face \"7\" is not a die label 1–6"),
    ];
    for (body, want) in cases {
        std::fs::write(&f, format!("{head}{body}")).unwrap();
        let e = load_reference_values(&f).unwrap_err().to_string();
        assert!(e.contains("ref.csv") && e.contains(want), "{want}: {e}");
    }
    std::fs::write(&f, format!("cube,face,x,y,sx,sy\n{all}")).unwrap();
    assert!(load_reference_values(&f).unwrap_err().to_string().contains("the header must be"));
}

#[test]
fn line_fit_recovers_slope_and_intercept() {
    let pts: Vec<(f64, f64)> = (0..40)
        .map(|i| {
            let x = 2.8 + i as f64 * 0.006;
            let wobble = if i % 2 == 0 { 1e-4 } else { -1e-4 };
            (x, 0.013 + 0.997 * x + wobble)
        })
        .collect();
    let f = fit_line(&pts).unwrap();
    assert!((f.slope - 0.997).abs() < 2e-3 && (f.intercept_mm - 0.013).abs() < 6e-3, "{f:?}");
    assert!(f.slope_err > 0.0 && f.slope_err < 2e-3);
    assert!((f.residual_um - 0.1).abs() < 0.01);
    assert!((f.to_reference(0.013 + 0.997 * 2.9) - 2.9).abs() < 1e-3);
    assert!(fit_line(&pts[..2]).is_none());
}

#[test]
fn identity_changes_nothing_and_round_trips() {
    let cal = Calibration::identity(6, 8, ConfigKey { camera: 1, platform: 1, orientation: 0 });
    for o in 0..4 {
        let key = ConfigKey { camera: 3, platform: 5, orientation: o };
        let raw = [2.91, 3.02, 10.2, 10.23];
        assert_eq!(cal.correct(key, raw), Some(raw));
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.toml");
    cal.save(&p).unwrap();
    let back = Calibration::load(&p, Some((6, 8))).unwrap();
    assert_eq!(back, cal);
    let err = Calibration::load(&p, Some((6, 4))).unwrap_err().to_string();
    assert!(err.contains("6 cameras × 8 platforms"), "{err}");
    std::fs::write(&p, "[calibration]\nversion = 1\n").unwrap();
    let err = Calibration::load(&p, None).unwrap_err().to_string();
    assert!(err.contains("c.toml") && err.contains("missing field"), "{err}");
    let err = Calibration::load(&dir.path().join("none.toml"), None).unwrap_err().to_string();
    assert!(err.contains("none.toml"), "{err}");
}

#[test]
fn paired_quantities_follow_parity() {
    assert_eq!(paired_quantity(0, 1, 0), 1);
    assert_eq!(paired_quantity(3, 2, 0), 3);
    assert_eq!(paired_quantity(2, 3, 2), 3);
    assert_eq!(to_face_frame([1.0, 2.0, 3.0, 4.0], 3), [2.0, 1.0, 4.0, 3.0]);
}
