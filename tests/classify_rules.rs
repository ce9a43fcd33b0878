//! The classification rules of the paper, each at its boundary, with the expected verdicts written
//! here from the paper's text (§3.8: defective beyond 0.21 mm of hole offset or P_bump > 0.7;
//! reinspect beyond 0.19 mm, a size beyond 10.215 ± 0.115 mm or P_bump > 0.5; §5.2: reinspect
//! counts as defective at the second look; §6.1: the Z face has the hole closest to nominal, X and
//! Y holes in 2 × 2 groups, × 3 orientations of Z = 48 categories, and the arm leaves cubes with
//! size or protrusion defects), not computed by the classifier.

use cubeqc::analysis::FaceMeasurement;
use cubeqc::classify::{classify, Criteria, FaceRecord, Verdict};
use cubeqc::station::record::{plan_destination, Destination, Detour};
use std::collections::BTreeSet;

/// Camera of each die label on the station: faces 1‥3 at point 1 (cameras 1‥3), their opposites
/// 6, 5, 4 at point 2 (cameras 4, 5, 6).
const CAMERA_OF_FACE: [usize; 7] = [0, 1, 2, 3, 6, 5, 4];

fn face(label: u8, x: f64, y: f64, size_x: f64, size_y: f64, p_bump: f64) -> FaceRecord {
    FaceRecord {
        face: label,
        camera: Some(CAMERA_OF_FACE[label as usize]),
        result: Ok(FaceMeasurement {
            x_hole_mm: x,
            y_hole_mm: y,
            size_x_mm: size_x,
            size_y_mm: size_y,
            p_bump,
            orientation: 0,
            ..Default::default()
        }),
    }
}

fn nominal_cube() -> Vec<FaceRecord> {
    (1..=6).map(|f| face(f, 2.92, 2.92, 10.215, 10.215, 0.0)).collect()
}

/// The nominal cube with face 1 replaced.
fn with_face1(x: f64, y: f64, size_x: f64, size_y: f64, p_bump: f64) -> Vec<FaceRecord> {
    let mut faces = nominal_cube();
    faces[0] = face(1, x, y, size_x, size_y, p_bump);
    faces
}

#[test]
fn each_criterion_of_the_paper_at_its_boundary() {
    use Verdict::*;
    let n = 10.215;
    // (what, x_hole, y_hole, size_x, size_y, P_bump, verdict)
    let table: &[(&str, f64, f64, f64, f64, f64, Verdict)] = &[
        ("nominal", 2.92, 2.92, n, n, 0.0, Acceptable),
        ("x hole +0.185 mm: inside 0.19", 3.105, 2.92, n, n, 0.0, Acceptable),
        ("x hole +0.195 mm: beyond 0.19", 3.115, 2.92, n, n, 0.0, Reinspect),
        ("x hole +0.205 mm: still inside 0.21", 3.125, 2.92, n, n, 0.0, Reinspect),
        ("x hole +0.215 mm: beyond 0.21", 3.135, 2.92, n, n, 0.0, Defective),
        ("x hole -0.185 mm", 2.735, 2.92, n, n, 0.0, Acceptable),
        ("x hole -0.195 mm", 2.725, 2.92, n, n, 0.0, Reinspect),
        ("x hole -0.215 mm", 2.705, 2.92, n, n, 0.0, Defective),
        ("y hole +0.195 mm", 2.92, 3.115, n, n, 0.0, Reinspect),
        ("y hole -0.215 mm", 2.92, 2.705, n, n, 0.0, Defective),
        ("size x +0.110 mm: inside 0.115", 2.92, 2.92, 10.325, n, 0.0, Acceptable),
        ("size x +0.120 mm: beyond 0.115", 2.92, 2.92, 10.335, n, 0.0, Reinspect),
        ("size x -0.110 mm", 2.92, 2.92, 10.105, n, 0.0, Acceptable),
        ("size y -0.120 mm", 2.92, 2.92, n, 10.095, 0.0, Reinspect),
        ("size +0.5 mm is reinspect, never defective", 2.92, 2.92, 10.715, n, 0.0, Reinspect),
        ("P_bump 0.50: not above 0.5", 2.92, 2.92, n, n, 0.50, Acceptable),
        ("P_bump 0.51", 2.92, 2.92, n, n, 0.51, Reinspect),
        ("P_bump 0.70: not above 0.7", 2.92, 2.92, n, n, 0.70, Reinspect),
        ("P_bump 0.71", 2.92, 2.92, n, n, 0.71, Defective),
        ("reinspect hole and defective bump", 3.115, 2.92, n, n, 0.71, Defective),
        ("reinspect size and reinspect bump", 2.92, 2.92, 10.335, n, 0.6, Reinspect),
    ];
    let c = Criteria::default();
    for &(what, x, y, sx, sy, p, want) in table {
        let r = classify("c", &with_face1(x, y, sx, sy, p), &c, false);
        assert_eq!(r.verdict, want, "{what}: {:?}", r.reasons);
        if want != Acceptable {
            assert!(r.reasons.iter().any(|r| r.text.starts_with("face 1: ")), "{what}: the reason names face 1");
        }
    }
}

#[test]
fn the_second_look_counts_reinspect_as_defective() {
    let c = Criteria::default();
    for (faces, first, second) in [
        (nominal_cube(), Verdict::Acceptable, Verdict::Acceptable),
        (with_face1(3.115, 2.92, 10.215, 10.215, 0.0), Verdict::Reinspect, Verdict::Defective),
        (with_face1(3.135, 2.92, 10.215, 10.215, 0.0), Verdict::Defective, Verdict::Defective),
    ] {
        assert_eq!(classify("c", &faces, &c, false).verdict, first);
        assert_eq!(classify("c", &faces, &c, true).verdict, second);
    }
}

#[test]
fn a_face_that_cannot_be_measured_or_is_missing_makes_the_cube_reinspect() {
    let c = Criteria::default();
    let mut faces = nominal_cube();
    faces[2].result = Err("cut off at the left border".into());
    let r = classify("c", &faces, &c, false);
    assert_eq!((r.verdict, r.category), (Verdict::Reinspect, None));
    assert!(r.reasons[0].text.contains("face 3: cut off"), "{:?}", r.reasons);
    let r = classify("c", &nominal_cube()[..5], &c, false);
    assert_eq!((r.verdict, r.category), (Verdict::Reinspect, None));
    assert_eq!(r.reasons[0].text, "face 6: missing");
}

/// Worked by hand: the holes read at point 2 are face 6 (camera 4) at (2.97, 2.97), face 5
/// (camera 5) at (2.87, 2.95) and face 4 (camera 6) at (2.93, 2.91). Their distances from
/// (2.92, 2.92) are 70.7, 58.3 and 14.1 µm, so the Z face is 4, seen by camera 6: Z lay along axis
/// (6 − 1) mod 3 = 2. X is the pair 1/6 (face 6: u > 2.92, v > 2.92 → group 3), Y the pair 2/5
/// (face 5: u < 2.92, v > 2.92 → group 1). Category = 2·16 + 3·4 + 1 + 1 = 46.
#[test]
fn the_z_face_and_the_category_of_a_hand_worked_cube() {
    let mut faces = nominal_cube();
    faces[5] = face(6, 2.97, 2.97, 10.215, 10.215, 0.0);
    faces[4] = face(5, 2.87, 2.95, 10.215, 10.215, 0.0);
    faces[3] = face(4, 2.93, 2.91, 10.215, 10.215, 0.0);
    let r = classify("c", &faces, &Criteria::default(), false);
    assert_eq!((r.verdict, r.z_face, r.category), (Verdict::Acceptable, Some(4), Some(46)));
    // The same face turned by 90° on the platform (orientation 1) reads x and y swapped in the
    // image; in the face's own frame nothing changed.
    if let Ok(m) = &mut faces[5].result {
        (m.x_hole_mm, m.y_hole_mm, m.orientation) = (2.97, 2.97, 1);
    }
    if let Ok(m) = &mut faces[4].result {
        (m.x_hole_mm, m.y_hole_mm, m.orientation) = (2.95, 2.87, 1);
    }
    assert_eq!(classify("c", &faces, &Criteria::default(), false).category, Some(46));
}

/// A cube whose Z hole is the pair `z` (0: faces 1/6, 1: 2/5, 2: 3/4), with the X and Y holes in
/// quadrants `gx`, `gy` (bit 1: u above the cut, bit 0: v above the cut).
fn cube_in(z: usize, gx: u8, gy: u8) -> Vec<FaceRecord> {
    let point2 = [6u8, 5, 4];
    let off = |g: u8, bit: u8| if g & bit != 0 { 2.92 + 0.06 } else { 2.92 - 0.06 };
    let mut faces = nominal_cube();
    let others: Vec<usize> = (0..3).filter(|&p| p != z).collect();
    for (p, g) in [(others[0], gx), (others[1], gy)] {
        let label = point2[p];
        faces[label as usize - 1] = face(label, off(g, 2), off(g, 1), 10.215, 10.215, 0.0);
    }
    faces
}

#[test]
fn all_48_categories_are_reachable_and_distinct() {
    let c = Criteria::default();
    let mut seen = BTreeSet::new();
    for z in 0..3 {
        for gx in 0..4 {
            for gy in 0..4 {
                let r = classify("c", &cube_in(z, gx, gy), &c, false);
                assert_eq!(r.verdict, Verdict::Acceptable);
                let cat = r.category.expect("a category");
                assert!(seen.insert(cat), "category {cat} twice (z {z}, gx {gx}, gy {gy})");
            }
        }
    }
    assert_eq!(seen, (1..=48).collect::<BTreeSet<u8>>());
    // Corners worked by hand: Z along axis 0, both holes low-low → 1; Z along axis 2, both
    // high-high → 2·16 + 3·4 + 3 + 1 = 48.
    assert_eq!(classify("c", &cube_in(0, 0, 0), &c, false).category, Some(1));
    assert_eq!(classify("c", &cube_in(2, 3, 3), &c, false).category, Some(48));
}

#[test]
fn the_robot_picks_what_the_paper_says_and_leaves_the_rest() {
    use Verdict::*;
    let c = Criteria::default();
    let n = 10.215;
    // (what, face 1 values, expected verdict, picked by the arm)
    let table: &[(&str, [f64; 5], Verdict, bool)] = &[
        ("nominal", [2.92, 2.92, n, n, 0.0], Acceptable, true),
        ("hole in the reinspection band: placed by category", [3.115, 2.92, n, n, 0.0], Reinspect, true),
        ("P_bump 0.6 (reinspect, no protrusion defect)", [2.92, 2.92, n, n, 0.6], Reinspect, true),
        ("size defect: the arm leaves it", [2.92, 2.92, 10.335, n, 0.0], Reinspect, false),
        ("protrusion defect", [2.92, 2.92, n, n, 0.75], Defective, false),
        ("hole defect", [3.135, 2.92, n, n, 0.0], Defective, false),
    ];
    for &(what, [x, y, sx, sy, p], verdict, picked) in table {
        let r = classify("c", &with_face1(x, y, sx, sy, p), &c, false);
        assert_eq!(r.verdict, verdict, "{what}");
        let (to, why) = plan_destination(r.verdict, r.category, false, true);
        assert_eq!(matches!(to, Destination::Slot(_)), picked, "{what}: {to} ({why:?})");
        if !picked {
            assert_eq!(to, Destination::Box(Defective), "{what}: what the arm leaves falls into the defective box");
        }
    }
    // Written out: the destination rules for every kind of cube, robot and valve station.
    assert_eq!(plan_destination(Acceptable, Some(7), false, true), (Destination::Slot(7), None));
    assert_eq!(plan_destination(Reinspect, Some(7), false, true), (Destination::Slot(7), None));
    assert_eq!(plan_destination(Defective, Some(7), false, true), (Destination::Box(Defective), None));
    assert_eq!(plan_destination(Reinspect, None, true, true), (Destination::Box(Defective), Some(Detour::NoRoll)));
    assert_eq!(plan_destination(Reinspect, None, false, true), (Destination::Box(Defective), Some(Detour::NoCategory)));
    assert_eq!(plan_destination(Reinspect, Some(7), false, false), (Destination::Box(Reinspect), None));
    assert_eq!(plan_destination(Acceptable, Some(7), false, false), (Destination::Box(Acceptable), None));
    assert_eq!(plan_destination(Defective, None, false, false), (Destination::Box(Defective), None));
}
