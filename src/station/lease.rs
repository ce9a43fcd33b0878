//! One writer per database: a station (headless or in the window) takes an exclusive lease on its
//! results database for as long as it runs. The lease is an OS file lock (`flock`) on
//! `DATABASE.lock` beside the database, which holds the owner's pid, host and start time; the
//! operating system releases it when the process ends, however it ends (exit, crash, `kill -9`), so
//! a lease is never left behind. A second process that wants to write is refused with the owner's
//! name; readers (history, export, a window opened on a database in use) open the database
//! read-only and need no lease. [`Database::recover`](super::db::Database::recover) takes a lease,
//! so it only ever touches runs whose owner is gone.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum LeaseError {
    #[error(
        "results database {db} is in use by {owner}: only one station may write to it (a reader opens it read-only)"
    )]
    Held { db: String, owner: String },
    #[error("results database {db}: cannot take its lock file {lock}: {source}")]
    Io { db: String, lock: String, source: std::io::Error },
}

/// Who holds a lease.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Owner {
    pub pid: u32,
    pub host: String,
    pub started_utc: String,
}

impl std::fmt::Display for Owner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "pid {} on {} since {}", self.pid, self.host, self.started_utc)
    }
}

impl Owner {
    /// This process.
    pub fn me() -> Self {
        Self { pid: std::process::id(), host: host_name(), started_utc: crate::calibration::now_utc() }
    }

    fn parse(text: &str) -> Option<Self> {
        let mut pid = None;
        let (mut host, mut started) = (String::new(), String::new());
        for line in text.lines() {
            match line.split_once('=') {
                Some(("pid", v)) => pid = v.trim().parse().ok(),
                Some(("host", v)) => host = v.trim().to_string(),
                Some(("started_utc", v)) => started = v.trim().to_string(),
                _ => {}
            }
        }
        Some(Self { pid: pid?, host, started_utc: started })
    }
}

/// The host's name, for lease owners and run records.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown host".into())
}

/// An exclusive lease on a database, held until dropped (or the process ends).
#[derive(Debug)]
pub struct Lease {
    _file: File,
    lock_path: PathBuf,
    pub owner: Owner,
}

/// The lock file of a database.
pub fn lock_path(db: &Path) -> PathBuf {
    let mut name = db.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".lock");
    db.with_file_name(name)
}

impl Lease {
    /// Takes the lease on `db` (creating its folder when needed) or says who holds it.
    pub fn acquire(db: &Path) -> Result<Lease, LeaseError> {
        let lock = lock_path(db);
        let io = |source| LeaseError::Io { db: db.display().to_string(), lock: lock.display().to_string(), source };
        if let Some(dir) = db.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut file =
            OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&lock).map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let owner = Owner::parse(&text)
                    .map(|o| o.to_string())
                    .unwrap_or_else(|| "another process (its lock file names no owner yet)".into());
                return Err(LeaseError::Held { db: db.display().to_string(), owner });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let owner = Owner::me();
        let text = format!("pid={}\nhost={}\nstarted_utc={}\n", owner.pid, owner.host, owner.started_utc);
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        file.write_all(text.as_bytes()).map_err(io)?;
        file.sync_all().map_err(io)?;
        Ok(Lease { _file: file, lock_path: lock, owner })
    }

    pub fn lock_path(&self) -> &Path {
        &self.lock_path
    }

    /// Who holds the lease on `db` now, if anyone.
    pub fn holder(db: &Path) -> Option<Owner> {
        let lock = lock_path(db);
        let mut file = OpenOptions::new().read(true).write(true).open(&lock).ok()?;
        match file.try_lock() {
            Ok(()) => None,
            Err(_) => {
                let mut text = String::new();
                file.read_to_string(&mut text).ok()?;
                Owner::parse(&text)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_until_the_first_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("sub/x.sqlite");
        let first = Lease::acquire(&db).unwrap();
        assert_eq!(first.lock_path(), dir.path().join("sub/x.sqlite.lock"));
        // flock locks belong to open files: a second open in the same process conflicts too.
        let e = Lease::acquire(&db).unwrap_err().to_string();
        let me = format!("pid {} on ", std::process::id());
        assert!(e.contains("x.sqlite is in use by") && e.contains(&me), "{e}");
        assert_eq!(Lease::holder(&db).unwrap().pid, std::process::id());
        drop(first);
        assert!(Lease::holder(&db).is_none());
        let again = Lease::acquire(&db).unwrap();
        drop(again);
    }
}
