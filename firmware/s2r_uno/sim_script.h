// A scripted host for the simavr test of the command handling (S2R_SIM_SCRIPT=1; only
// with S2R_SELFTEST_AT_BOOT=1). simavr's command line cannot type into the UART, so these
// lines are pushed into the receive ring at fixed times after reset, one byte per pass of
// the main loop, exactly as the UART interrupt would. A line without '*' gets its "*CC"
// appended here (crc8); a line with one is sent as written (the bad ones). After the
// last line the CPU stops (cli; sleep), which ends simavr's run.
// tests/test_firmware.py knows this script and checks the device's replies.
#ifndef S2R_SIM_SCRIPT_H
#define S2R_SIM_SCRIPT_H

#include <avr/pgmspace.h>

struct ScriptLine {
    uint16_t at_ms;
    const char *text;  // in flash
};

#define S2R_SCRIPT_LINE(name, s) static const char name[] PROGMEM = s
S2R_SCRIPT_LINE(k_s0, "PING,1");
S2R_SCRIPT_LINE(k_s1, "U,2,100");           // ERR,2,state: stopped
S2R_SCRIPT_LINE(k_s2, "PERIOD,3,50");
S2R_SCRIPT_LINE(k_s3, "ZERO,4");
S2R_SCRIPT_LINE(k_s4, "START,5");           // frames every 50 ms from 75 ms
S2R_SCRIPT_LINE(k_s5, "U,6,350");
S2R_SCRIPT_LINE(k_s6, "DEADBAND,7,80");
S2R_SCRIPT_LINE(k_s7, "U,8,200*00");        // ERR,,checksum
S2R_SCRIPT_LINE(k_s8, "U,9,1001");          // ERR,9,range
S2R_SCRIPT_LINE(k_s9, "JUMP,10");           // ERR,10,unknown_type
S2R_SCRIPT_LINE(k_s10, "HELLO,11");         // HELLO ... selftest, ACK
S2R_SCRIPT_LINE(k_s11, "\r");               // an empty line: ignored
S2R_SCRIPT_LINE(k_s12, "U,12,1*");          // ERR,,no_checksum
S2R_SCRIPT_LINE(k_s13,                      // ERR,,too_long (130 bytes)
                "PING,13,0000000000000000000000000000000000000000000000000000000000000000000000000000000000000"
                "000000000000000000000000000000000000*00");
// no U from 140 ms on: the watchdog (500 ms) stops the motor at 640 ms
S2R_SCRIPT_LINE(k_s14, "U,14,-200");        // u -200, flag 40 again
S2R_SCRIPT_LINE(k_s15, "SELFTEST,15,0");    // the real sensors: none under simavr
S2R_SCRIPT_LINE(k_s16, "HELLO,16");         // HELLO ... run
S2R_SCRIPT_LINE(k_s17, "U,17,500");
S2R_SCRIPT_LINE(k_s18, "STOP,18");          // EVENT STOPPED, ACK; no more frames
S2R_SCRIPT_LINE(k_s19, "U,19,0");           // ERR,19,state

static const ScriptLine k_script[] = {
    {5, k_s0},    {10, k_s1},   {15, k_s2},   {20, k_s3},   {25, k_s4},   {140, k_s5},  {150, k_s6},
    {160, k_s7},  {170, k_s8},  {180, k_s9},  {190, k_s10}, {195, k_s11}, {200, k_s12}, {210, k_s13},
    {800, k_s14}, {820, k_s15}, {830, k_s16}, {900, k_s17}, {1050, k_s18}, {1060, k_s19},
};
static const uint8_t k_script_len = sizeof k_script / sizeof k_script[0];
static const uint16_t k_script_end_ms = 1200;

static uint8_t g_script_i = 0;    // the line being sent
static uint8_t g_script_pos = 0;  // its next byte
static char g_script_cc[4];       // "*CC" of a line sent with its checksum
static uint8_t g_script_tail = 0; // 0: the text; 1..: "*CC\n" or "\n"

// One byte into the receive ring, as USART_RX_vect would put it; false if full.
static bool rx_inject(uint8_t c) {
    uint8_t sreg = SREG;
    cli();
    uint8_t next = (uint8_t)((g_rx_head + 1) & (kRxSize - 1));
    bool ok = next != g_rx_tail;
    if (ok) {
        g_rx[g_rx_head] = c;
        g_rx_head = next;
    }
    SREG = sreg;
    return ok;
}

// True when the script has ended.
static bool sim_script_poll(uint32_t now) {
    uint32_t ms = now / 1000;
    if (g_script_i >= k_script_len) return ms >= k_script_end_ms;
    const ScriptLine &l = k_script[g_script_i];
    if (ms < l.at_ms) return false;
    if (g_script_pos == 0 && g_script_tail == 0) {  // a new line: its checksum, unless it has one
        bool has_star = false, is_cr = false;
        uint8_t n = 0;
        for (char c; (c = (char)pgm_read_byte(l.text + n)) != 0; n++) {
            if (c == '*') has_star = true;
            if (c == '\r') is_cr = true;
        }
        g_script_cc[0] = 0;
        if (!has_star && !is_cr) {
            char body[kMaxLine + 1];
            for (uint8_t i = 0; i <= n; i++) body[i] = (char)pgm_read_byte(l.text + i);
            static const char hex[] = "0123456789ABCDEF";
            uint8_t c = crc8(body, n);
            g_script_cc[0] = '*';
            g_script_cc[1] = hex[c >> 4];
            g_script_cc[2] = hex[c & 0xF];
            g_script_cc[3] = 0;
        }
    }
    char c;
    if (g_script_tail == 0) {
        c = (char)pgm_read_byte(l.text + g_script_pos);
        if (c == 0) {
            g_script_tail = 1;
            return false;
        }
        if (rx_inject((uint8_t)c)) g_script_pos++;
        return false;
    }
    c = g_script_tail <= 3 && g_script_cc[0] ? g_script_cc[g_script_tail - 1] : '\n';
    if (c == 0) c = '\n';
    if (rx_inject((uint8_t)c)) {
        if (c == '\n') {
            g_script_i++;
            g_script_pos = 0;
            g_script_tail = 0;
        } else {
            g_script_tail++;
        }
    }
    return false;
}

#endif
