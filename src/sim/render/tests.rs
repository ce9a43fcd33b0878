use super::*;
use crate::analysis::subpixel::{crossing, Axis, ProfileParams};
use crate::sim::cube::{CubeSpec, HoleSpec};

fn cube() -> CubeSpec {
    let hole = HoleSpec { diameter_mm: 1.5, entry_mm: [2.92, 2.95], exit_mm: [2.9, 2.93], machine: 0 };
    CubeSpec {
        id: "t".into(),
        lengths_mm: [10.2, 10.23, 10.21],
        holes: [hole.clone(), hole.clone(), hole],
        bumps: vec![],
    }
}

fn scene(tilt_deg: f64, centre_px: [f64; 2]) -> FaceScene {
    FaceScene {
        layout: cube().face_in_orientation(1, 0),
        tilt_rad: tilt_deg.to_radians(),
        centre_px,
        dust: vec![],
        lens: None,
        systematics: Systematics::none(),
        texture_seed: 3,
        noise_seed: 4,
    }
}

#[test]
fn halfplane_matches_supersampling() {
    let n = 400;
    for &(angle, d) in &[(0.0f64, 0.1), (0.3, -0.2), (0.785, 0.05), (1.2, 0.6), (2.5, -0.45), (4.0, 0.0)] {
        let (nx, ny) = (angle.cos(), angle.sin());
        let mut inside = 0;
        for j in 0..n {
            for i in 0..n {
                let x = -0.5 + (i as f64 + 0.5) / n as f64;
                let y = -0.5 + (j as f64 + 0.5) / n as f64;
                if nx * x + ny * y <= d {
                    inside += 1;
                }
            }
        }
        let expected = inside as f64 / (n * n) as f64;
        let got = halfplane_coverage(nx, ny, d);
        assert!((got - expected).abs() < 3e-3, "angle {angle} d {d}: {got} vs {expected}");
        assert!((got + halfplane_coverage(-nx, -ny, -d) - 1.0).abs() < 1e-12);
    }
}

#[test]
fn summed_coverage_is_face_minus_hole_area() {
    let cam = CameraConfig::default();
    for &tilt in &[0.0, 0.73, -1.4] {
        let s = scene(tilt, [1631.3, 1223.8]);
        let cov = coverage(&s, &cam);
        let mm_per_px = cam.um_per_px / 1000.0;
        let face_px = s.layout.size_x_mm * s.layout.size_y_mm / (mm_per_px * mm_per_px);
        let r_px = s.layout.hole_d_mm / 2.0 / mm_per_px;
        let hole_px = std::f64::consts::PI * r_px * r_px;
        let face_err = cov.outline.sum() - face_px;
        let hole_err = cov.hole.sum() - hole_px;
        assert!(face_err.abs() < 0.05, "tilt {tilt}: outline area off by {face_err} px²");
        assert!(hole_err.abs() < 0.5, "tilt {tilt}: hole area off by {hole_err} px²");
    }
}

#[test]
fn edge_profile_crosses_midpoint_at_true_edge() {
    let cam = CameraConfig::default();
    let opts = RenderOptions { noise: false, texture: false, blur: true };
    for &cx in &[1631.5, 1631.27, 1630.91] {
        let s = scene(0.0, [cx, 1223.5]);
        let frame = render_face(&s, &cam, opts);
        let t = FaceTransform::new(&s, &cam);
        let row_y = t.image_from_layout([0.0, s.layout.size_y_mm / 2.0])[1].round();
        let edge_x = t.image_from_layout([0.0, s.layout.size_y_mm / 2.0])[0];
        let roi = crate::analysis::subpixel::GrayRoi {
            x0: 0,
            y0: row_y as usize,
            width: frame.width(),
            height: 1,
            data: (0..frame.width()).map(|c| frame.gray_at(c, row_y as usize)).collect(),
        };
        let params = ProfileParams { half_window: 10, n_level: 3, min_contrast: 50.0 };
        let c = crossing(&roi, Axis::Row, row_y as i64, edge_x, true, params).unwrap();
        let crossing = c.point[0];
        assert!((crossing - edge_x).abs() < 0.02, "centre {cx}: crossing {crossing}, edge {edge_x}");
    }
}

#[test]
fn same_seed_same_bytes() {
    let cam = CameraConfig::default();
    let mut s = scene(0.4, [1600.2, 1200.7]);
    s.dust = vec![Dust::Speck { centre_mm: [5.0, 0.0], radius_mm: 0.05, level: 0.3 }];
    let a = render_face(&s, &cam, RenderOptions::default());
    let b = render_face(&s, &cam, RenderOptions::default());
    assert_eq!(a, b);
    s.noise_seed += 1;
    let c = render_face(&s, &cam, RenderOptions::default());
    assert_ne!(a, c);
}

#[test]
fn protrusion_extends_outline_beyond_edge() {
    let cam = CameraConfig::default();
    let mut s = scene(0.0, [1631.5, 1223.5]);
    s.layout.bumps.push(LayoutBump { side: Side::Top, along_mm: 5.0, width_mm: 0.6, height_mm: 0.1 });
    let cov = coverage(&s, &cam);
    let plain = coverage(&scene(0.0, [1631.5, 1223.5]), &cam);
    let extra_px = cov.outline.sum() - plain.outline.sum();
    // Half-ellipse area π/4·w·h.
    let expected = std::f64::consts::FRAC_PI_4 * 0.6 * 0.1 / (0.015f64 * 0.015);
    assert!((extra_px - expected).abs() / expected < 0.02, "bump area {extra_px} px², expected {expected}");
}

#[test]
fn inverse_normal_cdf_is_accurate() {
    assert!(inverse_normal_cdf(0.5).abs() < 1e-12);
    assert!((inverse_normal_cdf(0.975) - 1.959963985).abs() < 1e-6);
    assert!((inverse_normal_cdf(0.001) + 3.090232306).abs() < 1e-6);
}

/// The area (px²) inside a closed polygon (shoelace).
fn polygon_area(p: &[[f64; 2]]) -> f64 {
    (0..p.len()).map(|i| p[i][0] * p[(i + 1) % p.len()][1] - p[(i + 1) % p.len()][0] * p[i][1]).sum::<f64>().abs() / 2.0
}

#[test]
fn through_a_lens_the_coverage_is_the_area_of_the_distorted_face() {
    let cam = CameraConfig::default();
    // A strong barrel lens (−2 % at the corner) with its centre off the face: the face lies 5 mm
    // right of the principal point, where the lens shrinks and bends its image most.
    let lens =
        LensModel { centre_px: [1300.0, 1200.0], radius_px: 2040.0, k1: -0.018, k2: -0.002, p1: 1e-4, p2: -2e-4 };
    for &tilt in &[0.0, 0.9] {
        let mut s = scene(tilt, [1631.3 + 333.3, 1223.8]);
        s.lens = Some(lens);
        let cov = coverage(&s, &cam);
        // The face's outline through the lens, independently: its edges sampled finely in the
        // ideal image, each point carried through the lens, the polygon's area.
        let t = FaceTransform::new(&s, &cam);
        let l = &s.layout;
        let corners = [[0.0, 0.0], [l.size_x_mm, 0.0], [l.size_x_mm, l.size_y_mm], [0.0, l.size_y_mm]];
        let mut outline = Vec::new();
        for i in 0..4 {
            let (a, b) = (corners[i], corners[(i + 1) % 4]);
            for k in 0..2000 {
                let f = k as f64 / 2000.0;
                let q = t.image_from_layout([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
                outline.push(lens.distort(q));
            }
        }
        let expected = polygon_area(&outline);
        let ideal = l.size_x_mm * l.size_y_mm / (0.015 * 0.015);
        assert!(ideal - expected > 1000.0, "the lens shrinks the face's image: {ideal} → {expected} px²");
        let err = cov.outline.sum() - expected;
        assert!(err.abs() < 0.5, "tilt {tilt}: outline {} px², distorted face {expected} px²", cov.outline.sum());
        assert!(cov.ideal_px.is_some());
    }
    // An ideal lens renders the very bytes of no lens.
    let plain = scene(0.3, [1631.3, 1223.8]);
    let mut ideal = plain.clone();
    ideal.lens = Some(LensModel::ideal(cam.width_px, cam.height_px));
    let opts = RenderOptions::default();
    assert_eq!(render_face(&plain, &cam, opts).as_gray8(), render_face(&ideal, &cam, opts).as_gray8());
}
