//! The fibre-insertion Monte Carlo: cubes drawn from the simulated population, classified by the
//! station's own rules ([`classify`]), kept by a [`Strategy`], laid into planes and threaded along
//! X, Y and Z under the [`FibreModel`](super::FibreModel) — the same packing, poses and line check
//! as the planner's ([`super::plan::Layout`]).
//!
//! A strategy keeps what the station keeps: `prototype` the acceptable cubes, `categories` those
//! the arm picks (a category), `none` every cube with six measured faces — the planner's `--use`
//! `acceptable`, `eligible` and `all`. It then lays them as a builder without the planner would:
//! at random (`none`, `prototype`) or row by row in category order (`categories`, the paper's
//! "cubes with similarly displaced holes in the same direction are grouped together in a row",
//! §5.1). With `--planner` the planner lays the same cubes instead. Cubes are "measured" at their
//! true values: the Monte Carlo asks what screening and laying do, not how well the station
//! measures (that is the station's own tests).
//!
//! Every cube `i` is drawn with its own generator seeded from `(seed, i)`, so a run is the same on
//! any number of threads.

use super::inventory::{InventoryCube, Origin};
use super::plan::{self, FibreLine, Plan, PlaneShape, Use};
use super::{FibreModel, Term};
use crate::classify::{classify, Criteria, FaceRecord, Verdict};
use crate::sim::config::{DefectConfig, PopulationConfig};
use crate::sim::cube::CubeSpec;
use crate::sim::mix_seed;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// How cubes are screened and laid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Strategy {
    /// Every cube as it comes.
    #[default]
    None,
    /// The prototype's cuts (§3.8): only acceptable cubes.
    Prototype,
    /// What the arm keeps, a row from one category where it can (48 in the paper, §5.1).
    Categories,
    /// SuperFGD's screening with steel rods (§1): the 5 % of the cubes with the largest hole
    /// offset removed, the rest at random.
    Rods,
}

impl Strategy {
    pub const ALL: [Strategy; 4] = [Strategy::None, Strategy::Rods, Strategy::Prototype, Strategy::Categories];

    /// The share of the cubes SuperFGD's rods removed (§1: "approximately 5 %").
    pub const RODS_REMOVED: f64 = 0.05;

    pub fn as_str(self) -> &'static str {
        match self {
            Strategy::None => "none",
            Strategy::Prototype => "prototype",
            Strategy::Categories => "categories",
            Strategy::Rods => "rods",
        }
    }

    /// The planner's rule for the same cubes.
    pub fn rule(self) -> Use {
        match self {
            Strategy::None | Strategy::Rods => Use::All,
            Strategy::Prototype => Use::Acceptable,
            Strategy::Categories => Use::Eligible,
        }
    }
}

impl std::fmt::Display for Strategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

impl std::str::FromStr for Strategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Strategy::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown strategy '{s}': none, rods, prototype or categories"))
    }
}

/// The population with the [`Term::Tails`] part left out: the double peak alone.
pub fn population_without(terms: &[Term], pop: &PopulationConfig) -> PopulationConfig {
    let mut p = pop.clone();
    if terms.contains(&Term::Tails) {
        let d = PopulationConfig::default();
        p.hole_machine_offsets_mm = d.hole_machine_offsets_mm;
        p.hole_machine_sd_mm = d.hole_machine_sd_mm;
        p.hole_wide_fraction = 0.0;
    }
    p
}

/// What a Monte Carlo run is asked.
#[derive(Clone, Debug)]
pub struct McOptions {
    pub strategy: Strategy,
    /// Lay with the planner instead of the strategy's own laying.
    pub planner: bool,
    pub shape: PlaneShape,
    pub planes: usize,
    pub seed: u64,
}

impl Default for McOptions {
    fn default() -> Self {
        Self {
            strategy: Strategy::None,
            planner: false,
            shape: PlaneShape { cols: 192, rows: 182 },
            planes: 4,
            seed: 1,
        }
    }
}

/// What it found.
#[derive(Clone, Debug, PartialEq)]
pub struct McReport {
    pub strategy: Strategy,
    pub planner: bool,
    /// Lines passing and lines in all, per axis X, Y, Z.
    pub by_axis: [(usize, usize); 3],
    pub smallest_margin_um: f64,
    /// Cubes drawn from the population and how many the strategy kept.
    pub drawn: usize,
    pub kept: usize,
    /// The verdicts of the drawn cubes: acceptable, reinspect, defective; and how many had a category.
    pub verdicts: [usize; 3],
    pub with_category: usize,
}

impl McReport {
    pub fn passed(&self) -> usize {
        self.by_axis.iter().map(|a| a.0).sum()
    }

    pub fn lines(&self) -> usize {
        self.by_axis.iter().map(|a| a.1).sum()
    }

    /// Percent of the lines of one axis that pass.
    pub fn axis_percent(&self, axis: super::Axis) -> f64 {
        let (p, n) = self.by_axis[axis.index()];
        100.0 * p as f64 / n.max(1) as f64
    }

    pub fn used_percent(&self) -> f64 {
        100.0 * self.kept as f64 / self.drawn.max(1) as f64
    }

    /// The line scripts read.
    pub fn line(&self) -> String {
        format!(
            "strategy {}{}: {} of {} fibre lines pass ({}), smallest margin {:.0} um, cubes used {:.1} %",
            self.strategy,
            if self.planner { " + planner" } else { "" },
            self.passed(),
            self.lines(),
            plan::axes_text(self.by_axis),
            self.smallest_margin_um,
            self.used_percent()
        )
    }
}

/// The faces of a simulated cube as an ideal station measures them.
pub fn measured_faces(spec: &CubeSpec) -> Vec<FaceRecord> {
    (1..=6u8)
        .map(|label| {
            let l = spec.face(label);
            FaceRecord {
                face: label,
                camera: None,
                result: Ok(crate::analysis::FaceMeasurement {
                    x_hole_mm: l.x_hole_mm(),
                    y_hole_mm: l.y_hole_mm(),
                    size_x_mm: l.size_x_mm,
                    size_y_mm: l.size_y_mm,
                    extent_x_mm: l.size_x_mm,
                    extent_y_mm: l.size_y_mm,
                    hole_d_mm: l.hole_d_mm,
                    orientation: 0,
                    ..Default::default()
                }),
            }
        })
        .collect()
}

/// Draws cube `index` of the population and classifies it: its planner view (when it has six
/// measured faces) and its verdict.
fn draw(index: u64, seed: u64, pop: &PopulationConfig, criteria: &Criteria) -> (Verdict, Option<InventoryCube>) {
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[seed, index, 0xA55E]));
    let defects = DefectConfig { bump_cube_fraction: 0.0, ..DefectConfig::default() };
    let spec = CubeSpec::sample(format!("mc-{index}"), pop, &defects, &mut rng);
    let faces = measured_faces(&spec);
    let result = classify(&spec.id, &faces, criteria, false);
    let cube =
        InventoryCube::from_faces(&spec.id, result.verdict, result.category, Origin::Batch, &faces, criteria).ok();
    (result.verdict, cube)
}

/// A simulated inventory of `n` cubes of the population that `rule` keeps, as the planner sees
/// them, with their real verdicts and categories; and how many were drawn and their verdicts.
pub fn drawn_inventory(
    n: usize,
    seed: u64,
    pop: &PopulationConfig,
    criteria: &Criteria,
    rule: Use,
) -> (Vec<InventoryCube>, usize, [usize; 3], usize) {
    const CHUNK: u64 = 65_536;
    let mut out = Vec::with_capacity(n);
    let mut next = 0u64;
    let (mut drawn, mut verdicts, mut with_category) = (0usize, [0usize; 3], 0usize);
    while out.len() < n {
        let chunk: Vec<(Verdict, Option<InventoryCube>)> =
            (next..next + CHUNK).into_par_iter().map(|i| draw(i, seed, pop, criteria)).collect();
        next += CHUNK;
        for (verdict, cube) in chunk {
            if out.len() == n {
                break;
            }
            drawn += 1;
            verdicts[match verdict {
                Verdict::Acceptable => 0,
                Verdict::Reinspect => 1,
                Verdict::Defective => 2,
            }] += 1;
            if cube.as_ref().is_some_and(|c| c.category.is_some()) {
                with_category += 1;
            }
            if let Some(c) = cube.filter(|c| rule.admits(c)) {
                out.push(c);
            }
        }
    }
    (out, drawn, verdicts, with_category)
}

/// A simulated screened inventory of `n` non-defective cubes (the benchmark's).
pub fn simulated_inventory(n: usize, seed: u64, pop: &PopulationConfig, criteria: &Criteria) -> Vec<InventoryCube> {
    let mut inv = Vec::with_capacity(n);
    let mut next_seed = seed;
    while inv.len() < n {
        let (more, _, _, _) = drawn_inventory(n - inv.len(), next_seed, pop, criteria, Use::All);
        inv.extend(more.into_iter().filter(|c| c.verdict != Verdict::Defective));
        next_seed = next_seed.wrapping_add(0x9E37_79B9);
    }
    inv
}

/// The strategy's own laying: at random, or in category order row by row.
fn laid_without_planner(
    strategy: Strategy,
    inv: &[InventoryCube],
    shape: PlaneShape,
    planes: usize,
    seed: u64,
) -> Plan {
    let grid: Vec<u32> = (0..inv.len() as u32).collect();
    let plan = Plan { shape, planes, grid, left_out: Vec::new() };
    match strategy {
        Strategy::Categories => {
            // Row-major by category: a row from one category wherever the category fills it.
            let mut grid = plan.grid.clone();
            grid.sort_by_key(|&i| (inv[i as usize].category.unwrap_or(u8::MAX), i));
            // Rows of successive planes first, as the planner does: row r of every plane, then r + 1.
            let PlaneShape { cols, rows } = shape;
            let mut out = vec![0u32; grid.len()];
            for (g, row) in grid.chunks(cols).enumerate() {
                let (k, r) = (g % planes, g / planes);
                out[(k * rows + r) * cols..(k * rows + r + 1) * cols].copy_from_slice(row);
            }
            Plan { grid: out, ..plan }
        }
        Strategy::None | Strategy::Rods | Strategy::Prototype => plan::random_fill(&plan, seed),
    }
}

/// Runs the Monte Carlo.
pub fn run(
    opts: &McOptions,
    model: &FibreModel,
    criteria: &Criteria,
    pop: &PopulationConfig,
) -> Result<McReport, plan::PlanError> {
    let pop = population_without(&model.without, pop);
    let needed = opts.planes.max(1) * opts.shape.cols * opts.shape.rows;
    let rule = opts.strategy.rule();
    let (inv, drawn, verdicts, with_category) = if opts.strategy == Strategy::Rods {
        // Draw enough that the rods leave the planes' cubes; remove the worst.
        let n = (needed as f64 / (1.0 - Strategy::RODS_REMOVED)).ceil() as usize;
        let (mut inv, drawn, verdicts, with_category) = drawn_inventory(n, opts.seed, &pop, criteria, rule);
        let offset: Vec<f32> = inv.iter().map(|c| plan::worst_offset_mm(c, model)).collect();
        let mut order: Vec<usize> = (0..inv.len()).collect();
        order.sort_by(|&a, &b| offset[a].total_cmp(&offset[b]).then(a.cmp(&b)));
        let mut keep = vec![false; inv.len()];
        order.into_iter().take(needed).for_each(|i| keep[i] = true);
        let mut kept = keep.into_iter();
        inv.retain(|_| kept.next().unwrap_or(false));
        (inv, drawn, verdicts, with_category)
    } else {
        drawn_inventory(needed, opts.seed, &pop, criteria, rule)
    };
    let p = if opts.planner {
        plan::plan(&inv, opts.shape, opts.planes.max(1), model, rule)?
    } else {
        laid_without_planner(opts.strategy, &inv, opts.shape, opts.planes.max(1), opts.seed)
    };
    let lines: Vec<FibreLine> = plan::check(&p, &inv, model);
    Ok(McReport {
        strategy: opts.strategy,
        planner: opts.planner,
        by_axis: plan::passing_by_axis(&lines),
        smallest_margin_um: plan::smallest_margin_um(&lines),
        drawn,
        kept: inv.len(),
        verdicts,
        with_category,
    })
}

/// Pass fraction against the allowance for every strategy, without and with the planner: rows of
/// (allowance mm, [reports: each strategy, then each strategy with the planner]).
pub fn sweep(
    allowances_mm: &[f64],
    opts: &McOptions,
    model: &FibreModel,
    criteria: &Criteria,
    pop: &PopulationConfig,
) -> Result<Vec<(f64, Vec<McReport>)>, plan::PlanError> {
    allowances_mm
        .iter()
        .map(|&allowance_mm| {
            let model = FibreModel { allowance_mm, ..model.clone() };
            let reports = [false, true]
                .into_iter()
                .flat_map(|planner| Strategy::ALL.map(|strategy| McOptions { strategy, planner, ..opts.clone() }))
                .map(|o| run(&o, &model, criteria, pop))
                .collect::<Result<Vec<_>, _>>()?;
            Ok((allowance_mm, reports))
        })
        .collect()
}

/// The chart of a [`sweep`]: X lines passing (%: 192 cubes with the detector's planes, the
/// longest) against the allowance, one line a strategy with and without the planner, as SVG or PNG
/// by the path's extension.
pub fn sweep_chart(rows: &[(f64, Vec<McReport>)], path: &std::path::Path) -> Result<(), crate::plot::PlotError> {
    let n = rows.first().map(|r| r.1.len()).unwrap_or(0);
    let series: Vec<crate::plot::Series> = (0..n)
        .map(|k| {
            let first = &rows[0].1[k];
            crate::plot::Series {
                name: format!("{}{}", first.strategy, if first.planner { " + planner" } else { "" }),
                points: rows
                    .iter()
                    .filter_map(|(a, reps)| reps.get(k).map(|r| (*a, r.axis_percent(super::Axis::X))))
                    .collect(),
            }
        })
        .collect();
    crate::plot::lines(
        "X fibre lines that pass, by screening and laying",
        ("allowance: hole minus fibre diameter [mm]", "X lines passing [%]"),
        Some((0.0, 102.0)),
        &series,
        path,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strategies_parse_from_their_names_only() {
        for s in Strategy::ALL {
            assert_eq!(s.as_str().parse::<Strategy>(), Ok(s));
        }
        assert!("all".parse::<Strategy>().is_err());
    }

    #[test]
    fn the_same_seed_gives_the_same_answer_and_no_screening_keeps_every_cube() {
        let o = McOptions { shape: PlaneShape { cols: 12, rows: 10 }, planes: 3, seed: 7, ..McOptions::default() };
        let pop = PopulationConfig::paper_with_tails();
        let a = run(&o, &FibreModel::default(), &Criteria::default(), &pop).unwrap();
        let b = run(&o, &FibreModel::default(), &Criteria::default(), &pop).unwrap();
        assert_eq!(a, b);
        assert_eq!((a.drawn, a.kept), (360, 360), "no screening: every cube drawn is laid");
        assert_eq!(a.by_axis.map(|x| x.1), [30, 36, 120], "3 × 10 X lines, 3 × 12 Y lines, 10 × 12 Z lines");
    }
}
