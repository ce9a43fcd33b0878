//! The station board firmware running in simavr: protocol round trips, START pulse and operation
//! bits, READY handshake and timeouts, servo pulse widths, heartbeat, behaviour on garbage.

use avr_tester::AvrTester;

fn avr() -> AvrTester {
    let elf = env!("CUBEQC_FIRMWARE_ELF");
    assert!(!elf.is_empty(), "firmware not built: avr-gcc missing (run setup.sh)");
    AvrTester::atmega328p().with_clock_of_16_mhz().load(elf)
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
    assert_eq!(hello, ["0 HELLO cubeqc-fw 1.0.0"]);
    send(&mut avr, "1 VER");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["1 DONE VER cubeqc-fw 1.0.0 1"]);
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
    assert_eq!(replies(&mut avr), ["2 ACK MOVE", "2 ERR 4 TIMEOUT"]);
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
    avr.run_for_ms(2100);
    let text: String = avr.uart0().read();
    assert_eq!(text.lines().filter(|l| l.starts_with("0 HB ") && l.contains(" IDLE*")).count(), 2, "{text}");
    send(&mut avr, "5 IN");
    avr.run_for_ms(10);
    assert_eq!(replies(&mut avr), ["5 DONE IN READY=1 ALARM=0 SERVO=90 IDLE"]);
}
