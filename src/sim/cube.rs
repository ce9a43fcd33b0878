//! Simulated cubes: the population of the paper and the layout of each face as a camera sees it.
//!
//! Cube frame and face frames: [`crate::cube_frame`] (the cube spans `[0, Lx] × [0, Ly] × [0, Lz]`;
//! faces 1 and 6 are normal to Z, 2 and 5 to X, 3 and 4 to Y; each face has its own `(u, v)` frame
//! in mm with the hole of that face nominally at `(2.92, 2.92)`, i.e. near the corner `u = 0, v = 0`).
//! [`CubeSpec::face`] gives each face in that frame; a test checks it against the solid. A face lies on the platform in one of four orientations `o`; the image shows the
//! face turned by `o × 90°` clockwise, so the hole lands in image corner `o`
//! (0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left).

use super::config::{DefectConfig, PopulationConfig};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// A side of a face as seen in the image: top (y = 0), right, bottom, left.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Side {
    Top = 0,
    Right = 1,
    Bottom = 2,
    Left = 3,
}

impl Side {
    pub const ALL: [Side; 4] = [Side::Top, Side::Right, Side::Bottom, Side::Left];
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn from_index(i: usize) -> Side {
        Side::ALL[i % 4]
    }
    /// The side this one becomes when the face turns 90° clockwise.
    pub fn turned_cw(self) -> Side {
        Side::from_index(self.index() + 1)
    }
    pub fn name(self) -> &'static str {
        ["top", "right", "bottom", "left"][self.index()]
    }
}

/// One through-hole: its position on the entry and exit faces, measured from the two edges it is near.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HoleSpec {
    pub diameter_mm: f64,
    /// Distances from the two adjacent edges on the entry face, in that face's (u, v).
    pub entry_mm: [f64; 2],
    /// The same on the exit face, expressed in the entry face's order (see [`CubeSpec::face`]).
    pub exit_mm: [f64; 2],
    /// Which drilling machine drilled it (index into the configured offsets).
    pub machine: usize,
}

/// A protrusion seen beyond one edge of one face image.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BumpSpec {
    /// Die label of the face whose outline shows it.
    pub face: u8,
    /// Side in the face's own frame (orientation 0).
    pub side: Side,
    /// Position of the bump centre along the side, as a fraction 0‥1 of its length.
    pub at: f64,
    pub width_mm: f64,
    pub height_mm: f64,
}

/// One simulated cube with its complete ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CubeSpec {
    pub id: String,
    /// Edge lengths Lx, Ly, Lz.
    pub lengths_mm: [f64; 3],
    /// Holes along X, Y, Z.
    pub holes: [HoleSpec; 3],
    pub bumps: Vec<BumpSpec>,
}

/// A bump placed on an image-aligned face layout.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayoutBump {
    pub side: Side,
    /// Centre along the side: x for top/bottom, y for left/right, in layout mm.
    pub along_mm: f64,
    pub width_mm: f64,
    pub height_mm: f64,
}

/// A face as it lies in the image before tilt: rectangle `[0, size_x] × [0, size_y]` (mm, x right,
/// y down), the hole, and the protrusions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaceLayout {
    pub face: u8,
    pub orientation: u8,
    pub size_x_mm: f64,
    pub size_y_mm: f64,
    pub hole_centre_mm: [f64; 2],
    pub hole_d_mm: f64,
    pub bumps: Vec<LayoutBump>,
}

impl FaceLayout {
    /// Distance of the hole centre from the nearer vertical edge.
    pub fn x_hole_mm(&self) -> f64 {
        self.hole_centre_mm[0].min(self.size_x_mm - self.hole_centre_mm[0])
    }
    /// Distance of the hole centre from the nearer horizontal edge.
    pub fn y_hole_mm(&self) -> f64 {
        self.hole_centre_mm[1].min(self.size_y_mm - self.hole_centre_mm[1])
    }

    /// The layout turned 90° clockwise in the image.
    fn turned_cw(&self) -> FaceLayout {
        let h = self.size_y_mm;
        let turn = |p: [f64; 2]| [h - p[1], p[0]];
        let bumps = self
            .bumps
            .iter()
            .map(|b| {
                let base = match b.side {
                    Side::Top => [b.along_mm, 0.0],
                    Side::Bottom => [b.along_mm, self.size_y_mm],
                    Side::Left => [0.0, b.along_mm],
                    Side::Right => [self.size_x_mm, b.along_mm],
                };
                let p = turn(base);
                let side = b.side.turned_cw();
                let along_mm = if matches!(side, Side::Top | Side::Bottom) { p[0] } else { p[1] };
                LayoutBump { side, along_mm, ..b.clone() }
            })
            .collect();
        FaceLayout {
            face: self.face,
            orientation: (self.orientation + 1) % 4,
            size_x_mm: self.size_y_mm,
            size_y_mm: self.size_x_mm,
            hole_centre_mm: turn(self.hole_centre_mm),
            hole_d_mm: self.hole_d_mm,
            bumps,
        }
    }
}

/// Die label of the face opposite `face`.
pub fn opposite_face(face: u8) -> u8 {
    7 - face
}

/// Axis (0 = X, 1 = Y, 2 = Z) normal to a face.
pub fn face_axis(face: u8) -> usize {
    match face {
        2 | 5 => 0,
        3 | 4 => 1,
        _ => 2,
    }
}

impl CubeSpec {
    /// Draws one cube of the population.
    pub fn sample<R: Rng>(id: String, pop: &PopulationConfig, defects: &DefectConfig, rng: &mut R) -> Self {
        let lengths_mm = [(); 3].map(|_| gauss(rng, pop.size_mean_mm, pop.size_sd_mm));
        let hole = |rng: &mut R| {
            let machine = if pop.hole_machine_offsets_mm.is_empty() {
                0
            } else {
                rng.random_range(0..pop.hole_machine_offsets_mm.len())
            };
            let offset = pop.hole_machine_offsets_mm.get(machine).copied().unwrap_or(0.0);
            let peak_mm = pop.hole_nominal_mm + offset;
            let entry_mm = [(); 2].map(|_| {
                if pop.hole_wide_fraction > 0.0 && rng.random_bool(pop.hole_wide_fraction.min(1.0)) {
                    gauss(rng, pop.hole_nominal_mm, pop.hole_wide_sd_mm)
                } else {
                    gauss(rng, peak_mm, pop.hole_machine_sd_mm)
                }
            });
            let exit_mm = entry_mm.map(|e| e + gauss(rng, 0.0, pop.hole_wander_sd_mm));
            HoleSpec { diameter_mm: gauss(rng, pop.hole_d_mean_mm, pop.hole_d_sd_mm), entry_mm, exit_mm, machine }
        };
        let holes = [hole(rng), hole(rng), hole(rng)];
        let mut bumps = Vec::new();
        if rng.random_bool(defects.bump_cube_fraction) {
            let n = rng.random_range(1..=2);
            for _ in 0..n {
                bumps.push(BumpSpec {
                    face: rng.random_range(1..=6),
                    side: Side::from_index(rng.random_range(0..4)),
                    at: rng.random_range(0.15..0.85),
                    width_mm: rng.random_range(defects.bump_width_mm[0]..=defects.bump_width_mm[1]),
                    height_mm: rng.random_range(defects.bump_height_mm[0]..=defects.bump_height_mm[1]),
                });
            }
        }
        CubeSpec { id, lengths_mm, holes, bumps }
    }

    /// The face in its own frame (orientation 0: hole near the top-left corner).
    pub fn face(&self, face: u8) -> FaceLayout {
        let [lx, ly, lz] = self.lengths_mm;
        let h = &self.holes[face_axis(face)];
        let (size_x_mm, size_y_mm, hole_centre_mm) = match face {
            1 => (lx, ly, h.entry_mm),
            6 => (ly, lx, [h.exit_mm[1], h.exit_mm[0]]),
            2 => (ly, lz, h.entry_mm),
            5 => (lz, ly, [h.exit_mm[1], h.exit_mm[0]]),
            3 => (lx, lz, h.entry_mm),
            _ => (lz, lx, [h.exit_mm[1], h.exit_mm[0]]),
        };
        let bumps = self
            .bumps
            .iter()
            .filter(|b| b.face == face)
            .map(|b| {
                let len = if matches!(b.side, Side::Top | Side::Bottom) { size_x_mm } else { size_y_mm };
                LayoutBump { side: b.side, along_mm: b.at * len, width_mm: b.width_mm, height_mm: b.height_mm }
            })
            .collect();
        FaceLayout { face, orientation: 0, size_x_mm, size_y_mm, hole_centre_mm, hole_d_mm: h.diameter_mm, bumps }
    }

    /// The face as it lies on the platform in `orientation` (0‥3).
    pub fn face_in_orientation(&self, face: u8, orientation: u8) -> FaceLayout {
        let mut layout = self.face(face);
        for _ in 0..orientation % 4 {
            layout = layout.turned_cw();
        }
        layout
    }
}

/// A normal deviate with the given mean and standard deviation.
pub fn gauss<R: Rng>(rng: &mut R, mean: f64, sd: f64) -> f64 {
    let z: f64 = rng.sample(StandardNormal);
    mean + sd * z
}

/// The id of the `i`-th calibration cube; cube 0 is the reference cube.
pub fn campaign_cube_id(seed: u64, i: usize) -> String {
    if i == 0 {
        format!("ref{seed}")
    } else {
        format!("cal{seed}-{i:02}")
    }
}

/// The reference cube of a campaign of `seed`: its first cube, drawn as `acquire` draws it (clean,
/// no protrusions).
pub fn reference_cube(seed: u64, sim: &super::SimConfig) -> CubeSpec {
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(super::mix_seed(&[seed, 0xCA1]));
    let cube = CubeSpec::sample(campaign_cube_id(seed, 0), &sim.population, &sim.defects, &mut rng);
    CubeSpec { bumps: vec![], ..cube }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn cube() -> CubeSpec {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        CubeSpec::sample("c".into(), &PopulationConfig::default(), &DefectConfig::default(), &mut rng)
    }

    #[test]
    fn orientation_moves_hole_to_corner() {
        let c = cube();
        for face in 1..=6 {
            for o in 0..4u8 {
                let l = c.face_in_orientation(face, o);
                let right = l.hole_centre_mm[0] > l.size_x_mm / 2.0;
                let bottom = l.hole_centre_mm[1] > l.size_y_mm / 2.0;
                let corner = match (right, bottom) {
                    (false, false) => 0,
                    (true, false) => 1,
                    (true, true) => 2,
                    (false, true) => 3,
                };
                assert_eq!(corner, o, "face {face} orientation {o}");
                // Distances to the nearer edges are invariant under turning.
                let l0 = c.face(face);
                assert!((l.x_hole_mm().min(l.y_hole_mm()) - l0.x_hole_mm().min(l0.y_hole_mm())).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn the_faces_are_those_of_the_solid_in_the_cube_frame() {
        // Each face's hole, put into the cube frame through the face's frame, lies on one straight
        // line with its pair's (a straight hole: no wander), and each face's sides are the solid's.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pop = PopulationConfig { hole_wander_sd_mm: 0.0, ..PopulationConfig::default() };
        for i in 0..20 {
            let c = CubeSpec::sample(i.to_string(), &pop, &DefectConfig::default(), &mut rng);
            for low in 1..=3u8 {
                let high = opposite_face(low);
                let point = |label: u8| {
                    let l = c.face(label);
                    let f = crate::cube_frame::face_frame(label).unwrap();
                    assert_eq!(f.size(c.lengths_mm), [l.size_x_mm, l.size_y_mm], "face {label}");
                    f.point(l.hole_centre_mm, c.lengths_mm)
                };
                let (p, q) = (point(low), point(high));
                let axis = face_axis(low);
                for k in (0..3).filter(|&k| k != axis) {
                    assert!((p[k] - q[k]).abs() < 1e-9, "cube {i} faces {low}/{high}: {p:?} {q:?}");
                }
            }
        }
    }

    #[test]
    fn opposite_faces_share_dimensions() {
        let c = cube();
        for face in 1..=3u8 {
            let a = c.face(face);
            let b = c.face(opposite_face(face));
            assert_eq!((a.size_x_mm, a.size_y_mm), (b.size_y_mm, b.size_x_mm));
        }
    }

    #[test]
    fn population_statistics() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pop = PopulationConfig::default();
        let n = 4000;
        let (mut s, mut s2, mut h, mut h2) = (0.0, 0.0, 0.0, 0.0);
        for i in 0..n {
            let c = CubeSpec::sample(i.to_string(), &pop, &DefectConfig::default(), &mut rng);
            s += c.lengths_mm[0];
            s2 += c.lengths_mm[0].powi(2);
            h += c.holes[2].entry_mm[0];
            h2 += c.holes[2].entry_mm[0].powi(2);
        }
        let n = n as f64;
        let sd = |a: f64, b: f64| (b / n - (a / n).powi(2)).sqrt();
        assert!((s / n - 10.215).abs() < 0.002);
        assert!((sd(s, s2) - 0.023).abs() < 0.002, "size sd {}", sd(s, s2));
        assert!((h / n - 2.92).abs() < 0.006);
        assert!((sd(h, h2) - 0.080).abs() < 0.005, "hole sd {}", sd(h, h2));
    }
}
