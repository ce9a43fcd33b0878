//! The station's fixed geometry, shared by the controller and the simulation (which imports it
//! from here, never the other way): the eight platforms and the carousel positions, which camera
//! looks at which face, the sorting valve's boxes and the robot's 48 slots.
//!
//! Positions are counted in 45° steps from the load position in the direction of motion: 0 load,
//! 1 imaging point 1 (cameras 1‥3, faces 1‥3), 2 imaging point 2 (cameras 4‥6, faces 6, 5, 4 after
//! the roll), 3 the drop into the sorting valve. Platform `p` (1‥8) sits at position
//! `(p − 1 + steps) mod 8`. In robot mode the stage stops half way between 2 and 3 (22.5°), where
//! the arm picks.

pub const PLATFORMS: usize = 8;
pub const CAMERAS: usize = 6;
pub const LOAD_POSITION: usize = 0;
pub const POINT1_POSITION: usize = 1;
pub const POINT2_POSITION: usize = 2;
/// A cube arriving here falls off its platform into the funnel of the sorting valve.
pub const DROP_POSITION: usize = 3;
/// Slots of the robot's sorting box (one per category).
pub const SLOTS: usize = 48;

/// The imaging point (1 or 2) of camera 1‥6.
pub fn imaging_point(camera: usize) -> u8 {
    if camera <= 3 {
        1
    } else {
        2
    }
}

/// The station's die label of the face camera `camera` (1‥6) sees: cameras 1‥3 at point 1 see
/// faces 1‥3, cameras 4‥6 at point 2 see their opposites 6, 5, 4.
pub fn station_face(camera: usize) -> u8 {
    match camera {
        1..=3 => camera as u8,
        4 => 6,
        5 => 5,
        _ => 4,
    }
}

/// Servo angle per box, shared by the controller's configuration and the simulated world.
#[derive(Clone, Debug, PartialEq)]
pub struct ValveGeometry {
    pub boxes: Vec<(String, u32)>,
    /// A pulse within this many degrees of a box's angle lands in that box.
    pub capture_deg: f64,
}

impl ValveGeometry {
    /// The box a servo pulse of `pulse_us` (500‥2500 µs for 0‥180°) points at.
    pub fn box_at(&self, pulse_us: u64) -> Option<String> {
        let deg = (pulse_us as f64 - 500.0) / 2000.0 * 180.0;
        self.boxes
            .iter()
            .map(|(name, a)| (name, (deg - *a as f64).abs()))
            .filter(|(_, d)| *d <= self.capture_deg)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(n, _)| n.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_faces_and_points() {
        let faces: Vec<u8> = (1..=6).map(station_face).collect();
        assert_eq!(faces, [1, 2, 3, 6, 5, 4], "opposite faces of a die add up to 7");
        assert_eq!((1..=6).map(imaging_point).collect::<Vec<_>>(), [1, 1, 1, 2, 2, 2]);
    }

    #[test]
    fn the_valve_pulse_names_the_box() {
        let v = ValveGeometry { boxes: vec![("acceptable".into(), 30), ("defective".into(), 150)], capture_deg: 10.0 };
        // 30° → 500 + 30/180·2000 = 833 µs.
        assert_eq!(v.box_at(833).as_deref(), Some("acceptable"));
        assert_eq!(v.box_at(2167).as_deref(), Some("defective"));
        assert_eq!(v.box_at(1500), None, "90° lies between the boxes");
    }
}
