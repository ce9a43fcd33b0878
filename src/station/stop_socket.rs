//! The unattended station's EMERGENCY STOP from another process: `cubeqc estop --db PATH` asks the
//! service that owns that database, over a Unix socket beside it (`PATH.estop.sock`), to press its
//! [`EmergencyStop`]; the reply is the report's line. The socket is made readable and writable by
//! its owner and group only (mode 0660): the service's own user and the leads in its group may stop
//! it, nobody else. A window opened as a viewer on the service's database sends the same request.

use super::estop::EmergencyStop;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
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
    super::local_socket::beside(db, ".estop.sock")
}

/// The listening side, in the service; removes its socket when dropped.
pub struct StopSocket(super::local_socket::LocalSocket);

impl StopSocket {
    /// Listens beside `db`; each request presses `estop` and answers with its line.
    pub fn start(db: &Path, estop: EmergencyStop) -> Result<Self, StopSocketError> {
        let path = socket_path(db);
        super::local_socket::LocalSocket::start(path.clone(), "estop-socket", move |stream| answer(stream, &estop))
            .map(Self)
            .map_err(|source| StopSocketError::Bind { path, source })
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

fn answer(stream: UnixStream, estop: &EmergencyStop) {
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
