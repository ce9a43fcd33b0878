//! The fibre-insertion Monte Carlo: cubes drawn from the simulated population, screened by a
//! [`Strategy`], laid into fibre lines and threaded under the [`FibreModel`](super::FibreModel).
//!
//! Each line is an interior X line of a plane: every cube is pressed against a neighbour of the
//! previous row (drawn from the same screened stream) and rests on the base plate. Cubes are
//! "measured" at their true values: the Monte Carlo asks what screening does, not how well the
//! station measures (that is the station's own tests).
//!
//! Every cube `i` is drawn with its own generator seeded from `(seed, i)`, so a run is the same on
//! any number of threads.

use super::inventory::{InventoryCube, Origin};
use super::{Axis, FibreModel, LineCube};
use crate::classify::{classify, Criteria, FaceRecord, Verdict};
use crate::sim::config::{DefectConfig, PopulationConfig};
use crate::sim::cube::CubeSpec;
use crate::sim::mix_seed;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::VecDeque;

/// How cubes are screened before they are laid into a line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Strategy {
    /// Every cube as it comes.
    #[default]
    None,
    /// The prototype's cuts (§3.8): only acceptable cubes.
    Prototype,
    /// The criteria's categories (48 in the paper, §6.1): a line is laid from cubes of one category.
    Categories,
}

impl Strategy {
    pub const ALL: [Strategy; 3] = [Strategy::None, Strategy::Prototype, Strategy::Categories];

    pub fn as_str(self) -> &'static str {
        match self {
            Strategy::None => "none",
            Strategy::Prototype => "prototype",
            Strategy::Categories => "categories",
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
            .ok_or_else(|| format!("unknown strategy '{s}': none, prototype or categories"))
    }
}

/// A part of the model left out, to show what each part contributes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Without {
    /// No shift from the pressed neighbour's size.
    Size,
    /// The paper's double peak without its tail.
    Tails,
    /// Entry and exit of a hole at the same place.
    Wander,
}

impl Without {
    pub const ALL: [Without; 3] = [Without::Size, Without::Tails, Without::Wander];

    pub fn as_str(self) -> &'static str {
        match self {
            Without::Size => "size",
            Without::Tails => "tails",
            Without::Wander => "wander",
        }
    }

    /// The population with this part left out.
    pub fn population(parts: &[Without], pop: &PopulationConfig) -> PopulationConfig {
        let mut p = pop.clone();
        if parts.contains(&Without::Tails) {
            let d = PopulationConfig::default();
            p.hole_machine_offsets_mm = d.hole_machine_offsets_mm;
            p.hole_machine_sd_mm = d.hole_machine_sd_mm;
            p.hole_wide_fraction = 0.0;
        }
        if parts.contains(&Without::Wander) {
            p.hole_wander_sd_mm = 0.0;
        }
        p
    }
}

impl std::str::FromStr for Without {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Without::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown part '{s}': size, tails or wander"))
    }
}

/// What a Monte Carlo run is asked.
#[derive(Clone, Debug, Default)]
pub struct McOptions {
    pub strategy: Strategy,
    pub fibre_cubes: usize,
    pub lines: usize,
    pub seed: u64,
    pub without: Vec<Without>,
}

/// What it found.
#[derive(Clone, Debug, PartialEq)]
pub struct McReport {
    pub strategy: Strategy,
    pub fibre_cubes: usize,
    pub lines: usize,
    pub passed: usize,
    /// Cubes drawn from the population and how many the strategy accepted.
    pub drawn: usize,
    pub accepted: usize,
}

impl McReport {
    pub fn pass_percent(&self) -> f64 {
        100.0 * self.passed as f64 / self.lines.max(1) as f64
    }

    pub fn used_percent(&self) -> f64 {
        100.0 * self.accepted as f64 / self.drawn.max(1) as f64
    }

    /// The line scripts read.
    pub fn line(&self) -> String {
        format!(
            "strategy {}: {} of {} fibre lines pass ({:.1} %), cubes used {:.1} %",
            self.strategy,
            self.passed,
            self.lines,
            self.pass_percent(),
            self.used_percent()
        )
    }
}

/// A simulated cube after screening: its planner view and its category.
struct Screened {
    cube: InventoryCube,
    accepted: bool,
    category: Option<u8>,
    verdict: Verdict,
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

/// Draws cube `index` of the stream and screens it.
fn draw(index: u64, seed: u64, pop: &PopulationConfig, criteria: &Criteria, strategy: Strategy) -> Option<Screened> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[seed, index, 0xA55E]));
    let defects = DefectConfig { bump_cube_fraction: 0.0, ..DefectConfig::default() };
    let spec = CubeSpec::sample(format!("mc-{index}"), pop, &defects, &mut rng);
    let faces = measured_faces(&spec);
    let result = classify(&spec.id, &faces, criteria, false);
    let accepted = match strategy {
        Strategy::None => true,
        Strategy::Prototype => result.verdict == Verdict::Acceptable,
        Strategy::Categories => result.category.is_some(),
    };
    // The model reads holes and sizes; a verdict of defective would refuse the cube, so the planner
    // view is built as if it were acceptable and the strategy decides.
    let cube =
        InventoryCube::from_faces(&spec.id, Verdict::Acceptable, result.category, Origin::Batch, &faces, criteria)
            .ok()?;
    Some(Screened { cube, accepted, category: result.category, verdict: result.verdict })
}

/// A simulated screened inventory of `n` non-defective cubes as the planner sees them, with their
/// real verdicts and categories: cubes drawn in order (in parallel chunks, seeded per cube) and
/// classified, the defective ones left aside.
pub fn simulated_inventory(n: usize, seed: u64, pop: &PopulationConfig, criteria: &Criteria) -> Vec<InventoryCube> {
    const CHUNK: u64 = 65_536;
    let mut out = Vec::with_capacity(n);
    let mut next = 0u64;
    while out.len() < n {
        let chunk: Vec<InventoryCube> = (next..next + CHUNK)
            .into_par_iter()
            .filter_map(|i| draw(i, seed, pop, criteria, Strategy::None))
            .filter(|s| s.verdict != Verdict::Defective)
            .map(|mut s| {
                s.cube.verdict = s.verdict;
                s.cube
            })
            .collect();
        next += CHUNK;
        let room = n - out.len();
        out.extend(chunk.into_iter().take(room));
    }
    out
}

/// A stream of screened cubes, drawn in parallel chunks, consumed in order.
struct Stream<'a> {
    next: u64,
    buffer: VecDeque<Screened>,
    seed: u64,
    pop: &'a PopulationConfig,
    criteria: &'a Criteria,
    strategy: Strategy,
    drawn: usize,
    accepted: usize,
}

impl Stream<'_> {
    const CHUNK: u64 = 4096;

    /// The next cube the strategy accepts.
    fn next_accepted(&mut self) -> Screened {
        loop {
            if self.buffer.is_empty() {
                let start = self.next;
                self.next += Self::CHUNK;
                let (seed, pop, criteria, strategy) = (self.seed, self.pop, self.criteria, self.strategy);
                let chunk: Vec<Option<Screened>> = (start..start + Self::CHUNK)
                    .into_par_iter()
                    .map(|i| draw(i, seed, pop, criteria, strategy))
                    .collect();
                self.buffer.extend(chunk.into_iter().flatten());
            }
            if let Some(s) = self.buffer.pop_front() {
                self.drawn += 1;
                if s.accepted {
                    self.accepted += 1;
                    return s;
                }
            }
        }
    }
}

/// The cubes of one line with the shifts their neighbours give them.
pub fn x_line(
    model: &FibreModel,
    cubes: &[&InventoryCube],
    below: &[&InventoryCube],
    size_shift: bool,
) -> Vec<LineCube> {
    cubes
        .iter()
        .zip(below)
        .map(|(c, n)| LineCube {
            hole: *c.hole(Axis::X),
            shift_mm: [
                if size_shift { n.size_mm[Axis::X.index()][0] - model.cube_nominal_mm as f32 } else { 0.0 },
                0.0,
            ],
        })
        .collect()
}

/// Runs the Monte Carlo.
pub fn run(opts: &McOptions, model: &FibreModel, criteria: &Criteria, pop: &PopulationConfig) -> McReport {
    let pop = &Without::population(&opts.without, pop);
    let size_shift = !opts.without.contains(&Without::Size);
    let mut stream = Stream {
        next: 0,
        buffer: VecDeque::new(),
        seed: opts.seed,
        pop,
        criteria,
        strategy: opts.strategy,
        drawn: 0,
        accepted: 0,
    };
    let n = opts.fibre_cubes.max(1);
    let mut pools: Vec<Vec<InventoryCube>> = vec![Vec::new(); criteria.categories.count() + 1];
    let mut passed = 0;
    for _ in 0..opts.lines {
        let (line, below): (Vec<InventoryCube>, Vec<InventoryCube>) = match opts.strategy {
            Strategy::None | Strategy::Prototype => {
                let line = (0..n).map(|_| stream.next_accepted().cube).collect();
                let below = (0..n).map(|_| stream.next_accepted().cube).collect();
                (line, below)
            }
            Strategy::Categories => {
                // The line's category: that of the next accepted cube; the row below is a line of its own.
                let line = fill_from_category(&mut stream, &mut pools, n);
                let below = fill_from_category(&mut stream, &mut pools, n);
                (line, below)
            }
        };
        let refs: Vec<&InventoryCube> = line.iter().collect();
        let below_refs: Vec<&InventoryCube> = below.iter().collect();
        if model.check_line(&x_line(model, &refs, &below_refs, size_shift)).pass {
            passed += 1;
        }
    }
    McReport {
        strategy: opts.strategy,
        fibre_cubes: n,
        lines: opts.lines,
        passed,
        drawn: stream.drawn,
        accepted: stream.accepted,
    }
}

/// `n` cubes of one category: the category of the next accepted cube, completed from what earlier
/// draws left in that category's slot and from new draws (cubes of other categories go to their slots).
fn fill_from_category(stream: &mut Stream, pools: &mut [Vec<InventoryCube>], n: usize) -> Vec<InventoryCube> {
    let first = stream.next_accepted();
    let cat = first.category.unwrap_or(0) as usize;
    let mut line = vec![first.cube];
    while line.len() < n {
        if let Some(c) = pools[cat].pop() {
            line.push(c);
            continue;
        }
        let s = stream.next_accepted();
        let k = s.category.unwrap_or(0) as usize;
        if k == cat {
            line.push(s.cube);
        } else {
            pools[k].push(s.cube);
        }
    }
    line
}

/// Pass fraction against line length for every strategy: rows of (length, [reports per strategy]).
pub fn sweep(
    lengths: &[usize],
    lines: usize,
    seed: u64,
    model: &FibreModel,
    criteria: &Criteria,
    pop: &PopulationConfig,
) -> Vec<(usize, Vec<McReport>)> {
    lengths
        .iter()
        .map(|&len| {
            let reports = Strategy::ALL
                .iter()
                .map(|&strategy| {
                    run(&McOptions { strategy, fibre_cubes: len, lines, seed, without: vec![] }, model, criteria, pop)
                })
                .collect();
            (len, reports)
        })
        .collect()
}

/// The chart of a [`sweep`]: pass fraction (%) against line length (cubes), one line a strategy,
/// as SVG or PNG by the path's extension.
pub fn sweep_chart(rows: &[(usize, Vec<McReport>)], path: &std::path::Path) -> Result<(), crate::plot::PlotError> {
    let series: Vec<crate::plot::Series> = Strategy::ALL
        .iter()
        .enumerate()
        .map(|(k, s)| crate::plot::Series {
            name: format!("screening: {s}"),
            points: rows
                .iter()
                .filter_map(|(len, reps)| reps.get(k).map(|r| (*len as f64, r.pass_percent())))
                .collect(),
        })
        .collect();
    crate::plot::lines(
        "Fibre lines that pass, by screening strategy",
        ("cubes per fibre line", "lines passing [%]"),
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
    fn the_same_seed_gives_the_same_answer() {
        let o = McOptions { strategy: Strategy::None, fibre_cubes: 24, lines: 30, seed: 7, without: vec![] };
        let pop = PopulationConfig::paper_with_tails();
        let a = run(&o, &FibreModel::default(), &Criteria::default(), &pop);
        let b = run(&o, &FibreModel::default(), &Criteria::default(), &pop);
        assert_eq!(a, b);
        assert_eq!(a.drawn, 2 * 24 * 30, "no screening: every cube drawn is laid");
    }
}
