//! A throwaway PostgreSQL cluster for the tests and benchmarks: Debian's server binaries,
//! `initdb` into a temporary folder (as the `postgres` user when this process is root, since
//! `initdb` refuses root), listening on a free port on 127.0.0.1 only, password (SCRAM)
//! authentication over TCP, DDL statements logged; stopped and removed when dropped. `kill` stops it as a crash would
//! (`pg_ctl -m immediate`), `start` brings it back on the same port.

use std::path::{Path, PathBuf};
use std::process::Command;

pub struct Cluster {
    pub dir: tempfile::TempDir,
    pub port: u16,
    bin: PathBuf,
    as_postgres: bool,
    pub superuser_password: String,
}

fn server_bin() -> Result<PathBuf, String> {
    let mut found: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .map_err(|e| format!("/usr/lib/postgresql: {e} (install Debian's postgresql package: bash setup.sh)"))?
        .filter_map(|e| e.ok().map(|e| e.path().join("bin")))
        .filter(|p| p.join("initdb").is_file())
        .collect();
    found.sort();
    found.pop().ok_or_else(|| "no PostgreSQL server under /usr/lib/postgresql (bash setup.sh installs it)".into())
}

fn free_port() -> Result<u16, String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    l.local_addr().map(|a| a.port()).map_err(|e| e.to_string())
}

impl Cluster {
    pub fn start_new() -> Result<Self, String> {
        let bin = server_bin()?;
        let as_postgres = unsafe_root();
        let dir = tempfile::Builder::new().prefix("cubeqc-pg-").tempdir().map_err(|e| e.to_string())?;
        if as_postgres {
            run(Command::new("chown").args(["-R", "postgres:postgres"]).arg(dir.path()))?;
        }
        let superuser_password = "cubeqc-admin".to_string();
        let pwfile = dir.path().join("pw");
        std::fs::write(&pwfile, &superuser_password).map_err(|e| e.to_string())?;
        if as_postgres {
            run(Command::new("chown").args(["postgres:postgres"]).arg(&pwfile))?;
        }
        let c = Self { dir, port: free_port()?, bin, as_postgres, superuser_password };
        let data = c.data();
        c.pg(
            "initdb",
            &[
                "-D",
                &data,
                "-U",
                "postgres",
                "--auth-local=trust",
                "--auth-host=scram-sha-256",
                "--pwfile",
                &pwfile.display().to_string(),
                "-E",
                "UTF8",
                "--no-sync",
            ],
        )?;
        c.start()?;
        Ok(c)
    }

    fn data(&self) -> String {
        self.dir.path().join("data").display().to_string()
    }

    fn pg(&self, tool: &str, args: &[&str]) -> Result<(), String> {
        let exe = self.bin.join(tool);
        let mut cmd = if self.as_postgres {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(&exe);
            c
        } else {
            Command::new(&exe)
        };
        cmd.args(args);
        run(&mut cmd)
    }

    /// Starts (again) on the same port.
    pub fn start(&self) -> Result<(), String> {
        let opts = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=60 -c log_statement=ddl",
            self.port,
            self.dir.path().display()
        );
        let log = self.dir.path().join("log").display().to_string();
        self.pg("pg_ctl", &["-D", &self.data(), "-o", &opts, "-l", &log, "-w", "start"])
    }

    /// Stops it as a crash would.
    pub fn kill(&self) -> Result<(), String> {
        self.pg("pg_ctl", &["-D", &self.data(), "-m", "immediate", "-w", "stop"])
    }

    /// `postgres://USER:PASSWORD@127.0.0.1:PORT/DB`.
    pub fn url(&self, user: &str, password: &str, db: &str) -> String {
        format!("postgres://{user}:{password}@127.0.0.1:{}/{db}", self.port)
    }

    pub fn admin_url(&self, db: &str) -> String {
        self.url("postgres", &self.superuser_password, db)
    }

    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Creates database `db` holding the central schema as the software of schema `version` left
    /// it (that version's migrations, and nothing of later ones): the server an older cubeqc made.
    pub fn central_at_schema(&self, db: &str, version: usize) -> Result<(), String> {
        use postgres::{Client, NoTls};
        let e = |x: postgres::Error| x.to_string();
        let mut admin = Client::connect(&self.admin_url("postgres"), NoTls).map_err(e)?;
        admin.batch_execute(&format!("CREATE DATABASE {db}")).map_err(e)?;
        let mut c = Client::connect(&self.admin_url(db), NoTls).map_err(e)?;
        c.batch_execute("CREATE TABLE cubeqc_schema (version INTEGER NOT NULL)").map_err(e)?;
        for sql in &super::central::CENTRAL_MIGRATIONS[..version] {
            c.batch_execute(sql).map_err(e)?;
        }
        c.execute("INSERT INTO cubeqc_schema VALUES ($1)", &[&(version as i32)]).map_err(e)?;
        Ok(())
    }

    /// The server's log (every DDL statement is logged: `log_statement = ddl`).
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("log")).unwrap_or_default()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.pg("pg_ctl", &["-D", &self.data(), "-m", "fast", "-w", "stop"]);
    }
}

fn run(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("{cmd:?}: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
    }
}

fn unsafe_root() -> bool {
    Command::new("id").arg("-u").output().map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0").unwrap_or(false)
}
