//! From the screened inventory to detector planes: the fibre-insertion model, its Monte Carlo
//! ([`mc`]) and the assembly planner ([`plan`]). Pure functions over [`Hole`]s and
//! [`InventoryCube`]s; the command line reads and writes the files.
//!
//! # The fibre-insertion model
//!
//! Detector frame: planes of `cols × rows` cubes lie flat, stacked along Z; a fibre runs along X
//! through every cube of a row of a plane (an *X line*, `cols` cubes), along Y through every cube of
//! a column of a plane (a *Y line*, `rows` cubes) and along Z through the cube at the same
//! `(row, col)` of every plane (a *Z line*, `planes` cubes). Each cube lies in one of the six poses
//! of [`crate::cube_frame::POSES`] that put a hole on every fibre: the hole the classifier chose
//! along Z, its X pair along X. A hole is described by its two ends — where the fibre enters and
//! leaves the cube — each as the two detector coordinates across the fibre, measured from the
//! turned cube's lowest corner (X hole `(y, z)`, Y hole `(x, z)`, Z hole `(x, y)`), and its diameter.
//!
//! **What positions a cube: its edges.** A plane is packed cube against cube from the corner of its
//! assembly frame, and the planes are stacked on one another in the mechanical box, each cube on
//! the cube below it. So a cube's lowest corner is the sum of the sizes of the cubes between it and
//! the frame: along X the cubes before it in its row, along Y those before it in its column, along
//! Z those below it in its stack. The fishing lines the paper threads through each plane (§1) go
//! through the holes where the packing puts them; they hold the cubes, they cannot move a packed
//! cube. (The small overlaps this allows between diagonal neighbours, tens of µm, are ignored.)
//!
//! What follows, each a [`Term`] that `--without TERM` leaves out to show what it contributes:
//!
//! - **the junction** (always): the fibre is flexible on the scale of a cube and passes a hole as a
//!   short straight bore. What blocks it is the step between the exit of one hole and the entry of
//!   the next, where two cubes touch: two discs of diameters `d₁`, `d₂` whose centres are `δ` apart
//!   leave a lens through which a fibre of diameter `d_f` passes when `δ ≤ (d₁ + d₂)/2 − d_f`. The
//!   allowance `d_hole − d_f` is 0.5 mm with the paper's 1.5 mm holes and 1.0 mm fibres (§1:
//!   "a misalignment of more than 0.5 mm between adjacent cubes prevents fiber insertion");
//!   `--allowance-mm` changes it. Measured hole diameters count.
//! - [`Term::Size`]: the build-up of sizes along rows and columns in a plane (the paper's
//!   argument, §1: deviations that accumulate along 192 cubes). Without it every cube sits at the
//!   nominal pitch.
//! - [`Term::Height`]: the build-up of heights from plane to plane: a cube of plane `k` sits on the
//!   `k` cubes below it. Without it every plane lies at `k` nominal heights.
//! - [`Term::Wander`]: a hole's exit differs from its entry (the station measures both ends; the
//!   drill wanders). Without it both ends are their mean.
//! - [`Term::Ends`]: a fibre line ends in the mechanical box's walls, whose fibre holes (nominal
//!   diameter) are at the nominal grid: `i` nominal sizes plus the nominal hole position. Each
//!   Z line registers its planes to the same wall holes, so how the separately assembled planes'
//!   Z holes meet is the build-up of each plane from the same frame corner. Without it a line is
//!   judged between its own cubes only.
//! - [`Term::Box`]: a row's, a column's and a stack's total length must fit the mechanical box:
//!   `n` nominal sizes plus a clearance (`--box-clearance-mm`, default 1.0 mm — a choice; the paper
//!   gives no figure). A line whose row, column or stack is longer fails.
//! - [`Term::Tails`] is a part of the simulated population, not of the geometry ([`mc`]).
//!
//! Parameters ([`FibreModel`]): hole 1.5 mm and fibre 1.0 mm (Kuraray Y11, §1), nominal cube size
//! 10.215 mm and hole position 2.92 mm (the simulated population's, [`crate::sim::config`]).
//!
//! # The population ([`crate::sim::config::PopulationConfig::paper_with_tails`])
//!
//! Each parameter from a figure of the paper, each other figure a check (docs/production.md, "From inventory
//! to detector", has the measured checks and the sensitivity to the tail):
//!
//! - sizes: sd 23 µm (§1, "the standard deviations in cube size and hole position were about 23 µm
//!   and 80 µm");
//! - hole positions: two drilling machines 80 µm apart, each with sd 34 µm (§4.2, the double peak of
//!   the hole-position histograms), and a tail — 14 % of the coordinates from a component of sd
//!   170 µm — which brings the overall sd to the 80 µm of §1 and is set from the prototype's
//!   rejection of about 20 % of the cubes (§5.1);
//! - checks: the categories' 3.1 % rejection (§5.2), "more than half of the fiber holes would become
//!   unusable" without screening (§1), and SuperFGD's "removal of approximately 5 %" after which
//!   every fibre went in (§1) — which this tail does not meet: it needs a tail of 100 µm or less.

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

/// A part of the model that `--without` leaves out (see the module's documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Term {
    Size,
    Height,
    Wander,
    Ends,
    Box,
    Tails,
}

impl Term {
    pub const ALL: [Term; 6] = [Term::Size, Term::Height, Term::Wander, Term::Ends, Term::Box, Term::Tails];

    pub fn as_str(self) -> &'static str {
        match self {
            Term::Size => "size",
            Term::Height => "height",
            Term::Wander => "wander",
            Term::Ends => "ends",
            Term::Box => "box",
            Term::Tails => "tails",
        }
    }
}

impl std::fmt::Display for Term {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Term {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Term::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown part '{s}': size, height, wander, ends, box or tails"))
    }
}

/// One through-hole of a placed cube: its two ends across the fibre, and its diameter.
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

    /// The hole's `(entry, exit)` across the fibre, from a cube at `place_mm`; without `wander`
    /// ([`Term::Wander`] left out) both are their mean.
    pub fn ends(&self, place_mm: [f32; 2], wander: bool) -> ([f32; 2], [f32; 2]) {
        let (entry, exit) = if wander {
            (self.entry_mm, self.exit_mm)
        } else {
            let m = [(self.entry_mm[0] + self.exit_mm[0]) / 2.0, (self.entry_mm[1] + self.exit_mm[1]) / 2.0];
            (m, m)
        };
        let at = |p: [f32; 2]| [p[0] + place_mm[0], p[1] + place_mm[1]];
        (at(entry), at(exit))
    }
}

/// The fibre, the box and which terms of the model are on.
#[derive(Clone, Debug, PartialEq)]
pub struct FibreModel {
    pub hole_nominal_d_mm: f64,
    /// Hole diameter minus fibre diameter.
    pub allowance_mm: f64,
    pub cube_nominal_mm: f64,
    /// Nominal distance of a hole from its two near edges.
    pub hole_offset_mm: f64,
    pub box_clearance_mm: f64,
    pub without: Vec<Term>,
}

impl Default for FibreModel {
    fn default() -> Self {
        Self {
            hole_nominal_d_mm: 1.5,
            allowance_mm: 0.5,
            cube_nominal_mm: 10.215,
            hole_offset_mm: 2.92,
            box_clearance_mm: 1.0,
            without: Vec::new(),
        }
    }
}

/// One cube of a line as the fibre meets it: its hole and where its lowest corner lies across the
/// fibre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineCube {
    pub hole: Hole,
    pub place_mm: [f32; 2],
}

/// The fibre's passage through one line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineCheck {
    pub pass: bool,
    /// Largest step between neighbouring holes along the line (and the walls), µm.
    pub worst_um: f64,
    /// Smallest margin left at a junction (allowed − step), µm; negative where the fibre is blocked.
    pub margin_um: f64,
    /// Index of the first cube the fibre cannot enter (the number of cubes: the far wall), if any.
    pub blocked_at: Option<usize>,
    /// How much longer than the box the line's row, column or stack is, µm (0 when it fits).
    pub too_long_um: f64,
}

/// The box's wall holes a line ends in, across the fibre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Walls {
    pub entry_mm: [f32; 2],
    pub exit_mm: [f32; 2],
}

impl FibreModel {
    pub fn with(&self, term: Term) -> bool {
        !self.without.contains(&term)
    }

    pub fn fibre_d_mm(&self) -> f64 {
        self.hole_nominal_d_mm - self.allowance_mm
    }

    /// The step (mm) between two hole ends and what the fibre allows there (mm).
    pub fn step(&self, from: [f32; 2], from_d: f32, to: [f32; 2], to_d: f32) -> (f64, f64) {
        let da = from[0] as f64 - to[0] as f64;
        let db = from[1] as f64 - to[1] as f64;
        (da.hypot(db), (from_d as f64 + to_d as f64) / 2.0 - self.fibre_d_mm())
    }

    /// The ends of a cube's hole where the fibre meets them: `(entry, exit)` across the fibre.
    pub fn ends(&self, c: &LineCube) -> ([f32; 2], [f32; 2]) {
        c.hole.ends(c.place_mm, self.with(Term::Wander))
    }

    /// Whether the fibre passes the whole line, in order, between its walls (when the
    /// [`Term::Ends`] term is on), with the line's excess length over the box.
    pub fn check_line(&self, cubes: &[LineCube], walls: Option<Walls>, too_long_mm: f64) -> LineCheck {
        let mut out = LineCheck {
            pass: true,
            worst_um: 0.0,
            margin_um: f64::INFINITY,
            blocked_at: None,
            too_long_um: if self.with(Term::Box) { too_long_mm.max(0.0) * 1000.0 } else { 0.0 },
        };
        let wall_d = self.hole_nominal_d_mm as f32;
        let walls = walls.filter(|_| self.with(Term::Ends));
        let mut junction = |i: usize, (step, allowed): (f64, f64)| {
            out.worst_um = out.worst_um.max(step * 1000.0);
            out.margin_um = out.margin_um.min((allowed - step) * 1000.0);
            if step > allowed && out.blocked_at.is_none() {
                out.pass = false;
                out.blocked_at = Some(i);
            }
        };
        let mut prev: Option<([f32; 2], f32)> = walls.map(|w| (w.entry_mm, wall_d));
        for (i, c) in cubes.iter().enumerate() {
            let (entry, exit) = self.ends(c);
            if let Some((p, d)) = prev {
                junction(i, self.step(p, d, entry, c.hole.d_mm));
            }
            prev = Some((exit, c.hole.d_mm));
        }
        if let (Some(w), Some((p, d))) = (walls, prev) {
            junction(cubes.len(), self.step(p, d, w.exit_mm, wall_d));
        }
        if cubes.iter().any(|c| (c.hole.d_mm as f64) < self.fibre_d_mm()) {
            out.pass = false;
            out.blocked_at = out.blocked_at.or(Some(0));
        }
        if out.too_long_um > 0.0 {
            out.pass = false;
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
        LineCube { hole: Hole::straight(a, b, 1.5), place_mm: [0.0, 0.0] }
    }

    fn check(line: &[LineCube]) -> LineCheck {
        FibreModel::default().check_line(line, None, 0.0)
    }

    #[test]
    fn a_line_of_perfect_cubes_passes_with_the_whole_clearance() {
        let line = vec![cube(2.92, 2.92); 192];
        let r = check(&line);
        assert!(r.pass);
        assert_eq!(r.worst_um, 0.0);
        // 1.5 mm holes, 1.0 mm fibre: 0.5 mm of lens at every junction.
        assert!((r.margin_um - 500.0).abs() < 1e-3, "{}", r.margin_um);
    }

    #[test]
    fn one_hole_beyond_the_clearance_blocks_the_fibre_there() {
        let mut line = vec![cube(2.92, 2.92); 10];
        line[6] = cube(2.92 + 0.52, 2.92);
        let r = check(&line);
        assert!(!r.pass);
        assert_eq!(r.blocked_at, Some(6));
        assert!((r.worst_um - 520.0).abs() < 0.01, "{}", r.worst_um);
        // 0.49 mm: inside the 0.5 mm lens.
        line[6] = cube(2.92 + 0.49, 2.92);
        assert!(check(&line).pass);
    }

    #[test]
    fn the_step_is_diagonal_and_counts_both_coordinates() {
        // 0.3 mm and 0.39 mm: 0.492 mm apart, inside the 0.5 mm allowance; 0.31 and 0.4: 0.506 mm.
        let line = [cube(2.92, 2.92), cube(3.22, 3.31)];
        assert!(check(&line).pass);
        let line = [cube(2.92, 2.92), cube(3.23, 3.32)];
        assert!(!check(&line).pass);
    }

    #[test]
    fn a_drift_passes_between_cubes_but_not_into_the_box_wall() {
        // 0.1 mm per cube over 20 cubes: never more than 0.1 mm between neighbours, so the line
        // passes on its own; ended in the box's wall holes at the nominal place, the last cube's
        // exit is 1.9 mm off the far wall's hole.
        let line: Vec<LineCube> = (0..20).map(|i| cube(2.92 + 0.1 * i as f32, 2.92)).collect();
        assert!(check(&line).pass);
        let walls = Walls { entry_mm: [2.92, 2.92], exit_mm: [2.92, 2.92] };
        let r = FibreModel::default().check_line(&line, Some(walls), 0.0);
        assert!(!r.pass);
        assert_eq!(r.blocked_at, Some(20), "at the far wall");
        assert!((r.worst_um - 1900.0).abs() < 0.1, "{}", r.worst_um);
        let without = FibreModel { without: vec![Term::Ends], ..FibreModel::default() };
        assert!(without.check_line(&line, Some(walls), 0.0).pass);
    }

    #[test]
    fn a_row_longer_than_the_box_fails_and_the_allowance_is_an_option() {
        let line = vec![cube(2.92, 2.92); 4];
        let r = FibreModel::default().check_line(&line, None, 0.2);
        assert!(!r.pass);
        assert!((r.too_long_um - 200.0).abs() < 1e-9);
        // A 0.3 mm allowance (1.2 mm fibre): a 0.35 mm step blocks.
        let tight = FibreModel { allowance_mm: 0.3, ..FibreModel::default() };
        let line = [cube(2.92, 2.92), cube(3.27, 2.92)];
        assert!(check(&line).pass);
        assert!(!tight.check_line(&line, None, 0.0).pass);
    }

    #[test]
    fn wander_inside_a_cube_moves_its_exit_and_the_place_moves_both_ends() {
        let mut a = cube(2.92, 2.92);
        a.hole.exit_mm = [2.92 + 0.3, 2.92];
        let b = cube(2.92 - 0.25, 2.92);
        // exit at +0.3, next entry at −0.25: 0.55 mm step.
        assert!(!check(&[a, b]).pass);
        let mut b2 = b;
        b2.place_mm = [0.1, 0.0];
        assert!(check(&[a, b2]).pass);
    }

    #[test]
    fn smaller_holes_leave_less_lens() {
        let mut b = cube(2.92 + 0.4, 2.92);
        b.hole.d_mm = 1.28; // allowance (1.5 + 1.28)/2 − 1.0 = 0.39 mm < 0.4 mm
        assert!(!check(&[cube(2.92, 2.92), b]).pass);
        b.hole.d_mm = 0.95; // narrower than the fibre: blocked wherever it is
        b.hole.entry_mm = [2.92, 2.92];
        b.hole.exit_mm = [2.92, 2.92];
        assert!(!check(&[cube(2.92, 2.92), b]).pass);
    }
}
