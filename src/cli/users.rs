//! `user` and `audit`: who may do what, and the trail of what they did.

use super::*;

#[derive(Debug, Subcommand)]
pub enum UserCommand {
    /// Add a user with a role; the password is read from standard input (one line) and stored only
    /// as an Argon2id hash.
    Add {
        name: String,
        #[arg(long)]
        role: crate::station::record::Role,
        /// Read the password from standard input (required: it is never taken from the command line).
        #[arg(long)]
        password_stdin: bool,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// A line per user: name, role, enabled or disabled, created.
    List {
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Disable a user: they can no longer sign in.
    Disable {
        name: String,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Enable a disabled user again.
    Enable {
        name: String,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Link a user to a Unix login: that login acts as the user at the service's sockets
    /// (`cubeqc reset`, `recover`, `start`, `trigger`), with the user's role.
    Link {
        name: String,
        /// The Unix login (as `id -un` prints it).
        #[arg(long)]
        unix: String,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Give a user another role.
    Role {
        name: String,
        #[arg(long)]
        role: crate::station::record::Role,
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub enum AuditCommand {
    /// Exit 0 when the hash chain is intact (prints the rows and the head hash), 1 naming the first
    /// row that was changed or removed.
    Verify {
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
    },
    /// Write the trail as CSV (to standard output without --out).
    Export {
        #[arg(long, default_value = "out/station.sqlite")]
        db: PathBuf,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

pub(super) fn run_user(cmd: UserCommand) -> anyhow::Result<ExitCode> {
    use crate::station::access::{self, Actor};
    use crate::station::db::Database;
    let by = Actor::command_line();
    match cmd {
        UserCommand::Add { name, role, password_stdin, db } => {
            if !password_stdin {
                anyhow::bail!("give the password on standard input with --password-stdin (never on the command line)");
            }
            if name.is_empty() || name.len() > 64 || !name.chars().all(|c| c.is_alphanumeric() || "._-".contains(c)) {
                anyhow::bail!("user name {name:?}: use letters, digits, '.', '_' and '-' (at most 64)");
            }
            let mut line = String::new();
            std::io::stdin().read_line(&mut line).context("reading the password from standard input")?;
            let password = line.trim_end_matches(['\r', '\n']);
            let phc = access::hash_password(password)?;
            let mut d = Database::open(&db)?;
            d.add_user(&by, &name, role, &phc)?;
            println!("user {name} added as {role}");
        }
        UserCommand::List { db } => {
            for (name, role, disabled, created) in Database::open_read_only(&db)?.users()? {
                println!("{name}  {role}  {}  created {created}", if disabled { "disabled" } else { "enabled" });
            }
        }
        UserCommand::Disable { name, db } => {
            Database::open(&db)?.set_user_disabled(&by, &name, true)?;
            println!("user {name} disabled");
        }
        UserCommand::Enable { name, db } => {
            Database::open(&db)?.set_user_disabled(&by, &name, false)?;
            println!("user {name} enabled");
        }
        UserCommand::Link { name, unix, db } => {
            if unix.is_empty() || !unix.chars().all(|c| c.is_alphanumeric() || "._-".contains(c)) {
                anyhow::bail!("Unix login {unix:?}: use letters, digits, '.', '_' and '-'");
            }
            Database::open(&db)?.link_unix(&name, &unix, &by)?;
            println!("user {name} is Unix login {unix} at the service's sockets");
        }
        UserCommand::Role { name, role, db } => {
            Database::open(&db)?.set_user_role(&by, &name, role)?;
            println!("user {name} is now {role}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub(super) fn run_audit(cmd: AuditCommand) -> anyhow::Result<ExitCode> {
    use crate::station::access;
    use crate::station::db::Database;
    match cmd {
        AuditCommand::Verify { db } => {
            let rows = Database::open_read_only(&db)?.audit_rows()?;
            match access::verify_chain(&rows) {
                Ok((n, head)) => {
                    println!("audit trail intact: {n} rows, head {head}");
                    Ok(ExitCode::SUCCESS)
                }
                Err(b) => {
                    println!("{b}");
                    Ok(ExitCode::from(1))
                }
            }
        }
        AuditCommand::Export { db, out } => {
            let rows = Database::open_read_only(&db)?.audit_rows()?;
            let mut w = csv::Writer::from_writer(Vec::new());
            for r in &rows {
                w.serialize(r)?;
            }
            let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?;
            match out {
                Some(path) => {
                    crate::config::write_atomic(&path, &bytes)
                        .with_context(|| format!("writing {}", path.display()))?;
                    println!("{} audit rows written to {}", rows.len(), path.display());
                }
                None => {
                    use std::io::Write;
                    std::io::stdout().write_all(&bytes)?;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
