//! The simulated station board: the real firmware (`assets/firmware/cubeqc_fw.c`) running in simavr,
//! bridged to the master end of a pseudo-terminal pair, with a model of the stepping-motor driver,
//! of the platform-index sensor, of the emergency-stop chain and of the sorting servo on its pins.
//!
//! The PC side opens the slave end (printed on stdout) with `serialport`, exactly as it would open a
//! USB Arduino. Simulated time is the AVR's own clock; it is paced to `--speed` times wall time.
//!
//! stdout, one line each:  `PTY <path>` (again after `replug`), `T <board_ms>` (every 20 ms of board
//! time: the board's clock, which the simulated station's clock follows), `START <op>`,
//! `MOVED <op> <steps>`, `HOMED <steps>`, `STOPPED <op> <steps> <of>` (a move stopped part way),
//! `SERVO <pulse_us>` (when the measured pulse width changes), `LED <0|1> <board_us>` (the indicator
//! LED on D12 switched), `DONE <command>` (a stdin command
//! acted on), `EXIT`.
//! stdin commands (fault injection): `silent` / `talk` (stop / resume forwarding bytes: a hung
//! board), `stall` (the next move never starts turning: READY stays low until STOP), `lose` (the
//! board's replies are lost on the cable from now until the next move has ended: the PC gives up on
//! a move the driver completes), `alarm` / `clear` (driver ALARM input), `chain-open` /
//! `chain-close` (the emergency-stop chain), `stop-press` / `stop-release` (the STOP input), `unplug` (close the pty: the cable is pulled), `replug`
//! (a new pty), `quit`.
//!
//! Driver model (a stored-data driver with START, M0/M1, HOME, STOP, READY, ALARM and the ASG
//! position pulse output): START rising edge with STOP off → operation read from M0/M1 → READY low
//! 2 ms later → the operation's steps as ASG pulses spread over its move time → READY high. HOME
//! rising edge → the same up to the next index position (platform 1 at the load position). STOP on
//! during a move → a few more steps while it decelerates, then READY high.

use avr_tester::AvrTester;
use serialport::{SerialPort, TTYPort};
use std::io::{BufRead, Read, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};

struct Args {
    elf: String,
    speed: f64,
    move_ms: [u64; 4],
    op_steps: [u64; 4],
}

fn parse_list(v: &str, out: &mut [u64; 4], name: &str) -> Result<(), String> {
    for (i, part) in v.split(',').enumerate().take(4) {
        out[i] = part.trim().parse().map_err(|e| format!("{name} {v:?}: {e}"))?;
    }
    Ok(())
}

fn parse_args() -> Result<Args, String> {
    let mut args = Args {
        elf: env!("CUBEQC_FIRMWARE_ELF").to_string(),
        speed: 1.0,
        move_ms: [1000, 600, 1000, 1000],
        op_steps: [250, 125, 250, 250],
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--elf" => args.elf = value()?,
            "--speed" => args.speed = value()?.parse().map_err(|e| format!("--speed: {e}"))?,
            "--move-ms" => parse_list(&value()?, &mut args.move_ms, "--move-ms")?,
            "--op-steps" => parse_list(&value()?, &mut args.op_steps, "--op-steps")?,
            "-h" | "--help" => {
                println!(
                    "cubeqc-simboard [--elf FIRMWARE.elf] [--speed F] [--move-ms OP0,OP1,OP2,OP3] \
                     [--op-steps OP0,OP1,OP2,OP3]"
                );
                std::process::exit(0);
            }
            other => return Err(format!("unknown argument {other:?}")),
        }
    }
    if args.elf.is_empty() {
        return Err("firmware not built (avr-gcc missing): run setup.sh, or pass --elf".into());
    }
    if !std::path::Path::new(&args.elf).exists() {
        return Err(format!("firmware {} does not exist", args.elf));
    }
    if args.op_steps[0] == 0 {
        return Err("--op-steps: operation 0 (one platform) needs at least one step".into());
    }
    Ok(args)
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// A pty pair; the slave is kept open so that the master never sees a hang-up while the PC side
/// reopens its end.
struct Pty {
    master: TTYPort,
    _slave: TTYPort,
}

fn open_pty() -> Result<Pty, String> {
    let (mut master, slave) = TTYPort::pair().map_err(|e| format!("pseudo-terminal: {e}"))?;
    master.set_timeout(Duration::ZERO).map_err(|e| format!("pseudo-terminal: {e}"))?;
    let name = slave.name().ok_or("pseudo-terminal without a name")?;
    say(&format!("PTY {name}"));
    Ok(Pty { master, _slave: slave })
}

/// `lose`: the board's replies are dropped on the way to the PC.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Lose {
    No,
    /// Until this many moves have ended …
    UntilMoves(u64),
    /// … and then until this board time (µs).
    UntilUs(u64),
}

/// Steps a stopped move still makes while the driver decelerates.
const DECELERATION_STEPS: u64 = 4;

/// What the driver is doing.
enum DriverState {
    Idle,
    /// START or HOME seen; READY drops 2 ms later.
    Starting {
        op: Option<u8>,
        ready_low_at_us: u64,
    },
    /// Turning: `total` steps from `t0_us`, one every `us_per_step`; `op` None for homing.
    Moving {
        op: Option<u8>,
        t0_us: u64,
        us_per_step: u64,
        total: u64,
        done: u64,
        stall: bool,
    },
}

/// The stepping-motor driver and the stage it turns.
struct Driver {
    move_ms: [u64; 4],
    op_steps: [u64; 4],
    start_was_high: bool,
    home_was_high: bool,
    stall_next: bool,
    /// Stage position in steps (ASG pulses) from the index; the index sensor sees platform 1 at
    /// the load position at every multiple of one revolution (8 platforms).
    position: u64,
    /// The ASG output is high (a pulse in progress) since this board time (µs).
    asg_high: bool,
    asg_since_us: u64,
    /// Steps when STOP came (the deceleration ends DECELERATION_STEPS later).
    stop_at: Option<u64>,
    state: DriverState,
    /// Calls back when a move ends (`lose` waits for it).
    moves_ended: u64,
}

impl Driver {
    fn revolution(&self) -> u64 {
        self.op_steps[0] * 8
    }

    /// Looks at the pins at simulated time `now_us`.
    fn tick(&mut self, avr: &mut AvrTester, now_us: u64) {
        // The driver's STOP input is active-low: a board that drives D7 low, or none at all, stops it.
        let stop_on = avr.pins().pd7().is_low();
        let start_high = avr.pins().pd2().is_high();
        let home_high = avr.pins().pb0().is_high();
        let idle = matches!(self.state, DriverState::Idle);
        let alarm = avr.pins().pd6().is_high();
        if idle && !stop_on && !alarm && start_high && !self.start_was_high {
            let op = u8::from(avr.pins().pd3().is_high()) | (u8::from(avr.pins().pd4().is_high()) << 1);
            say(&format!("START {op}"));
            self.state = DriverState::Starting { op: Some(op), ready_low_at_us: now_us + 2000 };
        } else if idle && !stop_on && !alarm && home_high && !self.home_was_high {
            say("START HOME");
            self.state = DriverState::Starting { op: None, ready_low_at_us: now_us + 2000 };
        }
        self.start_was_high = start_high;
        self.home_was_high = home_high;
        // An ASG pulse lasts at least 50 µs (the firmware's pin-change interrupt reads the pin).
        if self.asg_high && now_us >= self.asg_since_us + 50 {
            avr.pins().pc0().set_low();
            self.asg_high = false;
        }
        match self.state {
            DriverState::Starting { op, ready_low_at_us } if now_us >= ready_low_at_us => {
                avr.pins().pd5().set_low();
                avr.pins().pc2().set_low();
                let (total, ms) = match op {
                    Some(op) => (self.op_steps[op as usize], self.move_ms[op as usize]),
                    None => {
                        let rev = self.revolution();
                        let to_index = (rev - self.position % rev) % rev;
                        (to_index, self.move_ms[0] * to_index / self.op_steps[0])
                    }
                };
                let stall = std::mem::take(&mut self.stall_next);
                let us_per_step = (ms * 1000 / total.max(1)).max(1);
                self.stop_at = None;
                self.state = DriverState::Moving { op, t0_us: now_us, us_per_step, total, done: 0, stall };
            }
            DriverState::Moving { op, t0_us, us_per_step, total, ref mut done, stall } => {
                if stop_on && self.stop_at.is_none() {
                    self.stop_at = Some(*done);
                }
                let limit = match self.stop_at {
                    // A stalled motor makes no step, stopped or not.
                    Some(at) if stall => at,
                    Some(at) => (at + DECELERATION_STEPS).min(total),
                    None => total,
                };
                let due = if stall { 0 } else { ((now_us - t0_us) / us_per_step).min(limit) };
                // One ASG pulse per tick at most (the pin goes low again at the next tick).
                if *done < due && !self.asg_high {
                    *done += 1;
                    self.position += 1;
                    avr.pins().pc0().set_high();
                    self.asg_high = true;
                    self.asg_since_us = now_us;
                }
                let finished = *done >= limit && (self.stop_at.is_some() || (!stall && *done >= total));
                if finished && !self.asg_high {
                    let done = *done;
                    avr.pins().pd5().set_high();
                    let rev = self.revolution();
                    if self.position.is_multiple_of(rev) {
                        avr.pins().pc2().set_high();
                    }
                    // The board's time of the stop first: whoever follows this clock reads
                    // the stop's moment before the line that says it happened.
                    say(&format!("T {}", now_us / 1000));
                    match (op, self.stop_at.is_some() && done < total) {
                        (_, true) => say(&format!("STOPPED {} {done} {total}", op.map_or(9, |o| o))),
                        (Some(op), false) => say(&format!("MOVED {op} {done}")),
                        (None, false) => say(&format!("HOMED {done}")),
                    }
                    self.moves_ended += 1;
                    self.state = DriverState::Idle;
                }
            }
            _ => {}
        }
    }
}

/// Runs single instructions until PB1 (the servo output) has completed one high pulse, keeping the
/// driver model going; returns the pulse width in µs and advances `now_us`.
fn measure_servo(avr: &mut AvrTester, driver: &mut Driver, now_us: &mut u64) -> Option<u64> {
    let mut cycles: u64 = 0;
    let mut rise: Option<u64> = None;
    let mut was_high = avr.pins().pb1().is_high();
    // A 50 Hz signal completes a pulse within 25 ms.
    while cycles < 16 * 25_000 {
        cycles += avr.run().as_cycles();
        if cycles % 1024 < 4 {
            driver.tick(avr, *now_us + cycles / 16);
        }
        let high = avr.pins().pb1().is_high();
        match (was_high, high, rise) {
            (false, true, _) => rise = Some(cycles),
            (true, false, Some(r)) => {
                *now_us += cycles / 16;
                return Some((cycles - r) / 16);
            }
            _ => {}
        }
        was_high = high;
    }
    *now_us += cycles / 16;
    None
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("cubeqc-simboard: {e}");
            std::process::exit(2);
        }
    };
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            if tx.send(line.trim().to_string()).is_err() {
                break;
            }
        }
        let _ = tx.send("quit".into());
    });

    let mut avr = AvrTester::atmega328p().with_clock_of_16_mhz().load(&args.elf);
    avr.pins().pd5().set_high(); // the driver is ready
    avr.pins().pd6().set_low();
    avr.pins().pc1().set_low(); // the emergency-stop chain is closed
    avr.pins().pc3().set_low(); // the STOP input is released
    avr.pins().pc2().set_high(); // the stage starts at its index
    let mut pty = match open_pty() {
        Ok(p) => Some(p),
        Err(e) => {
            eprintln!("cubeqc-simboard: {e}");
            std::process::exit(1);
        }
    };
    let mut driver = Driver {
        move_ms: args.move_ms,
        op_steps: args.op_steps,
        start_was_high: false,
        home_was_high: false,
        stall_next: false,
        position: 0,
        asg_high: false,
        asg_since_us: 0,
        stop_at: None,
        state: DriverState::Idle,
        moves_ended: 0,
    };
    let mut lose = Lose::No;
    let mut next_time_report_us = 0;
    let wall0 = Instant::now();
    let mut sim_us: u64 = 0;
    let step_us = 250;
    let mut silent = false;
    let mut last_servo_us: Option<u64> = None;
    let mut led = false;
    let mut next_servo_check_us = 0;
    let mut buf = [0u8; 256];

    loop {
        // Commands.
        while let Ok(cmd) = rx.try_recv() {
            match cmd.as_str() {
                "silent" => silent = true,
                "talk" => silent = false,
                "stall" => driver.stall_next = true,
                // The current move if one is under way, else the next one.
                "lose" => lose = Lose::UntilMoves(driver.moves_ended + 1),
                "alarm" => avr.pins().pd6().set_high(),
                "clear" => avr.pins().pd6().set_low(),
                "chain-open" => avr.pins().pc1().set_high(),
                "chain-close" => avr.pins().pc1().set_low(),
                "stop-press" => avr.pins().pc3().set_high(),
                "stop-release" => avr.pins().pc3().set_low(),
                "unplug" => pty = None,
                "replug" => match open_pty() {
                    Ok(p) => pty = Some(p),
                    Err(e) => eprintln!("cubeqc-simboard: {e}"),
                },
                "quit" => {
                    say("EXIT");
                    return;
                }
                "" => {}
                other => {
                    eprintln!("cubeqc-simboard: unknown command {other:?}");
                    continue;
                }
            }
            if !cmd.is_empty() {
                say(&format!("DONE {cmd}"));
            }
        }
        // Bytes PC → board.
        if let Some(p) = pty.as_mut() {
            match p.master.read(&mut buf) {
                Ok(n) if n > 0 && !silent => avr.uart0().write(&buf[..n]),
                _ => {}
            }
        }
        avr.run_for_us(step_us);
        sim_us += step_us;
        driver.tick(&mut avr, sim_us);
        if avr.pins().pb4().is_high() != led {
            led = !led;
            say(&format!("LED {} {sim_us}", u8::from(led)));
        }
        // The servo: one pulse measured every 200 ms of simulated time (the valve itself needs about
        // that long to turn).
        if sim_us >= next_servo_check_us {
            next_servo_check_us = sim_us + 200_000;
            if let Some(us) = measure_servo(&mut avr, &mut driver, &mut sim_us) {
                if last_servo_us.is_none_or(|l| l.abs_diff(us) > 4) {
                    last_servo_us = Some(us);
                    say(&format!("SERVO {us}"));
                }
            }
        }
        // Bytes board → PC.
        let out: Vec<u8> = avr.uart0().read();
        lose = match lose {
            // The firmware's reply to the move comes a loop later: 50 ms of board time more.
            Lose::UntilMoves(n) if driver.moves_ended >= n => Lose::UntilUs(sim_us + 50_000),
            Lose::UntilUs(t) if sim_us >= t => Lose::No,
            l => l,
        };
        if sim_us >= next_time_report_us {
            next_time_report_us = sim_us + 20_000;
            say(&format!("T {}", sim_us / 1000));
        }
        if !out.is_empty() && !silent && lose == Lose::No {
            if let Some(p) = pty.as_mut() {
                let _ = p.master.write_all(&out);
            }
        }
        // Pace simulated time to `speed` × wall time.
        if args.speed > 0.0 {
            let wall_us = wall0.elapsed().as_secs_f64() * 1e6 * args.speed;
            if (sim_us as f64) > wall_us + 2000.0 {
                std::thread::sleep(Duration::from_micros(((sim_us as f64 - wall_us) / args.speed) as u64));
            }
        }
    }
}
