/*
 * cubeqc station board firmware for the Arduino Uno (ATmega328P, 16 MHz), plain C on avr-libc.
 *
 * Drives the stepping-motor driver (START pulse with the stored operation selected on M0/M1, waits
 * for READY) and the sorting servo (50 Hz PWM on OC1A), and speaks protocol version 1 with the PC
 * over the USB serial port at 115200 baud. See README.md beside this file for the protocol and pins.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define FW_NAME "cubeqc-fw"
#define FW_VERSION "1.0.0"
#define PROTOCOL_VERSION 1

#define BAUD_UBRR 16 /* 115200 baud with U2X at 16 MHz */
#define LINE_MAX 64
#define RX_SIZE 128

/* Port D pins. */
#define PIN_START PD2 /* out: START to the driver through the 5 V -> 24 V level shifter */
#define PIN_M0 PD3    /* out: operation select bit 0 */
#define PIN_M1 PD4    /* out: operation select bit 1 */
#define PIN_READY PD5 /* in: driver READY (high when ready) */
#define PIN_ALARM PD6 /* in: driver ALARM (high on alarm) */

#define START_PULSE_MS 10
#define MOVE_START_MS 100 /* READY must drop within this after the START pulse */
#define DEFAULT_MOVE_TIMEOUT_MS 3000
#define HEARTBEAT_MS 1000

enum state { IDLE, PULSING, WAIT_BUSY, MOVING };

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail, rx_overflow;
static volatile uint32_t ms_ticks;

static enum state state = IDLE;
static uint32_t state_since, move_timeout_ms, move_started;
static uint16_t move_seq;
static uint8_t move_op;
static uint8_t servo_angle = 90;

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

static uint32_t millis(void) {
  uint32_t m;
  uint8_t s = SREG;
  cli();
  m = ms_ticks;
  SREG = s;
  return m;
}

static void uart_put(char c) {
  while (!(UCSR0A & _BV(UDRE0))) {
  }
  UDR0 = (uint8_t)c;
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

/* Sends "<body>*XX\n". */
static void send_line(const char *body) {
  static const char hex[] = "0123456789ABCDEF";
  uint8_t n = (uint8_t)strlen(body);
  uint8_t x = checksum(body, n);
  for (uint8_t i = 0; i < n; i++) uart_put(body[i]);
  uart_put('*');
  uart_put(hex[x >> 4]);
  uart_put(hex[x & 15]);
  uart_put('\n');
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
    snprintf(text, sizeof text, "IN READY=%u ALARM=%u SERVO=%u %s", ready(), alarm(), servo_angle, state_name());
    reply(seq, "DONE", text);
  } else if (!strcmp(cmd, "SERVO")) {
    long a = arg1 ? strtol(arg1, NULL, 10) : -1;
    if (a < 0 || a > 180) {
      error(seq, 5, "RANGE angle 0..180");
      return;
    }
    servo_set((uint8_t)a);
    snprintf(text, sizeof text, "SERVO %ld", a);
    reply(seq, "DONE", text);
  } else if (!strcmp(cmd, "MOVE")) {
    long op = arg1 ? strtol(arg1, NULL, 10) : -1;
    long timeout = arg2 ? strtol(arg2, NULL, 10) : DEFAULT_MOVE_TIMEOUT_MS;
    if (state != IDLE) {
      error(seq, 3, "BUSY");
    } else if (op < 0 || op > 3 || timeout < 1 || timeout > 60000) {
      error(seq, 5, "RANGE op 0..3 timeout 1..60000");
    } else if (alarm()) {
      error(seq, 6, "ALARM");
    } else if (!ready()) {
      error(seq, 7, "NOTREADY");
    } else {
      move_op = (uint8_t)op;
      move_seq = seq;
      move_timeout_ms = (uint32_t)timeout;
      PORTD = (uint8_t)((PORTD & ~(_BV(PIN_M0) | _BV(PIN_M1))) | ((op & 1) ? _BV(PIN_M0) : 0) | ((op & 2) ? _BV(PIN_M1) : 0));
      PORTD |= _BV(PIN_START);
      state = PULSING;
      state_since = move_started = millis();
      reply(seq, "ACK", "MOVE");
    }
  } else if (!strcmp(cmd, "STOP")) {
    PORTD &= (uint8_t)~_BV(PIN_START);
    if (state != IDLE) error(move_seq, 8, "ABORTED");
    state = IDLE;
    reply(seq, "DONE", "STOP");
  } else {
    error(seq, 2, "UNKNOWN");
  }
}

static void step_motion(uint32_t now) {
  char text[32];
  switch (state) {
    case PULSING:
      if (now - state_since >= START_PULSE_MS) {
        PORTD &= (uint8_t)~_BV(PIN_START);
        state = WAIT_BUSY;
        state_since = now;
      }
      break;
    case WAIT_BUSY:
      if (!ready()) {
        state = MOVING;
        state_since = now;
      } else if (now - state_since >= MOVE_START_MS) {
        state = IDLE;
        error(move_seq, 4, "TIMEOUT no start");
      }
      break;
    case MOVING:
      if (alarm()) {
        state = IDLE;
        error(move_seq, 6, "ALARM");
      } else if (ready()) {
        state = IDLE;
        snprintf(text, sizeof text, "MOVE %u %lu", move_op, (unsigned long)(now - move_started));
        reply(move_seq, "DONE", text);
      } else if (now - move_started >= move_timeout_ms) {
        state = IDLE;
        error(move_seq, 4, "TIMEOUT");
      }
      break;
    default:
      break;
  }
}

int main(void) {
  DDRD |= _BV(PIN_START) | _BV(PIN_M0) | _BV(PIN_M1);
  PORTD &= (uint8_t)~(_BV(PIN_START) | _BV(PIN_M0) | _BV(PIN_M1));
  DDRB |= _BV(PB1); /* OC1A, Arduino D9: servo */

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
  sei();

  char line[LINE_MAX];
  uint8_t len = 0, discard = 0;
  uint32_t last_hb = 0;
  send_line("0 HELLO " FW_NAME " " FW_VERSION);
  for (;;) {
    int c;
    while ((c = uart_get()) >= 0) {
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
    if (now - last_hb >= HEARTBEAT_MS) {
      char hb[32];
      last_hb = now;
      snprintf(hb, sizeof hb, "0 HB %lu %s", (unsigned long)now, state_name());
      send_line(hb);
    }
  }
}
