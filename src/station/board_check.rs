//! `cubeqc board check`: proves a flashed station board answers as the station needs it, before any
//! cube goes on the carousel. Each check states what the board confirmed (its own replies and
//! counts), never what was merely sent:
//!
//! 1. version and protocol;
//! 2. inputs: the driver READY, no ALARM, the stop chain closed;
//! 3. one move of each stored operation (45° and 22.5°): the driver's steps equal `board.op_steps`,
//!    the board's count of completed moves rises by one each;
//! 4. STOP during a move: the board confirms the driver stopped, the move ends stopped, a MOVE is
//!    refused while the latch holds;
//! 5. the return to the platform index: HOME ends on the index sensor;
//! 6. the stop chain: while it is open the board refuses MOVE (error 12) and reports it open, and
//!    it reports it closed again (the hand that opens it is the operator's, or the simulation's);
//! 7. the sorting servo swept to each box's angle, read back from the board;
//! 8. the link's round trip (median and longest of 20 `IN`).
//!
//! Times are station time: wall time on hardware, the simulated board's own time in simulation.

use super::config::StationConfig;
use crate::hardware::{Board, BoardError};
use std::sync::mpsc;
use std::time::Duration;

/// The longest the station waits for an answer to `IN`, ms of station time: the board's 200 ms
/// and `SerialBoard`'s default reply margin of 0.5 s.
pub const IN_ALLOWANCE_MS: f64 = 700.0;

/// One check's outcome, in words for the screen.
#[derive(Clone, Debug, PartialEq)]
pub struct Check {
    pub name: &'static str,
    pub passed: bool,
    pub detail: String,
}

/// What `board check` found.
#[derive(Clone, Debug, Default)]
pub struct BoardReport {
    pub checks: Vec<Check>,
}

impl BoardReport {
    pub fn passed(&self) -> usize {
        self.checks.iter().filter(|c| c.passed).count()
    }
    pub fn all_passed(&self) -> bool {
        !self.checks.is_empty() && self.passed() == self.checks.len()
    }
    fn push(&mut self, name: &'static str, r: Result<String, String>) -> bool {
        let passed = r.is_ok();
        let detail = r.unwrap_or_else(|e| e);
        self.checks.push(Check { name, passed, detail });
        passed
    }
}

/// Who opens and closes the stop chain for check 6.
pub trait ChainHand<B: ?Sized> {
    /// Opens (true) or closes the chain: the operator presses or releases a mushroom button
    /// (prompted), or the simulation drives the chain input. False: the hand declined (skipped).
    fn set(&mut self, board: &mut B, open: bool) -> bool;
    /// How long to wait for the board to report the change (station time).
    fn patience(&self) -> Duration;
}

/// Runs every check in order; stops early only when the board does not answer at all.
pub fn check<B: Board + ?Sized>(board: &mut B, cfg: &StationConfig, hand: &mut dyn ChainHand<B>) -> BoardReport {
    let mut report = BoardReport::default();
    let b = &cfg.board;
    let clock = board.stopper().clock().clone();
    let (chain_tx, chain_rx) = mpsc::channel();
    board.watch_chain(chain_tx);

    let version = board.version().map_err(|e| e.to_string());
    let answered =
        report.push("version", version.map(|v| format!("{v}, protocol {}", crate::hardware::board::PROTOCOL_VERSION)));
    if !answered {
        return report;
    }

    report.push(
        "inputs",
        board.inputs().map_err(|e| e.to_string()).and_then(|i| {
            let text = format!(
                "READY {}, ALARM {}, chain {}",
                on_off(i.ready),
                on_off(i.alarm),
                if i.chain_open { "open" } else { "closed" }
            );
            match (i.ready, i.alarm, i.chain_open) {
                (true, false, false) => Ok(text),
                (_, true, _) => Err(format!("{text}: the driver reports an alarm (clear it on the driver)")),
                (false, _, _) => {
                    Err(format!("{text}: the driver is not ready (check its power and the READY wire on D5)"))
                }
                (_, _, true) => Err(format!(
                    "{text}: close the stop chain (release every EMERGENCY STOP button, reset the safety relay)"
                )),
            }
        }),
    );

    // The board comes up latched (every power-up and port open resets it): released here, with the
    // chain closed, as the station does at start.
    report.push(
        "reset",
        board.reset().map(|was| format!("RESET released the board's latch (set by {was})")).map_err(|e| e.to_string()),
    );

    let home = |board: &mut B| -> Result<String, String> {
        let m = board.home(b.home_timeout_ms).map_err(|e| e.to_string())?;
        let i = board.inputs().map_err(|e| e.to_string())?;
        if !i.at_index {
            return Err(format!(
                "HOME ended after {} steps but the index sensor (A2) does not see platform 1",
                m.steps
            ));
        }
        Ok(format!("{} steps in {} ms, platform 1 on the index sensor", m.steps, m.board_ms))
    };
    // The driver's return to home needs the stage off its index (from the index there is nothing
    // to seek): a stage that starts elsewhere is homed first, and every stage is homed after the
    // moves and the stopped move below.
    let at_index = board.inputs().map(|i| i.at_index).unwrap_or(false);
    let homed = at_index || report.push("return to the index", home(board));

    let mut op_ms = None;
    for (name, op) in [("move 45°", b.step_op), ("move 22.5°", b.half_step_op)] {
        let r = if homed { one_move(board, op, b.op_steps[op as usize], b.move_timeout_ms) } else { Err(not_homed()) };
        if let Ok((_, ms)) = &r {
            op_ms.get_or_insert(*ms);
        }
        report.push(name, r.map(|(text, _)| text));
    }

    // STOP 40 % into a 45° move, from another thread as EMERGENCY STOP presses it.
    let r = match op_ms {
        Some(ms) => stop_during_move(board, b.step_op, ms, b.move_timeout_ms, b.stop_confirm_ms, &*clock),
        None => Err("not tried: no move completed".into()),
    };
    report.push("STOP during a move", r);
    // The check's own reset of that stop (the station's is a person's: `cubeqc reset`).
    let _ = board.reset();
    board.gate().clear();
    let back = home(board);
    report.push(if at_index { "return to the index" } else { "return to the index again" }, back);

    report.push("stop chain", stop_chain(board, hand, &chain_rx, b.step_op));

    report.push("servo sweep", servo_sweep(board, cfg));

    report.push("round trip", round_trip(board, &*clock));
    report
}

fn on_off(v: bool) -> &'static str {
    if v {
        "on"
    } else {
        "off"
    }
}

fn not_homed() -> String {
    "not tried: the stage is not at its index".into()
}

/// One stored operation: (text, board ms).
fn one_move<B: Board + ?Sized>(board: &mut B, op: u8, steps: u64, timeout_ms: u64) -> Result<(String, u64), String> {
    let before = board.inputs().map_err(|e| e.to_string())?.moves;
    let m = board.move_op(op, timeout_ms).map_err(|e| e.to_string())?;
    let text = format!("operation {op}: {} steps in {} ms, move count {} → {}", m.steps, m.board_ms, before, m.moves);
    if m.steps != steps {
        return Err(format!(
            "{text}; board.op_steps says {steps} (set the driver's operation {op}, or the key, to agree)"
        ));
    }
    if m.moves != before + 1 {
        return Err(format!("{text}: the board counted {} moves, not one", m.moves.saturating_sub(before)));
    }
    Ok((text, m.board_ms))
}

fn stop_during_move<B: Board + ?Sized>(
    board: &mut B,
    op: u8,
    move_ms: u64,
    timeout_ms: u64,
    confirm_ms: u64,
    clock: &dyn crate::hardware::clock::Clock,
) -> Result<String, String> {
    let stopper = board.stopper();
    let press_after = Duration::from_millis(move_ms * 2 / 5);
    let within = Duration::from_millis(confirm_ms);
    let (moved, pressed) = std::thread::scope(|s| {
        let press = s.spawn(|| {
            clock.sleep(press_after);
            let at = clock.elapsed();
            let (_, done) = stopper.stop(within);
            (done, clock.elapsed().saturating_sub(at))
        });
        let moved = board.move_op(op, timeout_ms);
        (moved, press.join())
    });
    let (done, took) = pressed.map_err(|_| "the STOP thread panicked".to_string())?;
    let done = done.map_err(|e| format!("STOP not confirmed: {e}"))?;
    if !done.was_moving {
        return Err(format!(
            "the board says nothing was moving at the press, {} ms into a {move_ms} ms move",
            press_after.as_millis()
        ));
    }
    match moved {
        Err(BoardError::Refused { code: 8, .. }) => {}
        Ok(m) => return Err(format!("the move ran to its end ({} steps) though STOP was pressed", m.steps)),
        Err(e) => return Err(format!("the move ended with {e}, not as stopped")),
    }
    // Refused twice: by the station's gate, and — with the gate let go — by the firmware's own
    // latch, as a MOVE that slipped past the PC's check would be.
    let refused = match board.move_op(op, timeout_ms) {
        Err(BoardError::Gate(_)) => {
            board.gate().clear();
            match board.move_op(op, timeout_ms) {
                Err(BoardError::Latched { .. }) => true,
                Ok(_) => return Err("a MOVE after STOP ran: the board's latch did not hold".into()),
                Err(e) => return Err(format!("a MOVE after STOP failed otherwise: {e}")),
            }
        }
        Ok(_) => return Err("a MOVE after STOP ran: the latch did not hold".into()),
        Err(e) => return Err(format!("a MOVE after STOP failed otherwise: {e}")),
    };
    Ok(format!(
        "pressed {} ms into the move; driver stopped after {} steps, confirmed in {} ms (limit {confirm_ms}); next MOVE {}",
        press_after.as_millis(),
        done.steps,
        took.as_millis(),
        if refused { "refused by the station's gate and by the board's latch" } else { "ran" }
    ))
}

fn stop_chain<B: Board + ?Sized>(
    board: &mut B,
    hand: &mut dyn ChainHand<B>,
    changes: &mpsc::Receiver<bool>,
    op: u8,
) -> Result<String, String> {
    while changes.try_recv().is_ok() {}
    if !hand.set(board, true) {
        return Err("skipped: nobody opened the chain".into());
    }
    let patience = hand.patience();
    let wait_for = |open: bool| loop {
        match changes.recv_timeout(patience) {
            Ok(v) if v == open => return true,
            Ok(_) => continue,
            Err(_) => return false,
        }
    };
    if !wait_for(true) {
        return Err(format!(
            "the board did not report the chain open within {} s (check the wire on A1)",
            patience.as_secs()
        ));
    }
    let seen_open = board.inputs().map_err(|e| e.to_string())?.chain_open;
    let refused = matches!(board.move_op(op, 1000), Err(BoardError::Refused { code: 12, .. }));
    hand.set(board, false);
    let closed = wait_for(false);
    let seen_closed = board.inputs().map(|i| !i.chain_open).unwrap_or(false);
    // Closed again, the board's latch still holds until RESET.
    let latched = matches!(board.move_op(op, 1000), Err(BoardError::Latched { .. }));
    let reset = board.reset().is_ok();
    let text = format!(
        "opened: reported, IN says {}, MOVE {}; closed: {}, MOVE {}, RESET {}",
        if seen_open { "open" } else { "closed" },
        if refused { "refused (error 12)" } else { "NOT refused" },
        if closed && seen_closed { "reported" } else { "NOT reported" },
        if latched { "refused (latched)" } else { "NOT refused" },
        if reset { "released it" } else { "refused" }
    );
    if seen_open && refused && closed && seen_closed && latched && reset {
        Ok(text)
    } else {
        Err(text)
    }
}

fn servo_sweep<B: Board + ?Sized>(board: &mut B, cfg: &StationConfig) -> Result<String, String> {
    let rest = (format!("rest ({})", cfg.valve.rest), cfg.rest_deg());
    let mut seen = Vec::new();
    for (name, deg) in cfg.valve_geometry().boxes.into_iter().chain([rest]) {
        board.set_servo(deg).map_err(|e| format!("{name} ({deg}°): {e}"))?;
        let read = board.inputs().map_err(|e| e.to_string())?.servo_deg;
        if read != deg {
            return Err(format!("{name}: set {deg}°, the board reads back {read}°"));
        }
        seen.push(format!("{name} {deg}°"));
    }
    Ok(format!("{}, each read back", seen.join(", ")))
}

fn round_trip<B: Board + ?Sized>(board: &mut B, clock: &dyn crate::hardware::clock::Clock) -> Result<String, String> {
    let mut ms = Vec::with_capacity(20);
    for _ in 0..20 {
        let t = clock.elapsed();
        board.inputs().map_err(|e| e.to_string())?;
        ms.push(clock.elapsed().saturating_sub(t).as_secs_f64() * 1000.0);
    }
    ms.sort_by(f64::total_cmp);
    let (median, max) = (ms[ms.len() / 2], ms[ms.len() - 1]);
    let text = format!("IN answered in {median:.1} ms median, {max:.1} ms longest of 20");
    // What the station itself allows an IN (the board's 200 ms and the link's 0.5 s margin): a
    // link slower than that would fault the running station (a bad cable, hub or a busy port).
    if max < IN_ALLOWANCE_MS {
        Ok(text)
    } else {
        Err(format!(
            "{text}: over the {IN_ALLOWANCE_MS} ms the station waits for an IN (a bad cable, hub or a busy port)"
        ))
    }
}
