//! From the screened inventory to detector planes: the fibre-insertion model, its Monte Carlo
//! ([`mc`]) and the assembly planner ([`plan`]). Pure functions over [`Hole`]s and
//! [`InventoryCube`]s; the command line reads and writes the files.
//!
//! # The fibre-insertion model
//!
//! Detector frame: planes of `cols × rows` cubes; a fibre runs along X through every cube of a row
//! of a plane (an *X line*, `cols` cubes), along Y through every cube of a column of a plane (a
//! *Y line*, `rows` cubes) and along Z through the cube at the same `(row, col)` of every plane (a
//! *Z line*, `planes` cubes). Each cube is placed with its Z hole (the one closest to nominal, as
//! the classifier names it) along Z and its X and Y holes along X and Y, orientation kept from the
//! station.
//!
//! A hole is described by its transverse position at its entry and at its exit face — the hole's
//! distances `(a, b)` from the two cube edges it runs near, in mm — and its diameter. The station
//! measures both ends (the drill wanders between them). `a` is the coordinate in the plane of the
//! cube's layer, `b` the other one (for a Z hole: `a` along X, `b` along Y).
//!
//! Assumptions, each a choice stated so that it can be argued with:
//!
//! 1. **The fibre is flexible on the scale of a cube and passes a hole as a short straight bore.**
//!    What blocks it is the step between the exit of one hole and the entry of the next, where the
//!    two cubes touch: two discs of diameters `d₁`, `d₂` whose centres are `δ` apart leave a lens
//!    through which a fibre of diameter `d_f` passes when `δ ≤ (d₁ + d₂)/2 − d_f`. With the paper's
//!    1.5 mm holes and 1.0 mm fibres that is the paper's criterion: neighbours misaligned by more
//!    than 0.5 mm block insertion (§1).
//! 2. **The fishing lines keep each line of cubes in place**, so misalignments do not accumulate
//!    along a plane (the paper threads fishing lines through every row before the fibres).
//! 3. **A cube is pressed sideways against its neighbour of the previous line** (the row below for an
//!    X line, the previous column for a Y line; in a Z line the cube's place in its plane has both):
//!    its transverse place moves by that neighbour's size deviation from nominal along the pressing
//!    direction. Cubes of the first row and column lie against the assembly frame; the out-of-plane
//!    coordinate of X and Y lines is set by the flat base plate (no shift).
//!
//! Parameters ([`FibreModel`]): fibre diameter 1.0 mm (Kuraray Y11, §1), nominal cube size 10.215 mm.
//!
//! The population ([`crate::sim::config::PopulationConfig::paper_with_tails`]): sizes sd 23 µm; hole
//! positions double-peaked with an overall sd of 80 µm, as the paper reports, and a tail (14 % of the
//! coordinates from a component of sd 170 µm) chosen so that the prototype's cuts reject 20 % of the
//! cubes and the 48 categories 3 %, the paper's figures (§6.1); the double peak alone would reject 8 %.
//!
//! What the model gives (`cubeqc assembly mc`, 2000 lines of 192 cubes, README): without screening
//! 22 % of the lines pass — the paper's "more than half unusable"; with the prototype's cuts or the
//! 48 categories all do. Leaving parts out (`--without`): the tail is what blocks fibres (without
//! it 99 % pass: a smooth 80 µm distribution almost never puts neighbours 0.5 mm apart); the
//! neighbour's size and the drill's wander each cost about one point.

pub mod inventory;
pub mod mc;
pub mod output;
pub mod plan;

pub use inventory::{InventoryCube, InventoryError};

/// Detector axis of a fibre line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Axis::X => "x",
            Axis::Y => "y",
            Axis::Z => "z",
        }
    }
}

impl std::fmt::Display for Axis {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One through-hole of a placed cube: transverse position at entry and exit, diameter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hole {
    pub entry_mm: [f32; 2],
    pub exit_mm: [f32; 2],
    pub d_mm: f32,
}

impl Hole {
    /// A hole drilled exactly at `(a, b)` through the whole cube.
    pub fn straight(a_mm: f32, b_mm: f32, d_mm: f32) -> Self {
        Self { entry_mm: [a_mm, b_mm], exit_mm: [a_mm, b_mm], d_mm }
    }
}

/// The fibre and what a junction lets through.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FibreModel {
    pub fibre_d_mm: f64,
    pub cube_nominal_mm: f64,
}

impl Default for FibreModel {
    fn default() -> Self {
        Self { fibre_d_mm: 1.0, cube_nominal_mm: 10.215 }
    }
}

/// One cube of a line as the fibre meets it: its hole and the shift of its place in the plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineCube {
    pub hole: Hole,
    pub shift_mm: [f32; 2],
}

/// The fibre's passage through one line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineCheck {
    pub pass: bool,
    /// Largest step between neighbouring holes along the line, µm.
    pub worst_um: f64,
    /// Smallest margin left at a junction (allowed − step), µm; negative where the fibre is blocked.
    pub margin_um: f64,
    /// Index of the first cube the fibre cannot enter, if any.
    pub blocked_at: Option<usize>,
}

impl FibreModel {
    /// Step (mm) and allowance (mm) of the junction from cube `a`'s exit into cube `b`'s entry.
    pub fn junction(&self, a: &LineCube, b: &LineCube) -> (f64, f64) {
        let da = (a.hole.exit_mm[0] + a.shift_mm[0]) as f64 - (b.hole.entry_mm[0] + b.shift_mm[0]) as f64;
        let db = (a.hole.exit_mm[1] + a.shift_mm[1]) as f64 - (b.hole.entry_mm[1] + b.shift_mm[1]) as f64;
        let allowed = (a.hole.d_mm as f64 + b.hole.d_mm as f64) / 2.0 - self.fibre_d_mm;
        (da.hypot(db), allowed)
    }

    /// Whether the fibre passes the whole line, in order.
    pub fn check_line(&self, cubes: &[LineCube]) -> LineCheck {
        let mut out = LineCheck { pass: true, worst_um: 0.0, margin_um: f64::INFINITY, blocked_at: None };
        for (i, w) in cubes.windows(2).enumerate() {
            let (step, allowed) = self.junction(&w[0], &w[1]);
            out.worst_um = out.worst_um.max(step * 1000.0);
            out.margin_um = out.margin_um.min((allowed - step) * 1000.0);
            if step > allowed && out.blocked_at.is_none() {
                out.pass = false;
                out.blocked_at = Some(i + 1);
            }
        }
        if cubes.iter().any(|c| (c.hole.d_mm as f64) < self.fibre_d_mm) {
            out.pass = false;
            out.blocked_at = out.blocked_at.or(Some(0));
        }
        if !out.margin_um.is_finite() {
            out.margin_um = 0.0;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(a: f32, b: f32) -> LineCube {
        LineCube { hole: Hole::straight(a, b, 1.5), shift_mm: [0.0, 0.0] }
    }

    #[test]
    fn a_line_of_perfect_cubes_passes_with_the_whole_clearance() {
        let line = vec![cube(2.92, 2.92); 192];
        let r = FibreModel::default().check_line(&line);
        assert!(r.pass);
        assert_eq!(r.worst_um, 0.0);
        // 1.5 mm holes, 1.0 mm fibre: 0.5 mm of lens at every junction.
        assert!((r.margin_um - 500.0).abs() < 1e-3, "{}", r.margin_um);
    }

    #[test]
    fn one_hole_beyond_the_clearance_blocks_the_fibre_there() {
        let mut line = vec![cube(2.92, 2.92); 10];
        line[6] = cube(2.92 + 0.52, 2.92);
        let r = FibreModel::default().check_line(&line);
        assert!(!r.pass);
        assert_eq!(r.blocked_at, Some(6));
        assert!((r.worst_um - 520.0).abs() < 0.01, "{}", r.worst_um);
        // 0.49 mm: inside the 0.5 mm lens.
        line[6] = cube(2.92 + 0.49, 2.92);
        assert!(FibreModel::default().check_line(&line).pass);
    }

    #[test]
    fn the_step_is_diagonal_and_counts_both_coordinates() {
        // 0.3 mm and 0.39 mm: 0.492 mm apart, inside the 0.5 mm allowance; 0.31 and 0.4: 0.506 mm.
        let line = [cube(2.92, 2.92), cube(3.22, 3.31)];
        assert!(FibreModel::default().check_line(&line).pass);
        let line = [cube(2.92, 2.92), cube(3.23, 3.32)];
        assert!(!FibreModel::default().check_line(&line).pass);
    }

    #[test]
    fn a_gradual_drift_passes_where_one_jump_does_not() {
        // 0.1 mm per cube over 20 cubes: 2 mm in all, never more than 0.1 mm between neighbours.
        let line: Vec<LineCube> = (0..20).map(|i| cube(2.92 + 0.1 * i as f32, 2.92)).collect();
        assert!(FibreModel::default().check_line(&line).pass);
    }

    #[test]
    fn wander_inside_a_cube_moves_its_exit_and_the_shift_moves_both_ends() {
        let mut a = cube(2.92, 2.92);
        a.hole.exit_mm = [2.92 + 0.3, 2.92];
        let b = cube(2.92 - 0.25, 2.92);
        // exit at +0.3, next entry at −0.25: 0.55 mm step.
        assert!(!FibreModel::default().check_line(&[a, b]).pass);
        let mut b2 = b;
        b2.shift_mm = [0.1, 0.0];
        assert!(FibreModel::default().check_line(&[a, b2]).pass);
    }

    #[test]
    fn smaller_holes_leave_less_lens() {
        let mut b = cube(2.92 + 0.4, 2.92);
        b.hole.d_mm = 1.28; // allowance (1.5 + 1.28)/2 − 1.0 = 0.39 mm < 0.4 mm
        assert!(!FibreModel::default().check_line(&[cube(2.92, 2.92), b]).pass);
        b.hole.d_mm = 0.95; // narrower than the fibre: blocked wherever it is
        b.hole.entry_mm = [2.92, 2.92];
        b.hole.exit_mm = [2.92, 2.92];
        assert!(!FibreModel::default().check_line(&[cube(2.92, 2.92), b]).pass);
    }
}
