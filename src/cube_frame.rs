//! The cube as a solid: its frame, the frames of its six die-labelled faces, and the rotations that
//! place it in a detector. One table, used by the assembly (where a measured hole lies once the cube
//! is turned into its place) and checked against the simulated cubes' faces.
//!
//! # Cube frame
//!
//! The cube spans `[0, Lx] × [0, Ly] × [0, Lz]` (mm). Faces 1 and 6 are normal to Z, 2 and 5 to X,
//! 3 and 4 to Y; 1, 2 and 3 are the low faces (outward normals −Z, −X, −Y). Each face has its own
//! frame `(u, v)` in mm, as the station measures it: an origin at one corner and two edge
//! directions, right-handed seen from outside the cube (`u × v` points into the cube, as an image's
//! x × y points away from the camera), chosen so that the face's hole sits near the origin, nominally
//! at `(2.92, 2.92)`:
//!
//! | face | outward normal | origin | u | v |
//! |---|---|---|---|---|
//! | 1 | −Z | (0, 0, 0) | +X | +Y |
//! | 6 | +Z | (0, 0, Lz) | +Y | +X |
//! | 2 | −X | (0, Ly, Lz) | −Y | −Z |
//! | 5 | +X | (Lx, Ly, Lz) | −Z | −Y |
//! | 3 | −Y | (Lx, 0, 0) | −X | +Z |
//! | 4 | +Y | (Lx, Ly, 0) | +Z | −X |
//!
//! So the three holes run along the axes without crossing: the Z hole at `(x, y) ≈ (2.92, 2.92)`,
//! the X hole at `(y, z) ≈ (Ly − 2.92, Lz − 2.92)`, the Y hole at `(x, z) ≈ (Lx − 2.92, 2.92)`. A
//! face pair's high face sees its hole's coordinates in the low face's order swapped: face 6 sees
//! the Z hole's `(x, y)` as `(y, x)`.
//!
//! # Poses
//!
//! A cube's pose in a detector is a proper rotation taking the cube frame to the detector frame
//! ([`Rotation`], one of 24, a signed permutation of the axes), followed by the translation that
//! puts the turned cube's lowest corner at its place. A detector's fibres run along X, Y and Z at
//! the places where a cube in the identity pose has its holes, so only the rotations that carry the
//! nominal hole pattern onto itself put a hole on every fibre: [`POSES`], six of them — for each
//! choice of the hole along Z, two (the second swaps the other two holes between X and Y).

/// A direction along a cube or detector axis: the axis (0 = X, 1 = Y, 2 = Z) and its sign.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AxisDir {
    pub axis: u8,
    pub positive: bool,
}

impl AxisDir {
    pub const fn new(axis: u8, positive: bool) -> Self {
        Self { axis, positive }
    }

    fn sign(self) -> f64 {
        if self.positive {
            1.0
        } else {
            -1.0
        }
    }

    fn vector(self) -> [i8; 3] {
        let mut v = [0i8; 3];
        v[self.axis as usize] = if self.positive { 1 } else { -1 };
        v
    }
}

/// A face's frame in the cube frame: its outward normal, the corner its origin is at (per axis,
/// whether at the far end `L`), and its `u` and `v` edge directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FaceFrame {
    pub normal: AxisDir,
    pub origin_at_far: [bool; 3],
    pub u: AxisDir,
    pub v: AxisDir,
}

const fn d(axis: u8, positive: bool) -> AxisDir {
    AxisDir::new(axis, positive)
}

/// The face frames of the table above, by die label 1‥6.
const FACE_FRAMES: [FaceFrame; 6] = [
    FaceFrame { normal: d(2, false), origin_at_far: [false, false, false], u: d(0, true), v: d(1, true) },
    FaceFrame { normal: d(0, false), origin_at_far: [false, true, true], u: d(1, false), v: d(2, false) },
    FaceFrame { normal: d(1, false), origin_at_far: [true, false, false], u: d(0, false), v: d(2, true) },
    FaceFrame { normal: d(1, true), origin_at_far: [true, true, false], u: d(2, true), v: d(0, false) },
    FaceFrame { normal: d(0, true), origin_at_far: [true, true, true], u: d(2, false), v: d(1, false) },
    FaceFrame { normal: d(2, true), origin_at_far: [false, false, true], u: d(1, true), v: d(0, true) },
];

/// The frame of die face `label` (1‥6); `None` for another label.
pub fn face_frame(label: u8) -> Option<FaceFrame> {
    FACE_FRAMES.get(usize::from(label).checked_sub(1)?).copied()
}

/// The die label whose outward normal is `dir`.
pub fn face_facing(dir: AxisDir) -> u8 {
    match (dir.axis, dir.positive) {
        (2, false) => 1,
        (0, false) => 2,
        (1, false) => 3,
        (1, true) => 4,
        (0, true) => 5,
        _ => 6,
    }
}

/// The cube axis (0 = X, 1 = Y, 2 = Z) a face pair's hole runs along.
pub fn hole_axis_of_face(label: u8) -> u8 {
    match label {
        2 | 5 => 0,
        3 | 4 => 1,
        _ => 2,
    }
}

impl FaceFrame {
    /// The point `(u, v)` of this face, in the cube frame of a cube of edge lengths `lengths_mm`.
    pub fn point(&self, uv_mm: [f64; 2], lengths_mm: [f64; 3]) -> [f64; 3] {
        let mut p = [0.0; 3];
        for (i, far) in self.origin_at_far.iter().enumerate() {
            if *far {
                p[i] = lengths_mm[i];
            }
        }
        p[self.u.axis as usize] += self.u.sign() * uv_mm[0];
        p[self.v.axis as usize] += self.v.sign() * uv_mm[1];
        p
    }

    /// The face coordinates `(u, v)` of a point of the face (the inverse of [`FaceFrame::point`]).
    pub fn uv(&self, p: [f64; 3], lengths_mm: [f64; 3]) -> [f64; 2] {
        let along = |dir: AxisDir| {
            let i = dir.axis as usize;
            let origin = if self.origin_at_far[i] { lengths_mm[i] } else { 0.0 };
            dir.sign() * (p[i] - origin)
        };
        [along(self.u), along(self.v)]
    }

    /// The face's `u` and `v` edge lengths.
    pub fn size(&self, lengths_mm: [f64; 3]) -> [f64; 2] {
        [lengths_mm[self.u.axis as usize], lengths_mm[self.v.axis as usize]]
    }
}

/// A proper rotation detector ← cube: the detector axis `i` is the cube direction `rows[i]`
/// (detector `x_i = ±cube x_j`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Rotation {
    rows: [AxisDir; 3],
}

impl Rotation {
    pub const IDENTITY: Rotation = Rotation { rows: [d(0, true), d(1, true), d(2, true)] };

    /// All 24 proper rotations of the cube.
    pub fn all() -> Vec<Rotation> {
        const PERMUTATIONS: [[u8; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
        let mut out = Vec::with_capacity(24);
        for p in PERMUTATIONS {
            for signs in 0..8u8 {
                let rows = [0, 1, 2].map(|i| AxisDir::new(p[i], signs & (1 << i) == 0));
                let r = Rotation { rows };
                if r.determinant() == 1 {
                    out.push(r);
                }
            }
        }
        out
    }

    fn matrix(&self) -> [[i8; 3]; 3] {
        self.rows.map(AxisDir::vector)
    }

    fn determinant(&self) -> i8 {
        let m = self.matrix();
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }

    /// The detector direction a cube direction is turned to.
    pub fn turn(&self, cube: AxisDir) -> AxisDir {
        let (i, row) = self.rows.iter().enumerate().find(|(_, r)| r.axis == cube.axis).unwrap_or((0, &self.rows[0]));
        AxisDir::new(i as u8, row.positive == cube.positive)
    }

    /// The cube direction turned to a detector direction.
    pub fn cube_direction(&self, detector: AxisDir) -> AxisDir {
        let row = self.rows[detector.axis as usize];
        AxisDir::new(row.axis, row.positive == detector.positive)
    }

    /// The cube's extent along each detector axis.
    pub fn extents(&self, lengths_mm: [f64; 3]) -> [f64; 3] {
        self.rows.map(|r| lengths_mm[r.axis as usize])
    }

    /// A point of the cube in the detector frame of the turned cube: its lowest corner at 0.
    pub fn place(&self, p: [f64; 3], lengths_mm: [f64; 3]) -> [f64; 3] {
        self.rows.map(|r| {
            let c = p[r.axis as usize];
            if r.positive {
                c
            } else {
                lengths_mm[r.axis as usize] - c
            }
        })
    }

    /// The inverse of [`Rotation::place`]: a point of the turned cube back in the cube frame.
    pub fn unplace(&self, q: [f64; 3], lengths_mm: [f64; 3]) -> [f64; 3] {
        let mut p = [0.0; 3];
        for (i, r) in self.rows.iter().enumerate() {
            let j = r.axis as usize;
            p[j] = if r.positive { q[i] } else { lengths_mm[j] - q[i] };
        }
        p
    }

    /// The die label that looks down the detector direction `dir` (e.g. the entry face of the X
    /// fibre looks down −X).
    pub fn face_towards(&self, dir: AxisDir) -> u8 {
        face_facing(self.cube_direction(dir))
    }

    /// The rotation that turns face `down_z` to −Z and face `down_x` to −X; `None` when the two
    /// faces are not adjacent.
    pub fn from_faces(down_z: u8, down_x: u8) -> Option<Rotation> {
        let nz = face_frame(down_z)?.normal;
        let nx = face_frame(down_x)?.normal;
        Rotation::all()
            .into_iter()
            .find(|r| r.turn(nz) == AxisDir::new(2, false) && r.turn(nx) == AxisDir::new(0, false))
    }
}

/// Where the holes of a nominal cube lie: the hole along cube axis `j` at these two coordinates of
/// the other axes (in axis order), for edge `L` and hole offset `s`: Z hole `(s, s)`, X hole
/// `(L − s, L − s)`, Y hole `(L − s, s)`.
pub fn nominal_hole(axis: u8, edge_mm: f64, offset_mm: f64) -> [f64; 2] {
    let far = edge_mm - offset_mm;
    match axis {
        0 => [far, far],
        1 => [far, offset_mm],
        _ => [offset_mm, offset_mm],
    }
}

/// The rotations that carry the nominal hole pattern onto itself: the poses that put a hole on
/// every fibre of a detector. Six: the identity, the two turns about the diagonal that cycle the
/// holes, and their compositions with the half turn that swaps the X and Y holes.
pub fn poses() -> Vec<Rotation> {
    let (l, s) = (10.0, 3.0);
    let line = |axis: u8| {
        // A point of the nominal hole along `axis` (its middle).
        let t = nominal_hole(axis, l, s);
        let mut p = [0.0; 3];
        let mut k = 0;
        for (i, c) in p.iter_mut().enumerate() {
            if i as u8 == axis {
                *c = l / 2.0;
            } else {
                *c = t[k];
                k += 1;
            }
        }
        p
    };
    Rotation::all()
        .into_iter()
        .filter(|r| {
            (0..3u8).all(|j| {
                let q = r.place(line(j), [l; 3]);
                let along = r.turn(AxisDir::new(j, true)).axis;
                let expect = line(along);
                (0..3).all(|i| i == along as usize || (q[i] - expect[i]).abs() < 1e-9)
            })
        })
        .collect()
}

/// The six poses, computed once: for each detector Z hole, two.
pub static POSES: std::sync::LazyLock<Vec<Rotation>> = std::sync::LazyLock::new(poses);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn there_are_24_proper_rotations_each_once() {
        let all = Rotation::all();
        assert_eq!(all.len(), 24);
        let set: std::collections::HashSet<_> = all.iter().collect();
        assert_eq!(set.len(), 24);
    }

    #[test]
    fn every_face_frame_is_right_handed_seen_from_outside_and_has_its_hole_near_the_origin() {
        for label in 1..=6u8 {
            let f = face_frame(label).unwrap();
            let (u, v, n) = (f.u.vector(), f.v.vector(), f.normal.vector());
            let cross = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            assert_eq!(cross, n.map(|c| -c), "face {label}: u × v points into the cube");
            // The origin lies on the face's plane.
            let o = f.point([0.0, 0.0], [10.0, 11.0, 12.0]);
            let plane = if f.normal.positive { [10.0, 11.0, 12.0][f.normal.axis as usize] } else { 0.0 };
            assert_eq!(o[f.normal.axis as usize], plane, "face {label}");
            assert_eq!(face_facing(f.normal), label);
        }
    }

    #[test]
    fn both_faces_of_a_pair_see_the_same_straight_hole_with_the_coordinates_swapped() {
        let l = [10.1, 10.2, 10.3];
        for low in 1..=3u8 {
            let high = 7 - low;
            let (a, b) = (2.8, 3.1);
            let p = face_frame(low).unwrap().point([a, b], l);
            let q = face_frame(high).unwrap().point([b, a], l);
            let axis = hole_axis_of_face(low) as usize;
            for i in 0..3 {
                if i != axis {
                    assert!((p[i] - q[i]).abs() < 1e-12, "faces {low}/{high}: {p:?} {q:?}");
                }
            }
            assert_eq!((p[axis] - q[axis]).abs(), l[axis], "through the whole cube");
        }
    }

    #[test]
    fn the_holes_do_not_cross() {
        // Each pair of nominal holes is more than a hole diameter apart in the coordinate they share.
        let (l, s) = (10.215, 2.92);
        let z = nominal_hole(2, l, s); // (x, y)
        let x = nominal_hole(0, l, s); // (y, z)
        let y = nominal_hole(1, l, s); // (x, z)
        assert!((z[1] - x[0]).abs() > 1.5, "Z and X holes share y");
        assert!((z[0] - y[0]).abs() > 1.5, "Z and Y holes share x");
        assert!((x[1] - y[1]).abs() > 1.5, "X and Y holes share z");
    }

    #[test]
    fn a_rotation_from_two_faces_names_the_third_by_handedness() {
        // Worked by hand: face 2 (−X) down −Z and face 1 (−Z) towards −X turn cube X to detector Z
        // and cube Z to detector X, an odd swap; a proper rotation must then turn cube Y to −Y, so
        // face 4 (+Y) looks down −Y: the Y fibre enters through face 4.
        let r = Rotation::from_faces(2, 1).unwrap();
        assert_eq!(r.face_towards(AxisDir::new(1, false)), 4);
        let r = Rotation::from_faces(1, 2).unwrap();
        assert_eq!(r, Rotation::IDENTITY);
        assert_eq!(r.face_towards(AxisDir::new(1, false)), 3);
        assert!(Rotation::from_faces(1, 6).is_none(), "opposite faces");
    }

    #[test]
    fn six_poses_put_a_hole_on_every_fibre_two_for_each_hole_along_z() {
        let poses = poses();
        assert_eq!(poses.len(), 6, "{poses:?}");
        assert!(poses.contains(&Rotation::IDENTITY));
        for j in 0..3u8 {
            let along_z = poses.iter().filter(|r| r.turn(AxisDir::new(j, true)).axis == 2).count();
            assert_eq!(along_z, 2, "cube hole {j} along Z");
        }
        // Worked by hand: the half turn about the XY diagonal, (x, y, z) → (y, x, −z), keeps the Z
        // hole at (s, s) and swaps the X hole (y, z) = (L − s, L − s) with the Y hole
        // (x, z) = (L − s, s).
        let swap = Rotation { rows: [d(1, true), d(0, true), d(2, false)] };
        assert!(poses.contains(&swap));
        // The pose (2, 1) of the old planner (face 2 down, face 1 towards −X) is not one of them:
        // in it the X hole would lie along Z at (L − s, s), not at the Z fibre's (s, s).
        assert!(!poses.contains(&Rotation::from_faces(2, 1).unwrap()));
    }

    #[test]
    fn placing_and_unplacing_a_point_is_the_identity() {
        let l = [10.1, 10.2, 10.3];
        let p = [1.0, 2.0, 3.0];
        for r in Rotation::all() {
            let q = r.place(p, l);
            let e = r.extents(l);
            assert!(q.iter().zip(e).all(|(c, e)| (0.0..=e).contains(c)), "{r:?}: {q:?}");
            let back = r.unplace(q, l);
            assert!(back.iter().zip(p).all(|(a, b)| (a - b).abs() < 1e-12), "{r:?}");
        }
    }
}
