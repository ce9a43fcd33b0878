//! The station board firmware running in simavr: protocol round trips, START pulse and operation
//! bits, READY handshake and timeouts, servo pulse widths, heartbeat, behaviour on garbage, STOP
//! mid-move, the emergency-stop chain, the move count and homing to the platform index, and the stop
//! latch: set by STOP, the chain and the STOP input, kept across the board's own resets (the
//! watchdog's too), released only by RESET with the chain closed; the chain stopping the driver
//! from its interrupt while the serial port is flooded.
//!
//! The driver's STOP input is active-low: `pd7` low is STOP on.

use avr_tester::AvrTester;

fn load(elf: &str) -> AvrTester {
    assert!(!elf.is_empty(), "firmware not built: avr-gcc missing (run setup.sh)");
    let mut avr = AvrTester::atmega328p().with_clock_of_16_mhz().load(elf);
    avr.pins().pc1().set_low(); // the emergency-stop chain is closed
    avr.pins().pc3().set_low(); // the STOP input is released
    avr
}

/// A board just powered up: latched.
fn avr() -> AvrTester {
    load(env!("CUBEQC_FIRMWARE_ELF"))
}

/// A board whose power-up latch was reset, its greeting and reply read.
fn reset_board() -> AvrTester {
    let mut avr = avr();
    avr.run_for_ms(5);
    send(&mut avr, "99 RESET");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["0 HELLO cubeqc-fw 3.1.0 LATCHED POWERUP", "99 DONE RESET POWERUP"]);
    avr
}

fn framed(body: &str) -> String {
    let x = body.bytes().fold(0u8, |a, b| a ^ b);
    format!("{body}*{x:02X}\n")
}

/// Lines received since the last read, with valid checksums, heartbeats left out.
fn replies(avr: &mut AvrTester) -> Vec<String> {
    let text: String = avr.uart0().read();
    text.lines()
        .filter(|l| !l.is_empty())
        .map(|l| {
            let (body, cs) = l.rsplit_once('*').unwrap_or_else(|| panic!("no checksum: {l:?}"));
            let x = body.bytes().fold(0u8, |a, b| a ^ b);
            assert_eq!(format!("{x:02X}"), cs, "checksum of {l:?}");
            body.to_string()
        })
        .filter(|l| !l.starts_with("0 HB "))
        .collect()
}

fn send(avr: &mut AvrTester, body: &str) {
    avr.uart0().write(framed(body).as_str());
}

#[test]
fn greets_answers_version_and_survives_garbage() {
    let mut avr = avr();
    avr.run_for_ms(10);
    let hello = replies(&mut avr);
    assert_eq!(hello, ["0 HELLO cubeqc-fw 3.1.0 LATCHED POWERUP"]);
    send(&mut avr, "1 VER");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["1 DONE VER cubeqc-fw 3.1.0 3"]);
    avr.uart0().write("2 PING*00\n");
    avr.uart0().write("hello\n");
    avr.run_for_ms(20);
    assert_eq!(replies(&mut avr), ["0 ERR 1 CHECKSUM", "0 ERR 2 SYNTAX no checksum"]);
    let long = "x".repeat(200);
    avr.uart0().write(format!("{long}\n").as_str());
    avr.run_for_ms(40);
    assert_eq!(replies(&mut avr), ["0 ERR 9 OVERFLOW line too long"]);
    send(&mut avr, "3 FLY");
    send(&mut avr, "4 SERVO 200");
    send(&mut avr, "5 PING");
    avr.run_for_ms(20);
    assert_eq!(replies(&mut avr), ["3 ERR 2 UNKNOWN", "4 ERR 5 RANGE angle 0..180", "5 DONE PING"]);
}

#[test]
fn move_pulses_start_with_the_operation_and_waits_for_ready() {
    let mut avr = reset_board();
    avr.pins().pd5().set_high(); // driver READY
    avr.run_for_ms(5);
    replies(&mut avr);
    send(&mut avr, "7 MOVE 1 2000");
    // Run until the command is in and START rises.
    avr.pins().pd2().wait_while_low();
    avr.pins().pd3().assert_high(); // M0 = 1
    avr.pins().pd4().assert_low(); // M1 = 0
    let pulse = avr.pins().pd2().pulse_in();
    assert!((9..=11).contains(&pulse.as_millis()), "START pulse {} ms", pulse.as_millis());
    avr.pins().pd5().set_low(); // the driver is moving
    avr.run_for_ms(300);
    send(&mut avr, "8 MOVE 0");
    avr.run_for_ms(10);
    avr.pins().pd5().set_high(); // move complete
    avr.run_for_ms(10);
    let r = replies(&mut avr);
    assert_eq!(r[0], "7 ACK MOVE");
    assert_eq!(r[1], "8 ERR 3 BUSY");
    let done: Vec<&str> = r[2].split(' ').collect();
    assert_eq!(&done[..4], ["7", "DONE", "MOVE", "1"], "{r:?}");
    let ms: u64 = done[4].parse().unwrap();
    assert!((315..=340).contains(&ms), "move took {ms} ms");
    // No ASG pulse came; one completed move.
    assert_eq!(&done[5..], ["0", "1"], "{r:?}");
}

#[test]
fn move_timeouts_and_alarm_are_reported() {
    let mut avr = reset_board();
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    replies(&mut avr);
    // READY never drops: the driver did not start.
    send(&mut avr, "1 MOVE 0 500");
    avr.run_for_ms(200);
    assert_eq!(replies(&mut avr), ["1 ACK MOVE", "1 ERR 4 TIMEOUT no start"]);
    // READY drops and never comes back.
    send(&mut avr, "2 MOVE 2 500");
    avr.pins().pd2().wait_while_low();
    avr.pins().pd4().assert_high(); // M1 = 1 for operation 2
    avr.pins().pd5().set_low();
    avr.run_for_ms(600);
    // Past its limit the board puts STOP on the driver's input …
    avr.pins().pd7().assert_low();
    avr.run_for_ms(500);
    // … and, READY never coming back, reports the move as not confirmed stopped.
    assert_eq!(replies(&mut avr), ["2 ACK MOVE", "2 ERR 4 TIMEOUT 0 NOREADY"]);
    // The driver is still busy for the firmware until READY is back.
    send(&mut avr, "5 MOVE 0");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["5 ERR 3 BUSY"]);
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    avr.pins().pd5().set_low();
    // Not ready, and alarm.
    send(&mut avr, "3 MOVE 0");
    avr.run_for_ms(10);
    avr.pins().pd6().set_high();
    send(&mut avr, "4 MOVE 0");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["3 ERR 7 NOTREADY", "4 ERR 6 ALARM"]);
}

fn servo_pulse_us(avr: &mut AvrTester) -> u64 {
    avr.pins().pb1().wait_while_high();
    avr.pins().pb1().wait_while_low();
    avr.pins().pb1().pulse_in().as_micros()
}

#[test]
fn servo_pulse_widths_follow_the_angle() {
    let mut avr = reset_board();
    avr.run_for_ms(5);
    replies(&mut avr);
    for (angle, us) in [(0u32, 500u64), (90, 1500), (180, 2500)] {
        send(&mut avr, &format!("9 SERVO {angle}"));
        avr.run_for_ms(45);
        let got = servo_pulse_us(&mut avr);
        assert!(got.abs_diff(us) <= 5, "{angle}°: {got} µs, expected {us}");
        assert_eq!(replies(&mut avr), [format!("9 DONE SERVO {angle}")]);
    }
    let period = {
        avr.pins().pb1().wait_while_low();
        let high = avr.pins().pb1().pulse_in();
        let low = avr.pins().pb1().pulse_in();
        (high + low).as_micros()
    };
    assert!(period.abs_diff(20_000) <= 20, "servo period {period} µs");
}

#[test]
fn heartbeat_every_second_and_inputs() {
    let mut avr = avr();
    avr.pins().pd5().set_high();
    avr.run_for_ms(1100);
    let text: String = avr.uart0().read();
    // Every 250 ms: uptime, state, completed moves, the stop chain, the latch.
    let beats = |text: &str, tail: &str| text.lines().filter(|l| l.starts_with("0 HB ") && l.contains(tail)).count();
    assert_eq!(beats(&text, " IDLE 0 CLOSED LATCHED*"), 4, "{text}");
    send(&mut avr, "5 IN");
    avr.run_for_ms(20);
    assert_eq!(
        replies(&mut avr),
        ["5 DONE IN READY=1 ALARM=0 SERVO=90 MOVES=0 CHAIN=CLOSED INDEX=0 STEPS=0 STOPIN=0 LATCH=POWERUP IDLE"]
    );
    send(&mut avr, "6 RESET");
    avr.run_for_ms(600);
    let text: String = avr.uart0().read();
    assert_eq!(beats(&text, " IDLE 0 CLOSED RELEASED*"), 2, "{text}");
}

/// Starts `MOVE op` and lets the driver begin: READY low, `steps` ASG pulses.
fn start_move(avr: &mut AvrTester, seq: u32, op: u8, steps: u32) {
    send(avr, &format!("{seq} MOVE {op} 3000"));
    avr.pins().pd2().wait_while_low();
    avr.pins().pd7().assert_high(); // STOP is off while the driver moves
    avr.run_for_ms(12);
    avr.pins().pd5().set_low();
    avr.run_for_ms(2);
    asg_pulses(avr, steps);
}

fn asg_pulses(avr: &mut AvrTester, steps: u32) {
    for _ in 0..steps {
        avr.pins().pc0().set_high();
        avr.run_for_us(200);
        avr.pins().pc0().set_low();
        avr.run_for_us(200);
    }
}

fn ready_board() -> AvrTester {
    let mut avr = reset_board();
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    replies(&mut avr);
    avr
}

#[test]
fn stop_mid_move_puts_stop_on_the_driver_and_confirms_once_it_has_stopped() {
    let mut avr = ready_board();
    start_move(&mut avr, 3, 0, 40);
    send(&mut avr, "4 STOP");
    avr.run_for_ms(5);
    avr.pins().pd7().assert_low();
    avr.pins().pd2().assert_low();
    // The driver decelerates: a few more steps, then READY.
    asg_pulses(&mut avr, 6);
    assert_eq!(replies(&mut avr), ["3 ACK MOVE"], "no confirmation before READY");
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["3 ERR 8 STOPPED 46", "4 DONE STOP 46 STOPPED"]);
    // A stopped move is not a completed one.
    send(&mut avr, "5 IN");
    avr.run_for_ms(20);
    assert!(replies(&mut avr)[0].contains("MOVES=0 "), "a stopped move counted");
    // STOP while idle is confirmed at once (the driver is READY) and keeps STOP on.
    send(&mut avr, "6 STOP");
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["6 DONE STOP 0 IDLE"]);
    avr.pins().pd7().assert_low();
}

#[test]
fn stop_while_idle_is_confirmed_by_the_ready_pin_not_by_bookkeeping() {
    let mut avr = ready_board();
    // The driver turns without the board having started it (a move the board lost track of):
    // READY is low, and STOP waits for it.
    avr.pins().pd5().set_low();
    send(&mut avr, "1 STOP");
    avr.run_for_ms(50);
    assert_eq!(replies(&mut avr), Vec::<String>::new(), "confirmed while READY was low");
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["1 DONE STOP 0 IDLE"]);
    // READY never back: not confirmed.
    avr.pins().pd5().set_low();
    send(&mut avr, "2 STOP");
    avr.run_for_ms(600);
    assert_eq!(replies(&mut avr), ["2 ERR 11 NOTSTOPPED no READY after STOP"]);
}

#[test]
fn stop_without_ready_is_not_confirmed() {
    let mut avr = ready_board();
    start_move(&mut avr, 3, 1, 10);
    send(&mut avr, "4 STOP");
    avr.run_for_ms(600);
    let r = replies(&mut avr);
    assert!(r.contains(&"4 ERR 11 NOTSTOPPED no READY after STOP".to_string()), "{r:?}");
}

#[test]
fn the_stop_chain_stops_a_move_at_once_and_refuses_moves_while_open() {
    let mut avr = ready_board();
    start_move(&mut avr, 1, 0, 20);
    avr.pins().pc1().set_high(); // the emergency-stop chain opens
    avr.run_for_ms(2);
    avr.pins().pd7().assert_low();
    asg_pulses(&mut avr, 3);
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["1 ACK MOVE", "0 ESTOP OPEN", "1 ERR 12 ESTOP 23"]);
    send(&mut avr, "2 MOVE 0");
    send(&mut avr, "3 HOME");
    send(&mut avr, "4 SERVO 10");
    avr.run_for_ms(20);
    assert_eq!(
        replies(&mut avr),
        ["2 ERR 12 ESTOP chain open", "3 ERR 12 ESTOP chain open", "4 ERR 12 ESTOP chain open"]
    );
    avr.pins().pd2().assert_low();
    avr.pins().pc1().set_low();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["0 ESTOP CLOSED"]);
    // Closed again, the latch still holds: nothing moves until RESET.
    send(&mut avr, "6 MOVE 0");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["6 ERR 13 LATCHED"]);
    send(&mut avr, "7 RESET");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["7 DONE RESET CHAIN"]);
    start_move(&mut avr, 5, 0, 0);
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    let r = replies(&mut avr);
    assert!(r[1].starts_with("5 DONE MOVE 0 ") && r[1].ends_with(" 0 1"), "{r:?}");
}

#[test]
fn the_stop_chain_opening_while_idle_is_reported_and_keeps_stop_on() {
    let mut avr = ready_board();
    avr.pins().pc1().set_high();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["0 ESTOP OPEN"]);
    avr.pins().pd7().assert_low();
    send(&mut avr, "1 IN");
    avr.run_for_ms(20);
    assert!(replies(&mut avr)[0].contains("CHAIN=OPEN"));
}

#[test]
fn moves_are_counted_and_homing_ends_at_the_index() {
    let mut avr = ready_board();
    for seq in 1..=2 {
        start_move(&mut avr, seq, 1, 5);
        avr.pins().pd5().set_high();
        avr.run_for_ms(5);
    }
    let r = replies(&mut avr);
    assert!(r[3].starts_with("2 DONE MOVE 1 ") && r[3].ends_with(" 5 2"), "{r:?}");
    // HOME pulses the driver's HOME input; the driver seeks the sensor.
    send(&mut avr, "3 HOME 5000");
    avr.pins().pb0().wait_while_low();
    avr.run_for_ms(12);
    avr.pins().pb0().assert_low();
    avr.pins().pd5().set_low();
    asg_pulses(&mut avr, 17);
    avr.pins().pc2().set_high(); // platform 1 at the load position
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    let r = replies(&mut avr);
    assert_eq!(r[0], "3 ACK HOME");
    assert!(r[1].starts_with("3 DONE HOME 0 ") && r[1].ends_with(" 17 3"), "{r:?}");
    // Homing that ends off the index is refused.
    avr.pins().pc2().set_low();
    send(&mut avr, "4 HOME 5000");
    avr.pins().pb0().wait_while_low();
    avr.run_for_ms(12);
    avr.pins().pd5().set_low();
    avr.run_for_ms(5);
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["4 ACK HOME", "4 ERR 10 NOINDEX 0"]);
}

#[test]
fn a_stop_between_the_pcs_latch_check_and_its_move_leaves_the_stage_still() {
    let mut avr = ready_board();
    // The PC checked its own latch, then a stop was pressed: STOP reaches the idle board first,
    // the MOVE after it.
    send(&mut avr, "1 STOP");
    send(&mut avr, "2 MOVE 0 3000");
    avr.run_for_ms(30);
    assert_eq!(replies(&mut avr), ["1 DONE STOP 0 IDLE", "2 ERR 13 LATCHED"]);
    avr.pins().pd2().assert_low();
    avr.pins().pd7().assert_low();
}

#[test]
fn move_home_and_servo_answer_latched_until_reset() {
    let mut avr = avr();
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    replies(&mut avr);
    for (seq, cmd) in [(1, "MOVE 0"), (2, "HOME"), (3, "SERVO 10")] {
        send(&mut avr, &format!("{seq} {cmd}"));
    }
    avr.run_for_ms(30);
    assert_eq!(replies(&mut avr), ["1 ERR 13 LATCHED", "2 ERR 13 LATCHED", "3 ERR 13 LATCHED"]);
    avr.pins().pd2().assert_low();
    avr.pins().pb0().assert_low();
    avr.pins().pd7().assert_low();
    // RESET moves nothing: STOP stays on the driver until a MOVE releases it.
    send(&mut avr, "4 RESET");
    avr.run_for_ms(20);
    assert_eq!(replies(&mut avr), ["4 DONE RESET POWERUP"]);
    avr.pins().pd2().assert_low();
    avr.pins().pd7().assert_low();
    send(&mut avr, "5 SERVO 10");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["5 DONE SERVO 10"]);
    // A STOP command latches again.
    send(&mut avr, "6 STOP");
    send(&mut avr, "7 SERVO 20");
    avr.run_for_ms(20);
    assert_eq!(replies(&mut avr), ["6 DONE STOP 0 IDLE", "7 ERR 13 LATCHED"]);
    send(&mut avr, "8 RESET");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["8 DONE RESET COMMAND"]);
}

#[test]
fn reset_is_refused_while_the_chain_is_open_or_the_stop_input_pressed() {
    let mut avr = avr();
    avr.run_for_ms(5);
    replies(&mut avr);
    avr.pins().pc1().set_high();
    avr.run_for_ms(2);
    send(&mut avr, "1 RESET");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["0 ESTOP OPEN", "1 ERR 12 ESTOP chain open"]);
    avr.pins().pc1().set_low();
    avr.pins().pc3().set_high(); // the STOP button pressed
    avr.run_for_ms(2);
    send(&mut avr, "2 RESET");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["0 ESTOP CLOSED", "0 STOPIN PRESSED", "2 ERR 14 STOPIN stop input pressed"]);
    avr.pins().pc3().set_low();
    avr.run_for_ms(2);
    send(&mut avr, "3 RESET");
    send(&mut avr, "4 MOVE 0");
    avr.run_for_ms(10);
    // The latch records the first cause after power-up: the chain.
    let r = replies(&mut avr);
    assert_eq!(r[..2], ["0 STOPIN RELEASED", "3 DONE RESET CHAIN"], "{r:?}");
}

#[test]
fn a_watchdog_reset_comes_up_latched() {
    let mut avr = load(env!("CUBEQC_FIRMWARE_TEST_ELF"));
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    send(&mut avr, "1 RESET");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["0 HELLO cubeqc-fw 3.1.0 LATCHED POWERUP", "1 DONE RESET POWERUP"]);
    // The main loop hangs: no heartbeat, no reply, until the watchdog resets the board. (The
    // simulator's clock jumps at that reset, so the wait is counted in rounds, not milliseconds.)
    send(&mut avr, "2 HANG");
    let mut seen = Vec::new();
    for _ in 0..100 {
        avr.run_for_ms(10);
        seen.extend(replies(&mut avr));
        if !seen.is_empty() {
            break;
        }
    }
    assert_eq!(seen, ["0 HELLO cubeqc-fw 3.1.0 LATCHED WATCHDOG"]);
    avr.pins().pd7().assert_low();
    send(&mut avr, "3 MOVE 0");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["3 ERR 13 LATCHED"]);
}

#[test]
fn the_chain_stops_the_driver_within_a_millisecond_while_the_port_is_flooded() {
    let mut avr = ready_board();
    start_move(&mut avr, 1, 0, 5);
    // A stream of 100 IN requests: the board's loop is busy with them and its transmit buffer full.
    let flood: String = (0..100).map(|i| framed(&format!("{} IN", 100 + i))).collect();
    avr.uart0().write(flood.as_str());
    avr.run_for_ms(40);
    avr.pins().pd7().assert_high(); // still moving
    avr.pins().pc1().set_high(); // the chain opens
    avr.run_for_us(1000);
    avr.pins().pd7().assert_low();
    avr.pins().pd2().assert_low();
    // The move ends with the chain's cause once the driver is READY again, among the replies.
    avr.pins().pd5().set_high();
    avr.run_for_ms(2000);
    let r = replies(&mut avr);
    assert!(r.iter().any(|l| l == "1 ERR 12 ESTOP 5"), "{r:?}");
    assert!(r.iter().filter(|l| l.contains(" DONE IN ")).count() > 5, "{r:?}");
}

#[test]
fn the_indicator_led_switches_on_d12_even_while_latched_and_refuses_other_values() {
    // Just powered up: latched, and a light is no motion.
    let mut avr = avr();
    avr.run_for_ms(5);
    let _ = replies(&mut avr);
    assert!(avr.pins().pb4().is_low());
    send(&mut avr, "7 LED 1");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["7 DONE LED 1"]);
    assert!(avr.pins().pb4().is_high());
    send(&mut avr, "8 LED 2");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["8 ERR 5 RANGE 0|1"]);
    assert!(avr.pins().pb4().is_high(), "a refused value changes nothing");
    send(&mut avr, "9 LED 0");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["9 DONE LED 0"]);
    assert!(avr.pins().pb4().is_low());
}
