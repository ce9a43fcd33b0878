//! `input status`: the input box of the unattended station, as the record has it; `input answer`:
//! a lead's answer to the running service's question about the loading arm's cube.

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
    /// Where the cube the loading arm was taking is (the service asks after a restart): `back` in
    /// its position (it goes again) or `removed` (the position is failed). A linked lead's act.
    Answer {
        /// The results database of the running service.
        #[arg(long)]
        db: PathBuf,
        #[arg(value_enum)]
        where_: CubeWhere,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum CubeWhere {
    Back,
    Removed,
}

pub(super) fn run_input(cmd: InputCommand) -> anyhow::Result<ExitCode> {
    let (db, config, positions) = match cmd {
        InputCommand::Status { db, config, positions } => (db, config, positions),
        InputCommand::Answer { db, where_ } => {
            use crate::station::stop_socket::{control, Act, ControlReply};
            let act = Act::Answer(matches!(where_, CubeWhere::Back));
            return Ok(match control(&db, act, std::time::Duration::from_secs(60))? {
                ControlReply::Done(lines) => {
                    lines.iter().for_each(|l| println!("{l}"));
                    ExitCode::SUCCESS
                }
                ControlReply::Refused(why) => {
                    println!("answer refused: {why}");
                    ExitCode::from(1)
                }
            });
        }
    };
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
