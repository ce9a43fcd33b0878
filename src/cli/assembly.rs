//! `assembly mc|plan`: from the screened inventory to detector planes.

use super::*;

/// The fibre model's options, shared by `mc` and `plan`.
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// Hole diameter minus fibre diameter (the paper's 1.5 mm holes and 1.0 mm fibres: 0.5).
    #[arg(long, default_value_t = 0.5, value_name = "MM")]
    allowance_mm: f64,
    /// How much longer than n nominal cubes the mechanical box is along each line.
    #[arg(long, default_value_t = 1.0, value_name = "MM")]
    box_clearance_mm: f64,
    /// Leave a part of the model out to see what it contributes (size, height, wander, ends, box;
    /// tails for the simulated population). Repeatable.
    #[arg(long, value_name = "TERM")]
    without: Vec<crate::assembly::Term>,
}

impl ModelArgs {
    fn model(&self) -> anyhow::Result<crate::assembly::FibreModel> {
        if !(0.0..1.5).contains(&self.allowance_mm) {
            anyhow::bail!("--allowance-mm {}: give 0 to 1.5 mm (the hole's diameter)", self.allowance_mm);
        }
        if !self.box_clearance_mm.is_finite() || self.box_clearance_mm < 0.0 {
            anyhow::bail!("--box-clearance-mm {}: give 0 or more", self.box_clearance_mm);
        }
        Ok(crate::assembly::FibreModel {
            allowance_mm: self.allowance_mm,
            box_clearance_mm: self.box_clearance_mm,
            without: self.without.clone(),
            ..Default::default()
        })
    }
}

#[derive(Debug, Subcommand)]
pub enum AssemblyCommand {
    /// Planes of cubes drawn from the simulated population, classified by the station's rules,
    /// kept and laid by a strategy, every X, Y and Z fibre line threaded; prints `strategy S: F of
    /// N fibre lines pass (X a/b, Y c/d, Z e/f), smallest margin M um, cubes used U %`.
    Mc {
        /// none (every cube with six measured faces, at random), rods (SuperFGD's screening: the
        /// 5 % with the largest hole offset removed, at random), prototype (acceptable cubes, at
        /// random) or categories (what the arm keeps, rows by category).
        #[arg(long, default_value = "none")]
        strategy: crate::assembly::mc::Strategy,
        /// Lay the strategy's cubes with the planner instead.
        #[arg(long)]
        planner: bool,
        /// Plane size in cubes, COLSxROWS.
        #[arg(long, value_name = "COLSxROWS", default_value = "192x182")]
        plane: crate::assembly::plan::PlaneShape,
        #[arg(long, default_value_t = 4)]
        planes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[command(flatten)]
        model: ModelArgs,
        /// The population's tail: standard deviation of the wide component of the hole positions.
        #[arg(long, value_name = "MM")]
        tail_sd_mm: Option<f64>,
        /// The population's tail: the share of hole coordinates drawn from it.
        #[arg(long, value_name = "FRACTION")]
        tail_fraction: Option<f64>,
        /// Instead: every strategy, without and with the planner, at several allowances: a line
        /// each, and a chart of the X lines passing against the allowance.
        #[arg(long, value_name = "FILE.svg")]
        plot: Option<PathBuf>,
        /// The allowances of the chart, mm.
        #[arg(long, value_delimiter = ',', default_value = "0.30,0.35,0.40,0.45,0.50")]
        allowances: Vec<f64>,
    },
    /// Place the measured cubes of an inventory into planes so that their fibre lines pass;
    /// writes placement.csv, fibres.csv, unplaced.csv, a picking list and a map per plane.
    Plan {
        /// A batch results folder (faces.csv + cubes.csv), a station database, or the central
        /// database's postgres:// URL.
        #[arg(long, value_name = "SOURCE")]
        inventory: String,
        /// Plane size in cubes, COLSxROWS (the detector: 192x182).
        #[arg(long, value_name = "COLSxROWS")]
        plane: crate::assembly::plan::PlaneShape,
        /// Number of planes (default: as many whole planes as the usable cubes fill).
        #[arg(long)]
        planes: Option<usize>,
        /// Which cubes: acceptable, eligible (what the arm keeps) or all (every cube with six
        /// measured faces, defective ones included).
        #[arg(long = "use", default_value = "acceptable", value_name = "RULE")]
        rule: crate::assembly::plan::Use,
        #[arg(long)]
        out: PathBuf,
        /// Password file for a postgres:// inventory (host:port:database:user:password lines).
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Criteria the Z hole is chosen with (the nominal hole position).
        #[arg(long, value_name = "CRITERIA.toml")]
        criteria_file: Option<PathBuf>,
        /// Plan the cubes classified under this criteria fingerprint (12 hex digits, or `unknown`):
        /// needed when the inventory holds several (a category means something only under its
        /// criteria).
        #[arg(long, value_name = "FP")]
        criteria: Option<String>,
        #[command(flatten)]
        model: ModelArgs,
        /// Seed of the random fill the plan is compared with.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

pub(super) fn run_assembly(cmd: AssemblyCommand) -> anyhow::Result<ExitCode> {
    use crate::assembly::{inventory, mc, output, plan, Term};
    match cmd {
        AssemblyCommand::Mc {
            strategy,
            planner,
            plane,
            planes,
            seed,
            model,
            tail_sd_mm,
            tail_fraction,
            plot,
            allowances,
        } => {
            let model = model.model()?;
            let criteria = Criteria::default();
            let mut pop = crate::sim::config::PopulationConfig::paper_with_tails();
            if let Some(sd) = tail_sd_mm {
                if !(sd.is_finite() && sd >= 0.0) {
                    anyhow::bail!("--tail-sd-mm {sd}: give 0 or more");
                }
                pop.hole_wide_sd_mm = sd;
            }
            if let Some(f) = tail_fraction {
                if !(0.0..=1.0).contains(&f) {
                    anyhow::bail!("--tail-fraction {f}: give 0 to 1");
                }
                pop.hole_wide_fraction = f;
            }
            if planes == 0 {
                anyhow::bail!("--planes must be at least 1");
            }
            let opts = mc::McOptions { strategy, planner, shape: plane, planes, seed };
            if let Some(path) = plot {
                if let Some(a) = allowances.iter().find(|a| !(0.0..1.5).contains(*a)) {
                    anyhow::bail!("--allowances: {a} mm is not between 0 and 1.5 mm");
                }
                let rows = mc::sweep(&allowances, &opts, &model, &criteria, &pop)?;
                for (a, reps) in &rows {
                    for r in reps {
                        println!("allowance {a:.2} mm: {}", r.line());
                    }
                }
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
                }
                mc::sweep_chart(&rows, &path)?;
                println!("chart: {}", path.display());
                return Ok(ExitCode::SUCCESS);
            }
            let report = mc::run(&opts, &model, &criteria, &pop)?;
            println!("{}", report.line());
            let [a, r, d] = report.verdicts;
            let n = report.drawn.max(1) as f64;
            println!(
                "drawn {}: acceptable {:.1} %, reinspect {:.1} %, defective {:.1} %, with a category {:.1} %",
                report.drawn,
                100.0 * a as f64 / n,
                100.0 * r as f64 / n,
                100.0 * d as f64 / n,
                100.0 * report.with_category as f64 / n
            );
            Ok(ExitCode::SUCCESS)
        }
        AssemblyCommand::Plan {
            inventory: source,
            plane,
            planes,
            rule,
            out,
            passfile,
            criteria_file,
            criteria: fingerprint,
            model,
            seed,
        } => {
            let model = model.model()?;
            if model.without.contains(&Term::Tails) {
                anyhow::bail!("--without tails: the tail is a part of the simulated population; assembly plan reads measured cubes");
            }
            let criteria = load_or_default(criteria_file.as_deref(), "config/criteria.toml", Criteria::load)?;
            let src = inventory::Source::parse(&source)?;
            let inv = inventory::load(&src, passfile.as_deref(), &criteria, fingerprint.as_deref())?;
            let usable = inv.cubes.iter().filter(|c| rule.admits(c)).count();
            let k = plan::planes_for(usable, plane, planes)?;
            let p = plan::plan(&inv.cubes, plane, k, &model, rule)?;
            let lines = plan::check(&p, &inv.cubes, &model);
            let random = plan::random_fill(&p, seed);
            let random_lines = plan::check(&random, &inv.cubes, &model);
            output::write_plan(&out, &p, &inv.cubes, &lines, &inv.unplaced)?;
            print!("{}", output::summary(&p, &lines, &random, &random_lines));
            let refused = inv.unplaced.len();
            if refused + p.left_out.len() > 0 {
                println!(
                    "not placed: {refused} cubes the planner cannot use, {} left out (reasons in {})",
                    p.left_out.len(),
                    out.join("unplaced.csv").display()
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
