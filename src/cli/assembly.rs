//! `assembly mc|plan`: from the screened inventory to detector planes.

use super::*;

#[derive(Debug, Subcommand)]
pub enum AssemblyCommand {
    /// Fibre lines threaded through cubes drawn from the simulated population and screened by a
    /// strategy; prints `strategy S: F of N fibre lines pass (P %), cubes used U %`.
    Mc {
        /// none, prototype (acceptable cubes only) or categories (a line from one category of the criteria: 48 with the paper's cuts).
        #[arg(long, default_value = "none")]
        strategy: crate::assembly::mc::Strategy,
        /// Cubes in a fibre line (192 along the detector's longest axis).
        #[arg(long, default_value_t = 192)]
        fibre_cubes: usize,
        #[arg(long, default_value_t = 1000)]
        lines: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Instead: every strategy at several line lengths, as a table and an SVG chart of the pass
        /// fraction against line length.
        #[arg(long, value_name = "FILE.svg")]
        plot: Option<PathBuf>,
        /// Line lengths of the chart.
        #[arg(long, value_delimiter = ',', default_value = "12,24,48,96,144,192")]
        lengths: Vec<usize>,
        /// Leave a part of the model out (size, tails, wander) to see what it contributes. Repeatable.
        #[arg(long)]
        without: Vec<crate::assembly::mc::Without>,
    },
    /// Place the measured, non-defective cubes of an inventory into planes so that their fibre
    /// lines pass; writes placement.csv, fibres.csv, unplaced.csv, a picking list and a map per plane.
    Plan {
        /// A batch results folder (faces.csv + cubes.csv), a station database, or the central
        /// database's postgres:// URL.
        #[arg(long, value_name = "SOURCE")]
        inventory: String,
        /// Plane size in cubes, COLSxROWS (the detector: 192x182).
        #[arg(long, value_name = "COLSxROWS")]
        plane: crate::assembly::plan::PlaneShape,
        /// Number of planes (default: as many whole planes as the inventory fills).
        #[arg(long)]
        planes: Option<usize>,
        #[arg(long)]
        out: PathBuf,
        /// Password file for a postgres:// inventory (host:port:database:user:password lines).
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Criteria the Z hole is chosen with (the nominal hole position).
        #[arg(long)]
        criteria: Option<PathBuf>,
        /// Seed of the random fill the plan is compared with.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

pub(super) fn run_assembly(cmd: AssemblyCommand) -> anyhow::Result<ExitCode> {
    use crate::assembly::{inventory, mc, output, plan, FibreModel};
    let model = FibreModel::default();
    match cmd {
        AssemblyCommand::Mc { strategy, fibre_cubes, lines, seed, plot, lengths, without } => {
            let criteria = Criteria::default();
            let pop = crate::sim::config::PopulationConfig::paper_with_tails();
            if lines == 0 || fibre_cubes < 2 {
                anyhow::bail!("--lines must be at least 1 and --fibre-cubes at least 2");
            }
            if let Some(path) = plot {
                if lengths.iter().any(|&l| l < 2) {
                    anyhow::bail!("--lengths: every line needs at least 2 cubes");
                }
                let rows = mc::sweep(&lengths, lines, seed, &model, &criteria, &pop);
                println!("cubes  {}", mc::Strategy::ALL.map(|s| format!("{s:>12}")).join(""));
                for (len, reps) in &rows {
                    let cells: Vec<String> = reps.iter().map(|r| format!("{:>10.1} %", r.pass_percent())).collect();
                    println!("{len:>5}  {}", cells.join(" "));
                }
                if let Some((_, reps)) = rows.last() {
                    for r in reps {
                        println!("{}", r.line());
                    }
                }
                mc::sweep_chart(&rows, &path)?;
                println!("chart: {}", path.display());
                return Ok(ExitCode::SUCCESS);
            }
            let report =
                mc::run(&mc::McOptions { strategy, fibre_cubes, lines, seed, without }, &model, &criteria, &pop);
            println!("{}", report.line());
            Ok(ExitCode::SUCCESS)
        }
        AssemblyCommand::Plan { inventory: source, plane, planes, out, passfile, criteria, seed } => {
            let criteria = load_or_default(criteria.as_deref(), "config/criteria.toml", Criteria::load)?;
            let src = inventory::Source::parse(&source)?;
            let inv = inventory::load(&src, passfile.as_deref(), &criteria)?;
            let k = plan::planes_for(inv.cubes.len(), plane, planes)?;
            let p = plan::plan(&inv.cubes, plane, k, model.cube_nominal_mm)?;
            let lines = plan::check(&p, &inv.cubes, &model);
            let random = plan::random_fill(&p, seed);
            let random_lines = plan::check(&random, &inv.cubes, &model);
            output::write_plan(&out, &p, &inv.cubes, &lines, &inv.unplaced)?;
            print!("{}", output::summary(&p, &lines, &random_lines));
            let refused = inv.unplaced.len();
            if refused + p.left_out.len() > 0 {
                println!(
                    "not placed: {refused} cubes the planner cannot use, {} not needed (reasons in {})",
                    p.left_out.len(),
                    out.join("unplaced.csv").display()
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
