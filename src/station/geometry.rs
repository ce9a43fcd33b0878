//! The station's fixed geometry, shared by the controller and the simulation (which imports it
//! from here, never the other way): the eight platforms and the carousel positions, which camera
//! looks at which face, the sorting valve's boxes and the layout of the robot's slot box.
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
/// Where the sorting arm picks in robot mode, in degrees from the load position: half way between
/// imaging point 2 and the drop.
pub const PICK_POSITION_DEG: f32 = 112.5;
/// A cube arriving here falls off its platform into the funnel of the sorting valve.
pub const DROP_POSITION: usize = 3;

/// The robot's sorting box: `blocks` blocks of `rows × columns` slots (`robot.box_layout`), one
/// block per axis of the Z hole, and how the categories of the criteria lie in it. Slot `n` holds
/// category `n`: category `axis × per_block + k + 1` goes to block `axis`, row `k / columns`,
/// column `k % columns`, so with the paper's 48 categories and its 3 × 4 × 4 box, slot 1 is block 1
/// row 1 column 1 and slot 17 the first of block 2. With a larger box than the categories need,
/// the slots past each block's categories stay empty.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SlotLayout {
    pub blocks: usize,
    pub rows: usize,
    pub columns: usize,
    /// Hole groups of the X face and of the Y face: categories per block are their product.
    pub x_groups: usize,
    pub y_groups: usize,
}

/// A slot box that cannot hold the criteria's categories.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "robot.box_layout = [{blocks}, {rows}, {columns}] has {blocks} blocks of {} slots, but the criteria's cuts \
     make 3 axes × {x_groups} × {y_groups} = {} categories, {} per block: set robot.box_layout to at least \
     [3, {x_groups}, {y_groups}] or use fewer cuts ([categories] in the criteria file)",
    rows * columns, 3 * x_groups * y_groups, x_groups * y_groups
)]
pub struct BoxTooSmall {
    pub blocks: usize,
    pub rows: usize,
    pub columns: usize,
    pub x_groups: usize,
    pub y_groups: usize,
}

impl SlotLayout {
    /// The layout of a box `[blocks, rows, columns]` for `x_groups × y_groups` categories per axis.
    pub fn new(box_layout: [u32; 3], x_groups: usize, y_groups: usize) -> Result<Self, BoxTooSmall> {
        let [blocks, rows, columns] = box_layout.map(|v| v as usize);
        let l = SlotLayout { blocks, rows, columns, x_groups, y_groups };
        if blocks < 3 || rows * columns < x_groups * y_groups {
            return Err(BoxTooSmall { blocks, rows, columns, x_groups, y_groups });
        }
        Ok(l)
    }

    /// The box the categories need, no larger: 3 blocks of X groups × Y groups.
    pub fn fitted(x_groups: usize, y_groups: usize) -> Self {
        SlotLayout { blocks: 3, rows: x_groups, columns: y_groups, x_groups, y_groups }
    }

    /// Categories (and slots in use): 3 × X groups × Y groups.
    pub fn categories(&self) -> usize {
        3 * self.per_block()
    }

    pub fn per_block(&self) -> usize {
        self.x_groups * self.y_groups
    }

    /// Block, row and column (from 0) of category `category`'s slot; none outside the categories.
    pub fn cell(&self, category: u8) -> Option<(usize, usize, usize)> {
        let c = category as usize;
        (1..=self.categories()).contains(&c).then(|| {
            let (block, k) = ((c - 1) / self.per_block(), (c - 1) % self.per_block());
            (block, k / self.columns, k % self.columns)
        })
    }

    /// The category whose slot is at block, row, column, if any.
    pub fn category_at(&self, block: usize, row: usize, column: usize) -> Option<u8> {
        let k = row * self.columns + column;
        (block < 3 && k < self.per_block() && row < self.rows && column < self.columns)
            .then(|| u8::try_from(block * self.per_block() + k + 1).ok())
            .flatten()
    }
}

impl Default for SlotLayout {
    /// The paper's box: 3 blocks of 4 × 4 slots for 48 categories.
    fn default() -> Self {
        Self::fitted(4, 4)
    }
}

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
    #[test]
    fn the_paper_s_box_puts_slot_17_first_in_block_2_and_a_larger_box_leaves_room() {
        let l = super::SlotLayout::new([3, 4, 4], 4, 4).unwrap();
        assert_eq!(l.categories(), 48);
        assert_eq!(l.cell(1), Some((0, 0, 0)));
        assert_eq!(l.cell(16), Some((0, 3, 3)));
        assert_eq!(l.cell(17), Some((1, 0, 0)));
        assert_eq!(l.cell(48), Some((2, 3, 3)));
        assert_eq!(l.cell(49), None);
        assert_eq!(l.cell(0), None);
        // 9 categories per block in a box of 4 × 5: row-major, the rest of the block empty.
        let l = super::SlotLayout::new([3, 4, 5], 3, 3).unwrap();
        assert_eq!(l.cell(7), Some((0, 1, 1)));
        assert_eq!(l.cell(10), Some((1, 0, 0)));
        assert_eq!(l.category_at(0, 1, 1), Some(7));
        assert_eq!(l.category_at(0, 1, 4), None);
        for c in 1..=27u8 {
            let (b, r, k) = l.cell(c).unwrap();
            assert_eq!(l.category_at(b, r, k), Some(c));
        }
    }

    #[test]
    fn a_box_too_small_for_the_categories_is_refused_with_the_numbers() {
        let e = super::SlotLayout::new([3, 4, 4], 9, 9).unwrap_err().to_string();
        assert!(e.contains("[3, 4, 4] has 3 blocks of 16 slots"), "{e}");
        assert!(e.contains("3 axes × 9 × 9 = 243 categories, 81 per block"), "{e}");
        assert!(e.contains("at least [3, 9, 9]"), "{e}");
        assert!(super::SlotLayout::new([2, 9, 9], 4, 4).is_err(), "one block per axis");
    }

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
