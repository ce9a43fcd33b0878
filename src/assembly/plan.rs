//! The assembly planner: places screened cubes into detector planes so that their X, Y and Z fibre
//! lines pass under the [`FibreModel`], and checks every line of the result.
//!
//! Positions are `(plane, row, col)`; `row` runs along Y, `col` along X; plane 0 lies on the base.
//!
//! The method, `O(n log n)` in the number of cubes and a few words of memory per cube beyond the
//! inventory itself:
//!
//! 1. **Choose** the cubes: non-defective cubes with six measured faces; acceptable ones first, then
//!    by their largest hole offset from nominal; those the planes do not need are listed as such.
//! 2. **Rows from similar X holes.** The chosen cubes are ordered by the X hole's measured position
//!    along a serpentine through `(a, b)` (strips in `a`, alternating direction in `b`), so
//!    neighbours in the order have nearby holes, and cut into groups of `cols` cubes: one row each.
//!    Group `g` becomes row `g / planes` of plane `g % planes`, so that consecutive groups — the most
//!    alike — lie at the same row of successive planes.
//! 3. **Columns from similar Y holes.** Within a row, cubes are ordered the same way by their Y
//!    hole: the cube at column `c` of every row is then the `c`-th of similar distributions.
//! 4. **Z lines from similar Z holes.** At every `(row, col)` the cubes of the successive planes
//!    (which came from consecutive, alike groups) are ordered once more by their Z hole.
//!
//! The categories (1–48) are the coarse form of step 2–4; the planner uses the measured values
//! themselves, which the categories' 500 µm groups would blur.

use super::inventory::{InventoryCube, Unplaced};
use super::{Axis, FibreModel, LineCheck, LineCube};
use crate::classify::Verdict;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("plane {0:?}: give COLSxROWS, e.g. 192x182")]
    Shape(String),
    #[error("{available} placeable cubes: {planes} plane(s) of {cols}x{rows} need {needed}")]
    TooFew { available: usize, planes: usize, cols: usize, rows: usize, needed: usize },
}

/// The size of a plane in cubes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlaneShape {
    pub cols: usize,
    pub rows: usize,
}

impl std::str::FromStr for PlaneShape {
    type Err = PlanError;
    fn from_str(s: &str) -> Result<Self, PlanError> {
        let bad = || PlanError::Shape(s.to_string());
        let (c, r) = s.split_once(['x', 'X']).ok_or_else(bad)?;
        let cols: usize = c.trim().parse().map_err(|_| bad())?;
        let rows: usize = r.trim().parse().map_err(|_| bad())?;
        if cols == 0 || rows == 0 || cols > 10_000 || rows > 10_000 {
            return Err(bad());
        }
        Ok(PlaneShape { cols, rows })
    }
}

/// A plan: which inventory cube sits at each position.
#[derive(Clone, Debug)]
pub struct Plan {
    pub shape: PlaneShape,
    pub planes: usize,
    /// Inventory index per position, `(plane * rows + row) * cols + col`.
    pub grid: Vec<u32>,
    /// Cubes of the inventory the plan leaves out, with the reason.
    pub left_out: Vec<Unplaced>,
}

impl Plan {
    pub fn at(&self, plane: usize, row: usize, col: usize) -> u32 {
        self.grid[(plane * self.shape.rows + row) * self.shape.cols + col]
    }

    fn index(&self, plane: usize, row: usize, col: usize) -> usize {
        (plane * self.shape.rows + row) * self.shape.cols + col
    }

    /// Number of X, Y and Z lines (Z lines form only where planes are stacked: two or more).
    pub fn line_count(&self) -> usize {
        let PlaneShape { cols, rows } = self.shape;
        self.planes * rows + self.planes * cols + if self.planes > 1 { rows * cols } else { 0 }
    }
}

/// One fibre line of a plan and the fibre's passage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FibreLine {
    pub axis: Axis,
    pub plane: Option<usize>,
    pub row: Option<usize>,
    pub col: Option<usize>,
    pub check: LineCheck,
}

/// The largest offset of any hole end from nominal, mm: the chooser's measure of a cube.
fn worst_offset_mm(c: &InventoryCube, nominal_mm: f32) -> f32 {
    c.holes
        .iter()
        .flat_map(|h| h.entry_mm.into_iter().chain(h.exit_mm))
        .map(|v| (v - nominal_mm).abs())
        .fold(0.0, f32::max)
}

/// How many planes an inventory fills: `requested`, or as many whole planes as it has cubes for.
pub fn planes_for(available: usize, shape: PlaneShape, requested: Option<usize>) -> Result<usize, PlanError> {
    let per_plane = shape.cols * shape.rows;
    let planes = requested.unwrap_or(available / per_plane).max(1);
    if planes * per_plane > available {
        return Err(PlanError::TooFew {
            available,
            planes,
            cols: shape.cols,
            rows: shape.rows,
            needed: planes * per_plane,
        });
    }
    Ok(planes)
}

/// Step 1: the cubes the planes take, best first, and those they leave.
fn choose(inv: &[InventoryCube], needed: usize, nominal_mm: f32) -> (Vec<u32>, Vec<Unplaced>) {
    let mut order: Vec<(bool, f32, u32)> = inv
        .iter()
        .enumerate()
        .map(|(i, c)| (c.verdict != Verdict::Acceptable, worst_offset_mm(c, nominal_mm), i as u32))
        .collect();
    order.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
    let left = order[needed.min(order.len())..]
        .iter()
        .map(|&(_, _, i)| Unplaced {
            id: inv[i as usize].id.clone(),
            reason: format!("not needed: the planes hold {needed} cubes"),
        })
        .collect();
    (order.into_iter().take(needed).map(|t| t.2).collect(), left)
}

/// Orders cubes along a serpentine through the hole's mean `(a, b)`: `strips` strips in `a`,
/// alternately rising and falling in `b`.
fn serpentine(ids: &mut [u32], inv: &[InventoryCube], axis: Axis, strips: usize) {
    let mid = |i: u32, k: usize| {
        let h = inv[i as usize].hole(axis);
        (h.entry_mm[k] + h.exit_mm[k]) / 2.0
    };
    ids.sort_by(|&x, &y| mid(x, 0).total_cmp(&mid(y, 0)).then(x.cmp(&y)));
    let strips = strips.clamp(1, ids.len().max(1));
    let per = ids.len().div_ceil(strips);
    for (s, chunk) in ids.chunks_mut(per.max(1)).enumerate() {
        if s % 2 == 0 {
            chunk.sort_by(|&x, &y| mid(x, 1).total_cmp(&mid(y, 1)).then(x.cmp(&y)));
        } else {
            chunk.sort_by(|&x, &y| mid(y, 1).total_cmp(&mid(x, 1)).then(y.cmp(&x)));
        }
    }
}

/// Plans `planes` planes of `shape` from the inventory (see the module's method).
pub fn plan(inv: &[InventoryCube], shape: PlaneShape, planes: usize, nominal_mm: f64) -> Result<Plan, PlanError> {
    let needed = planes * shape.cols * shape.rows;
    if inv.len() < needed {
        return Err(PlanError::TooFew { available: inv.len(), planes, cols: shape.cols, rows: shape.rows, needed });
    }
    let (mut chosen, left_out) = choose(inv, needed, nominal_mm as f32);
    // Step 2: rows. Strips so that a strip holds about as many rows as there are strips.
    let groups = planes * shape.rows;
    serpentine(&mut chosen, inv, Axis::X, (groups as f64).sqrt().ceil() as usize);
    let mut grid = vec![0u32; needed];
    for (g, row_cubes) in chosen.chunks_mut(shape.cols).enumerate() {
        // Step 3: columns.
        serpentine(row_cubes, inv, Axis::Y, ((shape.cols as f64).sqrt() / 2.0).ceil() as usize);
        let (plane, row) = (g % planes, g / planes);
        for (col, &id) in row_cubes.iter().enumerate() {
            grid[(plane * shape.rows + row) * shape.cols + col] = id;
        }
    }
    let mut plan = Plan { shape, planes, grid, left_out };
    // Step 4: Z lines.
    if planes > 1 {
        let mut stack = Vec::with_capacity(planes);
        for row in 0..shape.rows {
            for col in 0..shape.cols {
                stack.clear();
                stack.extend((0..planes).map(|k| plan.at(k, row, col)));
                serpentine(&mut stack, inv, Axis::Z, 1);
                for (k, &id) in stack.iter().enumerate() {
                    let i = plan.index(k, row, col);
                    plan.grid[i] = id;
                }
            }
        }
    }
    Ok(plan)
}

/// The cubes a plan chose, placed at random (seeded): the comparison the plan must beat.
pub fn random_fill(plan: &Plan, seed: u64) -> Plan {
    let mut grid = plan.grid.clone();
    grid.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    Plan { grid, ..plan.clone() }
}

/// Every fibre line of a plan, checked: X lines (plane, row), then Y lines (plane, col), then Z
/// lines (row, col) when there are two planes or more.
pub fn check(plan: &Plan, inv: &[InventoryCube], model: &FibreModel) -> Vec<FibreLine> {
    let PlaneShape { cols, rows } = plan.shape;
    let nominal = model.cube_nominal_mm as f32;
    let cube = |k: usize, r: usize, c: usize| &inv[plan.at(k, r, c) as usize];
    // Size deviation along a hole's transverse coordinate `t` of the neighbour a cube is pressed against.
    let dev = |n: &InventoryCube, axis: Axis, t: usize| n.size_mm[axis.index()][t] - nominal;
    let mut out = Vec::with_capacity(plan.line_count());
    let mut buf: Vec<LineCube> = Vec::with_capacity(cols.max(rows).max(plan.planes));
    for k in 0..plan.planes {
        for r in 0..rows {
            buf.clear();
            buf.extend((0..cols).map(|c| LineCube {
                hole: *cube(k, r, c).hole(Axis::X),
                shift_mm: [if r > 0 { dev(cube(k, r - 1, c), Axis::X, 0) } else { 0.0 }, 0.0],
            }));
            out.push(FibreLine {
                axis: Axis::X,
                plane: Some(k),
                row: Some(r),
                col: None,
                check: model.check_line(&buf),
            });
        }
    }
    for k in 0..plan.planes {
        for c in 0..cols {
            buf.clear();
            buf.extend((0..rows).map(|r| LineCube {
                hole: *cube(k, r, c).hole(Axis::Y),
                shift_mm: [if c > 0 { dev(cube(k, r, c - 1), Axis::Y, 0) } else { 0.0 }, 0.0],
            }));
            out.push(FibreLine {
                axis: Axis::Y,
                plane: Some(k),
                row: None,
                col: Some(c),
                check: model.check_line(&buf),
            });
        }
    }
    for r in (0..rows).filter(|_| plan.planes > 1) {
        for c in 0..cols {
            buf.clear();
            buf.extend((0..plan.planes).map(|k| LineCube {
                hole: *cube(k, r, c).hole(Axis::Z),
                shift_mm: [
                    if c > 0 { dev(cube(k, r, c - 1), Axis::Z, 0) } else { 0.0 },
                    if r > 0 { dev(cube(k, r - 1, c), Axis::Z, 1) } else { 0.0 },
                ],
            }));
            out.push(FibreLine {
                axis: Axis::Z,
                plane: None,
                row: Some(r),
                col: Some(c),
                check: model.check_line(&buf),
            });
        }
    }
    out
}

/// How many lines pass.
pub fn passing(lines: &[FibreLine]) -> usize {
    lines.iter().filter(|l| l.check.pass).count()
}

#[cfg(test)]
mod tests {
    use super::super::inventory::Origin;
    use super::super::Hole;
    use super::*;

    fn cube(i: usize, x: [f32; 2], y: [f32; 2], z: [f32; 2]) -> InventoryCube {
        InventoryCube {
            id: format!("c{i}"),
            verdict: Verdict::Acceptable,
            category: None,
            origin: Origin::Batch,
            z_face: 1,
            x_face: 2,
            holes: [Hole::straight(x[0], x[1], 1.5), Hole::straight(y[0], y[1], 1.5), Hole::straight(z[0], z[1], 1.5)],
            size_mm: [[10.215; 2]; 3],
        }
    }

    #[test]
    fn shapes_parse_as_cols_by_rows() {
        assert_eq!("192x182".parse::<PlaneShape>(), Ok(PlaneShape { cols: 192, rows: 182 }));
        assert!("192".parse::<PlaneShape>().is_err());
        assert!("0x5".parse::<PlaneShape>().is_err());
    }

    #[test]
    fn perfect_cubes_pass_every_line_and_the_count_is_the_geometry() {
        let inv: Vec<InventoryCube> = (0..2 * 3 * 4).map(|i| cube(i, [2.92; 2], [2.92; 2], [2.92; 2])).collect();
        let shape = PlaneShape { cols: 4, rows: 3 };
        let p = plan(&inv, shape, 2, 10.215).expect("plan");
        let lines = check(&p, &inv, &FibreModel::default());
        // 2 planes × 3 rows of X lines, 2 × 4 columns of Y lines, 3 × 4 Z lines.
        assert_eq!(lines.len(), 6 + 8 + 12);
        assert_eq!(passing(&lines), lines.len());
        let mut seen = p.grid.clone();
        seen.sort();
        assert_eq!(seen, (0..24).collect::<Vec<u32>>(), "every cube once");
    }

    #[test]
    fn two_families_of_holes_are_kept_apart_where_random_fill_mixes_them() {
        // Half the cubes have their X hole 0.6 mm high: one such step in a row blocks the X fibre.
        let inv: Vec<InventoryCube> = (0..64)
            .map(|i| {
                let a = if i % 2 == 0 { 2.92 } else { 3.52 };
                cube(i, [a, 2.92], [2.92; 2], [2.92; 2])
            })
            .collect();
        let shape = PlaneShape { cols: 8, rows: 8 };
        let p = plan(&inv, shape, 1, 10.215).expect("plan");
        let lines = check(&p, &inv, &FibreModel::default());
        assert_eq!(passing(&lines), lines.len(), "rows of one family each");
        let r = random_fill(&p, 3);
        let (mut a, mut b) = (r.grid.clone(), p.grid.clone());
        a.sort_unstable();
        b.sort_unstable();
        assert_eq!(a, b, "the plan's cubes, placed elsewhere");
        let x_failing =
            check(&r, &inv, &FibreModel::default()).iter().filter(|l| l.axis == Axis::X && !l.check.pass).count();
        assert!(x_failing >= 6, "random fill mixes the families in most rows: {x_failing} of 8 fail");
    }

    #[test]
    fn too_small_an_inventory_is_refused_with_the_numbers() {
        let inv: Vec<InventoryCube> = (0..5).map(|i| cube(i, [2.92; 2], [2.92; 2], [2.92; 2])).collect();
        let e = planes_for(inv.len(), PlaneShape { cols: 3, rows: 2 }, None).unwrap_err();
        assert_eq!(e.to_string(), "5 placeable cubes: 1 plane(s) of 3x2 need 6");
    }

    #[test]
    fn a_pressed_neighbour_shifts_the_next_row() {
        // A cube 0.6 mm oversize in row 0 pushes the cube above it by 0.6 mm: the X line of row 1
        // steps there, the X line of row 0 does not.
        let mut inv: Vec<InventoryCube> = (0..4).map(|i| cube(i, [2.92; 2], [2.92; 2], [2.92; 2])).collect();
        inv[1].size_mm[0][0] = 10.815;
        let p = Plan { shape: PlaneShape { cols: 2, rows: 2 }, planes: 1, grid: vec![0, 1, 2, 3], left_out: vec![] };
        let lines = check(&p, &inv, &FibreModel::default());
        let x: Vec<bool> = lines.iter().filter(|l| l.axis == Axis::X).map(|l| l.check.pass).collect();
        assert_eq!(x, vec![true, false]);
    }
}
