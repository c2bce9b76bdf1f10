// s2r-serial/1 (docs/serial-protocol.md): the device's side, in portable C++11.
//
// No STL, no heap, no <stdio.h>: the same file builds with avr-gcc for the ATmega328P
// (the Arduino Uno firmware, firmware/s2r_uno/) and with g++ on a PC (the vector test,
// firmware/protocol/test_vectors.cpp). The tables live in flash on the AVR (PROGMEM).
//
//   crc8()        CRC-8/SMBUS (poly 0x07, init 0, no reflection, no final XOR)
//   parse_line()  one line (the bytes before its '\n') -> Message, or an invalid-line Reason;
//                 both directions: device messages (what a host reads) and host commands
//                 (what the device reads), with the reasons of the document
//   Writer        builds "TYPE,FIELD,...*CC\n" in a caller's char buffer
#ifndef S2R_PROTOCOL_H
#define S2R_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

namespace s2r {

static const uint8_t kVersion = 1;
static const uint8_t kMaxLine = 120;  // bytes before the '\n' (a '\r' before it is not counted)
static const uint8_t kMaxFields = 13; // the F frame has the most fields

// Why a line is invalid (OK: it is valid). The names are the document's (reason_name()).
enum Reason : uint8_t { OK = 0, NO_CHECKSUM, CHECKSUM, SYNTAX, RANGE, TOO_LONG, UNKNOWN_TYPE, REASON_COUNT };

// Which end sent the line: the parser knows a different set of types for each.
enum Direction : uint8_t { FROM_DEVICE = 0, FROM_HOST = 1 };

// Message types. D_*: device -> host. H_*: host -> device (their field 0 is `seq`).
enum MsgType : uint8_t {
    T_NONE = 0,
    D_HELLO, D_F, D_ACK, D_ERR, D_EVENT,
    H_U, H_PERIOD, H_START, H_STOP, H_ZERO, H_SELFTEST, H_WATCHDOG, H_DEADBAND, H_HELLO, H_PING,
    TYPE_COUNT
};

// Field indices of the F frame (Message::f[]).
enum FrameField : uint8_t {
    F_SEQ = 0, F_T_US, F_U, F_CMD_SEQ, F_RANGE_NEG, F_RANGE_POS, F_GYRO, F_AX, F_AY, F_AZ, F_X, F_THETA, F_FLAGS
};

// Flag bits of the F frame.
enum Flag : uint16_t {
    FLAG_DISAGREE = 0x01, FLAG_RANGE_NEG_MISSING = 0x02, FLAG_RANGE_POS_MISSING = 0x04, FLAG_IMU_FAILED = 0x08,
    FLAG_WATCHDOG = 0x10, FLAG_SELFTEST = 0x20, FLAG_MOTOR_ENABLED = 0x40
};

// One parsed field. Numbers: `num` holds the value's 32 bits; a field whose range is
// unsigned (seq, t_us, cmd_seq, flags) reads it as uint32_t, a signed one through i().
// Text fields (names, types, the firmware text): `off`/`len` into the parsed line.
struct Value {
    uint32_t num;
    uint8_t off;
    uint8_t len;
    uint8_t present;  // 0: an empty optional field
    int32_t i() const { return (int32_t)num; }
};

struct Message {
    MsgType type;
    uint8_t nfields;     // the fields defined for this type (extra fields are not kept)
    Value f[kMaxFields];
    // after any result past the checksum: the command's seq if field 1 of the line is a
    // valid u32 (for "ERR,<seq>,<code>"), else seq_ok = 0
    uint8_t seq_ok;
    uint32_t seq;
};

uint8_t crc8(const char *s, size_t n);

// Parse one line: `len` bytes (without the '\n'; a trailing '\r' is dropped). The text
// fields of `out` point into `line`, which must outlive `out`. Returns OK or the reason.
// The checks run in the document's order: too_long, no_checksum, checksum, then syntax
// (characters, TYPE), unknown_type, then the fields one by one (syntax/range, the first
// failing field decides).
Reason parse_line(const char *line, size_t len, Direction dir, Message *out);

// "no_checksum", ... (a string in RAM on every platform), "ok" for OK.
const char *reason_name(Reason r);
// "HELLO", "F", "U", ... ; 0 for T_NONE. On the AVR this copies from flash into a static buffer.
const char *type_name(MsgType t);
// The number of fields defined for a type (host commands: seq included).
uint8_t field_count(MsgType t);
#ifndef __AVR__
// The document's name of field i of type t ("seq", "t_us", ...; host commands: "seq", then
// the argument's name). Host builds only (the vector test); 0 if out of range.
const char *field_name(MsgType t, uint8_t i);
// Whether field i of type t is text (name/type/mode/firmware) rather than a number.
bool field_is_text(MsgType t, uint8_t i);
#endif

// Builds one line in buf[cap]: begin("F"), then fields, then finish() appends "*CC\n".
// finish() returns the length including the '\n', or 0 if the line would be longer than
// kMaxLine bytes before the '\n' or does not fit in buf (nothing valid is then in buf).
class Writer {
public:
    Writer(char *buf, uint8_t cap) : buf_(buf), cap_(cap), n_(0), bad_(false) {}
    Writer &begin(const char *type);  // TYPE (no comma)
    Writer &u32(uint32_t v);          // ",123"
    Writer &i32(int32_t v);           // ",-123"
    Writer &hex(uint16_t v);          // ",1F" upper-case, no leading zeros
    Writer &str(const char *s);       // ",text" (the caller keeps to the field's characters)
    Writer &empty();                  // ","  (an absent optional value)
    uint8_t finish();
    uint8_t size() const { return n_; }
private:
    void put(char c);
    void puts(const char *s);
    char *buf_;
    uint8_t cap_;
    uint8_t n_;
    bool bad_;
};

}  // namespace s2r

#endif
