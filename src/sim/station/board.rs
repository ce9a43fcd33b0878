//! The simulated station board: `cubeqc-simboard` (the firmware in simavr behind a
//! pseudo-terminal), spoken to by the real [`SerialBoard`], its motor-driver and servo reports
//! turned into carousel motion.

use super::*;

/// Where to find the simulated board's executable: `$CUBEQC_SIMBOARD`, next to this executable, or
/// in the firmware crate's build folder.
pub fn simboard_path() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("CUBEQC_SIMBOARD") {
        return Some(PathBuf::from(p));
    }
    let mut candidates = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            candidates.push(dir.join("cubeqc-simboard"));
            if let Some(up) = dir.parent() {
                candidates.push(up.join("cubeqc-simboard"));
            }
        }
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/firmware/simtest/target");
    candidates.push(root.join("release/cubeqc-simboard"));
    candidates.push(root.join("debug/cubeqc-simboard"));
    candidates.into_iter().find(|p| p.is_file())
}

pub(super) struct BridgeState {
    moves: u64,
    ptys: Vec<String>,
    exited: bool,
}

/// The simulated board: firmware in simavr behind a pseudo-terminal, spoken to by [`SerialBoard`].
pub struct SimBoard {
    inner: SerialBoard,
    child: Child,
    stdin: ChildStdin,
    state: Arc<(Mutex<BridgeState>, Condvar)>,
    faults: Arc<SimFaults>,
    unplugged: bool,
    silenced: bool,
    speed: f64,
    /// The space over the carousel the simulated arms share: the stage turning hits an arm in it.
    zone: Option<Arc<crate::sim::arm::SharedZone>>,
}

impl SimBoard {
    /// Starts the simulated board; `move_ms` are the driver's move times per operation (board time).
    pub fn start(
        world: Arc<Mutex<World>>,
        faults: Arc<SimFaults>,
        speed: f64,
        move_ms: [u64; 4],
    ) -> Result<Self, BoardError> {
        let missing = || {
            BoardError::Io(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "the simulated board (cubeqc-simboard) is not built: run `bash setup.sh` or \
                 `cargo build --release --manifest-path assets/firmware/simtest/Cargo.toml`, or set CUBEQC_SIMBOARD",
            ))
        };
        let path = simboard_path().ok_or_else(missing)?;
        let moves: Vec<String> = move_ms.iter().map(|m| m.to_string()).collect();
        let mut child = Command::new(&path)
            .args(["--speed", &speed.to_string(), "--move-ms", &moves.join(",")])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| BoardError::Io(std::io::Error::other(format!("{}: {e}", path.display()))))?;
        let stdin = child.stdin.take().ok_or_else(missing)?;
        let stdout = child.stdout.take().ok_or_else(missing)?;
        let state = Arc::new((Mutex::new(BridgeState { moves: 0, ptys: Vec::new(), exited: false }), Condvar::new()));
        let (tx, rx) = mpsc::channel::<String>();
        let st = state.clone();
        let zone = lock(&world).zone.clone();
        std::thread::Builder::new()
            .name("simboard-events".into())
            .spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    let mut w = line.split(' ');
                    match (w.next(), w.next()) {
                        (Some("PTY"), Some(p)) => {
                            lock(&st.0).ptys.push(p.to_string());
                            let _ = tx.send(p.to_string());
                        }
                        (Some("MOVED"), Some(op)) => {
                            lock(&world).moved(op.parse().unwrap_or(0));
                            lock(&st.0).moves += 1;
                        }
                        (Some("SERVO"), Some(us)) => {
                            if let Ok(us) = us.parse() {
                                lock(&world).servo_pulse_us = us;
                            }
                        }
                        _ => {}
                    }
                    st.1.notify_all();
                }
                lock(&st.0).exited = true;
                st.1.notify_all();
            })
            .map_err(BoardError::Io)?;
        let pty = rx.recv_timeout(Duration::from_secs(20)).map_err(|_| {
            BoardError::Io(std::io::Error::other("the simulated board did not open its pseudo-terminal"))
        })?;
        let mut inner = SerialBoard::open(&pty, 115_200, 1.0 / speed.max(1.0))?;
        // simavr reaches about 4× real time on one core; on a loaded machine the board's time can
        // fall behind the requested speed, so replies get a generous wall-time margin.
        inner.set_reply_margin(Duration::from_secs(2));
        Ok(Self { inner, child, stdin, state, faults, unplugged: false, silenced: false, speed, zone })
    }

    fn tell(&mut self, cmd: &str) {
        let _ = writeln!(self.stdin, "{cmd}");
        let _ = self.stdin.flush();
    }

    /// Waits until the bridge reported `n` completed moves (so the world has moved).
    fn wait_moves(&self, n: u64) {
        let (m, cv) = &*self.state;
        let mut g = lock(m);
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while g.moves < n && !g.exited {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                break;
            }
            g = cv.wait_timeout(g, left).map(|r| r.0).unwrap_or_else(|p| p.into_inner().0);
        }
    }
}

impl Board for SimBoard {
    fn version(&mut self) -> Result<String, BoardError> {
        self.inner.version().map(|v| format!("{v} (simulated in simavr, ×{} time)", self.speed))
    }

    fn move_op(&mut self, op: u8, timeout_ms: u64) -> Result<u64, BoardError> {
        if self.faults.take(Injection::Serial) {
            self.tell("unplug");
            self.unplugged = true;
            std::thread::sleep(Duration::from_millis(50));
        }
        if self.faults.take(Injection::Stall) {
            self.tell("stall");
        }
        // An arm still over the carousel is hit as the stage starts to turn.
        if let Some(z) = &self.zone {
            z.stage_turns();
        }
        let before = lock(&self.state.0).moves;
        let r = self.inner.move_op(op, timeout_ms);
        if r.is_ok() {
            self.wait_moves(before + 1);
        }
        r
    }

    fn set_servo(&mut self, angle_deg: u32) -> Result<(), BoardError> {
        if self.faults.take(Injection::Silent) {
            self.tell("silent");
            self.silenced = true;
        }
        self.inner.set_servo(angle_deg)
    }

    fn inputs(&mut self) -> Result<Inputs, BoardError> {
        self.inner.inputs()
    }

    fn stop(&mut self) -> Result<(), BoardError> {
        self.inner.stop()
    }

    fn reconnect(&mut self) -> Result<String, BoardError> {
        if self.unplugged {
            // The operator plugs the cable back in: a new pseudo-terminal appears.
            let known = lock(&self.state.0).ptys.len();
            self.tell("replug");
            let (m, cv) = &*self.state;
            let mut g = lock(m);
            let deadline = std::time::Instant::now() + Duration::from_secs(5);
            while g.ptys.len() <= known && std::time::Instant::now() < deadline {
                g = cv.wait_timeout(g, Duration::from_millis(100)).map(|r| r.0).unwrap_or_else(|p| p.into_inner().0);
            }
            if let Some(p) = g.ptys.last().cloned() {
                drop(g);
                self.inner.set_path(&p);
            }
            self.unplugged = false;
        }
        if self.silenced {
            // The operator resets the board.
            self.tell("talk");
            self.silenced = false;
        }
        self.inner.reconnect().map(|v| format!("{v} (simulated)"))
    }

    fn silent_for(&self) -> Option<Duration> {
        self.inner.silent_for()
    }

    fn set_abort(&mut self, flag: Arc<std::sync::atomic::AtomicBool>) {
        self.inner.set_abort(flag);
    }
}

impl Drop for SimBoard {
    fn drop(&mut self) {
        self.tell("quit");
        std::thread::sleep(Duration::from_millis(20));
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
