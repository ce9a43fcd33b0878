//! The real station board: an Arduino on a serial port (USB CDC or a pseudo-terminal), reached with
//! `serialport` and spoken to with the protocol of [`super::board`].

use super::board::{BoardClient, BoardError, Inputs};
use super::Board;
use serialport::SerialPort;
use std::time::{Duration, Instant};

/// A board on a serial port.
pub struct SerialBoard {
    path: String,
    baud: u32,
    client: Option<BoardClient<Box<dyn SerialPort>>>,
    /// Wall seconds per board second (1 on hardware; 1/speed for a sped-up simulated board).
    time_scale: f64,
    /// Extra wall time allowed on every reply.
    reply_margin: Duration,
    abort: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl SerialBoard {
    /// Opens the port and checks the firmware's protocol version.
    pub fn open(path: &str, baud: u32, time_scale: f64) -> Result<Self, BoardError> {
        let mut b = Self {
            path: path.to_string(),
            baud,
            client: None,
            time_scale: time_scale.clamp(1e-3, 1.0),
            reply_margin: Duration::from_millis(500),
            abort: None,
        };
        b.reconnect()?;
        Ok(b)
    }

    /// Extra wall time allowed on every reply beyond the board's own time (default 0.5 s).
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

    fn board_time(&self, board_ms: u64) -> Duration {
        Duration::from_millis(board_ms).mul_f64(self.time_scale) + self.reply_margin
    }

    /// Runs `f` on the open client with a reply wait of `board_ms` board time; an I/O error closes
    /// the port, so that the next command fails fast and `reconnect` reopens it.
    fn with_client<T>(
        &mut self,
        board_ms: u64,
        f: impl FnOnce(&mut BoardClient<Box<dyn SerialPort>>, Duration) -> Result<T, BoardError>,
    ) -> Result<T, BoardError> {
        let wait = self.board_time(board_ms);
        let client = self.client.as_mut().ok_or_else(|| {
            BoardError::Io(std::io::Error::new(std::io::ErrorKind::NotConnected, "serial port is closed"))
        })?;
        let r = f(client, wait);
        if let Err(BoardError::Io(_)) = &r {
            self.client = None;
        }
        r
    }
}

impl Board for SerialBoard {
    fn version(&mut self) -> Result<String, BoardError> {
        self.with_client(500, |c, t| c.version_within(t))
    }

    fn move_op(&mut self, op: u8, timeout_ms: u64) -> Result<u64, BoardError> {
        self.with_client(timeout_ms + 200, |c, t| c.move_op_within(op, timeout_ms, t))
    }

    fn set_servo(&mut self, angle_deg: u32) -> Result<(), BoardError> {
        self.with_client(200, |c, t| c.call(&format!("SERVO {angle_deg}"), t).map(|_| ()))
    }

    fn inputs(&mut self) -> Result<Inputs, BoardError> {
        self.with_client(200, |c, t| c.inputs_within(t))
    }

    fn stop(&mut self) -> Result<(), BoardError> {
        self.with_client(200, |c, t| c.call("STOP", t).map(|_| ()))
    }

    fn reconnect(&mut self) -> Result<String, BoardError> {
        self.client = None;
        let port = serialport::new(&self.path, self.baud)
            .timeout(Duration::from_millis(5))
            .open()
            .map_err(|e| BoardError::Io(std::io::Error::other(format!("{}: {e}", self.path))))?;
        let mut client = BoardClient::new(port);
        client.abort = self.abort.clone();
        self.client = Some(client);
        // A USB Arduino resets when the port opens; its bootloader needs up to 2 s before the
        // firmware greets. Ask until it answers.
        let deadline = Instant::now() + Duration::from_secs(3);
        loop {
            match self.version() {
                Ok(v) => return Ok(v),
                Err(BoardError::Timeout { .. }) if Instant::now() < deadline && self.client.is_some() => {}
                Err(e) => return Err(e),
            }
        }
    }

    fn silent_for(&self) -> Option<Duration> {
        self.client.as_ref().and_then(|c| c.last_heard).map(|t| t.elapsed())
    }

    fn set_abort(&mut self, flag: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        if let Some(c) = self.client.as_mut() {
            c.abort = Some(flag.clone());
        }
        self.abort = Some(flag);
    }
}
