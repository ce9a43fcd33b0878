//! The simulated station board: the real firmware (`assets/firmware/cubeqc_fw.c`) running in simavr,
//! bridged to the master end of a pseudo-terminal pair, with a model of the stepping-motor driver and
//! of the sorting servo on its pins.
//!
//! The PC side opens the slave end (printed on stdout) with `serialport`, exactly as it would open a
//! USB Arduino. Simulated time is the AVR's own clock; it is paced to `--speed` times wall time.
//!
//! stdout, one line each:  `PTY <path>` (again after `replug`), `START <op>`, `MOVED <op> <sim_ms>`,
//! `SERVO <pulse_us>` (when the measured pulse width changes), `EXIT`.
//! stdin commands (fault injection): `silent` / `talk` (stop / resume forwarding bytes: a hung
//! board), `stall` (the next move never finishes: READY stays low), `alarm` / `clear` (driver
//! ALARM input), `unplug` (close the pty: the cable is pulled), `replug` (a new pty), `quit`.
//!
//! Driver model: START rising edge → operation read from M0/M1 → READY low 2 ms later → READY high
//! after the operation's move time.

use avr_tester::AvrTester;
use serialport::{SerialPort, TTYPort};
use std::io::{BufRead, Read, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};

struct Args {
    elf: String,
    speed: f64,
    move_ms: [u64; 4],
}

fn parse_args() -> Result<Args, String> {
    let mut args = Args { elf: env!("CUBEQC_FIRMWARE_ELF").to_string(), speed: 1.0, move_ms: [1000, 600, 1000, 1000] };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--elf" => args.elf = value()?,
            "--speed" => args.speed = value()?.parse().map_err(|e| format!("--speed: {e}"))?,
            "--move-ms" => {
                let v = value()?;
                for (i, part) in v.split(',').enumerate().take(4) {
                    args.move_ms[i] = part.trim().parse().map_err(|e| format!("--move-ms {v:?}: {e}"))?;
                }
            }
            "-h" | "--help" => {
                println!("cubeqc-simboard [--elf FIRMWARE.elf] [--speed F] [--move-ms OP0,OP1,OP2,OP3]");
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

/// The motor driver: START rising edge → operation from M0/M1 → READY low 2 ms later → READY
/// high after the operation's move time (for a stalled move never: the driver gives up after 5 s
/// without having moved).
struct Driver {
    move_ms: [u64; 4],
    start_was_high: bool,
    stall_next: bool,
    state: DriverState,
}

enum DriverState {
    Idle,
    Starting { op: u8, ready_low_at_us: u64 },
    Moving { op: u8, done_at_us: u64, stalled: bool },
}

impl Driver {
    /// Looks at the pins at simulated time `now_us`.
    fn tick(&mut self, avr: &mut AvrTester, now_us: u64) {
        let start_high = avr.pins().pd2().is_high();
        if start_high && !self.start_was_high && matches!(self.state, DriverState::Idle) && avr.pins().pd6().is_low() {
            let op = u8::from(avr.pins().pd3().is_high()) | (u8::from(avr.pins().pd4().is_high()) << 1);
            say(&format!("START {op}"));
            self.state = DriverState::Starting { op, ready_low_at_us: now_us + 2000 };
        }
        self.start_was_high = start_high;
        match self.state {
            DriverState::Starting { op, ready_low_at_us } if now_us >= ready_low_at_us => {
                avr.pins().pd5().set_low();
                let stalled = std::mem::take(&mut self.stall_next);
                let ms = if stalled { 5000 } else { self.move_ms[op as usize] };
                self.state = DriverState::Moving { op, done_at_us: now_us + ms * 1000, stalled };
            }
            DriverState::Moving { op, done_at_us, stalled } if now_us >= done_at_us => {
                avr.pins().pd5().set_high();
                if stalled {
                    say(&format!("STALLED {op}"));
                } else {
                    say(&format!("MOVED {op} {}", self.move_ms[op as usize]));
                }
                self.state = DriverState::Idle;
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
    let mut pty = match open_pty() {
        Ok(p) => Some(p),
        Err(e) => {
            eprintln!("cubeqc-simboard: {e}");
            std::process::exit(1);
        }
    };
    let mut driver =
        Driver { move_ms: args.move_ms, start_was_high: false, stall_next: false, state: DriverState::Idle };
    let wall0 = Instant::now();
    let mut sim_us: u64 = 0;
    let step_us = 250;
    let mut silent = false;
    let mut last_servo_us: Option<u64> = None;
    let mut next_servo_check_us = 0;
    let mut buf = [0u8; 256];

    loop {
        // Commands.
        while let Ok(cmd) = rx.try_recv() {
            match cmd.as_str() {
                "silent" => silent = true,
                "talk" => silent = false,
                "stall" => driver.stall_next = true,
                "alarm" => avr.pins().pd6().set_high(),
                "clear" => avr.pins().pd6().set_low(),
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
                other => eprintln!("cubeqc-simboard: unknown command {other:?}"),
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
        if !out.is_empty() && !silent {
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
