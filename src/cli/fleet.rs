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
    /// Cubes available for assembly in each category across the fleet, one block per criteria
    /// set (a category number means something only under its criteria's fingerprint).
    Inventory {
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Only the block of this criteria fingerprint (12 hex digits, or `unknown`).
        #[arg(long, value_name = "FP")]
        criteria: Option<String>,
        /// Count every sorted cube again under these criteria from its stored faces instead.
        #[arg(long, value_name = "CRITERIA.toml", conflicts_with = "criteria")]
        reclassify: Option<PathBuf>,
        /// Also write criteria,category,cubes,meaning as CSV.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Continue a station database that the central record refused (restored from a backup,
    /// re-initialised, copied to a second machine) as a new instance of its station: rows sent
    /// earlier keep their central rows, new rows get rows of their own. Audited; stop the station
    /// (and its window) first.
    Adopt {
        #[arg(long)]
        db: PathBuf,
        #[arg(long, value_name = "URL")]
        central: String,
        #[arg(long)]
        passfile: Option<PathBuf>,
        /// Why (kept in the audit trail and the central record): "restored from the backup of 12 May".
        #[arg(long)]
        reason: String,
        /// The lead (a user of the station's record) who adopts it.
        #[arg(long = "as", value_name = "NAME")]
        as_user: String,
        /// Read that user's password from standard input (the only way to give it).
        #[arg(long)]
        password_stdin: bool,
    },
}

/// A CSV field: quoted when it holds a comma or a quote.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub(super) fn run_fleet(f: FleetCommand) -> anyhow::Result<ExitCode> {
    use crate::fleet::{Central, Forwarder};
    match f {
        FleetCommand::Init { central, station, reader, passfile } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            // A schema of another version is an error like any other here: exit 2.
            let grants =
                crate::fleet::init(&c, &station, &reader, passfile.as_deref(), &mut |line| println!("{line}"))?;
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
                Err(
                    e @ (crate::fleet::FleetError::Server { .. }
                    | crate::fleet::FleetError::WrongRole { .. }
                    | crate::fleet::FleetError::Instance { .. }
                    | crate::fleet::FleetError::Conflict { .. }
                    | crate::fleet::FleetError::Busy { .. }),
                ) => {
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
                let criteria =
                    if s.criteria.is_empty() { String::new() } else { format!(", criteria {}", s.criteria.join(" ")) };
                println!(
                    "station {}: {} cubes, {} acceptable, {} reinspect, {} defective, last seen {}, pending {}{criteria}{stop}",
                    s.name, s.cubes, s.acceptable, s.reinspect, s.defective, s.last_seen, s.pending
                );
            }
            for s in &rows {
                if let Some(r) = &s.refused {
                    println!(
                        "{}: REFUSED since {}: restored or copied database, instance {} ({}, {} attempts): adopt needed",
                        s.name, r.since, r.instance, r.why, r.attempts
                    );
                }
            }
            println!("fleet: {} stations, {} cubes", rows.len(), rows.iter().map(|s| s.cubes).sum::<i64>());
            Ok(ExitCode::SUCCESS)
        }
        FleetCommand::Inventory { central, passfile, criteria, reclassify, out } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            let mut csv = String::from("criteria,category,cubes,meaning\n");
            if let Some(file) = reclassify {
                let crit = crate::classify::Criteria::load(&file)?;
                let id = crit.identity();
                let r = crate::fleet::fleet_reclassify(&c, &crit)?;
                println!(
                    "reclassified under criteria {} ({} categories, {}): {} cubes from their stored faces",
                    id.fingerprint,
                    id.categories,
                    file.display(),
                    r.cubes
                );
                for (i, n) in r.per_category.iter().enumerate() {
                    let meaning = crit.categories.describe(i + 1).unwrap_or_default();
                    println!("  category {:3}: {n:6}  {meaning}", i + 1);
                    csv.push_str(&format!("{},{},{n},{}\n", id.fingerprint, i + 1, csv_field(&meaning)));
                }
                println!(
                    "reclassified: {} acceptable, {} reinspect, {} defective, {} without a category, {} unknown (no stored faces)",
                    r.per_category.iter().sum::<i64>(),
                    r.reinspect,
                    r.defective,
                    r.no_category,
                    r.unknown
                );
            } else {
                let blocks = crate::fleet::fleet_inventory(&c, criteria.as_deref())?;
                for b in &blocks {
                    println!(
                        "criteria {} ({} categories): {} stations, {} cubes",
                        b.fingerprint,
                        b.categories(),
                        b.stations,
                        b.cubes
                    );
                    println!(
                        "  awaiting review: {} cubes (reinspect or taken off; not counted above)",
                        b.awaiting_review
                    );
                    for (i, n) in b.per_category.iter().enumerate() {
                        let meaning = b.meaning(i + 1);
                        println!("  category {:3}: {n:6}  {meaning}", i + 1);
                        csv.push_str(&format!("{},{},{n},{}\n", b.fingerprint, i + 1, csv_field(&meaning)));
                    }
                }
                println!(
                    "inventory: {} cubes under {} criteria sets",
                    blocks.iter().map(|b| b.cubes).sum::<i64>(),
                    blocks.len()
                );
            }
            if let Some(p) = out {
                crate::config::write_atomic(&p, csv.as_bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            }
            Ok(ExitCode::SUCCESS)
        }
        FleetCommand::Adopt { db, central, passfile, reason, as_user, password_stdin } => {
            let c = Central::parse(&central, passfile.as_deref())?;
            if !password_stdin {
                anyhow::bail!(
                    "give {as_user}'s password on standard input with --password-stdin (never on the command line)"
                );
            }
            let mut line = String::new();
            std::io::stdin().read_line(&mut line).context("reading the password from standard input")?;
            let password = line.trim_end_matches(['\r', '\n']);
            let by = crate::station::db::Database::open(&db)?
                .sign_in(&as_user, password)?
                .map_err(|e| anyhow::anyhow!("{}: {e}", db.display()))?;
            crate::station::access::require(
                &by,
                crate::station::record::Role::Lead,
                "adopt the database as a new instance",
            )
            .map_err(|e| anyhow::anyhow!("{}: {e}", db.display()))?;
            let a = crate::fleet::adopt(&db, &c, &by, &reason)?;
            println!(
                "station {}: database adopted as instance {} (after {}); {} rows the central record holds stay as they are, \
                 {} rows to send: run `cubeqc fleet sync`",
                a.station, a.new, a.previous, a.kept, a.to_send
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
