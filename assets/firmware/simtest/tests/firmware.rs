//! The station board firmware running in simavr: protocol round trips, START pulse and operation
//! bits, READY handshake and timeouts, servo pulse widths, heartbeat, behaviour on garbage, STOP
//! mid-move, the emergency-stop chain, the move count and homing to the platform index.

use avr_tester::AvrTester;

fn avr() -> AvrTester {
    let elf = env!("CUBEQC_FIRMWARE_ELF");
    assert!(!elf.is_empty(), "firmware not built: avr-gcc missing (run setup.sh)");
    let mut avr = AvrTester::atmega328p().with_clock_of_16_mhz().load(elf);
    avr.pins().pc1().set_low(); // the emergency-stop chain is closed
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
    assert_eq!(hello, ["0 HELLO cubeqc-fw 2.0.0"]);
    send(&mut avr, "1 VER");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["1 DONE VER cubeqc-fw 2.0.0 2"]);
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
    let mut avr = avr();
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
    let mut avr = avr();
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
    avr.pins().pd7().assert_high();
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
    let mut avr = avr();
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
    // Every 250 ms: uptime, state, completed moves, the stop chain.
    assert_eq!(text.lines().filter(|l| l.starts_with("0 HB ") && l.contains(" IDLE 0 CLOSED*")).count(), 4, "{text}");
    send(&mut avr, "5 IN");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["5 DONE IN READY=1 ALARM=0 SERVO=90 MOVES=0 CHAIN=CLOSED INDEX=0 STEPS=0 IDLE"]);
}

/// Starts `MOVE op` and lets the driver begin: READY low, `steps` ASG pulses.
fn start_move(avr: &mut AvrTester, seq: u32, op: u8, steps: u32) {
    send(avr, &format!("{seq} MOVE {op} 3000"));
    avr.pins().pd2().wait_while_low();
    avr.pins().pd7().assert_low(); // STOP is off while the driver moves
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
    let mut avr = avr();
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
    avr.pins().pd7().assert_high();
    avr.pins().pd2().assert_low();
    // The driver decelerates: a few more steps, then READY.
    asg_pulses(&mut avr, 6);
    assert_eq!(replies(&mut avr), ["3 ACK MOVE"], "no confirmation before READY");
    avr.pins().pd5().set_high();
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["3 ERR 8 STOPPED 46", "4 DONE STOP 46 STOPPED"]);
    // A stopped move is not a completed one.
    send(&mut avr, "5 IN");
    avr.run_for_ms(10);
    assert!(replies(&mut avr)[0].contains("MOVES=0 "), "a stopped move counted");
    // STOP while idle is confirmed at once and keeps STOP on.
    send(&mut avr, "6 STOP");
    avr.run_for_ms(5);
    assert_eq!(replies(&mut avr), ["6 DONE STOP 0 IDLE"]);
    avr.pins().pd7().assert_high();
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
    avr.pins().pd7().assert_high();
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
    // Closed again: a move is taken, STOP released.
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
    avr.pins().pd7().assert_high();
    send(&mut avr, "1 IN");
    avr.run_for_ms(10);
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
