//! The station service's stop and control socket (`PATH.sockets/estop.sock`, see
//! [`super::local_socket`]), for other processes of the station PC:
//!
//! | request | who | what |
//! |---|---|---|
//! | `ESTOP` | anyone who can reach the socket | presses the service's [`EmergencyStop`]; the reply is its line |
//! | `STATUS` | anyone | the stop state, the mode, the motion commands since start |
//! | `RESET`, `RECOVER`, `START` | a Unix user linked to a station user of the role `[stop]` asks for (`cubeqc user link NAME --unix LOGIN`); root and the service's own user act as admin | the three acts of leaving a stop |
//! | `ANSWER BACK`, `ANSWER REMOVED` | a linked lead | where the loading arm's cube in question is |
//!
//! The service records the Unix user of every request (the kernel says who it is), and a client
//! believes an answer only from a process of the service's user.

use super::estop::EmergencyStop;
use super::local_socket::{check_server, socket_dir, LocalSocket, Peer};
use super::record::StopSource;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

const CONFIRMED: &str = "CONFIRMED";
const NOT_CONFIRMED: &str = "NOT-CONFIRMED";
const DONE: &str = "DONE";
const REFUSED: &str = "REFUSED";

/// A request to the service's controller, with who asked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Status,
    Reset,
    Recover,
    Start,
    /// A lead's answer to the loading arm's question: its cube is back in its position (true) or
    /// was taken out.
    Answer(bool),
}

impl Act {
    fn word(self) -> &'static str {
        match self {
            Act::Status => "STATUS",
            Act::Reset => "RESET",
            Act::Recover => "RECOVER",
            Act::Start => "START",
            Act::Answer(true) => "ANSWER BACK",
            Act::Answer(false) => "ANSWER REMOVED",
        }
    }

    /// `reset`, `recover`, … for messages.
    pub fn word_lower(self) -> String {
        self.word().to_lowercase()
    }

    fn parse(w: &str) -> Option<Self> {
        [Act::Status, Act::Reset, Act::Recover, Act::Start, Act::Answer(true), Act::Answer(false)]
            .into_iter()
            .find(|a| a.word() == w)
    }
}

/// One request waiting for the service's answer.
pub struct ControlRequest {
    pub act: Act,
    pub peer: Peer,
    pub reply: mpsc::Sender<ControlReply>,
}

/// The service's answer: what was done (lines), or why not.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ControlReply {
    Done(Vec<String>),
    Refused(String),
}

#[derive(Debug, thiserror::Error)]
pub enum StopSocketError {
    #[error("{path}: cannot open the service's socket: {source}")]
    Bind { path: PathBuf, source: std::io::Error },
    #[error(
        "no station service owns {db} (nothing listens on {path}: {source}); on a station run from the window, \
         use its buttons"
    )]
    NoService { db: PathBuf, path: PathBuf, source: std::io::Error },
    #[error("{path}: the request failed: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: the service gave no answer")]
    NoReport { path: PathBuf },
    #[error("{0}")]
    Untrusted(String),
}

/// Where the stop socket of the station owning `db` is.
pub fn socket_path(db: &Path) -> PathBuf {
    socket_dir(db).join("estop.sock")
}

/// The listening side, in the service; removes its socket when dropped.
pub struct StopSocket(LocalSocket);

impl StopSocket {
    /// Listens beside `db`: ESTOP presses `estop`; the other requests go to `control` with a
    /// channel for the answer, waited for at most `patience`.
    pub fn start(
        db: &Path,
        estop: EmergencyStop,
        control: mpsc::Sender<ControlRequest>,
        patience: Duration,
    ) -> Result<Self, StopSocketError> {
        let path = socket_path(db);
        let control = std::sync::Mutex::new(control);
        LocalSocket::start(path.clone(), "estop-socket", move |stream, peer, line| {
            let tx = control.lock().map(|c| c.clone());
            match (line.as_str(), tx) {
                ("ESTOP", _) => {
                    let report = estop.press_from(StopSource::Socket, Some(&peer.login()));
                    let word = if report.all_confirmed() { CONFIRMED } else { NOT_CONFIRMED };
                    let mut w = &stream;
                    let _ = writeln!(w, "{word} {}", report.line());
                }
                (other, Ok(tx)) => match Act::parse(other) {
                    Some(act) => answer(&stream, act, peer, &tx, patience),
                    None => {
                        let mut w = &stream;
                        let _ = writeln!(w, "{REFUSED} unknown request {other:?}");
                    }
                },
                (_, Err(_)) => {}
            }
        })
        .map(Self)
        .map_err(|source| StopSocketError::Bind { path, source })
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

fn answer(stream: &UnixStream, act: Act, peer: Peer, tx: &mpsc::Sender<ControlRequest>, patience: Duration) {
    let (reply_tx, reply_rx) = mpsc::channel();
    let reply = match tx.send(ControlRequest { act, peer, reply: reply_tx }) {
        Err(_) => ControlReply::Refused("the service is shutting down".into()),
        Ok(()) => reply_rx
            .recv_timeout(patience)
            .unwrap_or_else(|_| ControlReply::Refused(format!("no answer within {} s", patience.as_secs()))),
    };
    let mut w = stream;
    let _ = match reply {
        ControlReply::Done(lines) => {
            writeln!(w, "{DONE}").and_then(|()| lines.iter().try_for_each(|l| writeln!(w, "{l}")))
        }
        ControlReply::Refused(why) => writeln!(w, "{REFUSED} {why}"),
    };
}

/// Connects to the service owning `db`, checks who answers, sends `request`, reads the answer.
fn ask(db: &Path, request: &str, wait: Duration) -> Result<Vec<String>, StopSocketError> {
    let path = socket_path(db);
    let stream = UnixStream::connect(&path).map_err(|source| StopSocketError::NoService {
        db: db.to_path_buf(),
        path: path.clone(),
        source,
    })?;
    check_server(db, &stream, &path).map_err(StopSocketError::Untrusted)?;
    let io = |source| StopSocketError::Io { path: path.clone(), source };
    stream.set_read_timeout(Some(wait)).map_err(io)?;
    let mut w = &stream;
    writeln!(w, "{request}").map_err(io)?;
    let lines: Vec<String> = BufReader::new(&stream).lines().collect::<Result<_, _>>().map_err(io)?;
    if lines.is_empty() {
        return Err(StopSocketError::NoReport { path });
    }
    Ok(lines)
}

/// Asks the service owning `db` to stop; its report line, and whether every mover confirmed.
pub fn request(db: &Path) -> Result<(String, bool), StopSocketError> {
    let lines = ask(db, "ESTOP", Duration::from_secs(10))?;
    let path = socket_path(db);
    let (word, text) = lines[0].split_once(' ').ok_or(StopSocketError::NoReport { path })?;
    Ok((text.to_string(), word == CONFIRMED))
}

/// Asks the service owning `db` for `act` and waits (at most `wait`) for its answer.
pub fn control(db: &Path, act: Act, wait: Duration) -> Result<ControlReply, StopSocketError> {
    let lines = ask(db, act.word(), wait)?;
    let (word, rest) = lines[0].split_once(' ').unwrap_or((lines[0].as_str(), ""));
    match word {
        DONE => Ok(ControlReply::Done(lines[1..].to_vec())),
        REFUSED => Ok(ControlReply::Refused(rest.to_string())),
        _ => Err(StopSocketError::NoReport { path: socket_path(db) }),
    }
}
