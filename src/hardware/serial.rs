//! The real station board: an Arduino on a serial port (USB CDC or a pseudo-terminal), reached with
//! `serialport` and spoken to through a [`BoardLink`] (protocol of [`super::board`]).
//!
//! The board keeps the station's count of completed moves beside the firmware's: every completed
//! move, every reconnection and every heartbeat compares the two, and a difference is
//! [`BoardError::PositionLost`] until the stage is homed to its index. It never guesses where the
//! stage stands.

use super::board::{BoardError, BoardLink, ChainListener, Inputs, MoveDone, StopDone};
use super::clock::Clock;
use super::gate::MotionGate;
use super::Board;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The link in use, shared with [`BoardStopper`]s (replaced at every reconnection).
type CurrentLink = Arc<Mutex<Option<Arc<BoardLink>>>>;

/// A board on a serial port.
pub struct SerialBoard {
    path: String,
    baud: u32,
    link: CurrentLink,
    clock: Arc<dyn Clock>,
    gate: MotionGate,
    chain: ChainListener,
    /// Extra station time allowed on every reply beyond the board's own limit.
    reply_margin: Duration,
    /// Completed moves the station knows of (the board's count when they agree).
    moves: u64,
    /// The board's count differs from the station's: no move until the stage is homed.
    lost: Option<(u64, u64)>,
    /// The operation under way (None: homing), for EMERGENCY STOP's "S of N steps".
    moving: Arc<Mutex<Option<Option<u8>>>>,
}

/// Presses STOP on the board from any thread, on the board's current link, and latches the
/// station's motion gate (and, by the STOP itself, the firmware's own latch).
#[derive(Clone)]
pub struct BoardStopper {
    link: CurrentLink,
    gate: MotionGate,
    clock: Arc<dyn Clock>,
    moving: Arc<Mutex<Option<Option<u8>>>>,
}

impl BoardStopper {
    /// Latches, sends STOP and waits (at most `within`, station time) for the board's
    /// confirmation that the driver has stopped. Also returns the operation that was under way
    /// at the press (None: none, Some(None): the return to the index).
    pub fn stop(&self, within: Duration) -> (Option<Option<u8>>, Result<StopDone, BoardError>) {
        self.gate.latch();
        let op = *self.moving.lock().unwrap_or_else(|p| p.into_inner());
        (op, self.send_stop(within))
    }

    fn send_stop(&self, within: Duration) -> Result<StopDone, BoardError> {
        let link = self.link.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let link = link.ok_or_else(|| {
            BoardError::Io(std::io::Error::new(std::io::ErrorKind::NotConnected, "serial port is closed"))
        })?;
        link.stop(within)
    }

    pub fn clock(&self) -> &Arc<dyn Clock> {
        &self.clock
    }

    /// The gate this stopper latches.
    pub fn gate(&self) -> &MotionGate {
        &self.gate
    }
}

impl SerialBoard {
    /// Opens the port and checks the firmware's protocol version; waits are judged by `clock`.
    pub fn open(path: &str, baud: u32, clock: Arc<dyn Clock>) -> Result<Self, BoardError> {
        let mut b = Self {
            path: path.to_string(),
            baud,
            link: Arc::new(Mutex::new(None)),
            clock,
            gate: MotionGate::default(),
            chain: Arc::new(Mutex::new(None)),
            reply_margin: Duration::from_millis(500),
            moves: 0,
            lost: None,
            moving: Arc::new(Mutex::new(None)),
        };
        b.reconnect()?;
        b.moves = b.lost.take().map_or(b.moves, |(board, _)| board);
        Ok(b)
    }

    /// Shares `gate` with the station's other movers (the board makes a gate of its own otherwise).
    pub fn set_gate(&mut self, gate: MotionGate) {
        self.gate = gate;
    }

    /// Extra station time allowed on every reply beyond the board's own limit (default 0.5 s).
    pub fn set_reply_margin(&mut self, margin: Duration) {
        self.reply_margin = margin;
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// Points the board at another port path (a re-enumerated USB device, a new pty).
    pub fn set_path(&mut self, path: &str) {
        self.path = path.to_string();
    }

    fn current(&self) -> Result<Arc<BoardLink>, BoardError> {
        self.link.lock().unwrap_or_else(|p| p.into_inner()).clone().ok_or_else(|| {
            BoardError::Io(std::io::Error::new(std::io::ErrorKind::NotConnected, "serial port is closed"))
        })
    }

    /// Runs `f` on the link; an I/O error closes it, so that the next command fails fast and
    /// `reconnect` reopens it.
    fn with_link<T>(&mut self, f: impl FnOnce(&BoardLink) -> Result<T, BoardError>) -> Result<T, BoardError> {
        let link = self.current()?;
        let r = f(&link);
        if let Err(BoardError::Io(_)) = &r {
            *self.link.lock().unwrap_or_else(|p| p.into_inner()) = None;
        }
        r
    }

    fn set_moving(&self, op: Option<Option<u8>>) {
        *self.moving.lock().unwrap_or_else(|p| p.into_inner()) = op;
    }

    fn wait(&self, board_ms: u64) -> Duration {
        Duration::from_millis(board_ms) + self.reply_margin
    }

    /// Refuses to move while the position is lost or a heartbeat counted a move the station did
    /// not wait for.
    fn check_position(&mut self) -> Result<(), BoardError> {
        if let Some(hb) = self.current().ok().and_then(|l| l.heartbeat_moves()) {
            if hb > self.moves && self.lost.is_none() {
                self.lost = Some((hb, self.moves));
            }
        }
        match self.lost {
            Some((board, station)) => Err(BoardError::PositionLost { board, station }),
            None => Ok(()),
        }
    }

    /// A completed move: the counts must agree.
    fn completed(&mut self, m: MoveDone) -> Result<MoveDone, BoardError> {
        self.moves += 1;
        if m.moves != self.moves {
            self.lost = Some((m.moves, self.moves));
            return Err(BoardError::PositionLost { board: m.moves, station: self.moves });
        }
        Ok(m)
    }
}

impl Board for SerialBoard {
    fn version(&mut self) -> Result<String, BoardError> {
        let t = self.wait(500);
        self.with_link(|l| l.version(t))
    }

    fn move_op(&mut self, op: u8, timeout_ms: u64) -> Result<MoveDone, BoardError> {
        let command = format!("MOVE {op}");
        self.check_position()?;
        self.gate.pass(&format!("stage {command}"))?;
        let t = self.wait(timeout_ms + 200);
        self.set_moving(Some(Some(op)));
        let m = self.with_link(|l| l.move_op(op, timeout_ms, t));
        self.set_moving(None);
        self.completed(m?)
    }

    fn home(&mut self, timeout_ms: u64) -> Result<MoveDone, BoardError> {
        self.gate.pass("stage HOME")?;
        let t = self.wait(timeout_ms + 200);
        self.set_moving(Some(None));
        let m = self.with_link(|l| l.home(timeout_ms, t));
        self.set_moving(None);
        let m = m?;
        // The stage stands at its index: the counts start again from the board's.
        self.moves = m.moves;
        self.lost = None;
        Ok(m)
    }

    fn set_servo(&mut self, angle_deg: u32) -> Result<(), BoardError> {
        let command = format!("SERVO {angle_deg}");
        self.gate.pass(&format!("sorting valve {command}"))?;
        let t = self.wait(200);
        self.with_link(|l| l.call(&command, t).map(|_| ()))
    }

    fn set_indicator(&mut self, on: bool) -> Result<(), BoardError> {
        let command = format!("LED {}", u8::from(on));
        let t = self.wait(200);
        self.with_link(|l| l.call(&command, t).map(|_| ()))
    }

    fn inputs(&mut self) -> Result<Inputs, BoardError> {
        let t = self.wait(200);
        self.with_link(|l| l.inputs(t))
    }

    fn stop(&mut self) -> Result<StopDone, BoardError> {
        self.gate.latch();
        let t = self.wait(600);
        self.with_link(|l| l.stop(t))
    }

    fn reset(&mut self) -> Result<String, BoardError> {
        let t = self.wait(200);
        self.with_link(|l| l.reset(t))
    }

    fn reconnect(&mut self) -> Result<String, BoardError> {
        *self.link.lock().unwrap_or_else(|p| p.into_inner()) = None;
        let port = serialport::new(&self.path, self.baud)
            .timeout(Duration::from_millis(5))
            .open()
            .map_err(|e| BoardError::Io(std::io::Error::other(format!("{}: {e}", self.path))))?;
        let writer =
            port.try_clone().map_err(|e| BoardError::Io(std::io::Error::other(format!("{}: {e}", self.path))))?;
        let link = BoardLink::new(Box::new(port), Box::new(writer), self.clock.clone(), Some(self.chain.clone()))?;
        *self.link.lock().unwrap_or_else(|p| p.into_inner()) = Some(Arc::new(link));
        // A USB Arduino resets when the port opens; its bootloader needs up to 2 s before the
        // firmware greets. Ask until it answers.
        let deadline = self.clock.elapsed() + Duration::from_secs(3);
        let version = loop {
            match self.version() {
                Ok(v) => break v,
                Err(BoardError::Timeout { .. }) if self.clock.elapsed() < deadline => {}
                Err(e) => return Err(e),
            }
        };
        // Moves the board completed while the station did not listen.
        let inputs = self.inputs()?;
        if inputs.moves != self.moves && self.lost.is_none() {
            self.lost = Some((inputs.moves, self.moves));
        }
        Ok(version)
    }

    fn silent_for(&self) -> Option<Duration> {
        self.current().ok().and_then(|l| l.silent_for())
    }

    fn stopper(&self) -> BoardStopper {
        BoardStopper {
            link: self.link.clone(),
            gate: self.gate.clone(),
            clock: self.clock.clone(),
            moving: self.moving.clone(),
        }
    }

    fn gate(&self) -> MotionGate {
        self.gate.clone()
    }

    fn set_gate(&mut self, gate: MotionGate) {
        SerialBoard::set_gate(self, gate)
    }

    fn watch_chain(&mut self, listener: std::sync::mpsc::Sender<bool>) {
        *self.chain.lock().unwrap_or_else(|p| p.into_inner()) = Some(listener);
    }
}
