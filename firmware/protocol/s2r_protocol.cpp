// s2r-serial/1: CRC-8/SMBUS, the line parser (both directions) and the line writer.
// See s2r_protocol.h; the tables below are the document's field tables
// (docs/serial-protocol.md; s2r_sysid/protocol.py has the same ones).
#include "s2r_protocol.h"

#ifdef __AVR__
#include <avr/pgmspace.h>
#else
#define PROGMEM
#define pgm_read_byte(p) (*(const uint8_t *)(p))
#define pgm_read_dword(p) (*(const uint32_t *)(p))
#endif

namespace s2r {

uint8_t crc8(const char *s, size_t n) {
    uint8_t c = 0;
    for (size_t i = 0; i < n; i++) {
        c ^= (uint8_t)s[i];
        for (uint8_t b = 0; b < 8; b++) c = (c & 0x80) ? (uint8_t)((c << 1) ^ 0x07) : (uint8_t)(c << 1);
    }
    return c;
}

namespace {

// ---- field kinds: one byte per field, bit 7 = the field may be empty -------------------
// 0 ... 11: a decimal integer in range kRanges[kind]; then the non-numeric kinds.
enum Kind : uint8_t {
    R_U32 = 0, R_U, R_MM, R_GYRO, R_ACC, R_X, R_THETA, R_PROTO, R_PERIOD, R_ON, R_WD, R_DB,
    K_HEX16, K_NAME, K_TEXT, K_MODE, K_TYPE
};
const uint8_t OPT = 0x80;

struct Range {
    int32_t low;
    uint32_t high;
};
const Range kRanges[] PROGMEM = {
    {0, 4294967295UL},           // R_U32
    {-1000, 1000},               // R_U       1/1000
    {0, 10000},                  // R_MM      mm
    {-100000, 100000},           // R_GYRO    mrad/s
    {-200000, 200000},           // R_ACC     mm/s^2
    {-10000000L, 10000000UL},    // R_X       um
    {-1000000000L, 1000000000UL},// R_THETA   urad
    {1, 65535},                  // R_PROTO   (the Python parser's range; this document is 1)
    {5, 1000},                   // R_PERIOD  ms
    {0, 1},                      // R_ON
    {50, 10000},                 // R_WD      ms
    {0, 500},                    // R_DB      1/1000
};

struct TypeSpec {
    char name[9];
    uint8_t n;
    uint8_t spec[kMaxFields];
};
// Indexed by MsgType - 1. Host commands start with seq.
const TypeSpec kTypes[TYPE_COUNT - 1] PROGMEM = {
    {"HELLO", 4, {R_PROTO, K_NAME, K_TEXT, K_MODE}},
    {"F", 13, {R_U32, R_U32, R_U, R_U32, R_MM | OPT, R_MM | OPT, R_GYRO | OPT, R_ACC | OPT, R_ACC | OPT,
               R_ACC | OPT, R_X | OPT, R_THETA | OPT, K_HEX16}},
    {"ACK", 2, {R_U32, K_TYPE}},
    {"ERR", 2, {R_U32 | OPT, K_NAME}},
    {"EVENT", 2, {R_U32, K_NAME}},
    {"U", 2, {R_U32, R_U}},
    {"PERIOD", 2, {R_U32, R_PERIOD}},
    {"START", 1, {R_U32}},
    {"STOP", 1, {R_U32}},
    {"ZERO", 1, {R_U32}},
    {"SELFTEST", 2, {R_U32, R_ON}},
    {"WATCHDOG", 2, {R_U32, R_WD}},
    {"DEADBAND", 2, {R_U32, R_DB}},
    {"HELLO", 1, {R_U32}},
    {"PING", 1, {R_U32}},
};
const uint8_t kFirstHost = H_U;

bool is_digit(char c) { return c >= '0' && c <= '9'; }
bool is_upper(char c) { return c >= 'A' && c <= 'Z'; }
bool is_hex_upper(char c) { return is_digit(c) || (c >= 'A' && c <= 'F'); }
bool is_name_char(char c) {
    return is_digit(c) || is_upper(c) || (c >= 'a' && c <= 'z') || c == '_' || c == '-';
}
int hex_value(char c) { return is_digit(c) ? c - '0' : c - 'A' + 10; }

// TYPE: 1 to 8 upper-case letters.
bool is_type(const char *s, uint8_t n) {
    if (n < 1 || n > 8) return false;
    for (uint8_t i = 0; i < n; i++)
        if (!is_upper(s[i])) return false;
    return true;
}

// A decimal integer: 0 | -?[1-9][0-9]*. Sets neg/mag; over = the magnitude does not fit
// 32 bits (then it is outside every range). Returns false on a syntax error.
bool parse_decimal(const char *s, uint8_t n, bool *neg, uint32_t *mag, bool *over) {
    uint8_t i = 0;
    *neg = false;
    *mag = 0;
    *over = false;
    if (n == 0) return false;
    if (s[0] == '-') {
        *neg = true;
        i = 1;
    }
    if (i >= n) return false;                        // "-"
    if (s[i] == '0') return n == 1;                  // "0" only: no "-0", no leading zeros
    for (; i < n; i++) {
        if (!is_digit(s[i])) return false;
        uint8_t d = (uint8_t)(s[i] - '0');
        if (*mag > 429496729UL || (*mag == 429496729UL && d > 5)) *over = true;
        *mag = *mag * 10 + d;                        // meaningless once over
    }
    return true;
}

bool in_range(uint8_t kind, bool neg, uint32_t mag) {
    int32_t low = (int32_t)pgm_read_dword(&kRanges[kind].low);
    uint32_t high = pgm_read_dword(&kRanges[kind].high);
    if (neg) return low < 0 && mag <= (uint32_t)(-low);
    return (low <= 0 || mag >= (uint32_t)low) && mag <= high;
}

// A u32 decimal field (for the seq of ERR replies).
bool read_u32(const char *s, uint8_t n, uint32_t *v) {
    bool neg, over;
    if (!parse_decimal(s, n, &neg, v, &over)) return false;
    return !neg && !over;
}

bool text_is(const char *s, uint8_t n, const char *lit) {
    uint8_t i = 0;
    for (; i < n; i++)
        if (lit[i] == 0 || lit[i] != s[i]) return false;
    return lit[i] == 0;
}

// One field's text s[0..n) against its spec byte; fills v.
Reason parse_field(uint8_t spec, const char *s, uint8_t n, uint8_t off, Value *v) {
    uint8_t kind = spec & 0x7F;
    v->num = 0;
    v->off = off;
    v->len = n;
    v->present = n > 0;
    if (n == 0) return (spec & OPT) ? OK : SYNTAX;
    if (kind < K_HEX16) {
        bool neg, over;
        uint32_t mag;
        if (!parse_decimal(s, n, &neg, &mag, &over)) return SYNTAX;
        if (over || !in_range(kind, neg, mag)) return RANGE;
        v->num = neg ? (uint32_t)(-(int32_t)mag) : mag;
        return OK;
    }
    switch (kind) {
    case K_HEX16: {  // 0 | [1-9A-F][0-9A-F]*, at most FFFF
        if (s[0] == '0' && n > 1) return SYNTAX;
        uint32_t x = 0;
        bool over = false;
        for (uint8_t i = 0; i < n; i++) {
            if (!is_hex_upper(s[i])) return SYNTAX;
            if (x > 0xFFFF) over = true;
            else x = (x << 4) | (uint32_t)hex_value(s[i]);
        }
        if (over || x > 0xFFFF) return RANGE;
        v->num = x;
        return OK;
    }
    case K_NAME:
        for (uint8_t i = 0; i < n; i++)
            if (!is_name_char(s[i])) return SYNTAX;
        return OK;
    case K_TEXT:  // printable ASCII: the whole line is checked before the fields
        return OK;
    case K_MODE:
        return (text_is(s, n, "run") || text_is(s, n, "selftest")) ? OK : RANGE;
    case K_TYPE:
        return is_type(s, n) ? OK : SYNTAX;
    }
    return SYNTAX;
}

const char *const kReasonNames[REASON_COUNT] = {"ok", "no_checksum", "checksum", "syntax",
                                                "range", "too_long", "unknown_type"};

}  // namespace

const char *reason_name(Reason r) { return r < REASON_COUNT ? kReasonNames[r] : "?"; }

const char *type_name(MsgType t) {
    if (t == T_NONE || t >= TYPE_COUNT) return 0;
#ifdef __AVR__
    static char buf[9];
    for (uint8_t i = 0; i < 9; i++) buf[i] = (char)pgm_read_byte(&kTypes[t - 1].name[i]);
    return buf;
#else
    return kTypes[t - 1].name;
#endif
}

uint8_t field_count(MsgType t) {
    if (t == T_NONE || t >= TYPE_COUNT) return 0;
    return pgm_read_byte(&kTypes[t - 1].n);
}

#ifndef __AVR__
namespace {
const char *const kFieldNames[TYPE_COUNT - 1][kMaxFields] = {
    {"protocol", "device", "firmware", "mode"},
    {"seq", "t_us", "u", "cmd_seq", "range_neg", "range_pos", "gyro", "ax", "ay", "az", "x", "theta", "flags"},
    {"seq", "command"},
    {"seq", "code"},
    {"t_us", "name"},
    {"seq", "u"},
    {"seq", "ms"},
    {"seq"},
    {"seq"},
    {"seq"},
    {"seq", "on"},
    {"seq", "ms"},
    {"seq", "u"},
    {"seq"},
    {"seq"},
};
}  // namespace

const char *field_name(MsgType t, uint8_t i) {
    if (t == T_NONE || t >= TYPE_COUNT || i >= field_count(t)) return 0;
    return kFieldNames[t - 1][i];
}

bool field_is_text(MsgType t, uint8_t i) {
    if (t == T_NONE || t >= TYPE_COUNT || i >= field_count(t)) return false;
    return (kTypes[t - 1].spec[i] & 0x7F) > K_HEX16;
}
#endif

Reason parse_line(const char *line, size_t len, Direction dir, Message *out) {
    out->type = T_NONE;
    out->nfields = 0;
    out->seq_ok = 0;
    out->seq = 0;
    if (len > 0 && line[len - 1] == '\r') len--;
    if (len > kMaxLine) return TOO_LONG;
    // "*CC" at the end: the last '*' followed by exactly two upper-case hex digits
    size_t star = len;
    for (size_t i = len; i-- > 0;)
        if (line[i] == '*') {
            star = i;
            break;
        }
    if (star == len || len - star != 3 || !is_hex_upper(line[star + 1]) || !is_hex_upper(line[star + 2]))
        return NO_CHECKSUM;
    uint8_t want = (uint8_t)(hex_value(line[star + 1]) << 4 | hex_value(line[star + 2]));
    if (crc8(line, star) != want) return CHECKSUM;
    uint8_t n = (uint8_t)star;  // the body: TYPE,FIELD,...
    for (uint8_t i = 0; i < n; i++)
        if ((uint8_t)line[i] < 0x20 || (uint8_t)line[i] > 0x7E) return SYNTAX;  // control or not ASCII

    // token boundaries: token k is line[start[k] .. end[k])
    uint8_t tlen = 0;
    while (tlen < n && line[tlen] != ',') tlen++;
    // the seq of a command, for an ERR reply: field 1 when it reads as a u32
    if (tlen < n) {
        uint8_t s = (uint8_t)(tlen + 1), e = s;
        while (e < n && line[e] != ',') e++;
        uint32_t v;
        if (read_u32(line + s, (uint8_t)(e - s), &v)) {
            out->seq_ok = 1;
            out->seq = v;
        }
    }
    if (!is_type(line, tlen)) return SYNTAX;

    uint8_t first = dir == FROM_DEVICE ? (uint8_t)D_HELLO : kFirstHost;
    uint8_t last = dir == FROM_DEVICE ? (uint8_t)kFirstHost : (uint8_t)TYPE_COUNT;
    uint8_t t = T_NONE;
    for (uint8_t k = first; k < last && t == T_NONE; k++) {
        const char *nm = kTypes[k - 1].name;
        uint8_t i = 0;
        for (; i < tlen; i++)
            if ((char)pgm_read_byte(&nm[i]) != line[i]) break;
        if (i == tlen && pgm_read_byte(&nm[i]) == 0) t = k;
    }
    if (t == T_NONE) return UNKNOWN_TYPE;

    uint8_t nf = pgm_read_byte(&kTypes[t - 1].n);
    // count the fields first: too few is a syntax error before any value is looked at
    uint8_t have = 0;
    for (uint8_t i = tlen; i < n; i++)
        if (line[i] == ',') have++;
    if (have < nf) return SYNTAX;
    uint8_t pos = (uint8_t)(tlen + 1);
    for (uint8_t k = 0; k < nf; k++) {
        uint8_t e = pos;
        while (e < n && line[e] != ',') e++;
        Reason r = parse_field(pgm_read_byte(&kTypes[t - 1].spec[k]), line + pos, (uint8_t)(e - pos), pos, &out->f[k]);
        if (r != OK) return r;
        pos = (uint8_t)(e + 1);
    }
    // fields after the last defined one are ignored (a later version's)
    out->type = (MsgType)t;
    out->nfields = nf;
    return OK;
}

// ---- Writer ---------------------------------------------------------------------------
void Writer::put(char c) {
    if (n_ + 1 >= cap_ || n_ >= kMaxLine) {  // keep room for nothing past the limit
        bad_ = true;
        return;
    }
    buf_[n_++] = c;
}

void Writer::puts(const char *s) {
    while (*s) put(*s++);
}

Writer &Writer::begin(const char *type) {
    n_ = 0;
    bad_ = false;
    puts(type);
    return *this;
}

Writer &Writer::u32(uint32_t v) {
    char d[10];
    uint8_t k = 0;
    do {
        d[k++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    put(',');
    while (k) put(d[--k]);
    return *this;
}

Writer &Writer::i32(int32_t v) {
    if (v < 0) {
        put(',');
        put('-');
        // the magnitude as unsigned (also right for INT32_MIN); u32 adds its own comma,
        // so write the digits here
        uint32_t m = (uint32_t)0 - (uint32_t)v;
        char d[10];
        uint8_t k = 0;
        do {
            d[k++] = (char)('0' + m % 10);
            m /= 10;
        } while (m);
        while (k) put(d[--k]);
        return *this;
    }
    return u32((uint32_t)v);
}

Writer &Writer::hex(uint16_t v) {
    static const char digits[] = "0123456789ABCDEF";
    put(',');
    bool started = false;
    for (int8_t sh = 12; sh >= 0; sh -= 4) {
        uint8_t d = (uint8_t)((v >> sh) & 0xF);
        if (d || started || sh == 0) {
            put(digits[d]);
            started = true;
        }
    }
    return *this;
}

Writer &Writer::str(const char *s) {
    put(',');
    puts(s);
    return *this;
}

Writer &Writer::empty() {
    put(',');
    return *this;
}

uint8_t Writer::finish() {
    if (bad_ || n_ + 3 > kMaxLine || n_ + 4 > cap_) return 0;
    static const char digits[] = "0123456789ABCDEF";
    uint8_t c = crc8(buf_, n_);
    buf_[n_++] = '*';
    buf_[n_++] = digits[c >> 4];
    buf_[n_++] = digits[c & 0xF];
    buf_[n_++] = '\n';
    return n_;
}

}  // namespace s2r
