/* s2r_hil: the s2r-uno firmware in the loop.
 *
 * Runs the unmodified firmware ELF (the s2r_uno.elf that `make -C firmware` builds) on
 * simavr's ATmega328P at 16 MHz and attaches the rig's hardware as simavr parts:
 *
 *   - an MPU6050 on the TWI bus (address 0x68): its registers (PWR_MGMT_1, CONFIG,
 *     GYRO_CONFIG, ACCEL_CONFIG as the firmware writes them, WHO_AM_I 0x68), and the
 *     accelerometer and gyro data registers 0x3B-0x48 computed from the physical values
 *     the driver sends (m/s^2 and rad/s in the sensor's axes) in the full-scale range the
 *     firmware configured; it can NACK its address or stall the bus (SCL held low) on demand;
 *   - two US-100 on D4/D2 ("neg") and D5/D3 ("pos"): a trigger pulse (rising then falling
 *     edge on Trig) is answered ECHO_DELAY_US later by an echo pulse on the INT pin whose
 *     width is the range at the speed of sound the firmware assumes (0.1715 mm per us,
 *     there and back); on demand, no echo at all;
 *   - the motor driver: the duty of OC1A (OCR1A / (ICR1 + 1) while COM1A1 connects the
 *     pin) and the direction pin D8, reported to the driver after each step;
 *   - the UART: bytes from the host are fed to the USART one per byte time at 115200 baud
 *     (10 bits, 1389 cycles); bytes the firmware sends (simavr times them by UBRR) are
 *     returned to the driver with the cycle they left at.
 *
 * The driver (s2r_sysid/rig/firmware.py) runs this program as a subprocess and talks to it
 * over stdin/stdout in little-endian binary records, one request and one reply per step:
 *
 *   request: "S2RQ", u32 cycles to run, u32 flags, f64 range_neg_m, f64 range_pos_m,
 *            f64 gyro[3] (rad/s), f64 acc[3] (m/s^2), u32 n, n bytes from the host
 *   reply:   "S2RP", u64 cycle (after the step), u32 cpu state, u32 pins (bit0 D8 dir,
 *            bit1 PWM connected, bit2 D13 LED), u32 OCR1A, u32 ICR1, u32 i2c reads,
 *            u32 n_echo, u32 n_tx, n_echo x {u32 sensor, u32 0, u64 rise cycle, f64 width us},
 *            n_tx x {u64 cycle, u32 byte}
 *
 * flags: 1 reset the AVR now (as the reset pin would), 2 MPU6050 NACKs, 4 MPU6050 stalls
 * the bus, 8 no echo from "neg", 16 no echo from "pos", 32 quit.
 * Time is emulated: only the cycle count advances the part models.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_twi.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>
#include <simavr/sim_time.h>

#define F_CPU_HZ 16000000UL
#define BYTE_CYCLES ((F_CPU_HZ * 10UL) / 115200UL) /* 1389: one 8N1 byte at the host's 115200 baud */
#define ECHO_DELAY_US 100.0                        /* trigger's falling edge to the echo's rising edge */
#define MM_PER_US 0.1715                           /* the firmware's 343 m/s, there and back */
#define MPU_ADDR 0x68

enum { F_RESET = 1, F_IMU_NACK = 2, F_IMU_STALL = 4, F_NO_ECHO_NEG = 8, F_NO_ECHO_POS = 16, F_QUIT = 32 };

/* TWCR (data space 0xBC) and its TWINT bit; Timer1 and port B registers (data space). */
#define R_TWCR 0xBC
#define R_TCCR1A 0x80
#define R_ICR1L 0x86
#define R_OCR1AL 0x88
#define R_PORTB 0x25

typedef struct {
    uint32_t flags;
    double range[2];
    double gyro[3];
    double acc[3];
} inputs_t;

typedef struct {
    uint32_t sensor, pad;
    uint64_t rise;
    double width_us;
} echo_rec_t;

typedef struct {
    uint64_t cycle;
    uint32_t byte;
} __attribute__((packed)) tx_rec_t;

static avr_t *avr;
static FILE *pipe_out; /* the replies: fd 1 as it was given; simavr's own prints go to stderr */
static inputs_t in;

/* ---- growable output records of one step ---- */
static echo_rec_t echo_out[64];
static uint32_t n_echo_out;
static tx_rec_t *tx_out;
static uint32_t n_tx_out, cap_tx_out;

/* ---- host -> AVR bytes, fed one per byte time ---- */
static uint8_t rx_q[1 << 16];
static uint32_t rx_head, rx_tail; /* indices into rx_q, wrap with the mask */
static int rx_pumping;
static avr_irq_t *uart_in_irq;

static avr_cycle_count_t rx_pump(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)param;
    if (rx_head == rx_tail) {
        rx_pumping = 0;
        return 0;
    }
    uint8_t b = rx_q[rx_tail & 0xFFFF];
    rx_tail++;
    avr_raise_irq(uart_in_irq, b);
    return when + BYTE_CYCLES;
}

static void rx_push(const uint8_t *b, uint32_t n) {
    for (uint32_t i = 0; i < n; i++) {
        if (rx_head - rx_tail >= sizeof rx_q) break; /* never: the driver sends little */
        rx_q[rx_head & 0xFFFF] = b[i];
        rx_head++;
    }
    if (!rx_pumping && rx_head != rx_tail) {
        rx_pumping = 1;
        avr_cycle_timer_register(avr, 1, rx_pump, NULL);
    }
}

static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (n_tx_out == cap_tx_out) {
        cap_tx_out = cap_tx_out ? 2 * cap_tx_out : 1024;
        tx_out = realloc(tx_out, cap_tx_out * sizeof *tx_out);
        if (!tx_out) exit(3);
    }
    tx_out[n_tx_out].cycle = avr->cycle;
    tx_out[n_tx_out].byte = value & 0xFF;
    n_tx_out++;
}

/* ---- MPU6050 ---- */
typedef struct {
    avr_irq_t *irq; /* TWI_IRQ_INPUT, TWI_IRQ_OUTPUT */
    uint8_t reg[128];
    uint8_t ptr;
    int selected;   /* 0, or 1 for write, 2 for read */
    int have_ptr;   /* the register pointer was written in this write transaction */
    uint8_t snap[14];
    uint32_t reads; /* read transactions answered */
} mpu_t;
static mpu_t mpu;
static uint32_t twi_fixes; /* address-phase statuses corrected (see twi_status_hook) */

static int16_t sat16(double v) {
    if (v > 32767.0) return 32767;
    if (v < -32768.0) return -32768;
    return (int16_t)lround(v);
}

/* The data registers 0x3B-0x48 from the inputs, in the configured full-scale ranges.
 * Asleep (PWR_MGMT_1 bit 6, its reset value 0x40) the data registers read 0. */
static void mpu_snapshot(void) {
    memset(mpu.snap, 0, sizeof mpu.snap);
    if (mpu.reg[0x6B] & 0x40) return;
    /* the datasheet's sensitivities (PS-MPU-6000A 6.1, 6.2) for FS_SEL / AFS_SEL 0-3 */
    static const double lsb_per_dps[4] = {131.0, 65.5, 32.8, 16.4};
    static const double lsb_per_g[4] = {16384.0, 8192.0, 4096.0, 2048.0};
    double lsb_g = lsb_per_g[(mpu.reg[0x1C] >> 3) & 3];
    double lsb_dps = lsb_per_dps[(mpu.reg[0x1B] >> 3) & 3];
    for (int k = 0; k < 3; k++) {
        int16_t a = sat16(in.acc[k] / 9.80665 * lsb_g);
        int16_t w = sat16(in.gyro[k] * (180.0 / M_PI) * lsb_dps);
        mpu.snap[2 * k] = (uint8_t)((uint16_t)a >> 8);
        mpu.snap[2 * k + 1] = (uint8_t)a;
        mpu.snap[8 + 2 * k] = (uint8_t)((uint16_t)w >> 8);
        mpu.snap[9 + 2 * k] = (uint8_t)w;
    }
    int16_t temp = (int16_t)((25.0 - 36.53) * 340.0); /* 25 degC */
    mpu.snap[6] = (uint8_t)((uint16_t)temp >> 8);
    mpu.snap[7] = (uint8_t)temp;
}

static uint8_t mpu_read_reg(uint8_t r) {
    if (r >= 0x3B && r <= 0x48) return mpu.snap[r - 0x3B];
    return mpu.reg[r & 0x7F];
}

static void mpu_reg_write(uint8_t r, uint8_t v) {
    r &= 0x7F;
    if (r == 0x6B && (v & 0x80)) { /* DEVICE_RESET */
        memset(mpu.reg, 0, sizeof mpu.reg);
        mpu.reg[0x6B] = 0x40;
        mpu.reg[0x75] = MPU_ADDR;
        return;
    }
    if (r == 0x75 || (r >= 0x3B && r <= 0x60)) return; /* read-only */
    mpu.reg[r] = v;
}

/* simavr 1.6 reports SLA+W as a data byte: status 0x28/0x30 where the ATmega328P gives
 * 0x18 (SLA+W, ACK) / 0x20 (SLA+W, NACK). The status IRQ comes right after the register
 * is set, so the status of an address phase is put right here. */
static int sla_w_pending;
static void twi_status_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (!sla_w_pending) return;
    sla_w_pending = 0;
    if (value == 0x28 || value == 0x30) {
        avr->data[0xB9] = (uint8_t)((value == 0x28 ? 0x18 : 0x20) | (avr->data[0xB9] & 0x03));
        twi_fixes++;
    }
}

static void mpu_twi_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    avr_twi_msg_irq_t v;
    v.u.v = value;
    /* simavr 1.6 does not clear TWINT when the firmware writes a 1 to it (the ATmega328P
     * does): a polled master would see the previous step's flag at once. Each master
     * transfer step (address, data byte out or in) clears it here; simavr's status
     * timer sets it when the step completes. */
    if (v.u.twi.msg & (TWI_COND_START | TWI_COND_WRITE | TWI_COND_READ)) avr->data[R_TWCR] &= (uint8_t)~0x80;
    if (v.u.twi.msg & TWI_COND_START) sla_w_pending = !(v.u.twi.addr & 1);
    if (v.u.twi.msg & TWI_COND_STOP) {
        mpu.selected = 0;
    }
    if (v.u.twi.msg & TWI_COND_START) {
        mpu.selected = 0;
        if ((v.u.twi.addr >> 1) == MPU_ADDR && !(in.flags & (F_IMU_NACK | F_IMU_STALL))) {
            mpu.selected = (v.u.twi.addr & 1) ? 2 : 1;
            mpu.have_ptr = 0;
            if (mpu.selected == 2) {
                mpu_snapshot(); /* the burst reads one consistent sample, as the shadow registers do */
                mpu.reads++;
            }
            avr_raise_irq(mpu.irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, mpu.selected, 1));
        }
    }
    if (!mpu.selected) return;
    if (v.u.twi.msg & TWI_COND_WRITE) {
        avr_raise_irq(mpu.irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, mpu.selected, 1));
        if (!mpu.have_ptr) {
            mpu.ptr = v.u.twi.data & 0x7F;
            mpu.have_ptr = 1;
        } else {
            mpu_reg_write(mpu.ptr, v.u.twi.data);
            mpu.ptr = (mpu.ptr + 1) & 0x7F;
        }
    }
    if (v.u.twi.msg & TWI_COND_READ) {
        uint8_t d = mpu_read_reg(mpu.ptr);
        mpu.ptr = (mpu.ptr + 1) & 0x7F;
        avr_raise_irq(mpu.irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_READ, mpu.selected, d));
    }
}

/* A stalled bus (a slave holding SCL low): the TWI never completes its step, i.e. TWINT
 * stays clear. simavr's TWI always completes, so while stalling, clear TWINT again. */
static avr_cycle_count_t stall_tick(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)param;
    if (!(in.flags & F_IMU_STALL)) return 0;
    a->data[R_TWCR] &= (uint8_t)~0x80;
    return when + 16;
}

/* ---- US-100 ---- */
typedef struct {
    int idx;            /* 0 neg (D4 trig, D2 echo), 1 pos (D5 trig, D3 echo) */
    avr_irq_t *echo;    /* the PIND pin irq of the echo line */
    uint64_t trig_rise; /* cycle of Trig's rising edge */
    int trig_high;
    double width_us;
    int busy;
} sonar_t;
static sonar_t sonar[2];

static avr_cycle_count_t echo_fall(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)when;
    (void)a;
    sonar_t *s = param;
    avr_raise_irq(s->echo, 0);
    s->busy = 0;
    return 0;
}

static avr_cycle_count_t echo_rise(avr_t *a, avr_cycle_count_t when, void *param) {
    sonar_t *s = param;
    avr_raise_irq(s->echo, 1);
    if (n_echo_out < sizeof echo_out / sizeof echo_out[0]) {
        echo_rec_t *e = &echo_out[n_echo_out++];
        e->sensor = (uint32_t)s->idx;
        e->pad = 0;
        e->rise = a->cycle;
        e->width_us = s->width_us;
    }
    avr_cycle_timer_register(a, (avr_cycle_count_t)llround(s->width_us * (F_CPU_HZ / 1e6)), echo_fall, s);
    (void)when;
    return 0;
}

static void trig_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    sonar_t *s = param;
    if (value && !s->trig_high) {
        s->trig_high = 1;
        s->trig_rise = avr->cycle;
    } else if (!value && s->trig_high) {
        s->trig_high = 0;
        uint64_t len = avr->cycle - s->trig_rise;
        if (len < 10 * (F_CPU_HZ / 1000000UL)) return; /* a US-100 needs >= 10 us */
        if (s->busy) return;                            /* still measuring */
        if (in.flags & (s->idx == 0 ? F_NO_ECHO_NEG : F_NO_ECHO_POS)) return;
        double r = in.range[s->idx];
        if (!(r > 0.0) || r > 4.5) return; /* out of its range: no echo */
        s->width_us = r * 1000.0 / MM_PER_US;
        s->busy = 1;
        avr_cycle_timer_register_usec(avr, (uint32_t)ECHO_DELAY_US, echo_rise, s);
    }
}

/* ---- the motor driver pins ---- */
static uint32_t pins_now(void) {
    uint32_t p = 0;
    uint8_t portb = avr->data[R_PORTB];
    if (portb & 0x01) p |= 1;                 /* D8 = PB0: direction */
    if (avr->data[R_TCCR1A] & 0x80) p |= 2;   /* COM1A1: OC1A (D9) driven by the PWM */
    if (portb & 0x20) p |= 4;                 /* D13 = PB5: LED */
    return p;
}
static uint32_t reg16(uint16_t lo) { return (uint32_t)avr->data[lo] | ((uint32_t)avr->data[lo + 1] << 8); }

/* simavr 1.6 computes the byte time when UBRR0 is written, from U2X0 as it is then; the
 * firmware (rightly) writes UBRR0 before UCSR0A = U2X0, so simavr would send at half the
 * rate, and counts a parity bit that 8N1 does not have. Each step sets the byte time from
 * the registers as they are: (UBRR0 + 1) * (U2X0 ? 8 : 16) cycles a bit, 10 bits. */
static avr_uart_t *uart0;
static uint32_t uart_cycles_per_byte(void) {
    uint32_t ubrr = (uint32_t)avr->data[0xC4] | ((uint32_t)(avr->data[0xC5] & 0x0F) << 8);
    uint32_t per_bit = (ubrr + 1) * ((avr->data[0xC0] & 0x02) ? 8 : 16);
    return per_bit * 10;
}

/* ---- the pipe ---- */
static int read_all(void *buf, size_t n) {
    size_t got = 0;
    while (got < n) {
        size_t k = fread((char *)buf + got, 1, n - got, stdin);
        if (k == 0) return -1;
        got += k;
    }
    return 0;
}

static void write_all(const void *buf, size_t n) {
    if (n && fwrite(buf, 1, n, pipe_out) != n) exit(2);
}

static void attach_parts(void) {
    uint32_t f = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
    f &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
    for (avr_io_t *io = avr->io_port; io; io = io->next)
        if (io->kind && !strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0') uart0 = (avr_uart_t *)io;
    if (!uart0) {
        fprintf(stderr, "s2r_hil: no UART0 in simavr's atmega328p\n");
        exit(1);
    }
    uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);

    static const char *mpu_names[2] = {"8<mpu6050.in", "32>mpu6050.out"};
    mpu.irq = avr_alloc_irq(&avr->irq_pool, 0, 2, mpu_names);
    avr_irq_register_notify(mpu.irq + TWI_IRQ_OUTPUT, mpu_twi_hook, NULL);
    avr_connect_irq(mpu.irq + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
    avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), mpu.irq + TWI_IRQ_OUTPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_STATUS), twi_status_hook, NULL);
    memset(mpu.reg, 0, sizeof mpu.reg);
    mpu.reg[0x6B] = 0x40; /* asleep after power-up */
    mpu.reg[0x75] = MPU_ADDR;

    for (int i = 0; i < 2; i++) {
        sonar[i].idx = i;
        sonar[i].echo = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), i == 0 ? 2 : 3);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), i == 0 ? 4 : 5), trig_hook,
                                &sonar[i]);
    }
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s FIRMWARE.elf  (requests on stdin, replies on stdout)\n", argv[0]);
        return 1;
    }
    int fd = dup(1);
    if (fd < 0 || dup2(2, 1) < 0 || !(pipe_out = fdopen(fd, "wb"))) return 1;
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "s2r_hil: %s: cannot read the ELF\n", argv[1]);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "s2r_hil: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr->log = 1;
    fw.frequency = F_CPU_HZ;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU_HZ;
    attach_parts();
    setvbuf(pipe_out, NULL, _IOFBF, 1 << 16);
    fprintf(stderr, "s2r_hil: %s on atmega328p at 16 MHz\n", argv[1]);

    for (;;) {
        char magic[4];
        uint32_t cycles, nrx;
        if (read_all(magic, 4) || memcmp(magic, "S2RQ", 4)) break;
        if (read_all(&cycles, 4) || read_all(&in.flags, 4) || read_all(in.range, sizeof in.range) ||
            read_all(in.gyro, sizeof in.gyro) || read_all(in.acc, sizeof in.acc) || read_all(&nrx, 4))
            break;
        static uint8_t rxb[1 << 16];
        if (nrx > sizeof rxb || read_all(rxb, nrx)) break;
        if (in.flags & F_QUIT) break;
        if (in.flags & F_RESET) {
            avr_reset(avr); /* the reset pin: registers and RAM as after power-up; timers cancelled */
            rx_pumping = 0;
            rx_head = rx_tail = 0;
            for (int i = 0; i < 2; i++) sonar[i].busy = sonar[i].trig_high = 0;
        }
        if (in.flags & F_IMU_STALL) avr_cycle_timer_register(avr, 1, stall_tick, NULL);
        uart0->cycles_per_byte = uart_cycles_per_byte();
        rx_push(rxb, nrx);
        n_echo_out = 0;
        n_tx_out = 0;
        uint64_t end = avr->cycle + cycles;
        int state = avr->state;
        while (avr->cycle < end) {
            state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) break;
        }
        if ((state == cpu_Done || state == cpu_Crashed) && avr->cycle < end) avr->cycle = end;
        uint32_t hdr[7] = {(uint32_t)state, pins_now(), reg16(R_OCR1AL), reg16(R_ICR1L), mpu.reads, n_echo_out,
                           n_tx_out};
        uint64_t cyc = avr->cycle;
        write_all("S2RP", 4);
        write_all(&cyc, 8);
        write_all(hdr, sizeof hdr);
        write_all(echo_out, n_echo_out * sizeof echo_out[0]);
        write_all(tx_out, n_tx_out * sizeof *tx_out);
        fflush(pipe_out);
    }
    return 0;
}
