//! Where everything of a plan lies ([`Layout`]): each position's corner under the model's terms,
//! and every X, Y and Z fibre line of the result checked.

use super::*;

/// Where everything of a plan lies: each position's lowest corner under the model's terms.
pub struct Layout<'a> {
    pub plan: &'a Plan,
    inv: &'a [InventoryCube],
    model: &'a FibreModel,
    nominal: [[f32; 2]; 3],
    l0: f32,
    /// Lowest corner `(x, y, z)` per position.
    pub corner_mm: Vec<[f32; 3]>,
}

impl<'a> Layout<'a> {
    /// The packing of a plan: each corner the sum of the sizes before it (see the model).
    pub fn new(plan: &'a Plan, inv: &'a [InventoryCube], model: &'a FibreModel) -> Self {
        let mut l = Layout {
            plan,
            inv,
            model,
            nominal: nominal_holes(model),
            l0: model.cube_nominal_mm as f32,
            corner_mm: Vec::new(),
        };
        l.corner_mm = l.pack(&plan.grid);
        l
    }

    pub(super) fn pack(&self, grid: &[u32]) -> Vec<[f32; 3]> {
        let PlaneShape { cols, rows } = self.plan.shape;
        let planes = self.plan.planes;
        let mut corner = vec![[0.0f32; 3]; grid.len()];
        if grid.len() < planes * rows * cols {
            return corner;
        }
        let mut stack = vec![0.0f32; rows * cols];
        for k in 0..planes {
            let mut column = vec![0.0f32; cols];
            for r in 0..rows {
                let mut x = 0.0f32;
                for c in 0..cols {
                    let i = (k * rows + r) * cols + c;
                    let s = self.inv[grid[i] as usize].size_mm;
                    corner[i] = packed_corner(self.model, (k, r, c), [x, column[c], stack[r * cols + c]]);
                    x += s[0];
                    column[c] += s[1];
                    stack[r * cols + c] += s[2];
                }
            }
        }
        corner
    }

    /// The cube `cube` at position `p` as the fibre along `axis` meets it.
    pub(super) fn line_cube(&self, cube: u32, p: usize, axis: Axis) -> LineCube {
        LineCube { hole: *self.inv[cube as usize].hole(axis), place_mm: across(self.corner_mm[p], axis.index()) }
    }

    /// The box's wall holes of the line along `axis` through position `(k, r, c)`.
    pub(super) fn walls(&self, axis: Axis, k: usize, r: usize, c: usize) -> Walls {
        let at = wall_hole(&self.nominal, self.l0, axis.index(), (k, r, c));
        Walls { entry_mm: at, exit_mm: at }
    }

    /// The positions before and after `p` along `axis`, if any.
    pub(super) fn neighbours(&self, p: usize, axis: Axis) -> (Option<usize>, Option<usize>) {
        let PlaneShape { cols, rows } = self.plan.shape;
        let (k, r, c) = self.plan.position(p);
        let (at, len, stride) = match axis {
            Axis::X => (c, cols, 1),
            Axis::Y => (r, rows, cols),
            Axis::Z => (k, self.plan.planes, rows * cols),
        };
        (if at > 0 { Some(p - stride) } else { None }, if at + 1 < len { Some(p + stride) } else { None })
    }

    /// Visits the junctions of position `p` holding `cube` — with the cubes `grid` puts before and
    /// after it along each axis, and the box's walls at a line's ends — as `(step, allowed)` in mm.
    /// Z junctions only where planes are stacked.
    pub(super) fn junctions(&self, grid: &[u32], p: usize, cube: u32, mut visit: impl FnMut((f64, f64))) {
        let (k, r, c) = self.plan.position(p);
        let wall_d = self.model.hole_nominal_d_mm as f32;
        let ends = self.model.with(Term::Ends);
        for axis in Axis::ALL {
            if axis == Axis::Z && self.plan.planes < 2 {
                continue;
            }
            let me = self.line_cube(cube, p, axis);
            let (entry, exit) = self.model.ends(&me);
            let d = me.hole.d_mm;
            let (before, after) = self.neighbours(p, axis);
            let walls = self.walls(axis, k, r, c);
            let other = |q: usize| {
                (self.model.ends(&self.line_cube(grid[q], q, axis)), self.inv[grid[q] as usize].hole(axis).d_mm)
            };
            match before {
                Some(b) => {
                    let ((_, their_exit), their_d) = other(b);
                    visit(self.model.step(their_exit, their_d, entry, d));
                }
                None if ends => visit(self.model.step(walls.entry_mm, wall_d, entry, d)),
                None => {}
            }
            match after {
                Some(a) => {
                    let ((their_entry, _), their_d) = other(a);
                    visit(self.model.step(exit, d, their_entry, their_d));
                }
                None if ends => visit(self.model.step(exit, d, walls.exit_mm, wall_d)),
                None => {}
            }
        }
    }

    /// The planner's penalty of the junctions of position `p` holding `cube`.
    pub(super) fn place_penalty(&self, grid: &[u32], p: usize, cube: u32) -> f64 {
        let mut total = 0.0;
        self.junctions(grid, p, cube, |j| total += penalty(j));
        total
    }

    /// The smallest margin of the junctions of `p` holding `cube`, mm.
    pub(super) fn place_margin(&self, grid: &[u32], p: usize, cube: u32) -> f64 {
        let mut worst = f64::INFINITY;
        self.junctions(grid, p, cube, |(step, allowed)| worst = worst.min(allowed - step));
        worst
    }

    /// Whether two positions share a junction.
    pub(super) fn adjacent(&self, p: usize, q: usize) -> bool {
        Axis::ALL.iter().any(|&a| {
            let (b, n) = self.neighbours(p, a);
            b == Some(q) || n == Some(q)
        })
    }

    /// Every fibre line, checked: X lines (plane, row), then Y lines (plane, col), then Z lines
    /// (row, col) when there are two planes or more.
    pub fn check(&self) -> Vec<FibreLine> {
        let plan = self.plan;
        let PlaneShape { cols, rows } = plan.shape;
        let size = |p: usize, axis: Axis| self.inv[plan.grid[p] as usize].size_mm[axis.index()] as f64;
        let box_len = |n: usize| n as f64 * self.model.cube_nominal_mm + self.model.box_clearance_mm;
        let mut out = Vec::with_capacity(plan.line_count());
        let mut buf: Vec<LineCube> = Vec::with_capacity(cols.max(rows).max(plan.planes));
        let mut line = |axis: Axis, ps: &mut dyn Iterator<Item = usize>, (k, r, c): (usize, usize, usize)| {
            buf.clear();
            let mut length = 0.0;
            for p in ps {
                buf.push(self.line_cube(plan.grid[p], p, axis));
                length += size(p, axis);
            }
            let too_long = length - box_len(buf.len());
            let check = self.model.check_line(&buf, Some(self.walls(axis, k, r, c)), too_long);
            let (plane, row, col) = match axis {
                Axis::X => (Some(k), Some(r), None),
                Axis::Y => (Some(k), None, Some(c)),
                Axis::Z => (None, Some(r), Some(c)),
            };
            FibreLine { axis, plane, row, col, check }
        };
        for k in 0..plan.planes {
            for r in 0..rows {
                out.push(line(Axis::X, &mut (0..cols).map(|c| plan.index(k, r, c)), (k, r, 0)));
            }
        }
        for k in 0..plan.planes {
            for c in 0..cols {
                out.push(line(Axis::Y, &mut (0..rows).map(|r| plan.index(k, r, c)), (k, 0, c)));
            }
        }
        if plan.planes > 1 {
            for r in 0..rows {
                for c in 0..cols {
                    out.push(line(Axis::Z, &mut (0..plan.planes).map(|k| plan.index(k, r, c)), (0, r, c)));
                }
            }
        }
        out
    }
}
