//! Steps 3 and 4 of the planner's method: each row laid one place at a time as the assembly does,
//! exchanges within the row, then the repair by swaps of nearly equal-sized cubes.

use super::*;

/// Weights of the laying's pull towards the nominal packing: the row's running length towards its
/// share of the row's total, each column's and stack's height towards the nominal (per mm²,
/// against the junctions' mm² of step).
const PULL_ROW: f64 = 30.0;
const PULL_COLUMN: f64 = 30.0;
const PULL_STACK: f64 = 30.0;

/// Step 3 of the method: each row's cubes laid one place at a time.
pub(super) fn lay(plan: &mut Plan, chosen: &[u32], inv: &[InventoryCube], model: &FibreModel) {
    let PlaneShape { cols, rows } = plan.shape;
    let planes = plan.planes;
    let l0 = model.cube_nominal_mm as f32;
    let (wander, ends) = (model.with(Term::Wander), model.with(Term::Ends));
    // Rows by length: the groups in zigzag order of their total length, `planes` at a time.
    let groups: Vec<&[u32]> = chosen.chunks(cols).collect();
    let total = |g: &[u32]| g.iter().map(|&i| inv[i as usize].size_mm[0] as f64).sum::<f64>();
    let deviation: Vec<f64> = groups.iter().map(|g| total(g) - cols as f64 * l0 as f64).collect();
    let order = zigzag(&deviation);

    let mut grid = std::mem::take(&mut plan.grid);
    let mut corner = vec![[0.0f32; 3]; grid.len()];
    let mut column = vec![0.0f32; planes * cols];
    let mut stack = vec![0.0f32; rows * cols];
    let nominal = nominal_holes(model);
    let wall_d = model.hole_nominal_d_mm as f32;
    for r in 0..rows {
        for k in 0..planes {
            let g = order[r * planes + k];
            let mut left: Vec<u32> = groups[g].to_vec();
            let row_total = (deviation[g] + cols as f64 * l0 as f64) as f32;
            let mut x = 0.0f32;
            for c in 0..cols {
                let p = (k * rows + r) * cols + c;
                let here = packed_corner(model, (k, r, c), [x, column[k * cols + c], stack[r * cols + c]]);
                corner[p] = here;
                // What each fibre comes from at this place, and the far wall if the line ends here.
                let wall = |axis: usize| (wall_hole(&nominal, l0, axis, (k, r, c)), wall_d);
                let previous = [
                    if c > 0 { Some(p - 1) } else { None },
                    if r > 0 { Some(p - cols) } else { None },
                    if k > 0 { Some(p - rows * cols) } else { None },
                ];
                let mut from: [Option<([f32; 2], f32)>; 3] = [None; 3];
                let mut to: [Option<([f32; 2], f32)>; 3] = [None; 3];
                let last = [c + 1 == cols, r + 1 == rows, k + 1 == planes];
                for axis in 0..3 {
                    if axis == 2 && planes < 2 {
                        continue;
                    }
                    from[axis] = match previous[axis] {
                        Some(q) => {
                            let h = &inv[grid[q] as usize].holes[axis];
                            Some((h.ends(across(corner[q], axis), wander).1, h.d_mm))
                        }
                        None if ends => Some(wall(axis)),
                        None => None,
                    };
                    if last[axis] && ends {
                        to[axis] = Some(wall(axis));
                    }
                }
                let goal = [x_goal(c + 1, row_total, cols), (r + 1) as f32 * l0, (k + 1) as f32 * l0];
                let mut best = (f64::INFINITY, 0usize);
                for (n, &cube) in left.iter().enumerate() {
                    let cube = &inv[cube as usize];
                    let mut cost = 0.0;
                    for axis in 0..3 {
                        let h = &cube.holes[axis];
                        let (entry, exit) = h.ends(across(here, axis), wander);
                        if let Some((at, d)) = from[axis] {
                            cost += penalty(model.step(at, d, entry, h.d_mm));
                        }
                        if let Some((at, d)) = to[axis] {
                            cost += penalty(model.step(exit, h.d_mm, at, d));
                        }
                    }
                    let s = cube.size_mm;
                    let drift = |a: usize| drift_penalty((here[a] + s[a] - goal[a]) as f64);
                    cost += PULL_ROW * drift(0) + PULL_COLUMN * drift(1) + PULL_STACK * drift(2);
                    if cost < best.0 {
                        best = (cost, n);
                    }
                }
                let cube = left.swap_remove(best.1);
                grid[p] = cube;
                x += inv[cube as usize].size_mm[0];
            }
            // The row's exchanges: the greedy leaves the cubes nobody wanted to the last places.
            let p0 = (k * rows + r) * cols;
            let row_cost = |grid: &[u32], c: usize| -> f64 {
                // Everything of place `c` that does not depend on its neighbours in the row.
                let p = p0 + c;
                let cube = &inv[grid[p] as usize];
                let here = corner[p];
                let mut cost = 0.0;
                for axis in 0..3 {
                    if axis == 2 && planes < 2 {
                        continue;
                    }
                    let h = &cube.holes[axis];
                    let (entry, exit) = h.ends(across(here, axis), wander);
                    let wall_at = wall_hole(&nominal, l0, axis, (k, r, c));
                    let (first, last) = match axis {
                        0 => (c == 0, c + 1 == cols),
                        1 => (r == 0, r + 1 == rows),
                        _ => (k == 0, k + 1 == planes),
                    };
                    if axis > 0 && !first {
                        let q = if axis == 1 { p - cols } else { p - rows * cols };
                        let hq = &inv[grid[q] as usize].holes[axis];
                        cost += penalty(model.step(hq.ends(across(corner[q], axis), wander).1, hq.d_mm, entry, h.d_mm));
                    }
                    if first && ends {
                        cost += penalty(model.step(wall_at, wall_d, entry, h.d_mm));
                    }
                    if last && ends {
                        cost += penalty(model.step(exit, h.d_mm, wall_at, wall_d));
                    }
                }
                let s = cube.size_mm;
                let drift = |a: usize, goal: f32| drift_penalty((here[a] + s[a] - goal) as f64);
                cost + PULL_COLUMN * drift(1, (r + 1) as f32 * l0) + PULL_STACK * drift(2, (k + 1) as f32 * l0)
            };
            let x_junction = |grid: &[u32], c: usize| -> f64 {
                // Between places c − 1 and c of the row.
                let (a, b) = (&inv[grid[p0 + c - 1] as usize].holes[0], &inv[grid[p0 + c] as usize].holes[0]);
                let from = a.ends(across(corner[p0 + c - 1], 0), wander).1;
                let to = b.ends(across(corner[p0 + c], 0), wander).0;
                penalty(model.step(from, a.d_mm, to, b.d_mm))
            };
            for _ in 0..EXCHANGE_SWEEPS {
                let mut swapped = false;
                for c1 in 0..cols {
                    for c2 in c1 + 1..cols {
                        let (i1, i2) = (grid[p0 + c1] as usize, grid[p0 + c2] as usize);
                        if (inv[i1].size_mm[0] - inv[i2].size_mm[0]).abs() > EXCHANGE_SIZE_MM {
                            continue;
                        }
                        let mut touched: Vec<usize> =
                            [c1, c1 + 1, c2, c2 + 1].into_iter().filter(|&j| j > 0 && j < cols).collect();
                        touched.dedup();
                        let cost = |g: &[u32]| {
                            row_cost(g, c1) + row_cost(g, c2) + touched.iter().map(|&j| x_junction(g, j)).sum::<f64>()
                        };
                        let before = cost(&grid);
                        grid.swap(p0 + c1, p0 + c2);
                        if cost(&grid) < before - 1e-12 {
                            swapped = true;
                        } else {
                            grid.swap(p0 + c1, p0 + c2);
                        }
                    }
                }
                if !swapped {
                    break;
                }
            }
            for c in 0..cols {
                let s = inv[grid[p0 + c] as usize].size_mm;
                column[k * cols + c] += s[1];
                stack[r * cols + c] += s[2];
            }
        }
    }
    plan.grid = grid;
}

/// Sweeps of the row's exchanges, and how alike in length along the row two cubes must be to be
/// exchanged (so that the places after them hardly move).
const EXCHANGE_SWEEPS: usize = 2;
const EXCHANGE_SIZE_MM: f32 = 0.005;

/// The pull's penalty of a drift from the nominal packing (mm): its square, and steeply more past
/// [`DRIFT_FREE_MM`], where the drift would start to cost junctions of the lines across it.
fn drift_penalty(d_mm: f64) -> f64 {
    let over = (d_mm.abs() - DRIFT_FREE_MM).max(0.0);
    d_mm * d_mm + DRIFT_STEEP * over * over
}

const DRIFT_FREE_MM: f64 = 0.05;
const DRIFT_STEEP: f64 = 1000.0;

/// Where a row's running length should be after `n` cubes: its share of the row's total.
fn x_goal(n: usize, row_total: f32, cols: usize) -> f32 {
    row_total * n as f32 / cols as f32
}

/// Step 4 of the method: swaps of nearly equal-sized cubes where a junction is thin or blocked.
pub(super) fn repair(plan: &mut Plan, spares: &mut [u32], inv: &[InventoryCube], model: &FibreModel) {
    const CELL_MM: f32 = 0.012;
    const PASSES: usize = 12;
    const TRIES: usize = 1024;
    let cell = |cube: u32| {
        let s = inv[cube as usize].size_mm;
        s.map(|v| (v / CELL_MM).round() as i32)
    };
    // Slots of nearly equal size: a position (placed) or a spare (index into `spares`, high bit).
    const SPARE: u32 = 1 << 31;
    let mut cells: HashMap<[i32; 3], Vec<u32>> = HashMap::new();
    for (p, &cube) in plan.grid.iter().enumerate() {
        cells.entry(cell(cube)).or_default().push(p as u32);
    }
    for (n, &cube) in spares.iter().enumerate() {
        cells.entry(cell(cube)).or_default().push(n as u32 | SPARE);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0x5EED);
    for _ in 0..PASSES {
        let layout = Layout::new(plan, inv, model);
        let mut grid = plan.grid.clone();
        let mut swaps = 0usize;
        for p in 0..grid.len() {
            if layout.place_margin(&grid, p, grid[p]) >= TARGET_MARGIN_MM {
                continue;
            }
            let here = grid[p];
            let Some(slots) = cells.get(&cell(here)) else { continue };
            let before = layout.place_penalty(&grid, p, here);
            let mut best: Option<(f64, u32)> = None;
            let start = if slots.len() > TRIES { rand::Rng::random_range(&mut rng, 0..slots.len()) } else { 0 };
            for t in 0..slots.len().min(TRIES) {
                let slot = slots[(start + t) % slots.len()];
                let delta = if slot & SPARE != 0 {
                    let other = spares[(slot & !SPARE) as usize];
                    layout.place_penalty(&grid, p, other) - before
                } else {
                    let q = slot as usize;
                    if q == p || layout.adjacent(p, q) {
                        continue;
                    }
                    let other = grid[q];
                    layout.place_penalty(&grid, p, other) + layout.place_penalty(&grid, q, here)
                        - before
                        - layout.place_penalty(&grid, q, other)
                };
                if delta < -1e-12 && best.is_none_or(|b| delta < b.0) {
                    best = Some((delta, slot));
                }
            }
            if let Some((_, slot)) = best {
                if slot & SPARE != 0 {
                    let n = (slot & !SPARE) as usize;
                    grid[p] = spares[n];
                    spares[n] = here;
                } else {
                    grid.swap(p, slot as usize);
                }
                swaps += 1;
            }
        }
        plan.grid = grid;
        if swaps == 0 {
            break;
        }
    }
}
