//! The face analysis on synthetic renders with known truth: each step, the end-to-end accuracy with
//! stated tolerances, a property test over tilt, position and scale, and every failure kind.

use cubeqc::analysis::{analyze_face, AnalysisConfig, Method};
use cubeqc::frame::{Frame, FrameData};
use cubeqc::sim::cube::{HoleSpec, LayoutBump};
use cubeqc::sim::render::FaceTransform;
use cubeqc::sim::{render_face, CubeSpec, Dust, FaceScene, FaceTruth, RenderOptions, Side, SimConfig, Systematics};
use proptest::prelude::*;

fn cube() -> CubeSpec {
    let hole =
        |a: f64, b: f64| HoleSpec { diameter_mm: 1.49, entry_mm: [a, b], exit_mm: [a + 0.01, b - 0.01], machine: 0 };
    CubeSpec {
        id: "t".into(),
        lengths_mm: [10.231, 10.198, 10.215],
        holes: [hole(2.87, 2.99), hole(2.95, 2.84), hole(3.01, 2.9)],
        bumps: vec![],
    }
}

fn cam(um_per_px: f64) -> cubeqc::sim::config::CameraConfig {
    let mut c = SimConfig::default().camera;
    c.um_per_px = um_per_px;
    c
}

fn scene(orientation: u8, tilt_deg: f64, centre_px: [f64; 2]) -> FaceScene {
    FaceScene {
        layout: cube().face_in_orientation(1, orientation),
        tilt_rad: tilt_deg.to_radians(),
        centre_px,
        dust: vec![],
        systematics: Systematics::none(),
        lens: None,
        texture_seed: 11,
        noise_seed: 12,
    }
}

fn analysis(um_per_px: f64) -> AnalysisConfig {
    AnalysisConfig { um_per_px, ..Default::default() }
}

/// Largest error (µm) of hole position and size against truth.
fn errors_um(s: &FaceScene, m: &cubeqc::analysis::FaceMeasurement) -> [f64; 5] {
    let t = FaceTruth::of(s);
    [
        (m.x_hole_mm - t.x_hole_mm) * 1e3,
        (m.y_hole_mm - t.y_hole_mm) * 1e3,
        (m.size_x_mm - t.size_x_mm) * 1e3,
        (m.size_y_mm - t.size_y_mm) * 1e3,
        (m.hole_d_mm - t.hole_d_mm) * 1e3,
    ]
}

#[test]
fn measures_a_realistic_face_to_about_a_micrometre() {
    let c = cam(15.0);
    for (o, tilt) in [(0u8, 0.0), (1, 0.9), (2, -1.4), (3, 0.3)] {
        let s = scene(o, tilt, [1630.3, 1225.8]);
        let frame = render_face(&s, &c, RenderOptions::default());
        let m = analyze_face(&frame, &analysis(15.0)).unwrap();
        let e = errors_um(&s, &m);
        assert!(e.iter().all(|v| v.abs() < 1.5), "orientation {o}, tilt {tilt}: errors {e:?} µm");
        assert_eq!(m.orientation, o, "hole corner");
        assert!((m.tilt_rad.to_degrees() - tilt).abs() < 0.02, "tilt {} vs {tilt}", m.tilt_rad.to_degrees());
        assert!(m.p_bump < 0.5 && m.protrusions.is_empty());
        // Extents come from the thresholded contour: pixel-quantised and, with the threshold below the
        // midpoint, a little outside the edges; within three pixels above the size.
        for (extent, size) in [(m.extent_x_mm, m.size_x_mm), (m.extent_y_mm, m.size_y_mm)] {
            assert!(extent > size && extent - size < 0.045, "extent {extent} vs size {size}");
        }
        assert_eq!(m.overlay.edge_lines.len(), 4);
        assert!(m.quality.edge_points.iter().all(|&n| n > 400), "{:?}", m.quality.edge_points);
        assert!(m.quality.blur_sigma_px > 0.8 && m.quality.blur_sigma_px < 2.0, "blur {}", m.quality.blur_sigma_px);
    }
}

#[test]
fn paper_method_is_pixel_limited() {
    let c = cam(15.0);
    let s = scene(0, 0.6, [1630.3, 1225.8]);
    let frame = render_face(&s, &c, RenderOptions::default());
    let cfg = AnalysisConfig { method: Method::Paper, ..analysis(15.0) };
    let m = analyze_face(&frame, &cfg).unwrap();
    let e = errors_um(&s, &m);
    // One pixel is 15 µm: the paper's steps land within a pixel, not better.
    assert!(e[..4].iter().all(|v| v.abs() < 15.0), "{e:?}");
    assert!((m.tilt_rad.to_degrees() - 0.6).abs() < 0.1);
}

#[test]
fn protrusions_are_flagged_and_dust_is_not() {
    let c = cam(15.0);
    let mut s = scene(0, 0.4, [1630.3, 1225.8]);
    s.layout.bumps.push(LayoutBump { side: Side::Bottom, along_mm: 6.0, width_mm: 0.5, height_mm: 0.06 });
    let frame = render_face(&s, &c, RenderOptions::default());
    let m = analyze_face(&frame, &analysis(15.0)).unwrap();
    assert!(m.p_bump > 0.5, "60 µm bump: P_bump {}", m.p_bump);
    let p = &m.protrusions[0];
    assert_eq!(p.side, 2);
    assert!((p.height_mm - 0.06).abs() < 0.02 && (p.width_mm - 0.5).abs() < 0.2, "{p:?}");
    // The fitted edges ignore the bump.
    assert!(errors_um(&s, &m).iter().all(|v| v.abs() < 1.5), "{:?}", errors_um(&s, &m));

    let mut s = scene(0, 0.4, [1630.3, 1225.8]);
    s.dust = vec![
        Dust::Speck { centre_mm: [4.0, -0.02], radius_mm: 0.07, level: 0.55 },
        Dust::Fibre { a_mm: [10.0, 3.0], b_mm: [10.6, 3.4], width_mm: 0.035, level: 0.5 },
    ];
    let frame = render_face(&s, &c, RenderOptions::default());
    let m = analyze_face(&frame, &analysis(15.0)).unwrap();
    assert!(m.p_bump < 0.5, "dust: P_bump {}", m.p_bump);
    assert!(errors_um(&s, &m).iter().all(|v| v.abs() < 2.0), "{:?}", errors_um(&s, &m));
}

#[test]
fn colour_and_sixteen_bit_frames_measure_the_same() {
    let c = cam(15.0);
    let s = scene(2, -0.7, [1610.0, 1240.0]);
    let grey = render_face(&s, &c, RenderOptions::default());
    let g = grey.as_gray8().unwrap();
    let bgr =
        Frame::new(grey.width(), grey.height(), 3, FrameData::U8(g.iter().flat_map(|&v| [v, v, v]).collect())).unwrap();
    let deep = Frame::new(grey.width(), grey.height(), 1, FrameData::U16(g.iter().map(|&v| v as u16 * 257).collect()))
        .unwrap();
    let a = analyze_face(&grey, &analysis(15.0)).unwrap();
    for f in [bgr, deep] {
        let b = analyze_face(&f, &analysis(15.0)).unwrap();
        assert!((a.x_hole_mm - b.x_hole_mm).abs() < 2e-4 && (a.size_y_mm - b.size_y_mm).abs() < 2e-4);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 10, ..ProptestConfig::default() })]
    #[test]
    fn accurate_over_tilt_position_and_scale(
        tilt in -1.5f64..1.5,
        dx in -0.3f64..0.3,
        dy in -0.3f64..0.3,
        um_per_px in 8.0f64..20.0,
        orientation in 0u8..4,
    ) {
        let c = cam(um_per_px);
        let centre = [1631.5 + dx * 1000.0 / um_per_px, 1223.5 + dy * 1000.0 / um_per_px];
        let s = scene(orientation, tilt, centre);
        let frame = render_face(&s, &c, RenderOptions::default());
        let m = analyze_face(&frame, &analysis(um_per_px)).unwrap();
        let e = errors_um(&s, &m);
        // About a tenth of a pixel at the coarsest scale.
        prop_assert!(e.iter().all(|v| v.abs() < 2.5), "errors {:?} µm at {} µm/px, tilt {}", e, um_per_px, tilt);
        prop_assert_eq!(m.orientation, orientation);
    }
}

fn expect_err(frame: &Frame, cfg: &AnalysisConfig, kind: &str) -> String {
    match analyze_face(frame, cfg) {
        Err(e) => {
            assert_eq!(e.kind(), kind, "{e}");
            e.to_string()
        }
        Ok(m) => panic!("expected {kind}, measured {m:?}"),
    }
}

#[test]
fn every_failure_has_its_kind_and_message() {
    let c = cam(15.0);
    let cfg = analysis(15.0);
    let gray = |f: &Frame| f.as_gray8().unwrap().to_vec();
    let (w, h) = (c.width_px, c.height_px);

    let tiny = Frame::gray8(10, 10, vec![0; 100]).unwrap();
    assert!(expect_err(&tiny, &cfg, "too_small").contains("10×10"));

    let black = Frame::gray8(w, h, vec![3; w * h]).unwrap();
    assert!(expect_err(&black, &cfg, "no_object").contains("contrast"));

    let mut state = 12345u64;
    let noise: Vec<u8> = (0..w * h)
        .map(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 56) as u8
        })
        .collect();
    expect_err(&Frame::gray8(w, h, noise).unwrap(), &cfg, "no_object");

    let cut = render_face(&scene(0, 0.3, [200.0, 1200.0]), &c, RenderOptions::default());
    assert!(expect_err(&cut, &cfg, "cut_off").contains("left"));

    let a = render_face(&scene(0, 0.3, [900.0, 1200.0]), &c, RenderOptions::default());
    let b = render_face(&scene(1, -0.3, [2400.0, 1200.0]), &c, RenderOptions::default());
    let two: Vec<u8> = gray(&a).iter().zip(gray(&b)).map(|(p, q)| (*p).max(q)).collect();
    assert!(expect_err(&Frame::gray8(w, h, two).unwrap(), &cfg, "multiple_objects").starts_with("2 objects"));

    let mut no_hole = scene(0, 0.3, [1600.0, 1200.0]);
    no_hole.layout.hole_d_mm = 0.0;
    expect_err(&render_face(&no_hole, &c, RenderOptions::default()), &cfg, "no_hole");

    let one = render_face(&scene(0, 0.0, [1600.0, 1200.0]), &c, RenderOptions::default());
    let other = render_face(&scene(2, 0.0, [1600.0, 1200.0]), &c, RenderOptions::default());
    let two_holes: Vec<u8> = gray(&one).iter().zip(gray(&other)).map(|(p, q)| (*p).min(q)).collect();
    assert!(expect_err(&Frame::gray8(w, h, two_holes).unwrap(), &cfg, "multiple_holes").starts_with("2 holes"));

    let good = render_face(&scene(0, 0.3, [1600.0, 1200.0]), &c, RenderOptions::default());
    let wrong_scale = analysis(25.0);
    assert!(expect_err(&good, &wrong_scale, "implausible_size").contains("25 µm/px"));
}

#[test]
fn transform_round_trips() {
    let s = scene(1, 1.2, [1500.2, 1300.7]);
    let t = FaceTransform::new(&s, &cam(15.0));
    let p = [3.3, 7.1];
    let q = t.layout_from_image(t.image_from_layout(p));
    assert!((p[0] - q[0]).abs() < 1e-9 && (p[1] - q[1]).abs() < 1e-9);
}

/// At 4.2 µm/px a 10.2 mm face is about 2430 px in a 3264 × 2448 frame: a few pixels of platform
/// above and below it. Faces placed around the middle with up to ±12 px of offset: every face wholly
/// inside (by the renderer's own corners, pixel-centre convention) with at least 3 px to spare is
/// measured within 0.5 µm RMS; every face with a corner outside is `cut off` on that side.
#[test]
fn faces_that_fill_the_frame_are_measured_or_cut_off() {
    let c = cam(4.2);
    let (w, h) = (c.width_px as f64, c.height_px as f64);
    let cases: Vec<(u8, f64, [f64; 2])> = (0..20)
        .map(|i| {
            let dy = [-11.7, -6.3, -2.1, 0.4, 3.2, 7.9, 12.4, -9.4, -4.6, 4.4][i % 10];
            let tilt = [0.0, 0.08, -0.12, 0.05][i % 4];
            ((i % 4) as u8, tilt, [(w - 1.0) / 2.0 + 29.0 * (i as f64 - 10.0), (h - 1.0) / 2.0 + dy])
        })
        .collect();
    let mut sq = [0.0f64; 4];
    let (mut measured, mut cut) = (0, 0);
    for (o, tilt, centre) in cases {
        let s = scene(o, tilt, centre);
        let t = FaceTransform::new(&s, &c);
        let (sx, sy) = (s.layout.size_x_mm, s.layout.size_y_mm);
        let corners = [[0.0, 0.0], [sx, 0.0], [sx, sy], [0.0, sy]].map(|p| t.image_from_layout(p));
        let margin = |k: usize| {
            corners
                .iter()
                .map(|q| match k {
                    0 => q[1] + 0.5,
                    1 => w - 0.5 - q[0],
                    2 => h - 0.5 - q[1],
                    _ => q[0] + 0.5,
                })
                .fold(f64::INFINITY, f64::min)
        };
        let margins = [margin(0), margin(1), margin(2), margin(3)];
        let frame = render_face(&s, &c, RenderOptions::default());
        let r = analyze_face(&frame, &analysis(4.2));
        let least = margins.iter().copied().fold(f64::INFINITY, f64::min);
        if least >= 3.0 {
            let m = r.unwrap_or_else(|e| panic!("orientation {o}, centre {centre:?}, margins {margins:?}: {e}"));
            let e = errors_um(&s, &m);
            for k in 0..4 {
                sq[k] += e[k] * e[k];
            }
            assert!(e[..4].iter().all(|v| v.abs() < 1.5), "margins {margins:?}: errors {e:?} µm");
            measured += 1;
        } else if least < 0.0 {
            let side = ["top", "right", "bottom", "left"][(0..4).find(|&k| margins[k] < 0.0).unwrap()];
            match r {
                Err(cubeqc::analysis::FaceError::CutOff(s)) => assert_eq!(s, side, "margins {margins:?}"),
                other => panic!("margins {margins:?}: expected cut off at the {side}, got {other:?}"),
            }
            cut += 1;
        } else {
            // Within 3 px of the border: measured (as well) or cut off on the nearest side, nothing else.
            let side =
                ["top", "right", "bottom", "left"][(0..4).min_by(|&a, &b| margins[a].total_cmp(&margins[b])).unwrap()];
            match r {
                Ok(m) => {
                    let e = errors_um(&s, &m);
                    assert!(e[..4].iter().all(|v| v.abs() < 1.5), "margins {margins:?}: errors {e:?} µm");
                    eprintln!("margin {least:.1} px: measured, errors {:.2?} µm", &e[..4]);
                }
                Err(cubeqc::analysis::FaceError::CutOff(s)) => {
                    assert_eq!(s, side, "margins {margins:?}");
                    eprintln!("margin {least:.1} px: cut off at the {s}");
                }
                Err(e) => panic!("margins {margins:?}: {e}"),
            }
        }
    }
    let rms: Vec<f64> = sq.iter().map(|s| (s / measured.max(1) as f64).sqrt()).collect();
    eprintln!("4.2 µm/px: {measured} faces measured, {cut} cut off; RMS x_hole, y_hole, size_x, size_y {rms:.3?} µm");
    assert!(measured >= 6 && cut >= 4, "{measured} measured, {cut} cut off");
    assert!(rms.iter().all(|&v| v <= 0.5), "RMS {rms:?} µm");
}

#[test]
fn a_bent_face_is_measured_with_or_without_its_lens_and_the_lens_removes_the_error() {
    let c = cam(15.0);
    // −1.5 % barrel at the corner, the face 5 mm right of the principal point.
    let model = cubeqc::lens::LensModel {
        centre_px: [1631.5, 1223.5],
        radius_px: 2040.0,
        k1: -0.013,
        k2: -0.002,
        p1: 0.0,
        p2: 0.0,
    };
    for (o, tilt) in [(0u8, 0.4), (2, -1.1)] {
        let mut s = scene(o, tilt, [1631.5 + 333.3, 1223.5 + 40.0]);
        s.lens = Some(model);
        let frame = render_face(&s, &c, RenderOptions::default());
        // Without the lens file: measured (the bend does not make the line fits refuse the
        // edges), but the image of the face is shrunk and bent.
        let plain = analyze_face(&frame, &analysis(15.0)).expect("measured without its lens file");
        let e_plain = errors_um(&s, &plain);
        assert!(e_plain[2] < -8.0 && e_plain[3] < -8.0, "barrel shrinks the image: {e_plain:?} µm");
        // Through the lens: back to the accuracy of an ideal camera.
        let cfg = analysis(15.0).with_lens(Some(cubeqc::lens::LensInUse::known("known.toml", model, 15.0, 3264, 2448)));
        let m = analyze_face(&frame, &cfg).unwrap();
        let e = errors_um(&s, &m);
        assert!(e.iter().all(|v| v.abs() < 1.5), "orientation {o}: errors through the lens {e:?} µm");
        // The bend shows in the edge residuals without the lens, and goes with it.
        let worst = |m: &cubeqc::analysis::FaceMeasurement| m.quality.edge_rms_px.iter().copied().fold(0.0, f64::max);
        assert!(worst(&plain) > 1.25 * worst(&m), "edge rms {} without, {} through the lens", worst(&plain), worst(&m));
        // The overlay stays on the image: the hole's centre where the image has it.
        assert!(
            (plain.hole_centre_px[0] - m.hole_centre_px[0]).hypot(plain.hole_centre_px[1] - m.hole_centre_px[1]) < 0.5
        );
    }
}
