/*
 * cubeqc station board firmware for the Arduino Uno (ATmega328P, 16 MHz), plain C on avr-libc.
 *
 * Drives the stepping-motor driver (START pulse with the stored operation selected on M0/M1, waits
 * for READY; STOP to its stop input; HOME to its return-to-home operation), counts the driver's
 * ASG position pulses and its completed moves, watches the emergency-stop chain and the platform
 * index sensor, drives the sorting servo (50 Hz PWM on OC1A), and speaks protocol version 3 with
 * the PC over the USB serial port at 115200 baud. See README.md beside this file for the protocol,
 * the pins and the wiring of the stop chain.
 *
 * The stop latches. A STOP command, the stop chain opening or the STOP input being pressed puts
 * STOP on the driver (from the pin-change interrupt for the two inputs, whatever the main loop is
 * doing) and sets the latch; while it is set MOVE, HOME and SERVO answer ERR 13 LATCHED. Only RESET
 * releases it, and only while the chain is closed and the STOP input released. The board comes up
 * latched after every reset of its own (power, a port open, the watchdog). Serial transmit goes by
 * interrupt from a ring buffer, so the main loop never waits on a byte; the watchdog resets a hung
 * loop, and a board held in reset or dead leaves STOP on (the STOP output is active-low).
 */
#include <avr/wdt.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define FW_NAME "cubeqc-fw"
#define FW_VERSION "3.1.0"
#define PROTOCOL_VERSION 3

#define BAUD_UBRR 16 /* 115200 baud with U2X at 16 MHz */
#define LINE_MAX 64
#define RX_SIZE 128
#define TX_SIZE 256 /* a power of two */
/* A command is taken only while this much of the transmit buffer is free: room for its reply and
 * for the lines of a move ending in the same loop. */
#define TX_ROOM_FOR_COMMAND 160

/* Port D pins. */
#define PIN_START PD2 /* out: START to the driver through the 5 V -> 24 V level shifter */
#define PIN_M0 PD3    /* out: operation select bit 0 */
#define PIN_M1 PD4    /* out: operation select bit 1 */
#define PIN_READY PD5 /* in: driver READY (high when ready) */
#define PIN_ALARM PD6 /* in: driver ALARM (high on alarm) */
#define PIN_STOP PD7  /* out: STOP to the driver, active-low (low or unpowered: decelerate and stop) */
#define PIN_HOME PB0  /* out: HOME to the driver (a pulse starts its return to the home sensor) */
#define PIN_LED PB4   /* out: indicator LED in the cameras' view, D12 (`cubeqc cameras latency`) */
/* Port C pins (A0..A2). */
#define PIN_ASG PC0   /* in: the driver's ASG position pulse output, one pulse per step */
#define PIN_CHAIN PC1 /* in: emergency-stop chain, LOW while closed (pulled up: a broken wire is open) */
#define PIN_INDEX PC2 /* in: platform-index sensor, HIGH while platform 1 stands at the load position */
#define PIN_STOPIN PC3 /* in: the stop button (NC to ground), LOW while released (pulled up: a broken wire stops) */

#define START_PULSE_MS 10
#define MOVE_START_MS 100 /* READY must drop within this after the START pulse */
#define DEFAULT_MOVE_TIMEOUT_MS 3000
#define HEARTBEAT_MS 250
#define STOP_CONFIRM_MS 500 /* READY must be back this long after STOP, or the stop is not confirmed */

/* What the PC waits for. STOPPING: STOP is on the driver's input, READY not back yet. */
enum state { IDLE, PULSING, WAIT_BUSY, MOVING, STOPPING };
/* Why a move was stopped. */
enum stop_cause { BY_NONE, BY_COMMAND, BY_CHAIN, BY_TIMEOUT };

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail, rx_overflow;
static volatile uint32_t ms_ticks;

static enum state state = IDLE;
static uint32_t state_since, move_timeout_ms, move_started;
static uint16_t move_seq;
static uint8_t move_op;
static uint8_t move_is_home;
static uint8_t servo_angle = 90;
/* ASG pulses since the last START (written by the pin-change interrupt). */
static volatile uint16_t asg_steps;
static volatile uint8_t asg_was_high;
/* Completed moves: READY back after a START or HOME with no STOP during the move, whether or not
 * the PC was still waiting for it. */
static uint32_t moves_done;
/* The driver is in a move we started (READY dropped or about to drop). */
static uint8_t drv_moving;
static enum stop_cause stop_cause = BY_NONE;
/* A STOP command waiting for READY: its sequence number and when it came. */
static uint16_t stop_seq;
static uint8_t stop_pending;
static uint32_t stop_since;
static uint8_t chain_was_open;
/* The stop latch and why it was set (written by the pin-change interrupt too). */
enum latch_cause { LATCH_NONE, LATCH_POWERUP, LATCH_COMMAND, LATCH_CHAIN, LATCH_STOPIN, LATCH_WATCHDOG };
static volatile uint8_t latched = 1;
static volatile uint8_t latch_cause = LATCH_POWERUP;
/* The interrupt saw the chain open or the STOP input pressed: the main loop reports it. */
static volatile uint8_t input_stop_seen;
static uint8_t stopin_was_pressed;

static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;
static uint16_t tx_dropped;

ISR(USART_RX_vect) {
  uint8_t c = UDR0;
  uint8_t next = (uint8_t)((rx_head + 1) % RX_SIZE);
  if (next == rx_tail) {
    rx_overflow = 1;
    return;
  }
  rx_buf[rx_head] = c;
  rx_head = next;
}

ISR(TIMER0_COMPA_vect) { ms_ticks++; }

/* STOP on the driver's input (active-low), START and HOME low: safe from any context. */
static inline void stop_outputs(void) {
  PORTD &= (uint8_t)~(_BV(PIN_START) | _BV(PIN_STOP));
  PORTB &= (uint8_t)~_BV(PIN_HOME);
}

ISR(PCINT1_vect) {
  uint8_t pins = PINC;
  uint8_t high = (pins & _BV(PIN_ASG)) != 0;
  if (high && !asg_was_high) asg_steps++;
  asg_was_high = high;
  /* The chain opened or the STOP input was pressed: the driver stops now, not at the next loop. */
  if (pins & (_BV(PIN_CHAIN) | _BV(PIN_STOPIN))) {
    stop_outputs();
    if (!latched || latch_cause == LATCH_POWERUP) latch_cause = (pins & _BV(PIN_CHAIN)) ? LATCH_CHAIN : LATCH_STOPIN;
    latched = 1;
    input_stop_seen = 1;
  }
}

/* Transmit by interrupt: one byte from the ring buffer each time the data register empties. */
ISR(USART_UDRE_vect) {
  if (tx_head == tx_tail) {
    UCSR0B &= (uint8_t)~_BV(UDRIE0);
    return;
  }
  UDR0 = tx_buf[tx_tail];
  tx_tail = (uint8_t)((tx_tail + 1) & (TX_SIZE - 1));
}

static uint16_t steps_now(void) {
  uint16_t n;
  uint8_t s = SREG;
  cli();
  n = asg_steps;
  SREG = s;
  return n;
}

static uint32_t millis(void) {
  uint32_t m;
  uint8_t s = SREG;
  cli();
  m = ms_ticks;
  SREG = s;
  return m;
}

/* Bytes free in the transmit buffer. */
static uint16_t tx_free(void) {
  uint8_t s = SREG;
  cli();
  uint16_t used = (uint8_t)(tx_head - tx_tail) & (TX_SIZE - 1);
  SREG = s;
  return (uint16_t)(TX_SIZE - 1 - used);
}

static int uart_get(void) {
  if (rx_head == rx_tail) return -1;
  uint8_t c = rx_buf[rx_tail];
  rx_tail = (uint8_t)((rx_tail + 1) % RX_SIZE);
  return c;
}

static uint8_t checksum(const char *s, uint8_t n) {
  uint8_t x = 0;
  for (uint8_t i = 0; i < n; i++) x ^= (uint8_t)s[i];
  return x;
}

static void tx_push(uint8_t c) {
  tx_buf[tx_head] = c;
  tx_head = (uint8_t)((tx_head + 1) & (TX_SIZE - 1));
}

/* Queues "<body>*XX\n" for the transmit interrupt; never waits. A line that does not fit whole is
 * dropped and counted (the commands are taken only with room for their replies, so this is a
 * heartbeat at most). */
static void send_line(const char *body) {
  static const char hex[] = "0123456789ABCDEF";
  uint8_t n = (uint8_t)strlen(body);
  if (tx_free() < (uint16_t)n + 4) {
    tx_dropped++;
    return;
  }
  uint8_t x = checksum(body, n);
  uint8_t s = SREG;
  cli();
  for (uint8_t i = 0; i < n; i++) tx_push((uint8_t)body[i]);
  tx_push('*');
  tx_push((uint8_t)hex[x >> 4]);
  tx_push((uint8_t)hex[x & 15]);
  tx_push('\n');
  UCSR0B |= _BV(UDRIE0);
  SREG = s;
}

static void reply(uint16_t seq, const char *kind, const char *text) {
  char out[LINE_MAX + 16];
  snprintf(out, sizeof out, "%u %s %s", seq, kind, text);
  send_line(out);
}

static void error(uint16_t seq, uint8_t code, const char *text) {
  char out[LINE_MAX];
  snprintf(out, sizeof out, "%u %s", code, text);
  reply(seq, "ERR", out);
}

static uint8_t ready(void) { return (PIND & _BV(PIN_READY)) != 0; }
static uint8_t alarm(void) { return (PIND & _BV(PIN_ALARM)) != 0; }
static uint8_t chain_open(void) { return (PINC & _BV(PIN_CHAIN)) != 0; }
static uint8_t stopin_pressed(void) { return (PINC & _BV(PIN_STOPIN)) != 0; }
static uint8_t at_index(void) { return (PINC & _BV(PIN_INDEX)) != 0; }

/* STOP on the driver's input, START and HOME low. */
static void driver_stop(enum stop_cause why) {
  stop_outputs();
  if (drv_moving && stop_cause == BY_NONE) stop_cause = why;
}

/* Sets the latch (a STOP command; the inputs set it in their interrupt). */
static void latch(uint8_t why) {
  uint8_t s = SREG;
  cli();
  if (!latched || latch_cause == LATCH_POWERUP) latch_cause = why;
  latched = 1;
  SREG = s;
}

static const char *latch_name(void) {
  switch (latch_cause) {
    case LATCH_POWERUP: return "POWERUP";
    case LATCH_COMMAND: return "COMMAND";
    case LATCH_CHAIN: return "CHAIN";
    case LATCH_STOPIN: return "STOPIN";
    case LATCH_WATCHDOG: return "WATCHDOG";
    default: return "NONE";
  }
}

static void servo_set(uint8_t angle) {
  servo_angle = angle;
  /* 0.5 us ticks: 500 us at 0 deg to 2500 us at 180 deg. */
  OCR1A = (uint16_t)(1000 + (uint32_t)angle * 4000 / 180);
}

static const char *state_name(void) {
  switch (state) {
    case IDLE: return "IDLE";
    case PULSING: return "PULSE";
    case WAIT_BUSY: return "START";
    case STOPPING: return "STOPPING";
    default: return "MOVING";
  }
}

static void handle(char *line) {
  char *star = strrchr(line, '*');
  if (!star || strlen(star) != 3) {
    error(0, 2, "SYNTAX no checksum");
    return;
  }
  uint8_t want = (uint8_t)strtoul(star + 1, NULL, 16);
  if (checksum(line, (uint8_t)(star - line)) != want) {
    error(0, 1, "CHECKSUM");
    return;
  }
  *star = 0;
  char *save = NULL;
  char *seq_s = strtok_r(line, " ", &save);
  char *cmd = strtok_r(NULL, " ", &save);
  char *arg1 = strtok_r(NULL, " ", &save);
  char *arg2 = strtok_r(NULL, " ", &save);
  if (!seq_s || !cmd) {
    error(0, 2, "SYNTAX");
    return;
  }
  uint16_t seq = (uint16_t)strtoul(seq_s, NULL, 10);
  char text[40];
  if (!strcmp(cmd, "VER")) {
    snprintf(text, sizeof text, "VER %s %s %u", FW_NAME, FW_VERSION, PROTOCOL_VERSION);
    reply(seq, "DONE", text);
  } else if (!strcmp(cmd, "PING")) {
    reply(seq, "DONE", "PING");
  } else if (!strcmp(cmd, "IN")) {
    char in[128];
    snprintf(in, sizeof in,
             "%u DONE IN READY=%u ALARM=%u SERVO=%u MOVES=%lu CHAIN=%s INDEX=%u STEPS=%u STOPIN=%u LATCH=%s %s", seq,
             ready(), alarm(), servo_angle, (unsigned long)moves_done, chain_open() ? "OPEN" : "CLOSED", at_index(),
             steps_now(), stopin_pressed(), latched ? latch_name() : "NONE", state_name());
    send_line(in);
  } else if (!strcmp(cmd, "LED")) {
    /* A light, not a motion: allowed while latched. */
    long on = arg1 ? strtol(arg1, NULL, 10) : -1;
    if (on != 0 && on != 1) {
      error(seq, 5, "RANGE 0|1");
      return;
    }
    if (on)
      PORTB |= _BV(PIN_LED);
    else
      PORTB &= (uint8_t)~_BV(PIN_LED);
    snprintf(text, sizeof text, "LED %ld", on);
    reply(seq, "DONE", text);
  } else if (!strcmp(cmd, "SERVO")) {
    long a = arg1 ? strtol(arg1, NULL, 10) : -1;
    if (a < 0 || a > 180) {
      error(seq, 5, "RANGE angle 0..180");
      return;
    }
    if (chain_open()) {
      error(seq, 12, "ESTOP chain open");
      return;
    }
    if (latched) {
      error(seq, 13, "LATCHED");
      return;
    }
    servo_set((uint8_t)a);
    snprintf(text, sizeof text, "SERVO %ld", a);
    reply(seq, "DONE", text);
  } else if (!strcmp(cmd, "MOVE") || !strcmp(cmd, "HOME")) {
    uint8_t home = !strcmp(cmd, "HOME");
    long op = home ? 0 : (arg1 ? strtol(arg1, NULL, 10) : -1);
    char *targ = home ? arg1 : arg2;
    long timeout = targ ? strtol(targ, NULL, 10) : DEFAULT_MOVE_TIMEOUT_MS;
    if (state != IDLE || drv_moving) {
      error(seq, 3, "BUSY");
    } else if (op < 0 || op > 3 || timeout < 1 || timeout > 60000) {
      error(seq, 5, "RANGE op 0..3 timeout 1..60000");
    } else if (chain_open()) {
      error(seq, 12, "ESTOP chain open");
    } else if (latched) {
      error(seq, 13, "LATCHED");
    } else if (alarm()) {
      error(seq, 6, "ALARM");
    } else if (!ready()) {
      error(seq, 7, "NOTREADY");
    } else {
      move_op = (uint8_t)op;
      move_is_home = home;
      move_seq = seq;
      move_timeout_ms = (uint32_t)timeout;
      stop_cause = BY_NONE;
      uint8_t s = SREG;
      cli();
      asg_steps = 0;
      SREG = s;
      /* STOP off first (the driver ignores START while its STOP input is on), checked and done with
       * the interrupts off: a chain opening in between leaves STOP on and the latch set. */
      cli();
      if (latched) {
        SREG = s;
        error(seq, 13, "LATCHED");
        return;
      }
      PORTD |= _BV(PIN_STOP);
      if (home) {
        PORTB |= _BV(PIN_HOME);
      } else {
        PORTD = (uint8_t)((PORTD & ~(_BV(PIN_M0) | _BV(PIN_M1))) | ((op & 1) ? _BV(PIN_M0) : 0) |
                          ((op & 2) ? _BV(PIN_M1) : 0));
        PORTD |= _BV(PIN_START);
      }
      SREG = s;
      drv_moving = 1;
      state = PULSING;
      state_since = move_started = millis();
      reply(seq, "ACK", cmd);
    }
  } else if (!strcmp(cmd, "STOP")) {
    driver_stop(BY_COMMAND);
    latch(LATCH_COMMAND);
    /* Confirmed from the driver's READY, never from the board's own bookkeeping: a driver that
     * moves without the board having started it is waited for too. */
    if (drv_moving || !ready()) {
      /* Confirmed once the driver reports READY again (it decelerates first). */
      stop_seq = seq;
      stop_pending = 1;
      stop_since = millis();
      if (state != IDLE) {
        state = STOPPING;
        state_since = stop_since;
      }
    } else {
      reply(seq, "DONE", "STOP 0 IDLE");
    }
  } else if (!strcmp(cmd, "RESET")) {
    if (chain_open()) {
      error(seq, 12, "ESTOP chain open");
    } else if (stopin_pressed()) {
      error(seq, 14, "STOPIN stop input pressed");
    } else {
      const char *was = latched ? latch_name() : "NONE";
      snprintf(text, sizeof text, "RESET %s", was);
      uint8_t s = SREG;
      cli();
      latched = 0;
      latch_cause = LATCH_NONE;
      SREG = s;
      reply(seq, "DONE", text);
    }
#ifdef FW_TEST_HOOKS
  } else if (!strcmp(cmd, "HANG")) {
    /* Test builds only: the main loop hangs, as a firmware fault would, for the watchdog test. */
    for (;;) {
    }
#endif
  } else {
    error(seq, 2, "UNKNOWN");
  }
}

static const char *cause_name(void) {
  switch (stop_cause) {
    case BY_CHAIN: return "ESTOP";
    case BY_TIMEOUT: return "TIMEOUT";
    default: return "STOPPED";
  }
}

/* The driver's READY came back after a move we started: completed, or stopped part way. */
static void move_ended(uint32_t now) {
  char text[48];
  uint16_t steps = steps_now();
  drv_moving = 0;
  PORTB &= (uint8_t)~_BV(PIN_HOME);
  if (stop_cause == BY_NONE) {
    moves_done++;
    if (state == MOVING) {
      if (move_is_home && !at_index()) {
        snprintf(text, sizeof text, "10 NOINDEX %u", steps);
        reply(move_seq, "ERR", text);
      } else {
        snprintf(text, sizeof text, "%s %u %lu %u %lu", move_is_home ? "HOME" : "MOVE", move_op,
                 (unsigned long)(now - move_started), steps, (unsigned long)moves_done);
        reply(move_seq, "DONE", text);
      }
    }
  } else if (state == MOVING || state == STOPPING) {
    /* The PC still waits for this move: it ends with the cause and the steps made. */
    uint8_t code = stop_cause == BY_CHAIN ? 12 : (stop_cause == BY_TIMEOUT ? 4 : 8);
    snprintf(text, sizeof text, "%u %s %u", code, cause_name(), steps);
    reply(move_seq, "ERR", text);
  }
  if (stop_pending) {
    stop_pending = 0;
    snprintf(text, sizeof text, "STOP %u %s", steps, cause_name());
    reply(stop_seq, "DONE", text);
  }
  state = IDLE;
}

static void step_motion(uint32_t now) {
  uint8_t open = chain_open();
  uint8_t pressed = stopin_pressed();
  uint8_t seen = input_stop_seen;
  input_stop_seen = 0;
  /* The interrupt has put STOP on already; here the move's bookkeeping and the report. A pulse too
   * short to be read here still stopped the driver and set the latch. */
  if ((open && !chain_was_open) || (pressed && !stopin_was_pressed) || seen) {
    driver_stop(open ? BY_CHAIN : BY_COMMAND);
    latch(open ? LATCH_CHAIN : LATCH_STOPIN);
    if (state != IDLE && drv_moving) {
      state = STOPPING;
      state_since = now;
    }
  }
  if (open && !chain_was_open) {
    send_line("0 ESTOP OPEN");
  } else if (!open && chain_was_open) {
    send_line("0 ESTOP CLOSED");
  }
  if (pressed && !stopin_was_pressed) {
    send_line("0 STOPIN PRESSED");
  } else if (!pressed && stopin_was_pressed) {
    send_line("0 STOPIN RELEASED");
  }
  chain_was_open = open;
  stopin_was_pressed = pressed;
  if (open || pressed) stop_outputs();
  if (stop_pending && !drv_moving && ready()) {
    /* STOP came with no move of ours under way and READY low: the driver is still now. */
    stop_pending = 0;
    reply(stop_seq, "DONE", "STOP 0 IDLE");
  }
  if (stop_pending && now - stop_since >= STOP_CONFIRM_MS) {
    /* READY never came back after STOP: the stop is not confirmed. */
    stop_pending = 0;
    reply(stop_seq, "ERR", "11 NOTSTOPPED no READY after STOP");
  }
  switch (state) {
    case PULSING:
      if (now - state_since >= START_PULSE_MS) {
        PORTD &= (uint8_t)~_BV(PIN_START);
        PORTB &= (uint8_t)~_BV(PIN_HOME);
        state = WAIT_BUSY;
        state_since = now;
      }
      return;
    case WAIT_BUSY:
      if (!ready()) {
        state = MOVING;
        state_since = now;
      } else if (now - state_since >= MOVE_START_MS) {
        state = IDLE;
        drv_moving = 0;
        error(move_seq, 4, "TIMEOUT no start");
      }
      return;
    case MOVING:
      if (alarm()) {
        state = IDLE;
        drv_moving = 0;
        error(move_seq, 6, "ALARM");
        return;
      }
      if (now - move_started >= move_timeout_ms && stop_cause == BY_NONE) {
        /* Longer than its limit: the board stops the driver and reports when it has stopped. */
        driver_stop(BY_TIMEOUT);
        state = STOPPING;
        state_since = now;
      }
      break;
    case STOPPING:
      if (!ready() && now - state_since >= STOP_CONFIRM_MS) {
        /* STOP is on but the driver never reported READY: the move ends unconfirmed (the driver
         * stays busy for the firmware until READY comes back). */
        char text[40];
        uint8_t code = stop_cause == BY_CHAIN ? 12 : (stop_cause == BY_TIMEOUT ? 4 : 8);
        snprintf(text, sizeof text, "%u %s %u NOREADY", code, cause_name(), steps_now());
        reply(move_seq, "ERR", text);
        state = IDLE;
        return;
      }
      break;
    default:
      break;
  }
  if (drv_moving && state != PULSING && state != WAIT_BUSY && ready()) move_ended(now);
}

int main(void) {
  /* Why the board started: a watchdog reset is reported as such. The watchdog stays on after its
   * reset, so it is cleared first. */
  uint8_t reset_cause = MCUSR;
  MCUSR = 0;
  wdt_disable();
  if (reset_cause & _BV(WDRF)) latch_cause = LATCH_WATCHDOG;
  /* STOP active (low) until a MOVE after a RESET: the stage stays stopped. */
  PORTD &= (uint8_t)~(_BV(PIN_START) | _BV(PIN_M0) | _BV(PIN_M1) | _BV(PIN_STOP));
  DDRD |= _BV(PIN_START) | _BV(PIN_M0) | _BV(PIN_M1) | _BV(PIN_STOP);
  DDRB |= _BV(PB1) | _BV(PIN_HOME) | _BV(PIN_LED); /* OC1A, Arduino D9: servo; D8: HOME; D12: LED */
  PORTB &= (uint8_t)~(_BV(PIN_HOME) | _BV(PIN_LED));
  DDRC &= (uint8_t)~(_BV(PIN_ASG) | _BV(PIN_CHAIN) | _BV(PIN_INDEX) | _BV(PIN_STOPIN));
  /* The chain and STOP inputs have external 10 k pull-ups to 5 V (README: stiffer than the internal
   * ones on a long cable): an unconnected input reads open, a broken wire stops. */
  PCMSK1 = _BV(PCINT8) | _BV(PCINT9) | _BV(PCINT11); /* ASG on A0, the chain on A1, STOP input on A3 */
  PCICR = _BV(PCIE1);

  UCSR0A = _BV(U2X0);
  UBRR0H = 0;
  UBRR0L = BAUD_UBRR;
  UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
  UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);

  TCCR0A = _BV(WGM01); /* CTC, 1 kHz */
  TCCR0B = _BV(CS01) | _BV(CS00);
  OCR0A = 249;
  TIMSK0 = _BV(OCIE0A);

  TCCR1A = _BV(COM1A1) | _BV(WGM11); /* fast PWM, TOP = ICR1, 0.5 us ticks, 20 ms period */
  TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
  ICR1 = 39999;
  servo_set(90);
  chain_was_open = chain_open();
  stopin_was_pressed = stopin_pressed();
  sei();
  /* A loop that does not come round within 120 ms resets the board, which comes up latched. */
  wdt_enable(WDTO_120MS);

  char line[LINE_MAX];
  uint8_t len = 0, discard = 0;
  uint32_t last_hb = 0;
  {
    char hello[48];
    snprintf(hello, sizeof hello, "0 HELLO " FW_NAME " " FW_VERSION " LATCHED %s", latch_name());
    send_line(hello);
  }
  for (;;) {
    int c;
    wdt_reset();
    /* A command is taken only while its reply has room: the loop never waits on the serial port. */
    while (tx_free() >= TX_ROOM_FOR_COMMAND && (c = uart_get()) >= 0) {
      if (c == '\r') continue;
      if (c == '\n') {
        if (discard) {
          error(0, 9, "OVERFLOW line too long");
        } else if (len > 0) {
          line[len] = 0;
          handle(line);
        }
        len = 0;
        discard = 0;
      } else if (len < LINE_MAX - 1) {
        line[len++] = (char)c;
      } else {
        discard = 1;
      }
    }
    if (rx_overflow) {
      rx_overflow = 0;
      error(0, 9, "OVERFLOW receive buffer");
    }
    uint32_t now = millis();
    step_motion(now);
    if (now - last_hb >= HEARTBEAT_MS && tx_free() >= TX_ROOM_FOR_COMMAND) {
      char hb[64];
      last_hb = now;
      snprintf(hb, sizeof hb, "0 HB %lu %s %lu %s %s", (unsigned long)now, state_name(), (unsigned long)moves_done,
               chain_open() ? "OPEN" : "CLOSED", latched ? "LATCHED" : "RELEASED");
      send_line(hb);
    }
  }
}
