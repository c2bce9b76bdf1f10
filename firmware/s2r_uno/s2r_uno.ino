// s2r-uno: the firmware of the s2r-sysid reference rig, an Arduino Uno (ATmega328P, 16 MHz).
//
// It speaks s2r-serial/1 (docs/serial-protocol.md) over the USB serial line at 115200 8N1:
// a HELLO banner at start-up, then frames every PERIOD ms while started, commands from the
// host (U, PERIOD, START, STOP, ZERO, SELFTEST, WATCHDOG, DEADBAND, HELLO, PING), the
// watchdog, and a self-test mode with synthetic sensor values.
//
// Built with plain avr-gcc/avr-libc (firmware/Makefile compiles this file as C++ with
// ../protocol/ on the include path); there is no Arduino core: the UART, the clock
// (micros), the TWI (I2C) master, the echo capture and the PWM are below. The file is a
// .ino in a folder of the same name so that the Arduino IDE opens it; to build it there,
// copy ../protocol/s2r_protocol.{h,cpp} next to it (the core's own Timer0 and setup/loop
// are left alone: this firmware uses Timer1 and Timer2 only).
//
// Wiring (Uno pin names; see firmware/README.md):
//   D0/D1   USART RX/TX (the USB serial line)
//   D9      motor PWM (OC1A, 20 kHz)      D8   motor direction (high: toward +x)
//   D4      US-100 "neg" trigger (the sensor at the -x end stop, looking at the cart)
//   D2      US-100 "neg" echo (INT0)
//   D5      US-100 "pos" trigger (+x end stop)
//   D3      US-100 "pos" echo (INT1)
//   A4/A5   SDA/SCL of the MPU6050 (I2C address 0x68, AD0 low), 400 kHz
//   D13     LED: on while the motor is enabled
//
// Compile-time options (make CFLAGS_EXTRA=... or the Makefile's sim target):
//   S2R_SELFTEST_AT_BOOT=1  start in self-test mode and start streaming by itself, send
//                           S2R_SIM_FRAMES frames, then stop the CPU (cli; sleep): for simavr in CI
//   S2R_SIM_SCRIPT=1        (with S2R_SELFTEST_AT_BOOT=1) no auto start: a scripted host
//                           (sim_script.h) sends commands instead; the CPU stops after it
//   S2R_TRACK_SPAN_MM       the calibrated span: range_neg + range_pos with the cart anywhere
//   S2R_GYRO_AXIS, S2R_GYRO_SIGN   which MPU6050 gyro axis is the hinge axis (0 x, 1 y, 2 z), and
//                           its sign so that gyro > 0 when theta grows

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <math.h>
#include <stdint.h>
#include <util/delay.h>

#include "s2r_protocol.h"

#ifndef F_CPU
#define F_CPU 16000000UL
#endif
#ifndef S2R_FW_VERSION
#define S2R_FW_VERSION "0.1.0"
#endif
#ifndef S2R_DEVICE_NAME
#define S2R_DEVICE_NAME "s2r-uno"
#endif
#ifndef S2R_SELFTEST_AT_BOOT
#define S2R_SELFTEST_AT_BOOT 0
#endif
#ifndef S2R_SIM_SCRIPT
#define S2R_SIM_SCRIPT 0
#endif
#ifndef S2R_SIM_FRAMES
#define S2R_SIM_FRAMES 20
#endif
#ifndef S2R_SIM_PERIOD_MS
#define S2R_SIM_PERIOD_MS 20
#endif
#ifndef S2R_TRACK_SPAN_MM
#define S2R_TRACK_SPAN_MM 1000
#endif
#ifndef S2R_GYRO_AXIS
#define S2R_GYRO_AXIS 0
#endif
#ifndef S2R_GYRO_SIGN
#define S2R_GYRO_SIGN 1
#endif

using namespace s2r;

// (one translation unit: no namespace, so that the ISR() vectors keep their C names)

// ---- constants of the protocol and the rig -------------------------------------------
const uint16_t kDefaultPeriodMs = 20;
const uint16_t kDefaultWatchdogMs = 500;
const uint16_t kDisagreeMm = 20;          // flag 1 when |range_neg + range_pos - span| > this
const uint32_t kImuIntervalUs = 5000;     // gyro integration between frames: every 5 ms
const uint32_t kEchoTimeoutUs = 30000;    // no echo within 30 ms: no echo (about 5 m)
const uint32_t kRangeStaleUs = 200000;    // a range older than this is reported missing
const uint16_t kPwmTop = 799;             // Timer1 TOP: 16 MHz / 800 = 20 kHz

// ---- clock: Timer2, clk/64 = 4 us per tick, overflow every 1.024 ms ------------------
volatile uint32_t g_t2_overflows = 0;

ISR(TIMER2_OVF_vect) { g_t2_overflows++; }

void clock_init() {
    TCCR2A = 0;                        // normal mode
    TCCR2B = _BV(CS22);                // clk/64 (Timer2's prescaler: CS22 alone = /64)
    TIMSK2 = _BV(TOIE2);
}

// Microseconds since reset, wrapping after 2^32 us (4 us resolution). The count of 4-us
// ticks wraps modulo 2^32 with it, so t_us wraps exactly as the protocol says.
uint32_t clock_us() {
    uint8_t sreg = SREG;
    cli();
    uint32_t ovf = g_t2_overflows;
    uint8_t t = TCNT2;
    if ((TIFR2 & _BV(TOV2)) && t < 255) ovf++;  // an overflow not yet serviced
    SREG = sreg;
    return ((ovf << 8) | t) << 2;
}

// ---- UART: 115200 8N1 with U2X (error -0.8 %; without U2X it would be 2.1 %) ----------
const uint8_t kRxSize = 128;  // powers of two: the indices wrap with a mask
const uint16_t kTxSize = 256;
volatile uint8_t g_rx[kRxSize];
volatile uint8_t g_rx_head = 0, g_rx_tail = 0;
volatile uint8_t g_tx[kTxSize];
volatile uint8_t g_tx_head = 0, g_tx_tail = 0;  // 8-bit indices: kTxSize = 256 wraps by itself

ISR(USART_RX_vect) {
    uint8_t c = UDR0;
    uint8_t next = (uint8_t)((g_rx_head + 1) & (kRxSize - 1));
    if (next != g_rx_tail) {  // else: the ring is full, the byte is lost (the line will fail its CRC)
        g_rx[g_rx_head] = c;
        g_rx_head = next;
    }
}

ISR(USART_UDRE_vect) {
    if (g_tx_head == g_tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);  // nothing left: stop the interrupt
        return;
    }
    UDR0 = g_tx[g_tx_tail];
    UCSR0A |= _BV(TXC0);  // writing 1 clears "transmit complete": tx_idle() waits for this byte
    g_tx_tail = (uint8_t)(g_tx_tail + 1);
}

void uart_init() {
    const uint16_t ubrr = (uint16_t)((F_CPU / (8UL * 115200UL)) - 1);  // U2X: 16 MHz -> 16 (117647 baud)
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);  // 8N1
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

uint16_t tx_free() {
    uint8_t sreg = SREG;
    cli();
    uint8_t used = (uint8_t)(g_tx_head - g_tx_tail);
    SREG = sreg;
    return (uint16_t)(kTxSize - 1 - used);
}

void tx_byte(uint8_t c) {
    while (tx_free() == 0) {
    }  // wait for the UDRE interrupt to make room
    g_tx[g_tx_head] = c;
    g_tx_head = (uint8_t)(g_tx_head + 1);
    UCSR0B |= _BV(UDRIE0);
}

void tx_write(const char *s, uint8_t n) {
    for (uint8_t i = 0; i < n; i++) tx_byte((uint8_t)s[i]);
}

bool tx_idle() { return g_tx_head == g_tx_tail && (UCSR0A & _BV(TXC0)); }

int16_t rx_byte() {
    if (g_rx_head == g_rx_tail) return -1;
    uint8_t c = g_rx[g_rx_tail];
    g_rx_tail = (uint8_t)((g_rx_tail + 1) & (kRxSize - 1));
    return c;
}

// ---- motor: Timer1 fast PWM (mode 14, TOP = ICR1) on OC1A = D9, direction on D8 --------
void motor_init() {
    DDRB |= _BV(PB1) | _BV(PB0) | _BV(PB5);  // D9 PWM, D8 direction, D13 LED
    PORTB &= (uint8_t)~(_BV(PB1) | _BV(PB0) | _BV(PB5));
    ICR1 = kPwmTop;
    OCR1A = 0;
    TCCR1A = _BV(WGM11);                          // OC1A disconnected until a duty is set
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10); // clk/1
}

// applied: -1000 ... 1000 (after the deadband compensation). 0: both pins low, with the
// PWM disconnected from the pin (fast PWM with OCR1A = 0 would still give a 1-cycle pulse).
void motor_set(int16_t applied) {
    if (applied == 0) {
        TCCR1A = _BV(WGM11);
        PORTB &= (uint8_t)~(_BV(PB1) | _BV(PB0));
        OCR1A = 0;
        return;
    }
    if (applied > 0) PORTB |= _BV(PB0);
    else PORTB &= (uint8_t)~_BV(PB0);
    uint16_t mag = (uint16_t)(applied > 0 ? applied : -applied);
    OCR1A = (uint16_t)(((uint32_t)mag * (kPwmTop + 1)) / 1000);  // 1000 -> 800: 100 %
    TCCR1A = _BV(COM1A1) | _BV(WGM11);
}

void led_set(bool on) {
    if (on) PORTB |= _BV(PB5);
    else PORTB &= (uint8_t)~_BV(PB5);
}

// ---- ultrasonic: two US-100 in trigger/echo mode (jumper removed) ----------------------
// A 10+ us pulse on Trig starts a measurement; Echo is then high for the round trip time
// of the sound. The two are fired one after the other (so one does not hear the other's
// ping); INT0/INT1 on any edge time the echo pulse with clock_us().
struct Sonar {
    volatile uint32_t rise;
    volatile uint32_t fall;
    volatile uint8_t state;  // 0 idle, 1 triggered, 2 echo high, 3 done
    uint32_t trig_at;
    uint16_t mm;             // last measurement
    uint8_t valid;           // 1: mm is a real echo
    uint32_t measured_at;    // clock_us() of the last measurement (echo or timeout)
};
Sonar g_sonar[2];  // 0: neg (-x end), 1: pos (+x end)
uint8_t g_sonar_active = 0;

inline void echo_edge(Sonar &s, bool high) {
    if (s.state == 1 && high) {
        s.rise = clock_us();
        s.state = 2;
    } else if (s.state == 2 && !high) {
        s.fall = clock_us();
        s.state = 3;
    }
}
ISR(INT0_vect) { echo_edge(g_sonar[0], PIND & _BV(PD2)); }
ISR(INT1_vect) { echo_edge(g_sonar[1], PIND & _BV(PD3)); }

void sonar_init() {
    DDRD |= _BV(PD4) | _BV(PD5);            // triggers out, low
    PORTD &= (uint8_t)~(_BV(PD4) | _BV(PD5));
    DDRD &= (uint8_t)~(_BV(PD2) | _BV(PD3)); // echoes in (the US-100 drives them)
    EICRA = _BV(ISC00) | _BV(ISC10);         // INT0, INT1: any edge
    EIFR = _BV(INTF0) | _BV(INTF1);
    EIMSK = _BV(INT0) | _BV(INT1);
}

void sonar_trigger(uint8_t i) {
    Sonar &s = g_sonar[i];
    uint8_t pin = i == 0 ? _BV(PD4) : _BV(PD5);
    s.state = 1;
    s.trig_at = clock_us();
    PORTD |= pin;
    _delay_us(12);
    PORTD &= (uint8_t)~pin;
}

// Called from the main loop: finishes the active measurement and starts the other one.
void sonar_poll(uint32_t now) {
    Sonar &s = g_sonar[g_sonar_active];
    uint8_t st = s.state;
    if (st == 0) {
        sonar_trigger(g_sonar_active);
        return;
    }
    if (st == 3) {
        uint32_t us = s.fall - s.rise;
        uint32_t mm = (us * 1715UL) / 10000UL;  // sound at 343 m/s, there and back: 0.1715 mm/us
        s.valid = mm <= 10000;
        s.mm = (uint16_t)(mm <= 10000 ? mm : 0);
    } else if ((uint32_t)(now - s.trig_at) > kEchoTimeoutUs) {
        s.valid = 0;  // no echo
    } else {
        return;  // still waiting
    }
    s.measured_at = now;
    s.state = 0;
    g_sonar_active ^= 1;
}

// The latest range of sensor i in mm, or -1 if missing (no echo, or too old).
int16_t sonar_range(uint8_t i, uint32_t now) {
    const Sonar &s = g_sonar[i];
    if (!s.valid || (uint32_t)(now - s.measured_at) > kRangeStaleUs) return -1;
    return (int16_t)s.mm;
}

// ---- TWI (I2C) master, polled, every wait bounded so that a missing IMU cannot hang ----
const uint8_t kMpuAddr = 0x68;

bool twi_wait() {
    for (uint16_t n = 0; n < 4000; n++)  // ~1 ms at most
        if (TWCR & _BV(TWINT)) return true;
    return false;
}

bool twi_start(uint8_t addr_rw) {
    TWCR = _BV(TWINT) | _BV(TWSTA) | _BV(TWEN);
    if (!twi_wait()) return false;
    uint8_t st = TWSR & 0xF8;
    if (st != 0x08 && st != 0x10) return false;  // START / repeated START sent
    TWDR = addr_rw;
    TWCR = _BV(TWINT) | _BV(TWEN);
    if (!twi_wait()) return false;
    st = TWSR & 0xF8;
    return st == 0x18 || st == 0x40;  // SLA+W or SLA+R acknowledged
}

bool twi_write(uint8_t b) {
    TWDR = b;
    TWCR = _BV(TWINT) | _BV(TWEN);
    return twi_wait() && (TWSR & 0xF8) == 0x28;
}

void twi_stop() {
    TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN);
    for (uint16_t n = 0; n < 4000 && (TWCR & _BV(TWSTO)); n++) {
    }
}

void twi_init() {
    PORTC |= _BV(PC4) | _BV(PC5);  // weak internal pull-ups (the MPU6050 boards have 4.7k too)
    TWSR = 0;                      // prescaler 1
    TWBR = 12;                     // SCL = 16 MHz / (16 + 2 * 12) = 400 kHz
    TWCR = _BV(TWEN);
}

bool mpu_write(uint8_t reg, uint8_t val) {
    bool ok = twi_start((uint8_t)(kMpuAddr << 1)) && twi_write(reg) && twi_write(val);
    twi_stop();
    return ok;
}

bool mpu_read(uint8_t reg, uint8_t *buf, uint8_t n) {
    bool ok = twi_start((uint8_t)(kMpuAddr << 1)) && twi_write(reg) && twi_start((uint8_t)(kMpuAddr << 1 | 1));
    for (uint8_t i = 0; ok && i < n; i++) {
        TWCR = (uint8_t)(_BV(TWINT) | _BV(TWEN) | (i + 1 < n ? _BV(TWEA) : 0));  // ACK all but the last byte
        ok = twi_wait();
        if (ok) buf[i] = TWDR;
    }
    twi_stop();
    return ok;
}

// MPU6050: wake up, gyro +-1000 deg/s (32.8 LSB per deg/s), accel +-4 g (8192 LSB per g),
// digital low-pass filter 44 Hz. (+-500 deg/s, 8.7 rad/s, was too small: a 0.5 m pole that
// falls passes the bottom at ~10.8 rad/s, the gyro saturated and theta kept the error; the
// firmware-in-the-loop test, tests/test_firmware_hil.py, found it.)
bool mpu_init() {
    return mpu_write(0x6B, 0x01)      // PWR_MGMT_1: out of sleep, clock from the X gyro
           && mpu_write(0x1A, 0x03)   // CONFIG: DLPF 44 Hz
           && mpu_write(0x1B, 0x10)   // GYRO_CONFIG: +-1000 deg/s
           && mpu_write(0x1C, 0x08);  // ACCEL_CONFIG: +-4 g
}

struct Imu {
    bool ok;
    int32_t gyro;    // mrad/s about the hinge
    int32_t acc[3];  // mm/s^2, sensor axes
};

bool g_mpu_ready = false;
uint32_t g_mpu_retry_at = 0;

// One read of the accelerometer and gyro (registers 0x3B ... 0x48, big-endian).
Imu imu_read(uint32_t now) {
    Imu r;
    r.ok = false;
    if (!g_mpu_ready) {
        if ((int32_t)(now - g_mpu_retry_at) < 0) return r;
        g_mpu_ready = mpu_init();
        g_mpu_retry_at = now + 1000000UL;  // try again in 1 s if it failed
        if (!g_mpu_ready) return r;
    }
    uint8_t b[14];
    if (!mpu_read(0x3B, b, 14)) {
        g_mpu_ready = false;  // re-initialise (after a power glitch the MPU6050 sleeps again)
        return r;
    }
    for (uint8_t k = 0; k < 3; k++) {
        int16_t raw = (int16_t)((uint16_t)b[2 * k] << 8 | b[2 * k + 1]);
        r.acc[k] = ((int32_t)raw * 11971L) / 10000L;  // 9806.65 / 8192 = 1.1971 mm/s^2 per LSB
    }
    int16_t graw = (int16_t)((uint16_t)b[8 + 2 * S2R_GYRO_AXIS] << 8 | b[9 + 2 * S2R_GYRO_AXIS]);
    // 1 LSB = 1/32.8 deg/s = 0.53211 mrad/s (|graw| * 53211 < 2^31)
    r.gyro = (int32_t)S2R_GYRO_SIGN * (((int32_t)graw * 53211L) / 100000L);
    r.ok = true;
    return r;
}

// ---- the device state -------------------------------------------------------------------
struct State {
    bool started;
    bool selftest;
    bool watchdog_tripped;     // flag 10 until the next U
    uint16_t period_ms;
    uint16_t watchdog_ms;
    uint16_t deadband;         // 1/1000
    int16_t u;                 // the command echoed in frames (0 when stopped / tripped)
    uint32_t cmd_seq;
    uint32_t seq;              // the next frame's number
    uint32_t last_u_at;        // clock_us() of the last U (or START)
    uint32_t next_frame_at;
    uint32_t next_imu_at;
    // run mode: the integrated angle (urad) and the remainder below 1 urad (in 1e-3 urad)
    int32_t theta_urad;
    int32_t theta_rem;
    bool have_gyro;
    int32_t last_gyro;
    uint32_t last_gyro_at;
    bool imu_ok;
    int32_t gyro, acc[3];
    // self-test: phases of the triangle (0 ... 4 s) and of the sine (0 ... 1 s), in us
    uint32_t st_last;
    uint32_t st_tri;
    uint32_t st_sine;
    int32_t st_theta_zero;
} g;

// Deadband compensation: a non-zero u is applied as sign(u) (d + |u| (1000 - d) / 1000).
int16_t apply_deadband(int16_t u) {
    if (u == 0) return 0;
    int32_t m = u > 0 ? u : -u;
    int32_t a = (int32_t)g.deadband + (m * (int32_t)(1000 - g.deadband)) / 1000;
    return (int16_t)(u > 0 ? a : -a);
}

bool motor_enabled() { return g.started && !g.watchdog_tripped; }

// The motor pins follow the state: low when stopped, tripped or in self-test.
void motor_update() {
    bool on = motor_enabled();
    led_set(on);
    motor_set(on && !g.selftest ? apply_deadband(g.u) : 0);
}

// Integrate the gyro (trapezoid) from the last sample to `now`; dt split into ms and the
// rest so that every product fits 32 bits (gyro <= 1e5 mrad/s; mrad/s * us = 1e-3 urad).
void integrate(int32_t gyro, uint32_t now) {
    if (g.have_gyro) {
        uint32_t dt = now - g.last_gyro_at;
        if (dt > 1000000UL) dt = 1000000UL;  // after a long IMU outage: at most 1 s
        int32_t w2 = g.last_gyro + gyro;     // twice the mean rate
        int32_t ms = (int32_t)(dt / 1000), rest = (int32_t)(dt % 1000);
        // w2/2 * dt_us / 1000 urad = w2 * ms / 2 + w2 * rest / 2000
        int32_t whole = w2 * ms;                      // in 1/2 urad
        int32_t part = w2 * rest + g.theta_rem;       // in 1/2000 urad
        g.theta_urad += whole / 2 + part / 2000;
        g.theta_rem = part % 2000 + (whole % 2) * 1000;
        if (g.theta_urad > 1000000000L) g.theta_urad = 1000000000L;
        if (g.theta_urad < -1000000000L) g.theta_urad = -1000000000L;
    }
    g.have_gyro = true;
    g.last_gyro = gyro;
    g.last_gyro_at = now;
}

void sample_imu(uint32_t now) {
    Imu r = imu_read(now);
    g.imu_ok = r.ok;
    if (!r.ok) return;
    g.gyro = r.gyro;
    for (uint8_t k = 0; k < 3; k++) g.acc[k] = r.acc[k];
    integrate(r.gyro, now);
}

// ---- self-test: synthetic sensor values ----------------------------------------------------
const float kTwoPi = 6.2831853f;
const uint32_t kTriPeriodUs = 4000000UL;
const uint32_t kSinePeriodUs = 1000000UL;
const int32_t kGyroAmp = 500;                // mrad/s
const float kThetaAmp = 500.0f * 1000.0f / 6.2831853f;  // urad: the integral of 500 sin(2 pi t)

void selftest_begin(uint32_t now) {
    g.st_last = now;
    g.st_tri = 0;   // x = -100 mm, going up
    g.st_sine = 0;  // gyro = 0, theta = 0
    g.st_theta_zero = 0;
}

void selftest_advance(uint32_t now) {
    uint32_t dt = now - g.st_last;
    g.st_last = now;
    g.st_tri = (uint32_t)((g.st_tri + dt % kTriPeriodUs) % kTriPeriodUs);
    g.st_sine = (uint32_t)((g.st_sine + dt % kSinePeriodUs) % kSinePeriodUs);
}

// x of the triangle in um: -100 mm -> +100 mm in 2 s, and back in 2 s (0.1 um per us).
int32_t selftest_x_um() {
    uint32_t p = g.st_tri;
    return p < 2000000UL ? -100000L + (int32_t)(p / 10) : 100000L - (int32_t)((p - 2000000UL) / 10);
}

float selftest_phase() { return kTwoPi * (float)g.st_sine / (float)kSinePeriodUs; }

int32_t selftest_theta_raw() { return (int32_t)lroundf(kThetaAmp * (1.0f - cosf(selftest_phase()))); }

// ---- output -------------------------------------------------------------------------------
char g_out[kMaxLine + 4];

void send_line(Writer &w) {
    uint8_t n = w.finish();
    if (n) tx_write(g_out, n);
}

void send_hello() {
    Writer w(g_out, sizeof g_out);
    w.begin("HELLO").u32(kVersion).str(S2R_DEVICE_NAME).str(S2R_FW_VERSION).str(g.selftest ? "selftest" : "run");
    send_line(w);
}

void send_ack(uint32_t seq, MsgType t) {
    Writer w(g_out, sizeof g_out);
    w.begin("ACK").u32(seq).str(type_name(t));
    send_line(w);
}

void send_err(bool have_seq, uint32_t seq, const char *code) {
    Writer w(g_out, sizeof g_out);
    w.begin("ERR");
    if (have_seq) w.u32(seq);
    else w.empty();
    w.str(code);
    send_line(w);
}

// t_us: when it happened (the main loop's clock reading that saw it)
void send_event(uint32_t t_us, const char *name) {
    Writer w(g_out, sizeof g_out);
    w.begin("EVENT").u32(t_us).str(name);
    send_line(w);
}

// Read the sensors (or make them up) and send one frame.
void send_frame(uint32_t now) {
    int32_t rn, rp, x = 0, theta = 0;
    bool have_x, have_theta, imu_ok;
    int32_t gyro = 0, acc[3] = {0, 0, 0};
    uint16_t flags = 0;
    if (g.selftest) {
        selftest_advance(now);
        int32_t xu = selftest_x_um();
        int32_t xmm = xu >= 0 ? (xu + 500) / 1000 : -((-xu + 500) / 1000);
        rn = S2R_TRACK_SPAN_MM / 2 + xmm;
        rp = S2R_TRACK_SPAN_MM - rn;
        gyro = (int32_t)lroundf((float)kGyroAmp * sinf(selftest_phase()));
        acc[2] = 9810;
        imu_ok = true;
        theta = selftest_theta_raw() - g.st_theta_zero;
        have_theta = true;
        flags |= FLAG_SELFTEST;
    } else {
        sample_imu(now);
        g.next_imu_at = now + kImuIntervalUs;
        rn = sonar_range(0, now);
        rp = sonar_range(1, now);
        imu_ok = g.imu_ok;
        if (imu_ok) {
            gyro = g.gyro;
            for (uint8_t k = 0; k < 3; k++) acc[k] = g.acc[k];
        }
        theta = g.theta_urad;
        have_theta = g.have_gyro && imu_ok;  // not computed while the IMU fails
    }
    have_x = rn >= 0 && rp >= 0;
    if (rn < 0) flags |= FLAG_RANGE_NEG_MISSING;
    if (rp < 0) flags |= FLAG_RANGE_POS_MISSING;
    if (have_x) {
        x = (rn - rp) * 500L;  // (range_neg - range_pos) / 2, mm -> um
        int32_t d = rn + rp - S2R_TRACK_SPAN_MM;
        if (d > (int32_t)kDisagreeMm || d < -(int32_t)kDisagreeMm) flags |= FLAG_DISAGREE;
    }
    if (!imu_ok) flags |= FLAG_IMU_FAILED;
    if (g.watchdog_tripped) flags |= FLAG_WATCHDOG;
    if (motor_enabled()) flags |= FLAG_MOTOR_ENABLED;

    Writer w(g_out, sizeof g_out);
    w.begin("F").u32(g.seq).u32(now).i32(g.u).u32(g.cmd_seq);
    if (rn >= 0) w.u32((uint32_t)rn); else w.empty();
    if (rp >= 0) w.u32((uint32_t)rp); else w.empty();
    if (imu_ok) w.i32(gyro).i32(acc[0]).i32(acc[1]).i32(acc[2]);
    else w.empty().empty().empty().empty();
    if (have_x) w.i32(x); else w.empty();
    if (have_theta) w.i32(theta); else w.empty();
    w.hex(flags);
    uint8_t n = w.finish();
    // A frame that does not fit in the transmit buffer is dropped, not delayed: the next
    // frame keeps its time and the host sees the gap in seq ("frames were lost"). At
    // 115200 baud a full frame (~70 bytes) takes ~6 ms, so PERIOD 5 loses some.
    if (n && tx_free() >= n) tx_write(g_out, n);
    g.seq++;
}

// ---- commands -------------------------------------------------------------------------------
void start(uint32_t now) {
    g.started = true;
    g.seq = 0;
    g.u = 0;
    g.watchdog_tripped = false;
    g.last_u_at = now;
    g.next_frame_at = now + (uint32_t)g.period_ms * 1000UL;
    motor_update();
}

void handle_command(const Message &m, uint32_t now) {
    uint32_t seq = m.f[0].num;
    switch (m.type) {
    case H_U:
        if (!g.started) {
            send_err(true, seq, "state");
            return;
        }
        g.u = (int16_t)m.f[1].i();
        g.cmd_seq = seq;
        g.last_u_at = now;
        g.watchdog_tripped = false;
        motor_update();
        return;  // no ACK: the next frame shows u and cmd_seq
    case H_PERIOD:
        g.period_ms = (uint16_t)m.f[1].num;
        if (g.started) g.next_frame_at = now + (uint32_t)g.period_ms * 1000UL;
        break;
    case H_START:
        start(now);
        send_event(now, "STARTED");
        break;
    case H_STOP: {
        bool was = g.started;
        g.started = false;
        g.u = 0;
        g.watchdog_tripped = false;
        motor_update();
        if (was) send_event(now, "STOPPED");
        break;
    }
    case H_ZERO:
        if (g.selftest) g.st_theta_zero = selftest_theta_raw();
        g.theta_urad = 0;
        g.theta_rem = 0;
        send_event(now, "ZEROED");
        break;
    case H_SELFTEST: {
        bool on = m.f[1].num != 0;
        if (on != g.selftest) {
            g.selftest = on;
            if (on) selftest_begin(now);
            g.u = 0;  // a mode change never carries a command over to the motor
            motor_update();
        }
        break;
    }
    case H_WATCHDOG:
        g.watchdog_ms = (uint16_t)m.f[1].num;
        break;
    case H_DEADBAND:
        g.deadband = (uint16_t)m.f[1].num;
        motor_update();
        break;
    case H_HELLO:
        send_hello();
        break;
    case H_PING:
    default:
        break;
    }
    send_ack(seq, m.type);
}

// ---- the receive line ----------------------------------------------------------------------
char g_line[kMaxLine + 2];  // 120 bytes, a '\r', and one more to see that it is too long
uint8_t g_line_len = 0;
bool g_skipping = false;

void handle_line(uint32_t now) {
    Message m;
    Reason r = parse_line(g_line, g_line_len, FROM_HOST, &m);
    if (r == OK) handle_command(m, now);
    else send_err(m.seq_ok && r != CHECKSUM, m.seq, reason_name(r));
}

void poll_rx(uint32_t now) {
    int16_t c;
    while ((c = rx_byte()) >= 0) {
        if (c == '\n') {
            bool skip = g_skipping;
            g_skipping = false;
            uint8_t n = g_line_len;
            if (n > 0 && g_line[n - 1] == '\r') n--;
            if (!skip && n > 0) handle_line(now);  // empty lines are ignored
            g_line_len = 0;
            continue;
        }
        if (g_skipping) continue;
        if (g_line_len >= sizeof g_line) {  // 122 bytes without a '\n': too long
            g_skipping = true;
            g_line_len = 0;
            send_err(false, 0, "too_long");
            continue;
        }
        g_line[g_line_len++] = (char)c;
    }
}

void check_watchdog(uint32_t now) {
    if (!g.started || g.watchdog_tripped) return;
    if ((uint32_t)(now - g.last_u_at) > (uint32_t)g.watchdog_ms * 1000UL) {
        g.watchdog_tripped = true;
        g.u = 0;
        motor_update();
        send_event(now, "WATCHDOG");
    }
}

#if S2R_SELFTEST_AT_BOOT
uint16_t g_sim_frames = 0;

// The end of a simavr run: let the UART finish, then sleep with interrupts off (simavr exits).
void sim_halt() {
    while (!tx_idle()) {
    }
    cli();
    sleep_mode();
}
#endif
#if S2R_SIM_SCRIPT
#include "sim_script.h"
#endif

void setup_device() {
    cli();
    clock_init();
    uart_init();
    motor_init();
    sonar_init();
    twi_init();
    g.period_ms = kDefaultPeriodMs;
    g.watchdog_ms = kDefaultWatchdogMs;
    sei();
    uint32_t now = clock_us();
    g.next_imu_at = now;
#if S2R_SELFTEST_AT_BOOT
    g.selftest = true;
    g.period_ms = S2R_SIM_PERIOD_MS;
    selftest_begin(now);
#endif
    // A reset can cut a line short in the middle of its bytes: the host would read what was
    // sent before it and the banner as one bad line. An empty line first ends it (receivers
    // ignore empty lines), so the banner is read whole and the host sees the reboot.
    tx_byte('\n');
    send_hello();
#if S2R_SELFTEST_AT_BOOT && !S2R_SIM_SCRIPT
    start(clock_us());  // no host in CI: stream at once
#endif
}

void loop_device() {
    uint32_t now = clock_us();
#if S2R_SIM_SCRIPT
    if (sim_script_poll(now)) {
        g.started = false;
        motor_update();
        sim_halt();
    }
#endif
    poll_rx(now);
    now = clock_us();
    check_watchdog(now);
    if (g.started && (int32_t)(now - g.next_frame_at) >= 0) {
        g.next_frame_at += (uint32_t)g.period_ms * 1000UL;
        if ((int32_t)(now - g.next_frame_at) >= 0)  // late by a whole period: skip ahead
            g.next_frame_at = now + (uint32_t)g.period_ms * 1000UL;
        send_frame(now);
#if S2R_SELFTEST_AT_BOOT && !S2R_SIM_SCRIPT
        if (++g_sim_frames >= S2R_SIM_FRAMES) {
            g.started = false;
            motor_update();
            sim_halt();
        }
#endif
        return;
    }
    if (!g.selftest) {
        sonar_poll(now);
        if ((int32_t)(now - g.next_imu_at) >= 0) {
            g.next_imu_at = now + kImuIntervalUs;
            sample_imu(now);
        }
    }
}

#ifdef ARDUINO
// The Arduino IDE's core provides main(): it calls these.
void setup() { setup_device(); }
void loop() { loop_device(); }
#else
int main() {
    setup_device();
    for (;;) loop_device();
}
#endif
