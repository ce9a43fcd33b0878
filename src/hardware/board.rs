//! The PC side of the station board protocol, version 1 (see `assets/firmware/README.md`):
//! `<seq> <COMMAND> [args]*<XX>\n` with `XX` the XOR of the bytes before `*`; replies `ACK`, `DONE`,
//! `ERR`; unsolicited `HELLO` and `HB` with sequence number 0. Pure framing functions and a client
//! over any `Read + Write` port (a `serialport` port, a pseudo-terminal, a socket).

use std::io::{Read, Write};
use std::time::{Duration, Instant};
use thiserror::Error;

/// Protocol version this client speaks.
pub const PROTOCOL_VERSION: u32 = 1;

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
    #[error("board speaks protocol {found}, this software {expected}")]
    Version { found: u32, expected: u32 },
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
    Ack { seq: u32, command: String },
    Done { seq: u32, command: String, data: Vec<String> },
    Err { seq: u32, code: u32, text: String },
    Hello { firmware: String },
    Heartbeat { uptime_ms: u64, state: String },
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
        },
        _ => return Err(bad()),
    })
}

/// The board's answer to `IN`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Inputs {
    pub ready: bool,
    pub alarm: bool,
    pub servo_deg: u32,
    pub state: String,
}

/// A client of the board over a byte stream with a read timeout.
pub struct BoardClient<P: Read + Write> {
    port: P,
    /// When set while a MOVE is awaited, the client sends STOP once (emergency stop).
    pub abort: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    seq: u32,
    buf: Vec<u8>,
    /// When the last line (any line, heartbeats included) arrived.
    pub last_heard: Option<Instant>,
}

impl<P: Read + Write> BoardClient<P> {
    pub fn new(port: P) -> Self {
        Self { port, abort: None, seq: 0, buf: Vec::new(), last_heard: None }
    }

    /// Sends a command, returns its sequence number.
    pub fn send(&mut self, command: &str) -> Result<u32, BoardError> {
        self.seq = self.seq % 65_000 + 1;
        self.port.write_all(frame(&format!("{} {command}", self.seq)).as_bytes())?;
        self.port.flush()?;
        Ok(self.seq)
    }

    /// The next complete line within `timeout` (None when none came).
    fn next_line(&mut self, deadline: Instant) -> Result<Option<String>, BoardError> {
        loop {
            if let Some(i) = self.buf.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.buf.drain(..=i).collect();
                self.last_heard = Some(Instant::now());
                return Ok(Some(String::from_utf8_lossy(&line[..line.len() - 1]).into_owned()));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            if self.buf.len() > MAX_LINE_BYTES {
                // A board that talks without ever ending a line: never an unbounded buffer.
                let n = self.buf.len();
                self.buf.clear();
                return Err(BoardError::Malformed(format!(
                    "{n} bytes without a line end (a line is at most {MAX_LINE_BYTES})"
                )));
            }
            let mut chunk = [0u8; 256];
            match self.port.read(&mut chunk) {
                Ok(0) => std::thread::sleep(Duration::from_millis(1)),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// Waits for the final reply (DONE or ERR) to `seq`; ACKs and heartbeats are passed over.
    pub fn wait(&mut self, seq: u32, command: &str, timeout: Duration) -> Result<Vec<String>, BoardError> {
        let deadline = Instant::now() + timeout;
        let mut stop_sent = false;
        loop {
            if command.starts_with("MOVE") && !stop_sent {
                if let Some(a) = &self.abort {
                    if a.load(std::sync::atomic::Ordering::SeqCst) {
                        stop_sent = true;
                        self.send("STOP")?;
                    }
                }
            }
            let step = (Instant::now() + Duration::from_millis(20)).min(deadline);
            let Some(line) = self.next_line(step)? else {
                if Instant::now() >= deadline {
                    break;
                }
                continue;
            };
            match parse(&line) {
                Ok(Message::Done { seq: s, data, .. }) if s == seq => return Ok(data),
                Ok(Message::Err { seq: s, code, text }) if s == seq || s == 0 => {
                    return Err(BoardError::Refused { command: command.to_string(), code, text })
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("{e}"),
            }
        }
        Err(BoardError::Timeout { command: command.to_string(), timeout_ms: timeout.as_millis() as u64 })
    }

    /// Sends a command and waits for its final reply.
    pub fn call(&mut self, command: &str, timeout: Duration) -> Result<Vec<String>, BoardError> {
        let seq = self.send(command)?;
        self.wait(seq, command, timeout)
    }

    /// Firmware name and version; fails unless the board speaks this protocol version.
    pub fn version(&mut self) -> Result<String, BoardError> {
        self.version_within(Duration::from_millis(500))
    }

    pub fn version_within(&mut self, timeout: Duration) -> Result<String, BoardError> {
        let d = self.call("VER", timeout)?;
        let found: u32 = d.get(2).and_then(|v| v.parse().ok()).ok_or_else(|| BoardError::Malformed(d.join(" ")))?;
        if found != PROTOCOL_VERSION {
            return Err(BoardError::Version { found, expected: PROTOCOL_VERSION });
        }
        Ok(format!("{} {}", d[0], d[1]))
    }

    /// Runs stored motor operation `op` and waits for it to finish; returns the move time in ms.
    pub fn move_op(&mut self, op: u8, timeout: Duration) -> Result<u64, BoardError> {
        let board_ms = timeout.as_millis().max(1) as u64;
        self.move_op_within(op, board_ms, timeout + Duration::from_millis(500))
    }

    /// As [`Self::move_op`] with the board's own limit `board_ms` (board time) and the wall time to
    /// wait for its reply given separately (they differ on a sped-up simulated board).
    pub fn move_op_within(&mut self, op: u8, board_ms: u64, wait: Duration) -> Result<u64, BoardError> {
        let d = self.call(&format!("MOVE {op} {board_ms}"), wait)?;
        d.get(1).and_then(|v| v.parse().ok()).ok_or_else(|| BoardError::Malformed(d.join(" ")))
    }

    pub fn servo(&mut self, angle_deg: u32) -> Result<(), BoardError> {
        self.call(&format!("SERVO {angle_deg}"), Duration::from_millis(500)).map(|_| ())
    }

    pub fn inputs(&mut self) -> Result<Inputs, BoardError> {
        self.inputs_within(Duration::from_millis(500))
    }

    pub fn inputs_within(&mut self, timeout: Duration) -> Result<Inputs, BoardError> {
        let d = self.call("IN", timeout)?;
        let field = |k: &str| d.iter().find_map(|w| w.strip_prefix(k)).and_then(|v| v.parse::<u32>().ok());
        Ok(Inputs {
            ready: field("READY=") == Some(1),
            alarm: field("ALARM=") == Some(1),
            servo_deg: field("SERVO=").unwrap_or(0),
            state: d.last().cloned().unwrap_or_default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert_eq!(parse(l.trim_end()).unwrap(), Message::Heartbeat { uptime_ms: 1000, state: "IDLE".into() });
        assert!(parse("7 DONE MOVE 1 321*00").is_err(), "bad checksum");
        assert!(parse("garbage").is_err());
    }

    /// A port that plays back scripted board output and records what the client wrote.
    struct Script {
        input: std::collections::VecDeque<u8>,
        written: Vec<u8>,
    }

    impl Read for Script {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = buf.len().min(self.input.len()).min(7);
            for b in buf.iter_mut().take(n) {
                *b = self.input.pop_front().unwrap_or(0);
            }
            if n == 0 {
                return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "no data"));
            }
            Ok(n)
        }
    }

    impl Write for Script {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.written.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn client(lines: &[&str]) -> BoardClient<Script> {
        let input = lines.iter().map(|l| frame(l)).collect::<String>().into_bytes().into();
        BoardClient::new(Script { input, written: Vec::new() })
    }

    #[test]
    fn client_skips_acks_and_heartbeats_and_reports_errors() {
        let mut c = client(&[
            "0 HELLO cubeqc-fw 1.0.0",
            "1 DONE VER cubeqc-fw 1.0.0 1",
            "0 HB 10 IDLE",
            "2 ACK MOVE",
            "2 DONE MOVE 0 812",
            "3 ERR 5 RANGE angle 0..180",
        ]);
        assert_eq!(c.version().unwrap(), "cubeqc-fw 1.0.0");
        assert_eq!(c.move_op(0, Duration::from_millis(2000)).unwrap(), 812);
        let e = c.servo(200).unwrap_err().to_string();
        assert!(e.contains("SERVO 200") && e.contains("RANGE"), "{e}");
        let sent = String::from_utf8(c.port.written.clone()).unwrap();
        assert_eq!(sent, [frame("1 VER"), frame("2 MOVE 0 2000"), frame("3 SERVO 200")].concat());
        let e = c.inputs().unwrap_err();
        assert!(matches!(e, BoardError::Timeout { .. }), "{e}");
    }

    #[test]
    fn wrong_protocol_version_is_refused() {
        let mut c = client(&["1 DONE VER cubeqc-fw 9.0.0 2"]);
        assert!(matches!(c.version(), Err(BoardError::Version { found: 2, expected: 1 })));
    }
}
