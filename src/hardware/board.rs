//! The PC side of the station board protocol, version 2 (see `assets/firmware/README.md`):
//! `<seq> <COMMAND> [args]*<XX>\n` with `XX` the XOR of the bytes before `*`; replies `ACK`, `DONE`,
//! `ERR`; unsolicited `HELLO`, `HB` and `ESTOP` with sequence number 0. Pure framing functions, and
//! [`BoardLink`]: a reader thread that owns the port's incoming side, so that a reply reaches the
//! thread that waits for it whichever thread sent its command (the controller a MOVE, EMERGENCY
//! STOP a STOP at the same time).
//!
//! Every wait is judged in station time ([`Clock`]): on hardware that is wall time; on the
//! simulated station it is the simulated board's own clock, so a starved simulator slows the
//! station down instead of tripping its timeouts.

use super::clock::Clock;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use thiserror::Error;

/// Protocol version this client speaks.
pub const PROTOCOL_VERSION: u32 = 3;

#[derive(Debug, Error)]
pub enum BoardError {
    #[error("serial port: {0}")]
    Io(#[from] std::io::Error),
    #[error("no reply to {command} within {timeout_ms} ms: the board is silent")]
    Timeout { command: String, timeout_ms: u64 },
    #[error("board refused {command}: error {code} {text}")]
    Refused { command: String, code: u32, text: String },
    #[error("malformed line from the board: {0:?}")]
    Malformed(String),
    #[error("board speaks protocol {found}, this software {expected}: flash the firmware of this version (assets/firmware, make flash)")]
    Version { found: u32, expected: u32 },
    /// The firmware's own latch (`ERR 13 LATCHED`): set by a stop, the chain, the STOP input or the
    /// board's own restart; only a reset releases it.
    #[error("{command} refused by the board: its stop latch is set (a stop, or the board restarted): reset needed")]
    Latched { command: String },
    #[error(transparent)]
    Gate(#[from] super::gate::GateRefusal),
    #[error(
        "stage position lost: the board counts {board} completed moves, the station {station} (a move completed \
         that the station did not wait for, or one it waited for did not)"
    )]
    PositionLost { board: u64, station: u64 },
}

/// XOR checksum of a line body.
pub fn checksum(body: &str) -> u8 {
    body.bytes().fold(0, |a, b| a ^ b)
}

/// The longest line the board sends is under 100 bytes; anything far longer is refused.
pub const MAX_LINE_BYTES: usize = 4096;

/// A framed line: `body*XX\n`.
pub fn frame(body: &str) -> String {
    format!("{body}*{:02X}\n", checksum(body))
}

/// One line from the board.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Message {
    Ack {
        seq: u32,
        command: String,
    },
    Done {
        seq: u32,
        command: String,
        data: Vec<String>,
    },
    Err {
        seq: u32,
        code: u32,
        text: String,
    },
    Hello {
        firmware: String,
    },
    /// Every 250 ms: the board's uptime, its state, the moves it completed, whether the stop
    /// chain is open and whether the board's stop latch is set (protocol 3).
    Heartbeat {
        uptime_ms: u64,
        state: String,
        moves: Option<u64>,
        chain_open: Option<bool>,
        latched: Option<bool>,
    },
    /// The STOP input (the stop button wired to the board) was pressed (true) or released.
    StopInput {
        pressed: bool,
    },
    /// The emergency-stop chain opened (true) or closed again.
    Chain {
        open: bool,
    },
}

/// Parses one line (without the newline); checks the checksum.
pub fn parse(line: &str) -> Result<Message, BoardError> {
    let bad = || BoardError::Malformed(line.to_string());
    let line = line.trim_end_matches('\r');
    let (body, cs) = line.rsplit_once('*').ok_or_else(bad)?;
    if u8::from_str_radix(cs, 16).ok() != Some(checksum(body)) || cs.len() != 2 {
        return Err(bad());
    }
    let mut words = body.split(' ');
    let seq: u32 = words.next().and_then(|s| s.parse().ok()).ok_or_else(bad)?;
    let kind = words.next().ok_or_else(bad)?;
    let rest: Vec<String> = words.map(String::from).collect();
    Ok(match kind {
        "ACK" => Message::Ack { seq, command: rest.first().cloned().ok_or_else(bad)? },
        "DONE" => {
            let (command, data) = rest.split_first().ok_or_else(bad)?;
            Message::Done { seq, command: command.clone(), data: data.to_vec() }
        }
        "ERR" => {
            let (code, text) = rest.split_first().ok_or_else(bad)?;
            Message::Err { seq, code: code.parse().map_err(|_| bad())?, text: text.join(" ") }
        }
        "HELLO" => Message::Hello { firmware: rest.join(" ") },
        "HB" => Message::Heartbeat {
            uptime_ms: rest.first().and_then(|s| s.parse().ok()).ok_or_else(bad)?,
            state: rest.get(1).cloned().unwrap_or_default(),
            moves: rest.get(2).and_then(|s| s.parse().ok()),
            chain_open: rest.get(3).map(|s| s == "OPEN"),
            latched: rest.get(4).map(|s| s == "LATCHED"),
        },
        "ESTOP" => Message::Chain { open: rest.first().ok_or_else(bad)? == "OPEN" },
        "STOPIN" => Message::StopInput { pressed: rest.first().ok_or_else(bad)? == "PRESSED" },
        _ => return Err(bad()),
    })
}

/// The board's answer to `IN`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Inputs {
    pub ready: bool,
    pub alarm: bool,
    pub servo_deg: u32,
    /// Moves the board counted complete (READY back after START or HOME, no STOP during it).
    pub moves: u64,
    /// The emergency-stop chain is open.
    pub chain_open: bool,
    /// The platform-index sensor sees platform 1 at the load position.
    pub at_index: bool,
    /// The STOP input (the stop button on the board) is pressed.
    pub stop_input_pressed: bool,
    /// The board's stop latch and what set it (`POWERUP`, `COMMAND`, `CHAIN`, `STOPIN`,
    /// `WATCHDOG`); None when released.
    pub latch: Option<String>,
    pub state: String,
}

impl Inputs {
    fn parse(d: &[String]) -> Self {
        let field = |k: &str| d.iter().find_map(|w| w.strip_prefix(k));
        let num = |k: &str| field(k).and_then(|v| v.parse::<u64>().ok());
        Inputs {
            ready: num("READY=") == Some(1),
            alarm: num("ALARM=") == Some(1),
            servo_deg: num("SERVO=").unwrap_or(0) as u32,
            moves: num("MOVES=").unwrap_or(0),
            // An answer without the field is a board that cannot say: taken as open.
            chain_open: field("CHAIN=") != Some("CLOSED"),
            at_index: num("INDEX=") == Some(1),
            // Taken as pressed and latched when the board does not say.
            stop_input_pressed: num("STOPIN=") != Some(0),
            latch: match field("LATCH=") {
                Some("NONE") => None,
                Some(cause) => Some(cause.to_string()),
                None => Some("UNKNOWN".into()),
            },
            state: d.last().cloned().unwrap_or_default(),
        }
    }
}

/// A completed move: `DONE MOVE op ms steps moves` (or `HOME`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MoveDone {
    pub op: u8,
    pub board_ms: u64,
    /// ASG pulses the driver gave during the move.
    pub steps: u64,
    /// The board's count of completed moves after it.
    pub moves: u64,
}

impl MoveDone {
    fn parse(d: &[String]) -> Result<Self, BoardError> {
        let n =
            |i: usize| d.get(i).and_then(|v| v.parse::<u64>().ok()).ok_or_else(|| BoardError::Malformed(d.join(" ")));
        Ok(MoveDone { op: n(0)? as u8, board_ms: n(1)?, steps: n(2)?, moves: n(3)? })
    }
}

/// The board's confirmation of STOP: `DONE STOP steps STOPPED|ESTOP|TIMEOUT|IDLE`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StopDone {
    /// A move was under way and the driver reported READY after decelerating.
    pub was_moving: bool,
    /// ASG pulses of the interrupted move.
    pub steps: u64,
}

/// What the reader thread keeps for the waiting threads.
#[derive(Default)]
struct LinkState {
    seq: u32,
    /// Final replies (DONE data, or ERR code and text) of commands being waited for.
    finals: HashMap<u32, Result<Vec<String>, (u32, String)>>,
    waiting: std::collections::HashSet<u32>,
    /// Station time when the last line (any line) arrived.
    last_heard: Option<Duration>,
    /// The last heartbeat's move count and chain state, and the last ESTOP line's.
    moves: Option<u64>,
    chain_open: Option<bool>,
    /// Why the reader stopped (the port closed).
    closed: Option<String>,
    quit: bool,
}

struct Shared {
    state: Mutex<LinkState>,
    cv: Condvar,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, LinkState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Where the stop chain's changes go (the station presses EMERGENCY STOP when it opens); shared by
/// every link a board opens, so that a listener set once follows reconnections.
pub type ChainListener = Arc<Mutex<Option<std::sync::mpsc::Sender<bool>>>>;

fn tell_chain(chain: Option<&ChainListener>, open: bool) {
    if let Some(tx) = chain.and_then(|c| c.lock().ok().and_then(|g| g.clone())) {
        let _ = tx.send(open);
    }
}

/// One open connection to the board: the writing half behind a lock (any thread may send) and a
/// reader thread that hands each final reply to the thread waiting for its sequence number.
pub struct BoardLink {
    writer: Mutex<Box<dyn Write + Send>>,
    shared: Arc<Shared>,
    clock: Arc<dyn Clock>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl BoardLink {
    /// Starts the reader thread on `reader`; `reader` must return from `read` regularly (a read
    /// timeout) so that the thread can end when the link is dropped.
    pub fn new(
        reader: Box<dyn Read + Send>,
        writer: Box<dyn Write + Send>,
        clock: Arc<dyn Clock>,
        chain: Option<ChainListener>,
    ) -> Result<Self, BoardError> {
        let shared = Arc::new(Shared { state: Mutex::new(LinkState::default()), cv: Condvar::new() });
        let (sh, ck) = (shared.clone(), clock.clone());
        let reader = std::thread::Builder::new()
            .name("board-reader".into())
            .spawn(move || read_lines(reader, &sh, ck.as_ref(), chain))
            .map_err(BoardError::Io)?;
        Ok(Self { writer: Mutex::new(writer), shared, clock, reader: Some(reader) })
    }

    /// Sends a command; returns its sequence number (registered for its final reply).
    pub fn send(&self, command: &str) -> Result<u32, BoardError> {
        let seq = {
            let mut st = self.shared.lock();
            if let Some(why) = &st.closed {
                return Err(BoardError::Io(std::io::Error::new(std::io::ErrorKind::NotConnected, why.clone())));
            }
            st.seq = st.seq % 65_000 + 1;
            let seq = st.seq;
            st.waiting.insert(seq);
            seq
        };
        let mut w = self.writer.lock().unwrap_or_else(|p| p.into_inner());
        let r = w.write_all(frame(&format!("{seq} {command}")).as_bytes()).and_then(|()| w.flush());
        if let Err(e) = r {
            self.shared.lock().waiting.remove(&seq);
            return Err(e.into());
        }
        Ok(seq)
    }

    /// Waits up to `timeout` of station time for the final reply to `seq`.
    pub fn wait(&self, seq: u32, command: &str, timeout: Duration) -> Result<Vec<String>, BoardError> {
        let deadline = self.clock.elapsed() + timeout;
        let mut st = self.shared.lock();
        loop {
            if let Some(r) = st.finals.remove(&seq) {
                st.waiting.remove(&seq);
                return r.map_err(|(code, text)| match code {
                    13 => BoardError::Latched { command: command.to_string() },
                    _ => BoardError::Refused { command: command.to_string(), code, text },
                });
            }
            if let Some(why) = st.closed.clone() {
                st.waiting.remove(&seq);
                return Err(BoardError::Io(std::io::Error::new(std::io::ErrorKind::BrokenPipe, why)));
            }
            if self.clock.elapsed() >= deadline {
                st.waiting.remove(&seq);
                return Err(BoardError::Timeout {
                    command: command.to_string(),
                    timeout_ms: timeout.as_millis() as u64,
                });
            }
            // Station time may run slower than wall time: look again every few milliseconds.
            st = self
                .shared
                .cv
                .wait_timeout(st, Duration::from_millis(5))
                .map(|r| r.0)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Sends a command and waits up to `timeout` (station time) for its final reply.
    pub fn call(&self, command: &str, timeout: Duration) -> Result<Vec<String>, BoardError> {
        let seq = self.send(command)?;
        self.wait(seq, command, timeout)
    }

    /// Firmware name and version; fails unless the board speaks this protocol version.
    pub fn version(&self, timeout: Duration) -> Result<String, BoardError> {
        let d = self.call("VER", timeout)?;
        let found: u32 = d.get(2).and_then(|v| v.parse().ok()).ok_or_else(|| BoardError::Malformed(d.join(" ")))?;
        if found != PROTOCOL_VERSION {
            return Err(BoardError::Version { found, expected: PROTOCOL_VERSION });
        }
        Ok(format!("{} {}", d[0], d[1]))
    }

    /// Runs stored operation `op` with the board's own limit `board_ms`; `wait` is how long to
    /// wait for its reply (station time).
    pub fn move_op(&self, op: u8, board_ms: u64, wait: Duration) -> Result<MoveDone, BoardError> {
        MoveDone::parse(&self.call(&format!("MOVE {op} {board_ms}"), wait)?)
    }

    /// The driver's return to the platform index.
    pub fn home(&self, board_ms: u64, wait: Duration) -> Result<MoveDone, BoardError> {
        MoveDone::parse(&self.call(&format!("HOME {board_ms}"), wait)?)
    }

    /// STOP: confirmed once the driver has stopped (the board waits for READY).
    pub fn stop(&self, wait: Duration) -> Result<StopDone, BoardError> {
        let d = self.call("STOP", wait)?;
        let steps = d.first().and_then(|v| v.parse().ok()).ok_or_else(|| BoardError::Malformed(d.join(" ")))?;
        Ok(StopDone { was_moving: d.get(1).is_some_and(|w| w != "IDLE"), steps })
    }

    /// RESET: releases the board's stop latch (refused while the chain is open or the STOP input
    /// pressed); moves nothing. Returns what had set the latch (`NONE` when it was not set).
    pub fn reset(&self, timeout: Duration) -> Result<String, BoardError> {
        Ok(self.call("RESET", timeout)?.first().cloned().unwrap_or_default())
    }

    pub fn inputs(&self, timeout: Duration) -> Result<Inputs, BoardError> {
        Ok(Inputs::parse(&self.call("IN", timeout)?))
    }

    /// Station time since the last line arrived.
    pub fn silent_for(&self) -> Option<Duration> {
        let heard = self.shared.lock().last_heard?;
        Some(self.clock.elapsed().saturating_sub(heard))
    }

    /// The last heartbeat's move count.
    pub fn heartbeat_moves(&self) -> Option<u64> {
        self.shared.lock().moves
    }

    /// The stop chain as the board last reported it.
    pub fn chain_open(&self) -> Option<bool> {
        self.shared.lock().chain_open
    }
}

impl Drop for BoardLink {
    fn drop(&mut self) {
        self.shared.lock().quit = true;
        if let Some(t) = self.reader.take() {
            let _ = t.join();
        }
    }
}

/// The reader thread: lines in, replies handed to their waiters.
fn read_lines(mut port: Box<dyn Read + Send>, sh: &Shared, clock: &dyn Clock, chain: Option<ChainListener>) {
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 256];
    let closed = loop {
        if sh.lock().quit {
            break "the link was closed".to_string();
        }
        match port.read(&mut chunk) {
            Ok(0) => std::thread::sleep(Duration::from_millis(1)),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
                ) => {}
            Err(e) => break e.to_string(),
        }
        while let Some(i) = buf.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = buf.drain(..=i).collect();
            let line = String::from_utf8_lossy(&line[..line.len() - 1]).into_owned();
            take_line(&line, sh, clock, chain.as_ref());
        }
        if buf.len() > MAX_LINE_BYTES {
            // A board that talks without ever ending a line: never an unbounded buffer.
            tracing::warn!(
                "{} bytes from the board without a line end (a line is at most {MAX_LINE_BYTES})",
                buf.len()
            );
            buf.clear();
        }
    };
    sh.lock().closed = Some(closed);
    sh.cv.notify_all();
}

fn take_line(line: &str, sh: &Shared, clock: &dyn Clock, chain: Option<&ChainListener>) {
    let mut st = sh.lock();
    st.last_heard = Some(clock.elapsed());
    match parse(line) {
        Ok(Message::Done { seq, data, .. }) if st.waiting.contains(&seq) => {
            st.finals.insert(seq, Ok(data));
        }
        Ok(Message::Err { seq, code, text }) if st.waiting.contains(&seq) => {
            st.finals.insert(seq, Err((code, text)));
        }
        Ok(Message::Err { seq: 0, code, text }) => tracing::warn!("the board reports error {code} {text}"),
        Ok(Message::Heartbeat { moves, chain_open, .. }) => {
            st.moves = moves.or(st.moves);
            if let Some(open) = chain_open {
                if st.chain_open != Some(open) {
                    tell_chain(chain, open);
                }
                st.chain_open = Some(open);
            }
        }
        Ok(Message::Chain { open }) => {
            st.chain_open = Some(open);
            tell_chain(chain, open);
        }
        // The board's stop button: the board stopped the driver; the arms and the record follow.
        Ok(Message::StopInput { pressed: true }) => tell_chain(chain, true),
        Ok(_) => {}
        Err(e) => tracing::warn!("{e}"),
    }
    drop(st);
    sh.cv.notify_all();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hardware::clock::SystemClock;

    #[test]
    fn framing_round_trips() {
        // 0x31 ^ 0x20 ^ 0x56 ^ 0x45 ^ 0x52 = 0x50
        assert_eq!(frame("1 VER"), "1 VER*50\n");
        assert!(parse("1 ACK MOVE*").is_err(), "empty checksum");
        let l = frame("7 DONE MOVE 1 321");
        assert_eq!(
            parse(l.trim_end()).unwrap(),
            Message::Done { seq: 7, command: "MOVE".into(), data: vec!["1".into(), "321".into()] }
        );
        let l = frame("0 ERR 1 CHECKSUM");
        assert_eq!(parse(l.trim_end()).unwrap(), Message::Err { seq: 0, code: 1, text: "CHECKSUM".into() });
        let l = frame("0 HB 1000 IDLE");
        assert_eq!(
            parse(l.trim_end()).unwrap(),
            Message::Heartbeat { uptime_ms: 1000, state: "IDLE".into(), moves: None, chain_open: None, latched: None }
        );
        let l = frame("0 HB 1250 MOVING 17 OPEN LATCHED");
        assert_eq!(
            parse(l.trim_end()).unwrap(),
            Message::Heartbeat {
                uptime_ms: 1250,
                state: "MOVING".into(),
                moves: Some(17),
                chain_open: Some(true),
                latched: Some(true)
            }
        );
        assert_eq!(parse(frame("0 STOPIN PRESSED").trim_end()).unwrap(), Message::StopInput { pressed: true });
        assert_eq!(parse(frame("0 ESTOP CLOSED").trim_end()).unwrap(), Message::Chain { open: false });
        assert!(parse("7 DONE MOVE 1 321*00").is_err(), "bad checksum");
        assert!(parse("garbage").is_err());
    }

    /// What the client wrote.
    #[derive(Clone, Default)]
    struct Written(Arc<Mutex<Vec<u8>>>);

    impl Written {
        fn commands(&self) -> usize {
            self.0.lock().unwrap().iter().filter(|&&b| b == b'\n').count()
        }
    }

    impl Write for Written {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    /// Scripted board output: each line is given once the client has written that many commands
    /// (as a board answers only what it was asked), a few bytes at a time; otherwise read timeouts.
    struct Script {
        lines: std::collections::VecDeque<(usize, Vec<u8>)>,
        written: Written,
    }

    impl Read for Script {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let asked = self.written.commands();
            match self.lines.front_mut() {
                Some((after, bytes)) if *after <= asked => {
                    let n = buf.len().min(bytes.len()).min(7);
                    buf[..n].copy_from_slice(&bytes[..n]);
                    bytes.drain(..n);
                    if bytes.is_empty() {
                        self.lines.pop_front();
                    }
                    Ok(n)
                }
                _ => {
                    std::thread::sleep(Duration::from_millis(1));
                    Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "no data"))
                }
            }
        }
    }

    fn link(lines: &[(usize, &str)]) -> (BoardLink, Written) {
        let written = Written::default();
        let lines = lines.iter().map(|(n, l)| (*n, frame(l).into_bytes())).collect();
        let script = Script { lines, written: written.clone() };
        let l =
            BoardLink::new(Box::new(script), Box::new(written.clone()), Arc::new(SystemClock::new()), None).unwrap();
        (l, written)
    }

    #[test]
    fn link_hands_each_final_reply_to_its_waiter_and_reports_errors() {
        let (l, written) = link(&[
            (0, "0 HELLO cubeqc-fw 3.1.0 LATCHED POWERUP"),
            (1, "1 DONE VER cubeqc-fw 3.1.0 3"),
            (1, "0 HB 10 IDLE 0 CLOSED"),
            (2, "2 ACK MOVE"),
            (2, "2 DONE MOVE 0 812 250 1"),
            (3, "3 ERR 5 RANGE angle 0..180"),
        ]);
        assert_eq!(l.version(Duration::from_millis(500)).unwrap(), "cubeqc-fw 3.1.0");
        let m = l.move_op(0, 2000, Duration::from_millis(2500)).unwrap();
        assert_eq!(m, MoveDone { op: 0, board_ms: 812, steps: 250, moves: 1 });
        let e = l.call("SERVO 200", Duration::from_millis(500)).unwrap_err().to_string();
        assert!(e.contains("SERVO 200") && e.contains("RANGE"), "{e}");
        assert_eq!(l.heartbeat_moves(), Some(0));
        assert_eq!(l.chain_open(), Some(false));
        let sent = String::from_utf8(written.0.lock().unwrap().clone()).unwrap();
        assert_eq!(sent, [frame("1 VER"), frame("2 MOVE 0 2000"), frame("3 SERVO 200")].concat());
        let e = l.inputs(Duration::from_millis(50)).unwrap_err();
        assert!(matches!(e, BoardError::Timeout { .. }), "{e}");
    }

    #[test]
    fn wrong_protocol_version_is_refused() {
        let (l, _) = link(&[(1, "1 DONE VER cubeqc-fw 1.0.0 1")]);
        assert!(matches!(l.version(Duration::from_millis(500)), Err(BoardError::Version { found: 1, expected: 3 })));
    }
}
