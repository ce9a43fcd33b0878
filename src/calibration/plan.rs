//! The calibration campaign on the real station (`cubeqc calibrate capture`): which cube to load,
//! how it is turned, and where its faces are seen. Pure: the command moves the stage and the
//! cameras; this only says what each load is and what each image shows.
//!
//! A load puts one calibration cube on the platform at the load position with faces `a`, `b`, `c`
//! (die labels) toward cameras 1, 2, 3, each turned by `orientation` quarter turns; after the roll
//! between the imaging points cameras 4, 5, 6 see the opposite faces (7 − a, 7 − b, 7 − c) in the
//! same orientation. The stage turns one platform per load, so 8 loads put a cube on every
//! platform; the orientation changes every 8 loads and the faces toward the cameras every 32, so
//! that 32 loads see every camera × platform × orientation once and 96 loads every face of the
//! cubes in each.

/// The point-1 face triples, turning the faces round the cameras (no two opposite in one).
const TRIPLES: [[u8; 3]; 3] = [[1, 2, 3], [2, 3, 1], [3, 1, 2]];

/// One load of the campaign.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Load {
    /// 0-based.
    pub index: usize,
    pub cube_id: String,
    /// The faces toward cameras 1, 2, 3.
    pub point1_faces: [u8; 3],
    /// Quarter turns, 0‥3.
    pub orientation: u8,
}

impl Load {
    /// The die face camera `camera` (1‥6) sees of this cube.
    pub fn face_seen_by(&self, camera: usize) -> u8 {
        match camera {
            1..=3 => self.point1_faces[camera - 1],
            _ => 7 - self.point1_faces[(camera.clamp(4, 6)) - 4],
        }
    }

    /// The operator's instruction for it.
    pub fn instruction(&self, total: usize, platform: usize) -> String {
        let [a, b, c] = self.point1_faces;
        format!(
            "load {} of {total}: cube {} on platform {platform}, face {a} toward camera 1, face {b} toward camera 2, \
             face {c} toward camera 3, turned {} quarter{} (orientation {})",
            self.index + 1,
            self.cube_id,
            self.orientation,
            if self.orientation == 1 { "" } else { "s" },
            self.orientation
        )
    }
}

/// `loads` loads cycling through `cubes` (at least 3: a cube falls off during the third turn after
/// it was loaded, so it can be loaded again one load later) on a carousel of `platforms`.
pub fn plan(cubes: &[String], loads: usize, platforms: usize) -> Vec<Load> {
    let platforms = platforms.max(1);
    (0..loads)
        .map(|n| Load {
            index: n,
            cube_id: cubes[n % cubes.len().max(1)].clone(),
            point1_faces: TRIPLES[(n / (platforms * 4)) % TRIPLES.len()],
            orientation: ((n / platforms) % 4) as u8,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirty_two_loads_see_every_camera_platform_and_orientation_once() {
        let cubes: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let p = plan(&cubes, 32, 8);
        // The stage turns one platform per load: load n lands on the n-th platform round.
        let mut seen = std::collections::BTreeSet::new();
        for l in &p {
            for camera in 1..=6 {
                seen.insert((camera, l.index % 8, l.orientation));
            }
        }
        assert_eq!(seen.len(), 6 * 8 * 4);
        assert_eq!(p[31].orientation, 3);
        assert_eq!(p[3].cube_id, "a", "the cubes cycle");
    }

    #[test]
    fn cameras_four_to_six_see_the_opposite_faces() {
        let l = Load { index: 0, cube_id: "x".into(), point1_faces: [2, 3, 1], orientation: 1 };
        assert_eq!((1..=6).map(|c| l.face_seen_by(c)).collect::<Vec<_>>(), vec![2, 3, 1, 5, 4, 6]);
        assert!(l.instruction(8, 1).contains("turned 1 quarter (orientation 1)"));
    }
}
