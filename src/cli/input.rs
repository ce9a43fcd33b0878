//! `input status`: the input box of the unattended station, as the record has it.

use super::*;

#[derive(Debug, Subcommand)]
pub enum InputCommand {
    /// `input box B: P picked, E empty, F failed, R to go` for the box in use.
    Status {
        /// Results database (default: storage.database of the configuration).
        #[arg(long)]
        db: Option<PathBuf>,
        #[arg(long, default_value = "config/station.toml")]
        config: PathBuf,
        /// Also a line per recorded position (position, state, cube, note).
        #[arg(long)]
        positions: bool,
    },
}

pub(super) fn run_input(cmd: InputCommand) -> anyhow::Result<ExitCode> {
    let InputCommand::Status { db, config, positions } = cmd;
    let db = match db {
        Some(p) => p,
        None => station_config(&config)?.storage.database,
    };
    anyhow::ensure!(db.is_file(), "{}: no results database there", db.display());
    let d = crate::station::db::Database::open_read_only(&db)?;
    let Some(b) = d.input_box()? else {
        println!("no input box recorded in {}", db.display());
        return Ok(ExitCode::SUCCESS);
    };
    if positions {
        for r in d.input_positions(&b.id)? {
            println!("{}\t{}\t{}\t{}", r.position, r.state, r.label.unwrap_or_default(), r.note);
        }
    }
    println!("{}", d.input_counts(&b.id, b.shape)?.line(&b.id));
    Ok(ExitCode::SUCCESS)
}
