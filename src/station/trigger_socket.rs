//! A headless station's Trigger from another process: `cubeqc trigger --db PATH` asks the service
//! that owns that database (a valve-only or sorting-arm-only station, loaded by hand) to run one
//! cycle, over a Unix socket in the service's socket folder (`PATH.sockets/trigger.sock`, see
//! [`super::local_socket`]); the reply is what the cycle did, once it is done. The service decides
//! what to answer (and whether the Unix user who asked may trigger): this module only carries the
//! request to it, with who asked, and its line back.

use super::local_socket::{check_server, socket_dir, LocalSocket, Peer};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

const REQUEST: &str = "TRIGGER";
const DONE: &str = "DONE";
const REFUSED: &str = "REFUSED";

/// The service's answer to one trigger.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TriggerReply {
    /// The cycle ran: what it did.
    Done(String),
    /// It did not run, or it faulted: why.
    Refused(String),
}

/// One trigger waiting for the service's answer, and who asked.
pub struct TriggerRequest {
    pub peer: Peer,
    pub reply: mpsc::Sender<TriggerReply>,
}

#[derive(Debug, thiserror::Error)]
pub enum TriggerSocketError {
    #[error("{path}: cannot open the trigger socket: {source}")]
    Bind { path: PathBuf, source: std::io::Error },
    #[error("no station service owns {db} (nothing listens on {path}: {source}); start it with `cubeqc service`")]
    NoService { db: PathBuf, path: PathBuf, source: std::io::Error },
    #[error("{path}: the trigger request failed: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: the service gave no answer")]
    NoAnswer { path: PathBuf },
    #[error("{0}")]
    Untrusted(String),
}

/// Where the trigger socket of the station owning `db` is.
pub fn socket_path(db: &Path) -> PathBuf {
    socket_dir(db).join("trigger.sock")
}

/// The listening side, in the service; removes its socket when dropped.
pub struct TriggerSocket(LocalSocket);

impl TriggerSocket {
    /// Listens beside `db`; each request goes to `service` with a channel for its answer, and the
    /// connection waits (at most `patience`) for that answer.
    pub fn start(
        db: &Path,
        service: mpsc::Sender<TriggerRequest>,
        patience: Duration,
    ) -> Result<Self, TriggerSocketError> {
        let path = socket_path(db);
        let service = std::sync::Mutex::new(service);
        LocalSocket::start(path.clone(), "trigger-socket", move |stream, peer, line| {
            if let Ok(service) = service.lock().map(|s| s.clone()) {
                answer(stream, peer, &line, &service, patience)
            }
        })
        .map(Self)
        .map_err(|source| TriggerSocketError::Bind { path, source })
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

fn answer(stream: UnixStream, peer: Peer, line: &str, service: &mpsc::Sender<TriggerRequest>, patience: Duration) {
    if line != REQUEST {
        return;
    }
    let (tx, rx) = mpsc::channel();
    let reply = match service.send(TriggerRequest { peer, reply: tx }) {
        Err(_) => TriggerReply::Refused("the station is shutting down".into()),
        Ok(()) => rx.recv_timeout(patience).unwrap_or_else(|_| {
            TriggerReply::Refused(format!("the cycle did not end within {} s", patience.as_secs()))
        }),
    };
    let mut w = &stream;
    let _ = match reply {
        TriggerReply::Done(text) => writeln!(w, "{DONE} {text}"),
        TriggerReply::Refused(text) => writeln!(w, "{REFUSED} {text}"),
    };
}

/// Triggers one cycle of the service owning `db` and waits for its answer.
pub fn request(db: &Path, wait: Duration) -> Result<TriggerReply, TriggerSocketError> {
    let path = socket_path(db);
    let stream = UnixStream::connect(&path).map_err(|source| TriggerSocketError::NoService {
        db: db.to_path_buf(),
        path: path.clone(),
        source,
    })?;
    check_server(db, &stream, &path).map_err(TriggerSocketError::Untrusted)?;
    let io = |source| TriggerSocketError::Io { path: path.clone(), source };
    stream.set_read_timeout(Some(wait)).map_err(io)?;
    let mut w = &stream;
    writeln!(w, "{REQUEST}").map_err(io)?;
    let mut line = String::new();
    BufReader::new(&stream).read_line(&mut line).map_err(io)?;
    match line.trim_end().split_once(' ') {
        Some((DONE, text)) => Ok(TriggerReply::Done(text.to_string())),
        Some((REFUSED, text)) => Ok(TriggerReply::Refused(text.to_string())),
        _ => Err(TriggerSocketError::NoAnswer { path }),
    }
}
