//! `fleet init|sync|status|inventory`: the central database.

use super::*;

#[derive(Debug, Subcommand)]
pub enum FleetCommand {
    /// Create the central database's schema, the group roles and a login role per station; print
    /// the grants made.
    Init {
        /// An administrator's URL (postgres://USER@HOST:PORT/DATABASE); the database is created if missing.
        #[arg(long, value_name = "URL")]
        central: String,
        /// A station to create a role for. Repeatable.
        #[arg(long)]
        station: Vec<String>,
        /// A dashboard login to create in cubeqc_reader (reads every station's rows). Repeatable.
        #[arg(long)]
        reader: Vec<String>,
        /// host:port:database:user:password lines: the URL's password and each station role's.
        #[arg(long)]
        passfile: Option<PathBuf>,
    },
    /// Push what a station's database holds that the central one has not; exit 0 when nothing is
    /// left, 1 when the server cannot be reached.
    Sync {
        #[arg(long)]
        db: PathBuf,
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
    },
    /// A line per station (cubes, verdicts, last seen, pending) and a fleet total.
    Status {
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
    },
    /// Cubes available for assembly in each category across the fleet.
    Inventory {
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Also write category,cubes as CSV.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

pub(super) fn run_fleet(f: FleetCommand) -> anyhow::Result<ExitCode> {
    use crate::fleet::{Central, Forwarder};
    match f {
        FleetCommand::Init { central, station, reader, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let grants = crate::fleet::init(&c, &station, &reader, passfile.as_deref())?;
            println!("central database {} ready: schema, roles cubeqc_station and cubeqc_reader", c.shown);
            for g in grants {
                println!("{};", g.split_whitespace().collect::<Vec<_>>().join(" "));
            }
            Ok(ExitCode::SUCCESS)
        }
        FleetCommand::Sync { db, central, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let local = crate::station::db::Database::open_read_only(&db)?;
            let station = local.station_name()?.ok_or_else(|| {
                anyhow::anyhow!("{}: no station has run on this database yet: nothing to push", db.display())
            })?;
            drop(local);
            let mut fw = Forwarder::new(&station, &db, c)?;
            match fw.sync(None) {
                Ok(rows) => {
                    println!("station {station}: {rows} rows pushed, 0 pending");
                    Ok(ExitCode::SUCCESS)
                }
                Err(e @ (crate::fleet::FleetError::Server { .. } | crate::fleet::FleetError::WrongRole { .. })) => {
                    let pending = fw.pending().unwrap_or(0);
                    eprintln!("cubeqc: {e}");
                    println!("station {station}: {pending} rows pending");
                    Ok(ExitCode::from(1))
                }
                Err(e) => Err(e.into()),
            }
        }
        FleetCommand::Status { central, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let rows = crate::fleet::fleet_status(&c)?;
            for s in &rows {
                let stop = s.last_stop.as_deref().map(|t| format!(", last stop {t}")).unwrap_or_default();
                println!(
                    "station {}: {} cubes, {} acceptable, {} reinspect, {} defective, last seen {}, pending {}{stop}",
                    s.name, s.cubes, s.acceptable, s.reinspect, s.defective, s.last_seen, s.pending
                );
            }
            println!("fleet: {} stations, {} cubes", rows.len(), rows.iter().map(|s| s.cubes).sum::<i64>());
            Ok(ExitCode::SUCCESS)
        }
        FleetCommand::Inventory { central, passfile, out } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let inv = crate::fleet::fleet_inventory(&c)?;
            let mut csv = String::from("category,cubes\n");
            for (i, n) in inv.iter().enumerate() {
                println!("category {:2}: {n}", i + 1);
                csv.push_str(&format!("{},{n}\n", i + 1));
            }
            println!("inventory: {} cubes in {} categories", inv.iter().sum::<i64>(), inv.len());
            if let Some(p) = out {
                crate::config::write_atomic(&p, csv.as_bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
