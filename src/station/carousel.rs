//! Which cube is on which platform: the controller's model of the carousel, pure and testable.
//!
//! Positions are counted in 45° steps from the load position in the direction of motion: 0 load,
//! 1 imaging point 1 (faces 1‥3), 2 imaging point 2 (faces 4‥6, after the roll), 3 the drop into
//! the sorting valve. Platform `p` (1‥8) sits at position `(p − 1 + steps) mod 8`.

use crate::analysis::FaceMeasurement;
use crate::frame::Frame;
use std::sync::Arc;

pub use super::geometry::PLATFORMS;
pub use super::geometry::{DROP_POSITION, LOAD_POSITION, POINT1_POSITION, POINT2_POSITION};

/// A cube's identity on the station: run and sequence number, and its database row.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CubeRef {
    pub db_id: i64,
    pub run: i64,
    pub seq: u64,
    /// `R-SSSSS`, e.g. `3-00017`.
    pub label: String,
    pub platform: usize,
    pub tag: Option<String>,
    pub truth: Option<crate::classify::Verdict>,
    /// The second-pass queue row it answers when it was loaded again for its second look.
    pub remeasures: Option<i64>,
    /// The reference cube of the periodic check: measured, never recorded as production, and
    /// put back into its nest.
    pub reference: bool,
}

pub fn cube_label(run: i64, seq: u64) -> String {
    format!("{run}-{seq:05}")
}

/// One analysed face.
#[derive(Clone, Debug)]
pub struct FaceResult {
    /// Station die label (cameras 1‥3 → faces 1‥3, cameras 4‥6 → faces 6, 5, 4).
    pub face: u8,
    pub camera: usize,
    pub platform: usize,
    /// Corrected when a calibration is in force.
    pub result: Result<FaceMeasurement, String>,
    /// Raw `[x_hole, y_hole, size_x, size_y]` when a calibration corrected them.
    pub raw_mm: Option<[f64; 4]>,
    pub status: String,
    /// The true `[x_hole, y_hole, size_x, size_y, hole_d]` (mm) of the simulated face.
    pub truth_mm: Option<[f64; 5]>,
    /// The frame it was measured on: sequence, exposure after the stage's READY, buffers
    /// discarded before it, clipped pixels.
    pub frame: Option<crate::hardware::FrameInfo>,
}

/// A cube on a platform of the carousel with what is known of it so far.
#[derive(Clone, Debug)]
pub struct Occupant {
    pub cube: CubeRef,
    /// Faces 1‥3 once analysed at point 1.
    pub point1: Vec<FaceResult>,
    /// Frames kept until the verdict decides whether they are archived.
    pub frames: Vec<(usize, Arc<Frame>)>,
    /// Where it goes, once its classification is committed.
    pub planned: Option<crate::station::record::Destination>,
}

#[derive(Clone, Debug, Default)]
pub struct Carousel {
    steps: u64,
    platforms: [Option<Occupant>; PLATFORMS],
}

impl Carousel {
    /// Platform (1‥8) at `position`.
    pub fn platform_at(&self, position: usize) -> usize {
        (position + PLATFORMS * 8 - (self.steps as usize) % PLATFORMS) % PLATFORMS + 1
    }

    pub fn at(&self, position: usize) -> Option<&Occupant> {
        self.platforms[self.platform_at(position) - 1].as_ref()
    }

    pub fn at_mut(&mut self, position: usize) -> Option<&mut Occupant> {
        let p = self.platform_at(position);
        self.platforms[p - 1].as_mut()
    }

    /// Puts a cube on the platform at `position`; false (and nothing changes) when it is occupied.
    pub fn put(&mut self, position: usize, occupant: Occupant) -> bool {
        let p = self.platform_at(position);
        if self.platforms[p - 1].is_some() {
            return false;
        }
        self.platforms[p - 1] = Some(occupant);
        true
    }

    /// The stage turned one 45° step: returns the cube that reached the drop (and fell off).
    pub fn advance(&mut self) -> Option<Occupant> {
        self.steps += 1;
        let p = self.platform_at(DROP_POSITION);
        self.platforms[p - 1].take()
    }

    /// The stage was homed to its index: platform 1 stands at the load position. Only for an empty
    /// carousel (the cubes are taken off before homing).
    pub fn set_at_index(&mut self) {
        debug_assert!(self.occupied() == 0, "homing with cubes on the carousel");
        self.steps = 0;
    }

    /// Takes every cube off (the operator clears the carousel).
    pub fn clear(&mut self) -> Vec<Occupant> {
        self.platforms.iter_mut().filter_map(Option::take).collect()
    }

    /// Takes off the cubes `which` selects.
    pub fn clear_where(&mut self, which: impl Fn(&Occupant) -> bool) -> Vec<Occupant> {
        let mut out = Vec::new();
        for slot in self.platforms.iter_mut() {
            if slot.as_ref().is_some_and(&which) {
                out.extend(slot.take());
            }
        }
        out
    }

    /// The cubes on the carousel, by platform.
    pub fn occupants(&self) -> impl Iterator<Item = &Occupant> {
        self.platforms.iter().flatten()
    }

    pub fn occupied(&self) -> usize {
        self.platforms.iter().flatten().count()
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Labels by position 0‥7 (for the status display).
    pub fn labels_by_position(&self) -> Vec<Option<String>> {
        (0..PLATFORMS).map(|pos| self.at(pos).map(|s| s.cube.label.clone())).collect()
    }
}

/// A face's four quantities in the face's own frame (independent of the orientation it lay in):
/// `[size_u, size_v, hole_u, hole_v]`.
pub fn face_frame_quad(m: &FaceMeasurement) -> [f64; 4] {
    if m.orientation.is_multiple_of(2) {
        [m.size_x_mm, m.size_y_mm, m.x_hole_mm, m.y_hole_mm]
    } else {
        [m.size_y_mm, m.size_x_mm, m.y_hole_mm, m.x_hole_mm]
    }
}

/// True when point 2 shows the faces point 1 already saw: the cube did not roll. Camera `k` and
/// `k + 3` look at opposite faces, whose sizes come swapped and whose hole positions differ by the
/// hole's wander and the two drillings (tens of µm); the same face seen twice agrees within the
/// measurement's reproducibility. Needs at least two comparable pairs, all alike within `tol_mm`.
pub fn did_not_roll(point1: &[FaceResult], point2: &[FaceResult], tol_mm: f64) -> bool {
    let mut pairs = 0;
    for a in point1 {
        let Some(b) = point2.iter().find(|b| b.camera == a.camera + 3) else { continue };
        let (Ok(ma), Ok(mb)) = (&a.result, &b.result) else { continue };
        let (qa, qb) = (face_frame_quad(ma), face_frame_quad(mb));
        if qa.iter().zip(qb.iter()).any(|(x, y)| (x - y).abs() > tol_mm) {
            return false;
        }
        pairs += 1;
    }
    pairs >= 2
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(label: &str) -> Occupant {
        Occupant {
            cube: CubeRef {
                db_id: 0,
                run: 1,
                seq: 0,
                label: label.into(),
                platform: 0,
                tag: None,
                truth: None,
                remeasures: None,
                reference: false,
            },
            point1: Vec::new(),
            frames: Vec::new(),
            planned: None,
        }
    }

    #[test]
    fn cubes_travel_load_point1_point2_drop() {
        let mut c = Carousel::default();
        assert_eq!(c.platform_at(LOAD_POSITION), 1);
        assert!(c.put(LOAD_POSITION, slot("a")));
        assert!(!c.put(LOAD_POSITION, slot("x")), "occupied platform refused");
        assert!(c.advance().is_none());
        assert_eq!(c.at(POINT1_POSITION).unwrap().cube.label, "a");
        assert_eq!(c.platform_at(POINT1_POSITION), 1);
        assert_eq!(c.platform_at(LOAD_POSITION), 8, "the next platform comes round");
        assert!(c.put(LOAD_POSITION, slot("b")));
        assert!(c.advance().is_none());
        assert_eq!(c.at(POINT2_POSITION).unwrap().cube.label, "a");
        assert_eq!(c.at(POINT1_POSITION).unwrap().cube.label, "b");
        assert_eq!(c.advance().unwrap().cube.label, "a", "a drops after three steps");
        assert_eq!(c.occupied(), 1);
        assert_eq!(c.advance().unwrap().cube.label, "b");
        assert_eq!(c.occupied(), 0);
        for _ in 0..4 {
            assert!(c.advance().is_none());
        }
        assert_eq!(c.platform_at(LOAD_POSITION), 1, "eight steps are a full turn");
    }

    fn face(camera: usize, q: [f64; 4], orientation: u8) -> FaceResult {
        let m = FaceMeasurement {
            size_x_mm: q[0],
            size_y_mm: q[1],
            x_hole_mm: q[2],
            y_hole_mm: q[3],
            orientation,
            ..Default::default()
        };
        FaceResult {
            face: 0,
            camera,
            platform: 1,
            result: Ok(m),
            raw_mm: None,
            status: "ok".into(),
            truth_mm: None,
            frame: None,
        }
    }

    #[test]
    fn a_cube_that_did_not_roll_is_recognised() {
        let p1 = vec![
            face(1, [10.20, 10.24, 2.90, 2.97], 0),
            face(2, [10.23, 10.19, 2.85, 2.99], 1),
            face(3, [10.21, 10.22, 2.93, 2.88], 2),
        ];
        // Rolled: opposite faces, sizes swapped, holes differ by tens of µm.
        let rolled = vec![
            face(4, [10.24, 10.20, 2.96, 2.92], 0),
            face(5, [10.19, 10.23, 3.01, 2.86], 0),
            face(6, [10.22, 10.21, 2.87, 2.91], 0),
        ];
        assert!(!did_not_roll(&p1, &rolled, 0.012));
        // Not rolled: the same faces in other orientations, within 3 µm.
        let same = vec![
            face(4, [10.2402, 10.2011, 2.9708, 2.9014], 1),
            face(5, [10.1898, 10.2303, 2.9877, 2.8512], 2),
            face(6, [10.2208, 10.2102, 2.8791, 2.9312], 3),
        ];
        assert!(did_not_roll(&p1, &same, 0.012));
        // One pair alone is not evidence.
        assert!(!did_not_roll(&p1[..1], &same, 0.012));
    }
}
