//! The assembly planner: places measured cubes into detector planes so that their X, Y and Z fibre
//! lines pass under the [`FibreModel`], and checks every line of the result.
//!
//! Positions are `(plane, row, col)`; `row` runs along Y, `col` along X; plane 0 lies on the base.
//! The method:
//!
//! 1. **Choose** the cubes the `--use` rule admits ([`Use`]): those with the smallest hole offsets
//!    from nominal first; the others are kept as spares for step 4.
//! 2. **Rows from similar X holes.** The chosen cubes are ordered by the X hole's measured position
//!    along a serpentine through `(a, b)` (strips in `a`, alternating direction in `b`), so
//!    neighbours in the order have nearby holes, and cut into groups of `cols` cubes: one row each.
//!    Each group's length is brought to the mean of the groups around it by exchanges with the next
//!    group (`balance_rows`); the groups are then ordered by length in a zigzag (rows of alike
//!    length side by side, the rows at the box's walls nearest nominal), `planes` at a time: row `r`
//!    of every plane.
//! 3. **Lay each row as the assembly does**, from the base up and from column 0: at each place the
//!    row's next cube is the one whose three hole entries best meet the exits of the cubes already
//!    laid before it (left in the row, below in the column, below in the stack — both coordinates,
//!    where the packing puts them) and whose sizes keep the row at its share of its length and the
//!    column and the stack at the nominal height (steeply past 50 µm). Exchanges within the row
//!    then undo what the greedy leaves to the last places.
//! 4. **Repair.** Every place with a junction whose margin is below the target (100 µm) swaps its
//!    cube for the best of the cubes of nearly the same size (within 12 µm on each axis, so the
//!    packing hardly moves), placed or spare, when that lowers the penalty of both places' junctions.
//!    Up to twelve passes, the packing recomputed between them.
//!
//! Memory: the inventory and a few words per place.

use super::inventory::{InventoryCube, Unplaced};
use super::{Axis, FibreModel, LineCheck, LineCube, Term, Walls};
use crate::classify::Verdict;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

mod lay;
mod layout;

use lay::{lay, repair};
pub use layout::Layout;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("plane {0:?}: give COLSxROWS, e.g. 192x182")]
    Shape(String),
    #[error("{available} usable cubes: {planes} plane(s) of {cols}x{rows} need {needed}")]
    TooFew { available: usize, planes: usize, cols: usize, rows: usize, needed: usize },
}

/// Which cubes a plan may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Use {
    /// Acceptable cubes only (the prototype's screening, §3.8).
    #[default]
    Acceptable,
    /// What the station's arm keeps: cubes with a category (§5.1), less those a lead rejected
    /// or a second look found defective afterwards.
    Eligible,
    /// Every cube with six measured faces, defective ones included.
    All,
}

impl Use {
    pub const ALL: [Use; 3] = [Use::Acceptable, Use::Eligible, Use::All];

    pub fn as_str(self) -> &'static str {
        match self {
            Use::Acceptable => "acceptable",
            Use::Eligible => "eligible",
            Use::All => "all",
        }
    }

    /// Whether the plan may use the cube, by its *effective* verdict (a lead's decision or a
    /// second look where there is one).
    pub fn admits(self, c: &InventoryCube) -> bool {
        self.refusal(c).is_none()
    }

    /// Why the plan leaves the cube out (none when it is admitted).
    fn refusal(self, c: &InventoryCube) -> Option<&'static str> {
        match self {
            Use::Acceptable if c.verdict != Verdict::Acceptable => Some("not acceptable (--use acceptable)"),
            // The arm keeps what its category limits allow; a lead's reject or a second look's
            // defective verdict after that takes the cube out.
            Use::Eligible if c.rejected => Some("rejected after its classification (--use eligible)"),
            Use::Eligible if !c.eligible() => Some("not kept by the arm: no category (--use eligible)"),
            _ => None,
        }
    }
}

impl std::fmt::Display for Use {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

impl std::str::FromStr for Use {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Use::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown use '{s}': acceptable, eligible or all"))
    }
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
        self.grid[self.index(plane, row, col)]
    }

    pub fn index(&self, plane: usize, row: usize, col: usize) -> usize {
        (plane * self.shape.rows + row) * self.shape.cols + col
    }

    /// `(plane, row, col)` of a position index.
    pub fn position(&self, index: usize) -> (usize, usize, usize) {
        let PlaneShape { cols, rows } = self.shape;
        (index / (rows * cols), (index / cols) % rows, index % cols)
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

/// The nominal hole ends across each detector axis's fibre (X `(y, z)`, Y `(x, z)`, Z `(x, y)`).
fn nominal_holes(model: &FibreModel) -> [[f32; 2]; 3] {
    [0u8, 1, 2]
        .map(|a| crate::cube_frame::nominal_hole(a, model.cube_nominal_mm, model.hole_offset_mm).map(|v| v as f32))
}

/// The box's wall hole of the line along `axis` (0 = X, 1 = Y, 2 = Z) through position
/// `(k, r, c)`, across the fibre: the nominal grid of the box.
fn wall_hole(nominal: &[[f32; 2]; 3], l0: f32, axis: usize, (k, r, c): (usize, usize, usize)) -> [f32; 2] {
    let n = nominal[axis];
    match axis {
        0 => [r as f32 * l0 + n[0], k as f32 * l0 + n[1]],
        1 => [c as f32 * l0 + n[0], k as f32 * l0 + n[1]],
        _ => [c as f32 * l0 + n[0], r as f32 * l0 + n[1]],
    }
}

/// A corner of the packing (see the model): the running sums `(x, y, z)` of the sizes before the
/// place `(k, r, c)` along its row, column and stack, or the nominal pitch where the build-up
/// ([`Term::Size`], [`Term::Height`]) is left out.
fn packed_corner(model: &FibreModel, (k, r, c): (usize, usize, usize), running: [f32; 3]) -> [f32; 3] {
    let l0 = model.cube_nominal_mm as f32;
    let size = model.with(Term::Size);
    [
        if size { running[0] } else { c as f32 * l0 },
        if size { running[1] } else { r as f32 * l0 },
        if model.with(Term::Height) { running[2] } else { k as f32 * l0 },
    ]
}

/// A corner's two coordinates across the fibre along `axis` (0 = X: `(y, z)`, 1 = Y: `(x, z)`,
/// 2 = Z: `(x, y)`), the order of a [`super::Hole`]'s ends.
fn across(corner: [f32; 3], axis: usize) -> [f32; 2] {
    match axis {
        0 => [corner[1], corner[2]],
        1 => [corner[0], corner[2]],
        _ => [corner[0], corner[1]],
    }
}

/// The largest offset of any hole end from nominal, mm.
pub fn worst_offset_mm(c: &InventoryCube, model: &FibreModel) -> f32 {
    offset_from(c, &nominal_holes(model))
}

/// The largest offset of any hole end from `nominal`, mm: the chooser's measure of a cube.
fn offset_from(c: &InventoryCube, nominal: &[[f32; 2]; 3]) -> f32 {
    c.holes
        .iter()
        .zip(nominal)
        .flat_map(|(h, n)| (0..2).flat_map(move |k| [(h.entry_mm[k] - n[k]).abs(), (h.exit_mm[k] - n[k]).abs()]))
        .fold(0.0, f32::max)
}

/// The cubes a rule admits, and why the others are refused.
pub fn usable(inv: &[InventoryCube], rule: Use) -> (Vec<u32>, Vec<Unplaced>) {
    let mut ok = Vec::new();
    let mut refused = Vec::new();
    for (i, c) in inv.iter().enumerate() {
        match rule.refusal(c) {
            None => ok.push(i as u32),
            Some(why) => refused.push(Unplaced { id: c.id.clone(), reason: why.to_string() }),
        }
    }
    (ok, refused)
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

/// The margin the repair aims at, mm.
const TARGET_MARGIN_MM: f64 = 0.100;

/// The planner's penalty for a junction: the step's square, and steeply more past the allowance
/// less the target margin.
fn penalty((step, allowed): (f64, f64)) -> f64 {
    let over = (step - (allowed - TARGET_MARGIN_MM)).max(0.0);
    step * step + 500.0 * over * over
}

/// Plans `planes` planes of `shape` from the cubes of the inventory that `rule` admits (see the
/// module's method).
pub fn plan(
    inv: &[InventoryCube],
    shape: PlaneShape,
    planes: usize,
    model: &FibreModel,
    rule: Use,
) -> Result<Plan, PlanError> {
    let needed = planes * shape.cols * shape.rows;
    let (admitted, mut left_out) = usable(inv, rule);
    if admitted.len() < needed {
        return Err(PlanError::TooFew {
            available: admitted.len(),
            planes,
            cols: shape.cols,
            rows: shape.rows,
            needed,
        });
    }
    // Step 1: the best cubes; the rest are spares.
    let nominal = nominal_holes(model);
    let mut order: Vec<(f32, u32)> = admitted.iter().map(|&i| (offset_from(&inv[i as usize], &nominal), i)).collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut chosen: Vec<u32> = order.iter().take(needed).map(|t| t.1).collect();
    let mut spares: Vec<u32> = order.iter().skip(needed).map(|t| t.1).collect();
    drop(order);
    // Step 2: rows. Strips so that a strip holds about as many rows as there are strips.
    let groups = planes * shape.rows;
    serpentine(&mut chosen, inv, Axis::X, (groups as f64).sqrt().ceil() as usize);
    let mut plan = Plan { shape, planes, grid: vec![u32::MAX; needed], left_out: Vec::new() };
    balance_rows(&mut chosen, inv, shape.cols);
    // Step 3: lay the rows, base first, each plane's row `r` after the row below it and after the
    // same row of the plane below.
    lay(&mut plan, &chosen, inv, model);
    drop(chosen);
    // Step 4: repair.
    repair(&mut plan, &mut spares, inv, model);
    left_out.extend(spares.iter().map(|&i| Unplaced {
        id: inv[i as usize].id.clone(),
        reason: format!("not needed: the planes hold {needed} cubes"),
    }));
    plan.left_out = left_out;
    Ok(plan)
}

/// Step 2's rows made alike in length. A group's natural length wanders from the next by
/// √cols × 23 µm, and the sum over many groups like a random walk; so each group is brought, by
/// exchanges with the next group (the most alike in X hole), to the mean length of the groups
/// around it (±[`BALANCE_WINDOW`]), the targets adding up to the whole. What is passed on from group
/// to group stays bounded, every group ends within a few µm of its target, and the targets vary
/// slowly — within tens of µm of the overall mean.
fn balance_rows(chosen: &mut [u32], inv: &[InventoryCube], cols: usize) {
    let sx = |i: u32| inv[i as usize].size_mm[0] as f64;
    let groups = chosen.len() / cols;
    if groups < 2 {
        return;
    }
    let natural: Vec<f64> = chosen.chunks(cols).take(groups).map(|g| g.iter().map(|&i| sx(i)).sum()).collect();
    let mut prefix = vec![0.0f64; groups + 1];
    for g in 0..groups {
        prefix[g + 1] = prefix[g] + natural[g];
    }
    let mut target: Vec<f64> = (0..groups)
        .map(|g| {
            let (a, b) = (g.saturating_sub(BALANCE_WINDOW), (g + BALANCE_WINDOW + 1).min(groups));
            (prefix[b] - prefix[a]) / (b - a) as f64
        })
        .collect();
    let correction = (prefix[groups] - target.iter().sum::<f64>()) / groups as f64;
    target.iter_mut().for_each(|t| *t += correction);
    for g in 0..groups - 1 {
        let (this, rest) = chosen[g * cols..].split_at_mut(cols);
        let next = &mut rest[..cols];
        next.sort_by(|&a, &b| sx(a).total_cmp(&sx(b)).then(a.cmp(&b)));
        for _ in 0..BALANCE_EXCHANGES {
            let excess = this.iter().map(|&i| sx(i)).sum::<f64>() - target[g];
            if excess.abs() < BALANCE_TOLERANCE_MM {
                break;
            }
            // The exchange whose difference in length is closest to the excess.
            let mut best: Option<(f64, usize, usize)> = None;
            for (n, &i) in this.iter().enumerate() {
                let want = sx(i) - excess;
                let at = next.partition_point(|&j| sx(j) < want);
                for m in [at.saturating_sub(1), at.min(cols - 1)] {
                    let left = (excess - (sx(i) - sx(next[m]))).abs();
                    if best.is_none_or(|b| left < b.0) {
                        best = Some((left, n, m));
                    }
                }
            }
            match best {
                Some((left, n, m)) if left < excess.abs() => {
                    std::mem::swap(&mut this[n], &mut next[m]);
                    next.sort_by(|&a, &b| sx(a).total_cmp(&sx(b)).then(a.cmp(&b)));
                }
                _ => break,
            }
        }
    }
}

/// Groups on either side whose mean length a group is brought to.
const BALANCE_WINDOW: usize = 32;
const BALANCE_EXCHANGES: usize = 256;
const BALANCE_TOLERANCE_MM: f64 = 0.002;

/// An order of values that starts and ends near zero and steps little: down through every other
/// value below zero to the lowest, back up through the rest, then the same above zero. Used to
/// order rows by their length's deviation from nominal, so that neighbouring rows (and the first
/// and last rows, which meet the box's walls) are alike.
fn zigzag(deviation: &[f64]) -> Vec<usize> {
    let mut sorted: Vec<usize> = (0..deviation.len()).collect();
    sorted.sort_by(|&a, &b| deviation[a].total_cmp(&deviation[b]).then(a.cmp(&b)));
    let m = sorted.partition_point(|&i| deviation[i] < 0.0);
    let (low, high) = sorted.split_at(m);
    let mut out = Vec::with_capacity(sorted.len());
    // Below zero, from the value nearest zero down and back.
    let down: Vec<usize> = low.iter().rev().copied().collect();
    out.extend(down.iter().step_by(2));
    out.extend(down.iter().skip(1).step_by(2).rev());
    // Above zero, up and back.
    out.extend(high.iter().skip(1).step_by(2));
    out.extend(high.iter().step_by(2).rev());
    out
}

/// The cubes a plan chose, placed at random (seeded): the comparison the plan must beat.
pub fn random_fill(plan: &Plan, seed: u64) -> Plan {
    let mut grid = plan.grid.clone();
    grid.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    Plan { grid, ..plan.clone() }
}

/// Every fibre line of a plan, checked (see [`Layout::check`]).
pub fn check(plan: &Plan, inv: &[InventoryCube], model: &FibreModel) -> Vec<FibreLine> {
    Layout::new(plan, inv, model).check()
}

/// How many lines pass.
pub fn passing(lines: &[FibreLine]) -> usize {
    lines.iter().filter(|l| l.check.pass).count()
}

/// Lines passing and lines in all, per axis (X, Y, Z).
pub fn passing_by_axis(lines: &[FibreLine]) -> [(usize, usize); 3] {
    let mut out = [(0, 0); 3];
    for l in lines {
        let e = &mut out[l.axis.index()];
        e.1 += 1;
        if l.check.pass {
            e.0 += 1;
        }
    }
    out
}

/// Lines passing per axis as the summary lines print them: `X a/b, Y c/d, Z e/f`.
pub fn axes_text(by_axis: [(usize, usize); 3]) -> String {
    let [x, y, z] = by_axis;
    format!("X {}/{}, Y {}/{}, Z {}/{}", x.0, x.1, y.0, y.1, z.0, z.1)
}

/// The smallest margin of any line, µm.
pub fn smallest_margin_um(lines: &[FibreLine]) -> f64 {
    lines.iter().map(|l| l.check.margin_um).fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::super::inventory::Origin;
    use super::super::Hole;
    use super::*;
    use crate::cube_frame::Rotation;

    /// A cube of nominal size with its holes `d` mm off the nominal places, both ends.
    fn cube(i: usize, x: [f32; 2], y: [f32; 2], z: [f32; 2]) -> InventoryCube {
        let n = nominal_holes(&FibreModel::default());
        let h = |a: usize, d: [f32; 2]| Hole::straight(n[a][0] + d[0], n[a][1] + d[1], 1.5);
        InventoryCube {
            id: format!("c{i}"),
            verdict: Verdict::Acceptable,
            rejected: false,
            category: Some(1),
            origin: Origin::Batch,
            pose: Rotation::IDENTITY,
            holes: [h(0, x), h(1, y), h(2, z)],
            size_mm: [10.215; 3],
        }
    }

    #[test]
    fn shapes_and_rules_parse_from_their_names() {
        assert_eq!("192x182".parse::<PlaneShape>(), Ok(PlaneShape { cols: 192, rows: 182 }));
        assert!("192".parse::<PlaneShape>().is_err());
        assert!("0x5".parse::<PlaneShape>().is_err());
        for u in Use::ALL {
            assert_eq!(u.as_str().parse::<Use>(), Ok(u));
        }
        assert!("good".parse::<Use>().is_err());
    }

    /// Each rule by the effective verdict: a cube of the reinspect band or beyond the prototype's
    /// cuts that the arm kept is eligible, not acceptable; one a lead rejected afterwards is
    /// neither, whatever its category.
    #[test]
    fn the_rules_admit_cubes_by_their_effective_verdict() {
        let with = |i: usize, verdict: Verdict, rejected: bool, category: Option<u8>| InventoryCube {
            verdict,
            rejected,
            category,
            ..cube(i, [0.0; 2], [0.0; 2], [0.0; 2])
        };
        let inv = [
            with(0, Verdict::Acceptable, false, Some(7)),
            with(1, Verdict::Reinspect, false, Some(7)),
            with(2, Verdict::Defective, true, Some(7)),
            with(3, Verdict::Acceptable, false, None),
            with(4, Verdict::Defective, false, Some(7)),
        ];
        let reasons = |rule: Use| -> Vec<(String, String)> {
            let (ok, refused) = usable(&inv, rule);
            ok.iter()
                .map(|&i| (inv[i as usize].id.clone(), "used".to_string()))
                .chain(refused.into_iter().map(|u| (u.id, u.reason)))
                .collect()
        };
        let pairs = |v: &[(&str, &str)]| v.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect::<Vec<_>>();
        assert_eq!(
            reasons(Use::Eligible),
            pairs(&[
                ("c0", "used"),
                ("c1", "used"),
                ("c4", "used"),
                ("c2", "rejected after its classification (--use eligible)"),
                ("c3", "not kept by the arm: no category (--use eligible)"),
            ])
        );
        assert_eq!(
            reasons(Use::Acceptable),
            pairs(&[
                ("c0", "used"),
                ("c3", "used"),
                ("c1", "not acceptable (--use acceptable)"),
                ("c2", "not acceptable (--use acceptable)"),
                ("c4", "not acceptable (--use acceptable)"),
            ])
        );
        assert_eq!(usable(&inv, Use::All).0, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn perfect_cubes_pass_every_line_and_the_count_is_the_geometry() {
        let inv: Vec<InventoryCube> = (0..2 * 3 * 4).map(|i| cube(i, [0.0; 2], [0.0; 2], [0.0; 2])).collect();
        let shape = PlaneShape { cols: 4, rows: 3 };
        let model = FibreModel::default();
        let p = plan(&inv, shape, 2, &model, Use::Acceptable).expect("plan");
        let lines = check(&p, &inv, &model);
        // 2 planes × 3 rows of X lines, 2 × 4 columns of Y lines, 3 × 4 Z lines.
        assert_eq!(lines.len(), 6 + 8 + 12);
        assert_eq!(passing(&lines), lines.len());
        // Nominal cubes meet the box's wall holes exactly: the whole 0.5 mm allowance is left.
        assert!((smallest_margin_um(&lines) - 500.0).abs() < 0.01, "{}", smallest_margin_um(&lines));
        let mut seen = p.grid.clone();
        seen.sort();
        assert_eq!(seen, (0..24).collect::<Vec<u32>>(), "every cube once");
    }

    #[test]
    fn two_families_of_holes_are_kept_apart_where_random_fill_mixes_them() {
        // Half the cubes have their X hole 0.3 mm high, half 0.3 mm low: neighbours of different
        // families are 0.6 mm apart, which blocks the X fibre. Without the box's walls (which sit
        // at nominal, 0.3 mm from either family) a row of one family passes.
        let inv: Vec<InventoryCube> = (0..64)
            .map(|i| {
                let a = if i % 2 == 0 { 0.3 } else { -0.3 };
                cube(i, [a, 0.0], [0.0; 2], [0.0; 2])
            })
            .collect();
        let shape = PlaneShape { cols: 8, rows: 8 };
        let model = FibreModel { without: vec![Term::Ends], ..FibreModel::default() };
        let p = plan(&inv, shape, 1, &model, Use::All).expect("plan");
        let lines = check(&p, &inv, &model);
        assert_eq!(passing(&lines), lines.len(), "rows of one family each");
        let r = random_fill(&p, 3);
        let (mut a, mut b) = (r.grid.clone(), p.grid.clone());
        a.sort_unstable();
        b.sort_unstable();
        assert_eq!(a, b, "the plan's cubes, placed elsewhere");
        let x_failing = check(&r, &inv, &model).iter().filter(|l| l.axis == Axis::X && !l.check.pass).count();
        assert!(x_failing >= 6, "random fill mixes the families in most rows: {x_failing} of 8 fail");
    }

    #[test]
    fn too_small_an_inventory_is_refused_with_the_numbers() {
        let e = planes_for(5, PlaneShape { cols: 3, rows: 2 }, None).unwrap_err();
        assert_eq!(e.to_string(), "5 usable cubes: 1 plane(s) of 3x2 need 6");
        let mut inv: Vec<InventoryCube> = (0..6).map(|i| cube(i, [0.0; 2], [0.0; 2], [0.0; 2])).collect();
        inv[2].verdict = Verdict::Reinspect;
        let e = plan(&inv, PlaneShape { cols: 3, rows: 2 }, 1, &FibreModel::default(), Use::Acceptable).unwrap_err();
        assert_eq!(e.to_string(), "5 usable cubes: 1 plane(s) of 3x2 need 6");
        assert!(plan(&inv, PlaneShape { cols: 3, rows: 2 }, 1, &FibreModel::default(), Use::All).is_ok());
    }

    #[test]
    fn sizes_build_up_along_a_column_and_shift_the_rows_above() {
        // Hand-worked: column 1 of a 2 × 3 plane holds two cubes 0.3 mm tall over nominal, so the
        // cube of row 2 in column 1 sits 0.6 mm higher than its neighbour in column 0: the X line of
        // row 2 steps 0.6 mm there; row 1's steps 0.3 mm and passes; row 0 sits on the frame.
        let mut inv: Vec<InventoryCube> = (0..6).map(|i| cube(i, [0.0; 2], [0.0; 2], [0.0; 2])).collect();
        inv[1].size_mm[1] += 0.3;
        inv[3].size_mm[1] += 0.3;
        let p = Plan { shape: PlaneShape { cols: 2, rows: 3 }, planes: 1, grid: (0..6).collect(), left_out: vec![] };
        let model = FibreModel { without: vec![Term::Ends], ..FibreModel::default() };
        let lines = check(&p, &inv, &model);
        let x: Vec<(bool, i64)> = lines
            .iter()
            .filter(|l| l.axis == Axis::X)
            .map(|l| (l.check.pass, l.check.worst_um.round() as i64))
            .collect();
        assert_eq!(x, vec![(true, 0), (true, 300), (false, 600)]);
        // Without the build-up every cube sits at the nominal pitch: all pass.
        let flat = FibreModel { without: vec![Term::Ends, Term::Size], ..FibreModel::default() };
        assert_eq!(passing(&check(&p, &inv, &flat)), 5);
        // The taller column is 0.6 mm over its nominal length: inside the 1 mm box clearance.
        assert!(lines.iter().all(|l| l.check.too_long_um == 0.0));
        inv[5].size_mm[1] += 0.5;
        let lines = check(&p, &inv, &model);
        let y1 = lines.iter().find(|l| l.axis == Axis::Y && l.col == Some(1)).unwrap();
        assert!((y1.check.too_long_um - 100.0).abs() < 0.5, "{:?}", y1.check);
        assert!(!y1.check.pass);
    }

    #[test]
    fn the_planner_mends_what_a_random_fill_breaks() {
        // 4 × 4 × 3 cubes with holes spread ±0.3 mm: the plan passes every line, a random fill
        // of the same cubes does not.
        let mut inv = Vec::new();
        for i in 0..48 {
            let t = |k: usize| ((i * 7 + k * 13) % 11) as f32 / 10.0 * 0.6 - 0.3;
            inv.push(cube(i, [t(0), t(1)], [t(2), t(3)], [t(4), t(5)]));
        }
        let model = FibreModel { without: vec![Term::Ends], ..FibreModel::default() };
        let shape = PlaneShape { cols: 4, rows: 4 };
        let p = plan(&inv, shape, 3, &model, Use::All).unwrap();
        let lines = check(&p, &inv, &model);
        let random = check(&random_fill(&p, 1), &inv, &model);
        assert!(passing(&lines) > passing(&random), "{} vs {}", passing(&lines), passing(&random));
    }
}
