// softlab firmware for the sperling-arm board (Arduino Uno, ATmega328P at 16 MHz).
//
// Implements the softlab wire protocol, version 1 (docs/protocol.md): the thesis's command set
// (r s t c a), identification (i, and the banner after every reset), streaming with sequence
// numbers (g), stop-all (x), keep-alive (k), a watchdog that stops the motors after a
// configurable silence (w), error replies (E1..E6) and a CRC-16/CCITT-FALSE check (*hhhh) on
// every line it sends.
//
// Hardware (docs/firmware.md has the wiring table):
//   stretch sensors  A0 A1 A2  each in a divider with a 2 kOhm pull-down at 5 V; reported as
//                              R = 2000 * (1023 / adc - 1) ohm (thesis eq 4.1), "nan" for adc 0.
//                              Converted in the background, round robin, by the ADC interrupt.
//   Hall sensors     D2 D3 D4  one pulse per count (PCINT18..20; D2/D3 are also INT0/INT1).
//                              A single Hall sensor cannot sense direction: a pulse counts in
//                              the direction of the last non-zero drive commanded to its motor.
//   motors           PWM D5 D6 D9, direction D7 D8 D12 (thesis Algorithm 1: speed v in [-1, 1]
//                              -> duty |v| * 255 on the PWM pin, direction pin HIGH for v > 0,
//                              which pulls the tendon in and increases the counter).
//
// Plain C++ for avr-gcc (no IDE preprocessing): every function is declared before use.

#include <Arduino.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <util/atomic.h>
#include <util/crc16.h>

#ifndef SOFTLAB_BAUD
#define SOFTLAB_BAUD 500000UL  // exact at 16 MHz (U2X, UBRR 3); 500 Hz streaming needs > 300 kbaud
#endif

#define FIRMWARE_VERSION "softlab-fw-1.0.0"
#define N_MOTORS 3
#define N_SENSORS 3
#define R_PULLDOWN_OHM 2000UL
#define ADC_FULL 1023UL
#define LINE_MAX 96             // longest command line accepted (longer: E6)
#define OUT_MAX 128             // longest line sent
#define WATCHDOG_DEFAULT_MS 1000UL
#define STREAM_MAX_HZ 2000L
#define WATCHDOG_MAX_MS 60000L
#define CONTROL_PERIOD_US 1000UL     // on-board loop (t, c) at 1 kHz
#define TARGET_DEADBAND_COUNTS 1L
#define TARGET_FULL_SPEED_COUNTS 15L  // u = error / 15, clipped to [-1, 1]
#define STALL_MS 200UL               // c: a motor with no pulse for this long is at its stop
#define CALIBRATE_TIMEOUT_MS 15000UL

static const uint8_t PWM_PIN[N_MOTORS] = {5, 6, 9};
static const uint8_t DIR_PIN[N_MOTORS] = {7, 8, 12};
static const uint8_t ENCODER_BIT[N_MOTORS] = {_BV(PD2), _BV(PD3), _BV(PD4)};
#define ENCODER_MASK (_BV(PD2) | _BV(PD3) | _BV(PD4))

static const char IDENT[] PROGMEM =
    "Isperling-arm," FIRMWARE_VERSION ",1,"
    "stretch1:ohm,stretch2:ohm,stretch3:ohm,count1:count,count2:count,count3:count";

enum Mode : uint8_t { MODE_SPEED, MODE_TARGET, MODE_CALIBRATE };

enum ErrorCode : uint8_t {
  E_NONE = 0,
  E_UNKNOWN = 1,
  E_ARGUMENT = 2,
  E_RANGE = 3,
  E_CHECK = 4,
  E_WATCHDOG = 5,
  E_OVERRUN = 6,
};

static const char ERR1[] PROGMEM = "unknown command";
static const char ERR2[] PROGMEM = "bad argument";
static const char ERR3[] PROGMEM = "out of range";
static const char ERR4[] PROGMEM = "check mismatch";
static const char ERR5[] PROGMEM = "watchdog: actuators stopped";
static const char ERR6[] PROGMEM = "receive buffer overrun";
static const char *const ERROR_TEXT[] PROGMEM = {ERR1, ERR2, ERR3, ERR4, ERR5, ERR6};

// --- state shared with interrupts ------------------------------------------------------------
static volatile int32_t g_count[N_MOTORS];
static volatile int8_t g_count_sign[N_MOTORS] = {1, 1, 1};
static volatile uint16_t g_pulses[N_MOTORS];  // pulses seen (any direction), for stall checks
static volatile uint8_t g_encoder_last;
static volatile uint16_t g_adc[N_SENSORS];
static volatile uint8_t g_adc_channel;

// --- main-loop state -------------------------------------------------------------------------
static Mode g_mode = MODE_SPEED;
static int16_t g_drive[N_MOTORS];     // commanded drive, -255..255 (sign = direction)
static int32_t g_target[N_MOTORS];
static int32_t g_calibrate_value;
static uint32_t g_calibrate_start_ms;
static uint32_t g_last_pulse_ms[N_MOTORS];
static uint16_t g_last_pulses[N_MOTORS];
static uint8_t g_stalled;               // bit i: motor i reached its stop (calibration)
static uint32_t g_control_us;

static uint32_t g_watchdog_ms = WATCHDOG_DEFAULT_MS;
static uint32_t g_last_command_us;  // micros(): the watchdog is timed to 4 us
static bool g_watchdog_tripped;

static uint16_t g_stream_hz;
static uint32_t g_stream_period_us;
static uint16_t g_stream_remainder;    // 1e6 % hz: spread over the samples of each second
static uint16_t g_stream_fraction;
static uint32_t g_stream_due_us;
static uint32_t g_seq;
static bool g_stream_warned;

static char g_line[LINE_MAX + 1];
static uint8_t g_line_len;
static bool g_line_overrun;

static char g_out[OUT_MAX];
static uint8_t g_out_len;

// --- declarations ----------------------------------------------------------------------------
void setup();
void loop();
static void set_drive(uint8_t motor, int16_t drive);
static void stop_motors();
static bool motors_active();
static void read_counts(int32_t *counts);
static void write_counts(int32_t value);
static void out_begin(char head);
static void out_char(char c);
static void out_str(const char *s);
static void out_str_P(const char *s);
static void out_u32(uint32_t v);
static void out_i32(int32_t v);
static void out_resistance(uint16_t adc);
static void out_channels();
static void out_end();
static void send_error(uint8_t code);
static void send_ack(char letter);
static void send_comment_P(const char *text);
static void poll_serial();
static void handle_line(char *line, uint8_t len);
static uint8_t execute(char *payload, uint8_t len);
static bool hex_digit(char c, uint8_t *value);
static uint8_t parse_longs(char *args, int32_t *values, uint8_t max, uint8_t *n);
static uint8_t parse_speeds(char *args, float *values, uint8_t max, uint8_t *n);
static void start_stream(uint16_t hz);
static void service_stream();
static void service_control();
static void service_watchdog();
static void idle();
static int16_t drive_from_speed(float v);

// --- interrupts ------------------------------------------------------------------------------
ISR(PCINT2_vect) {
  uint8_t now = PIND & ENCODER_MASK;
  uint8_t rising = now & (uint8_t)~g_encoder_last;
  g_encoder_last = now;
  for (uint8_t i = 0; i < N_MOTORS; i++) {
    if (rising & ENCODER_BIT[i]) {
      g_count[i] += g_count_sign[i];
      g_pulses[i]++;
    }
  }
}

ISR(ADC_vect) {
  uint8_t ch = g_adc_channel;
  g_adc[ch] = ADC;
  ch = (uint8_t)(ch + 1 < N_SENSORS ? ch + 1 : 0);
  g_adc_channel = ch;
  ADMUX = _BV(REFS0) | ch;  // AVcc reference, next channel
  ADCSRA |= _BV(ADSC);
}

// --- motors ----------------------------------------------------------------------------------
// The motor driver's wiring, a build setting (make firmware DRIVER=0|1; docs/firmware.md):
//  0 (default) sign-magnitude, for a driver with a PWM (enable) and a direction input:
//    PWM duty = |v|, direction HIGH for v > 0 (pull in);
//  1 thesis Algorithm 1, for a bridge whose two inputs are the PWM and the direction pin:
//    v >= 0: PWM = v, direction LOW;  v < 0: PWM = 5 V + v (duty 255 - |v|), direction HIGH,
//    so the motor sees PWM - DIR = v either way.
#ifndef SOFTLAB_MOTOR_DRIVER
#define SOFTLAB_MOTOR_DRIVER 0
#endif
static void set_drive(uint8_t motor, int16_t drive) {
  if (drive > 255) drive = 255;
  if (drive < -255) drive = -255;
  g_drive[motor] = drive;
  if (drive != 0) {
    g_count_sign[motor] = drive > 0 ? 1 : -1;  // the pulses count in the driven direction
  }
#if SOFTLAB_MOTOR_DRIVER == 1
  digitalWrite(DIR_PIN[motor], drive < 0 ? HIGH : LOW);
  analogWrite(PWM_PIN[motor], drive >= 0 ? drive : 255 + drive);
#else
  digitalWrite(DIR_PIN[motor], drive > 0 ? HIGH : LOW);
  analogWrite(PWM_PIN[motor], drive >= 0 ? drive : -drive);
#endif
}

static void stop_motors() {
  for (uint8_t i = 0; i < N_MOTORS; i++) set_drive(i, 0);
  g_mode = MODE_SPEED;
}

static bool motors_active() {
  if (g_mode != MODE_SPEED) return true;
  for (uint8_t i = 0; i < N_MOTORS; i++) {
    if (g_drive[i] != 0) return true;
  }
  return false;
}

static int16_t drive_from_speed(float v) {
  return (int16_t)lroundf(v * 255.0f);
}

static void read_counts(int32_t *counts) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    for (uint8_t i = 0; i < N_MOTORS; i++) counts[i] = g_count[i];
  }
}

static void write_counts(int32_t value) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    for (uint8_t i = 0; i < N_MOTORS; i++) g_count[i] = value;
  }
}

// --- output lines ----------------------------------------------------------------------------
static void out_begin(char head) {
  g_out_len = 0;
  out_char(head);
}

static void out_char(char c) {
  if (g_out_len < OUT_MAX - 6) g_out[g_out_len++] = c;  // room for "*hhhh\n"
}

static void out_str(const char *s) {
  while (*s) out_char(*s++);
}

static void out_str_P(const char *s) {
  char c;
  while ((c = (char)pgm_read_byte(s++)) != 0) out_char(c);
}

static void out_u32(uint32_t v) {
  char buf[11];
  ultoa(v, buf, 10);
  out_str(buf);
}

static void out_i32(int32_t v) {
  char buf[12];
  ltoa(v, buf, 10);
  out_str(buf);
}

// R = R_pd (1023 / adc - 1), in tenths of an ohm, rounded; "nan" where adc is 0.
static void out_resistance(uint16_t adc) {
  if (adc == 0) {
    out_str("nan");
    return;
  }
  uint32_t tenths = (10UL * R_PULLDOWN_OHM * (ADC_FULL - adc) + adc / 2) / adc;
  out_u32(tenths / 10);
  out_char('.');
  out_char((char)('0' + tenths % 10));
}

static void out_channels() {
  uint16_t adc[N_SENSORS];
  int32_t counts[N_MOTORS];
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    for (uint8_t i = 0; i < N_SENSORS; i++) adc[i] = g_adc[i];
    for (uint8_t i = 0; i < N_MOTORS; i++) counts[i] = g_count[i];
  }
  for (uint8_t i = 0; i < N_SENSORS; i++) {
    if (i) out_char(',');
    out_resistance(adc[i]);
  }
  for (uint8_t i = 0; i < N_MOTORS; i++) {
    out_char(',');
    out_i32(counts[i]);
  }
}

// Append the check "*hhhh" (CRC-16/CCITT-FALSE of the payload) and the newline, then send.
static void out_end() {
  static const char HEX_DIGITS[] = "0123456789ABCDEF";
  uint16_t crc = 0xFFFF;
  for (uint8_t i = 0; i < g_out_len; i++) crc = _crc_xmodem_update(crc, (uint8_t)g_out[i]);
  g_out[g_out_len++] = '*';
  for (int8_t shift = 12; shift >= 0; shift -= 4) g_out[g_out_len++] = HEX_DIGITS[(crc >> shift) & 0xF];
  g_out[g_out_len++] = '\n';
  Serial.write((const uint8_t *)g_out, g_out_len);
}

static void send_error(uint8_t code) {
  out_begin('E');
  out_char((char)('0' + code));
  out_char(',');
  out_str_P((const char *)pgm_read_word(&ERROR_TEXT[code - 1]));
  out_end();
}

static void send_ack(char letter) {
  out_begin('K');
  out_char(letter);
  out_end();
}

static void send_comment_P(const char *text) {
  out_begin('#');
  out_str_P(text);
  out_end();
}

// --- input lines -----------------------------------------------------------------------------
static void poll_serial() {
  int waiting = Serial.available();
  if (waiting >= SERIAL_RX_BUFFER_SIZE - 1) g_line_overrun = true;  // full: bytes were dropped
  while (waiting-- > 0) {
    char c = (char)Serial.read();
    if (c == '\n') {
      if (g_line_overrun) {
        g_line_overrun = false;
        send_error(E_OVERRUN);
      } else {
        handle_line(g_line, g_line_len);
      }
      g_line_len = 0;
    } else if (g_line_len < LINE_MAX) {
      g_line[g_line_len++] = c;
    } else {
      g_line_overrun = true;  // too long for the line buffer
    }
  }
}

static bool hex_digit(char c, uint8_t *value) {
  if (c >= '0' && c <= '9') *value = (uint8_t)(c - '0');
  else if (c >= 'A' && c <= 'F') *value = (uint8_t)(c - 'A' + 10);
  else if (c >= 'a' && c <= 'f') *value = (uint8_t)(c - 'a' + 10);
  else return false;
  return true;
}

static void handle_line(char *line, uint8_t len) {
  if (len && line[len - 1] == '\r') len--;
  if (len == 0) return;
  char *star = (char *)memchr(line, '*', len);
  if (star) {
    uint8_t payload_len = (uint8_t)(star - line);
    if (len != payload_len + 5) {
      send_error(E_CHECK);
      return;
    }
    uint16_t sent = 0;
    for (uint8_t i = 1; i <= 4; i++) {
      uint8_t d;
      if (!hex_digit(star[i], &d)) {
        send_error(E_CHECK);
        return;
      }
      sent = (uint16_t)((sent << 4) | d);
    }
    uint16_t crc = 0xFFFF;
    for (uint8_t i = 0; i < payload_len; i++) crc = _crc_xmodem_update(crc, (uint8_t)line[i]);
    if (crc != sent) {
      send_error(E_CHECK);
      return;
    }
    len = payload_len;
  } else {
    for (uint8_t i = 0; i < len; i++) {
      if (line[i] < 32 || line[i] > 126) {  // noise on an unchecked line
        send_error(E_CHECK);
        return;
      }
    }
  }
  if (len == 0) {
    send_error(E_UNKNOWN);
    return;
  }
  line[len] = 0;
  uint8_t error = execute(line, len);
  if (error) send_error(error);
}

// Comma-separated integers (int32). Returns an error code; *n gets the count.
static uint8_t parse_longs(char *args, int32_t *values, uint8_t max, uint8_t *n) {
  *n = 0;
  if (!*args) return E_ARGUMENT;
  char *p = args;
  uint8_t error = E_NONE;
  while (true) {
    char *end;
    errno = 0;
    long v = strtol(p, &end, 10);
    if (end == p || (*end != ',' && *end != 0)) return E_ARGUMENT;
    if (errno == ERANGE) error = E_RANGE;
    if (*n >= max) return E_ARGUMENT;
    values[(*n)++] = (int32_t)v;
    if (*end == 0) break;
    p = end + 1;
  }
  return error;
}

// Comma-separated speeds in [-1, 1].
static uint8_t parse_speeds(char *args, float *values, uint8_t max, uint8_t *n) {
  *n = 0;
  if (!*args) return E_ARGUMENT;
  char *p = args;
  uint8_t error = E_NONE;
  while (true) {
    char *end;
    double v = strtod(p, &end);
    if (end == p || (*end != ',' && *end != 0)) return E_ARGUMENT;
    if (!isfinite(v) || v < -1.0 || v > 1.0) error = E_RANGE;
    if (*n >= max) return E_ARGUMENT;
    values[(*n)++] = (float)v;
    if (*end == 0) break;
    p = end + 1;
  }
  return error;
}

// One command (checked and stripped). Returns 0 (replied) or an error code.
static uint8_t execute(char *payload, uint8_t len) {
  char letter = payload[0];
  char *args = payload + 1;
  bool has_args = len > 1;
  int32_t ints[N_MOTORS + 1];
  float speeds[N_MOTORS + 1];
  uint8_t n = 0;
  uint8_t error;

  switch (letter) {
    case 'i':
    case 'r':
    case 'x':
    case 'k':
      if (has_args) return E_ARGUMENT;
      break;
    case 's':
      error = parse_speeds(args, speeds, N_MOTORS + 1, &n);
      if (error) return error;
      if (n != N_MOTORS) return E_ARGUMENT;
      break;
    case 't':
      error = parse_longs(args, ints, N_MOTORS + 1, &n);
      if (error) return error;
      if (n != N_MOTORS) return E_ARGUMENT;
      break;
    case 'c':
    case 'a':
    case 'g':
    case 'w':
      error = parse_longs(args, ints, 2, &n);
      if (error == E_NONE && n != 1) error = E_ARGUMENT;
      if (error) return error;
      if (letter == 'g' && (ints[0] < 0 || ints[0] > STREAM_MAX_HZ)) return E_RANGE;
      if (letter == 'w' && (ints[0] < 0 || ints[0] > WATCHDOG_MAX_MS)) return E_RANGE;
      break;
    default:
      return E_UNKNOWN;
  }

  // A valid command: it feeds the watchdog.
  g_last_command_us = micros();
  g_watchdog_tripped = false;

  switch (letter) {
    case 'i':
      out_begin((char)pgm_read_byte(&IDENT[0]));
      out_str_P(IDENT + 1);
      out_end();
      return E_NONE;
    case 'r':
      out_begin('R');
      out_channels();
      out_end();
      return E_NONE;
    case 's':
      g_mode = MODE_SPEED;
      for (uint8_t i = 0; i < N_MOTORS; i++) set_drive(i, drive_from_speed(speeds[i]));
      break;
    case 't':
      for (uint8_t i = 0; i < N_MOTORS; i++) g_target[i] = ints[i];
      g_mode = MODE_TARGET;
      g_control_us = micros() - CONTROL_PERIOD_US;  // run the loop at once
      break;
    case 'c': {
      g_calibrate_value = ints[0];
      g_calibrate_start_ms = millis();
      g_stalled = 0;
      for (uint8_t i = 0; i < N_MOTORS; i++) {
        g_last_pulse_ms[i] = g_calibrate_start_ms;
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { g_last_pulses[i] = g_pulses[i]; }
        set_drive(i, 255);  // pull every tendon toward its stop
      }
      g_mode = MODE_CALIBRATE;
      break;
    }
    case 'a':
      write_counts(ints[0]);
      break;
    case 'g':
      start_stream((uint16_t)ints[0]);
      break;
    case 'w':
      g_watchdog_ms = (uint32_t)ints[0];
      break;
    case 'x':
      stop_motors();
      g_stream_hz = 0;
      break;
    case 'k':
      break;
  }
  send_ack(letter);
  return E_NONE;
}

// --- streaming -------------------------------------------------------------------------------
static void start_stream(uint16_t hz) {
  g_stream_hz = hz;
  g_stream_warned = false;
  if (!hz) return;
  g_stream_period_us = 1000000UL / hz;
  g_stream_remainder = (uint16_t)(1000000UL % hz);
  g_stream_fraction = 0;
  g_stream_due_us = micros();
}

static void service_stream() {
  if (!g_stream_hz) return;
  uint32_t now = micros();
  if ((int32_t)(now - g_stream_due_us) < 0) return;
  out_begin('D');
  out_u32(g_seq++);
  out_char(',');
  out_u32(now);
  out_char(',');
  out_channels();
  out_end();
  g_stream_due_us += g_stream_period_us;
  g_stream_fraction += g_stream_remainder;
  if (g_stream_fraction >= g_stream_hz) {
    g_stream_fraction -= g_stream_hz;
    g_stream_due_us++;
  }
  // Behind by more than a few periods (the link is too slow for the rate): send at the rate the
  // link allows instead of bursting. Sequence numbers stay gapless; the board times show it.
  if ((int32_t)(now - g_stream_due_us) > (int32_t)(4 * g_stream_period_us)) {
    g_stream_due_us = now + g_stream_period_us;
    if (!g_stream_warned) {
      g_stream_warned = true;
      static const char SLOW[] PROGMEM = "stream rate limited by the serial link";
      send_comment_P(SLOW);
    }
  }
}

// --- on-board loops: targets (t) and calibration (c), at 1 kHz ----------------------------
static void service_control() {
  uint32_t now = micros();
  if ((uint32_t)(now - g_control_us) < CONTROL_PERIOD_US) return;
  g_control_us += CONTROL_PERIOD_US;
  if ((uint32_t)(now - g_control_us) > 10 * CONTROL_PERIOD_US) g_control_us = now;

  if (g_mode == MODE_TARGET) {
    int32_t counts[N_MOTORS];
    read_counts(counts);
    for (uint8_t i = 0; i < N_MOTORS; i++) {
      int32_t error = g_target[i] - counts[i];
      int32_t drive = 0;
      if (error > TARGET_DEADBAND_COUNTS || error < -TARGET_DEADBAND_COUNTS) {
        drive = error * 255L / TARGET_FULL_SPEED_COUNTS;
        if (drive > 255) drive = 255;
        if (drive < -255) drive = -255;
      }
      if (drive != g_drive[i]) set_drive(i, (int16_t)drive);
    }
  } else if (g_mode == MODE_CALIBRATE) {
    uint32_t ms = millis();
    for (uint8_t i = 0; i < N_MOTORS; i++) {
      if (g_stalled & _BV(i)) continue;
      uint16_t pulses;
      ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { pulses = g_pulses[i]; }
      if (pulses != g_last_pulses[i]) {
        g_last_pulses[i] = pulses;
        g_last_pulse_ms[i] = ms;
      } else if (ms - g_last_pulse_ms[i] >= STALL_MS) {
        g_stalled |= _BV(i);
        set_drive(i, 0);  // at its stop: stop pulling
      }
    }
    if (g_stalled == _BV(N_MOTORS) - 1) {
      write_counts(g_calibrate_value);
      stop_motors();
      static const char DONE[] PROGMEM = "calibrated";
      send_comment_P(DONE);
    } else if (ms - g_calibrate_start_ms >= CALIBRATE_TIMEOUT_MS) {
      stop_motors();
      static const char TIMEOUT[] PROGMEM = "calibration timed out: counters unchanged";
      send_comment_P(TIMEOUT);
    }
  }
}

static void service_watchdog() {
  if (!g_watchdog_ms || g_watchdog_tripped || !motors_active()) return;
  if (micros() - g_last_command_us >= g_watchdog_ms * 1000UL) {  // <= 60 s: no wrap issue
    stop_motors();
    g_watchdog_tripped = true;
    send_error(E_WATCHDOG);
  }
}

// --- Arduino entry points --------------------------------------------------------------------
void setup() {
  for (uint8_t i = 0; i < N_MOTORS; i++) {
    pinMode(DIR_PIN[i], OUTPUT);
    pinMode(PWM_PIN[i], OUTPUT);
    set_drive(i, 0);
  }
  // Hall sensors: inputs with pull-ups, pin-change interrupts on PD2..PD4.
  DDRD &= (uint8_t)~ENCODER_MASK;
  PORTD |= ENCODER_MASK;
  g_encoder_last = PIND & ENCODER_MASK;
  PCMSK2 |= ENCODER_MASK;  // PCINT18..20
  PCIFR = _BV(PCIF2);
  PCICR |= _BV(PCIE2);

  Serial.begin(SOFTLAB_BAUD);

  // ADC: AVcc reference, prescaler 128 (set by init()), interrupt-driven round robin A0..A2.
  g_adc_channel = 0;
  ADMUX = _BV(REFS0);
  ADCSRA |= _BV(ADEN) | _BV(ADIE);
  ADCSRA |= _BV(ADSC);

  g_last_command_us = micros();
  g_control_us = micros();
  out_begin((char)pgm_read_byte(&IDENT[0]));  // the banner
  out_str_P(IDENT + 1);
  out_end();
}

// Sleep (idle mode: timers, UART and ADC keep running) until the next interrupt: the ADC's
// every 104 us at the latest, so nothing waits longer than that.
static void idle() {
  set_sleep_mode(SLEEP_MODE_IDLE);
  noInterrupts();
  if (Serial.available() == 0) {
    sleep_enable();
    interrupts();  // sei takes effect after the next instruction: no wake-up can be missed
    sleep_cpu();
    sleep_disable();
  } else {
    interrupts();
  }
}

void loop() {
  poll_serial();
  service_stream();
  service_control();
  service_watchdog();
  idle();
}
