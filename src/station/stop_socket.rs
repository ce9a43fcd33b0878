//! The unattended station's EMERGENCY STOP from another process: `cubeqc estop --db PATH` asks the
//! service that owns that database, over a Unix socket beside it (`PATH.estop.sock`), to press its
//! [`EmergencyStop`]; the reply is the report's line. The socket is made readable and writable by
//! its owner and group only (mode 0660): the service's own user and the leads in its group may stop
//! it, nobody else. A window opened as a viewer on the service's database sends the same request.

use super::estop::EmergencyStop;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The request, and the two first words of a reply.
const REQUEST: &str = "ESTOP";
const CONFIRMED: &str = "CONFIRMED";
const NOT_CONFIRMED: &str = "NOT-CONFIRMED";

#[derive(Debug, thiserror::Error)]
pub enum StopSocketError {
    #[error("{path}: cannot open the emergency-stop socket: {source}")]
    Bind { path: PathBuf, source: std::io::Error },
    #[error(
        "no station service owns {db} (nothing listens on {path}: {source}); on a station run from the window, \
         press its EMERGENCY STOP"
    )]
    NoService { db: PathBuf, path: PathBuf, source: std::io::Error },
    #[error("{path}: the emergency-stop request failed: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: the service gave no report")]
    NoReport { path: PathBuf },
}

/// Where the stop socket of the station owning `db` is.
pub fn socket_path(db: &Path) -> PathBuf {
    let mut p = db.as_os_str().to_owned();
    p.push(".estop.sock");
    PathBuf::from(p)
}

/// The listening side, in the service; removes its socket when dropped.
pub struct StopSocket {
    path: PathBuf,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl StopSocket {
    /// Listens beside `db`; each request presses `estop` and answers with its line.
    pub fn start(db: &Path, estop: EmergencyStop) -> Result<Self, StopSocketError> {
        let path = socket_path(db);
        let bind_err = |source| StopSocketError::Bind { path: path.clone(), source };
        // A socket left by a service that died: nobody answers on it.
        if path.exists() && UnixStream::connect(&path).is_err() {
            std::fs::remove_file(&path).map_err(bind_err)?;
        }
        let listener = UnixListener::bind(&path).map_err(bind_err)?;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o660)).map_err(bind_err)?;
        listener.set_nonblocking(true).map_err(bind_err)?;
        let quit = Arc::new(AtomicBool::new(false));
        let q = quit.clone();
        let thread = std::thread::Builder::new()
            .name("estop-socket".into())
            .spawn(move || {
                while !q.load(Ordering::SeqCst) {
                    match listener.accept() {
                        Ok((stream, _)) => answer(stream, &estop),
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                            std::thread::sleep(Duration::from_millis(5))
                        }
                        Err(e) => tracing::warn!("emergency-stop socket: {e}"),
                    }
                }
            })
            .map_err(bind_err)?;
        Ok(Self { path, quit, thread: Some(thread) })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn answer(stream: UnixStream, estop: &EmergencyStop) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let mut line = String::new();
    let mut reader = BufReader::new(&stream);
    if reader.read_line(&mut line).is_err() || line.trim() != REQUEST {
        return;
    }
    let report = estop.press();
    let word = if report.all_confirmed() { CONFIRMED } else { NOT_CONFIRMED };
    let mut w = &stream;
    let _ = writeln!(w, "{word} {}", report.line());
}

impl Drop for StopSocket {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Asks the service owning `db` to stop; its report line, and whether every mover confirmed.
pub fn request(db: &Path) -> Result<(String, bool), StopSocketError> {
    let path = socket_path(db);
    let stream = UnixStream::connect(&path).map_err(|source| StopSocketError::NoService {
        db: db.to_path_buf(),
        path: path.clone(),
        source,
    })?;
    let io = |source| StopSocketError::Io { path: path.clone(), source };
    stream.set_read_timeout(Some(Duration::from_secs(10))).map_err(io)?;
    let mut w = &stream;
    writeln!(w, "{REQUEST}").map_err(io)?;
    let mut line = String::new();
    BufReader::new(&stream).read_line(&mut line).map_err(io)?;
    let (word, text) = line.trim_end().split_once(' ').ok_or(StopSocketError::NoReport { path: path.clone() })?;
    Ok((text.to_string(), word == CONFIRMED))
}
