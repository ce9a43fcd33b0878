//! The station service's stop and control socket (`PATH.sockets/estop.sock`, see
//! [`super::local_socket`]), for other processes of the station PC:
//!
//! | request | who | what |
//! |---|---|---|
//! | `ESTOP` | anyone who can reach the socket | presses the service's [`EmergencyStop`]; the reply is its line |
//! | `STATUS` | anyone | the stop state, the mode, the motion commands since start |
//! | `RESET`, `RECOVER`, `START` | a Unix user linked to a station user of the role `[stop]` asks for (`cubeqc user link NAME --unix LOGIN`); root and the service's own user act as admin | the three acts of leaving a stop |
//! | `ANSWER BACK`, `ANSWER REMOVED` | a linked lead | where the loading arm's cube in question is |
//! | `SIGNIN NAME PASSWORD` (both hex) | anyone | checks a station user's password against the record (audited) and answers a session token the service holds |
//! | `RESET AS TOKEN`, … | the session's station user, from the Unix user who signed in | an act under a user signed in at a window that views this service |
//! | `SIGNOUT TOKEN` | the session's Unix user | ends the session |
//!
//! The service records the Unix user of every request (the kernel says who it is), and a client
//! believes an answer only from a process of the service's user. A session is the service's own
//! token: a window never asks in a user's name the service did not check itself.

use super::access::Actor;
use super::estop::EmergencyStop;
use super::local_socket::{check_server, socket_dir, LocalSocket, Peer};
use super::record::{Role, StopSource};
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

const CONFIRMED: &str = "CONFIRMED";
const NOT_CONFIRMED: &str = "NOT-CONFIRMED";
const DONE: &str = "DONE";
const REFUSED: &str = "REFUSED";

/// The line of a `STATUS` answer that gives the stop's [`crate::hardware::GateState`] as its word,
/// for a window; the other lines are for people.
pub const GATE_LINE: &str = "gate: ";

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
    /// The station user of the session the request came under (`… AS TOKEN`), checked by the
    /// service at its sign-in; None for a request under the Unix user alone.
    pub session: Option<Actor>,
    pub reply: mpsc::Sender<ControlReply>,
}

/// A session ends after this long without a request.
pub const SESSION_IDLE: Duration = Duration::from_secs(600);

/// The sessions the service holds: a token per user signed in at a window, bound to the Unix user
/// who signed in.
#[derive(Clone, Default)]
pub struct Sessions(Arc<Mutex<HashMap<String, Held>>>);

struct Held {
    actor: Actor,
    uid: u32,
    last_used: Instant,
}

impl Sessions {
    /// A new session of `actor` for the Unix user `uid`: its token (128 bits from the operating
    /// system's generator).
    fn open(&self, actor: Actor, uid: u32) -> String {
        use rand::RngCore;
        let mut bytes = [0u8; 16];
        rand::rng().fill_bytes(&mut bytes);
        let token = hex(&bytes);
        if let Ok(mut m) = self.0.lock() {
            m.retain(|_, h| h.last_used.elapsed() < SESSION_IDLE);
            m.insert(token.clone(), Held { actor, uid, last_used: Instant::now() });
        }
        token
    }

    /// The station user of `token`, for a request from the Unix user `uid`.
    fn actor(&self, token: &str, uid: u32) -> Result<Actor, String> {
        let mut m = self.0.lock().map_err(|_| "the service's sessions are unavailable".to_string())?;
        match m.get_mut(token) {
            Some(h) if h.last_used.elapsed() >= SESSION_IDLE => {
                m.remove(token);
                Err(format!(
                    "the session ended after {} min without a request: sign in again",
                    SESSION_IDLE.as_secs() / 60
                ))
            }
            Some(h) if h.uid != uid => Err("the session belongs to another Unix user".into()),
            Some(h) => {
                h.last_used = Instant::now();
                Ok(h.actor.clone())
            }
            None => Err("no such session at this service (it was restarted or signed out): sign in again".into()),
        }
    }

    fn close(&self, token: &str, uid: u32) {
        if let Ok(mut m) = self.0.lock() {
            if m.get(token).is_some_and(|h| h.uid == uid) {
                m.remove(token);
            }
        }
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<String> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    let bytes: Option<Vec<u8>> =
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok()).collect();
    String::from_utf8(bytes?).ok()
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
    /// Listens beside `db`: ESTOP presses `estop`; SIGNIN checks a password against `db`; the
    /// other requests go to `control` with a channel for the answer, waited for at most `patience`.
    pub fn start(
        db: &Path,
        estop: EmergencyStop,
        control: mpsc::Sender<ControlRequest>,
        patience: Duration,
    ) -> Result<Self, StopSocketError> {
        let path = socket_path(db);
        let control = std::sync::Mutex::new(control);
        let sessions = Sessions::default();
        let record = db.to_path_buf();
        LocalSocket::start(path.clone(), "estop-socket", move |stream, peer, line| {
            let mut w = &stream;
            if line == "ESTOP" {
                let report = estop.press_from(StopSource::Socket, Some(&peer.login()));
                let word = if report.all_confirmed() { CONFIRMED } else { NOT_CONFIRMED };
                let _ = writeln!(w, "{word} {}", report.line());
                return;
            }
            let (head, token) = match line.split_once(" AS ") {
                Some((head, token)) => (head, Some(token.trim())),
                None => (line.as_str(), None),
            };
            if let Some(args) = head.strip_prefix("SIGNIN ") {
                let _ = match sign_in_here(&record, args) {
                    Ok(actor) => {
                        let role = actor.role;
                        let name = hex(actor.name.as_bytes());
                        let token = sessions.open(actor, peer.uid);
                        writeln!(w, "{DONE}\nsession {token}\nuser {name}\nrole {role}")
                    }
                    Err(why) => writeln!(w, "{REFUSED} {why}"),
                };
                return;
            }
            if let Some(token) = head.strip_prefix("SIGNOUT ") {
                sessions.close(token.trim(), peer.uid);
                let _ = writeln!(w, "{DONE}");
                return;
            }
            let Some(act) = Act::parse(head) else {
                let _ = writeln!(w, "{REFUSED} unknown request {head:?}");
                return;
            };
            let session = match token.map(|t| sessions.actor(t, peer.uid)).transpose() {
                Ok(s) => s,
                Err(why) => {
                    let _ = writeln!(w, "{REFUSED} {why}");
                    return;
                }
            };
            if let Ok(tx) = control.lock().map(|c| c.clone()) {
                answer(&stream, (act, peer, session), &tx, patience);
            }
        })
        .map(Self)
        .map_err(|source| StopSocketError::Bind { path, source })
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

/// `SIGNIN`'s arguments checked against the record: the user, or why not (audited either way).
fn sign_in_here(db: &Path, args: &str) -> Result<Actor, String> {
    let malformed = || "a sign-in is `SIGNIN NAME PASSWORD`, both in hex".to_string();
    let (name, password) = args.split_once(' ').ok_or_else(malformed)?;
    let (name, password) = (unhex(name).ok_or_else(malformed)?, unhex(password).ok_or_else(malformed)?);
    let mut record = super::db::Database::open(db).map_err(|e| e.to_string())?;
    record.sign_in(&name, &password).map_err(|e| e.to_string())?.map_err(|e| e.to_string())
}

/// Hands one request to the service's loop and writes its answer.
fn answer(
    stream: &UnixStream,
    (act, peer, session): (Act, Peer, Option<Actor>),
    tx: &mpsc::Sender<ControlRequest>,
    patience: Duration,
) {
    let (reply, reply_rx) = mpsc::channel();
    let reply = match tx.send(ControlRequest { act, peer, session, reply }) {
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
    control_as(db, act, None, wait)
}

/// [`control`] under the service's session `token` (see [`sign_in`]) when one is given.
pub fn control_as(db: &Path, act: Act, token: Option<&str>, wait: Duration) -> Result<ControlReply, StopSocketError> {
    let request = match token {
        Some(t) => format!("{} AS {t}", act.word()),
        None => act.word().to_string(),
    };
    let lines = ask(db, &request, wait)?;
    let (word, rest) = lines[0].split_once(' ').unwrap_or((lines[0].as_str(), ""));
    match word {
        DONE => Ok(ControlReply::Done(lines[1..].to_vec())),
        REFUSED => Ok(ControlReply::Refused(rest.to_string())),
        _ => Err(StopSocketError::NoReport { path: socket_path(db) }),
    }
}

/// A session at the service owning `db`: the service checks `name` and `password` against its
/// record and answers its token, or why not.
pub fn sign_in(db: &Path, name: &str, password: &str) -> Result<Result<(String, Actor), String>, StopSocketError> {
    let request = format!("SIGNIN {} {}", hex(name.as_bytes()), hex(password.as_bytes()));
    let lines = ask(db, &request, Duration::from_secs(30))?;
    let no_report = || StopSocketError::NoReport { path: socket_path(db) };
    if let Some(why) = lines[0].strip_prefix(REFUSED) {
        return Ok(Err(why.trim().to_string()));
    }
    let field = |key: &str| lines.iter().find_map(|l| l.strip_prefix(key)).map(str::trim);
    let token = field("session ").ok_or_else(no_report)?.to_string();
    let name = field("user ").and_then(unhex).ok_or_else(no_report)?;
    let role: Role = field("role ").and_then(|r| r.parse().ok()).ok_or_else(no_report)?;
    Ok(Ok((token, Actor { name, role })))
}

/// Ends the session `token` at the service owning `db`.
pub fn sign_out(db: &Path, token: &str) -> Result<(), StopSocketError> {
    ask(db, &format!("SIGNOUT {token}"), Duration::from_secs(5)).map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_passwords_travel_as_hex_whatever_they_hold() {
        for s in ["lena", "Dr. Émile Zola", "pass word\twith tab", ""] {
            assert_eq!(unhex(&hex(s.as_bytes())).as_deref(), Some(s));
        }
        assert_eq!(hex(b"AS"), "4153", "no word of the grammar survives the encoding");
        assert_eq!(unhex("4"), None);
        assert_eq!(unhex("zz"), None);
    }

    #[test]
    fn a_session_answers_only_its_own_unix_user_and_ends_when_closed() {
        let s = Sessions::default();
        let token = s.open(Actor { name: "lena".into(), role: Role::Lead }, 1000);
        assert_eq!(token.len(), 32);
        assert_eq!(s.actor(&token, 1000).unwrap().name, "lena");
        assert_eq!(s.actor(&token, 1001).unwrap_err(), "the session belongs to another Unix user");
        s.close(&token, 1001);
        assert!(s.actor(&token, 1000).is_ok(), "another Unix user cannot end it");
        s.close(&token, 1000);
        assert!(s.actor(&token, 1000).unwrap_err().starts_with("no such session"));
        assert_ne!(s.open(Actor::operator(), 1000), token);
    }
}
