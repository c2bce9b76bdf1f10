"""Write vectors.json, the test vectors of s2r-serial/1 (docs/serial-protocol.md).

Run from the repository root: python firmware/protocol/make_vectors.py. The valid lines'
checksums come from the Python implementation; every line is then checked by both parsers
(tests/test_protocol.py runs the Python one and the C++ one built on the host), so a vector
that one of them reads differently fails there.
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from s2r_sysid.protocol import crc8, encode  # noqa: E402


def line(*parts) -> str:
    return encode(*parts).decode("ascii").rstrip("\n")


def with_cc(body: str) -> str:
    return f"{body}*{crc8(body.encode('latin-1')):02X}"


F = ("F", 17, 340000, 350, 16, 312, 288, -15, 120, -40, 9790, 12000, -2100, "60")
valid = [
    # device -> host
    {"direction": "device", "line": line("HELLO", 1, "s2r-uno", "0.1.0", "run"),
     "type": "HELLO", "fields": {"protocol": 1, "device": "s2r-uno", "firmware": "0.1.0", "mode": "run"}},
    {"direction": "device", "line": line("HELLO", 1, "virtual-study", "s2r-sysid 0.1", "selftest"),
     "type": "HELLO", "fields": {"protocol": 1, "device": "virtual-study", "firmware": "s2r-sysid 0.1",
                                 "mode": "selftest"}},
    {"direction": "device", "line": line(*F), "type": "F",
     "fields": {"seq": 17, "t_us": 340000, "u": 350, "cmd_seq": 16, "range_neg": 312, "range_pos": 288, "gyro": -15,
                "ax": 120, "ay": -40, "az": 9790, "x": 12000, "theta": -2100, "flags": 0x60}},
    {"direction": "device", "line": line("F", 0, 4294967295, -1000, 0, None, 288, None, None, None, None, None, None,
                                         "E"),
     "type": "F", "fields": {"seq": 0, "t_us": 4294967295, "u": -1000, "cmd_seq": 0, "range_neg": None,
                             "range_pos": 288, "gyro": None, "ax": None, "ay": None, "az": None, "x": None,
                             "theta": None, "flags": 0xE}},
    {"direction": "device", "line": line("F", 4294967295, 0, 0, 7, 0, 10000, 100000, -200000, 200000, 0, -10000000,
                                         1000000000, "FFFF"),
     "type": "F", "fields": {"seq": 4294967295, "t_us": 0, "u": 0, "cmd_seq": 7, "range_neg": 0, "range_pos": 10000,
                             "gyro": 100000, "ax": -200000, "ay": 200000, "az": 0, "x": -10000000,
                             "theta": 1000000000, "flags": 0xFFFF}},
    {"direction": "device", "line": line(*F, 42, "later"), "type": "F", "note": "extra fields are ignored",
     "fields": {"seq": 17, "t_us": 340000, "u": 350, "cmd_seq": 16, "range_neg": 312, "range_pos": 288, "gyro": -15,
                "ax": 120, "ay": -40, "az": 9790, "x": 12000, "theta": -2100, "flags": 0x60}},
    {"direction": "device", "line": line("F", 3, 60000, 0, 0, 312, 288, -15, 120, -40, 9790, 12000, -2100, "60")
     + "\r", "type": "F", "note": "a \\r before the \\n is ignored",
     "fields": {"seq": 3, "t_us": 60000, "u": 0, "cmd_seq": 0, "range_neg": 312, "range_pos": 288, "gyro": -15,
                "ax": 120, "ay": -40, "az": 9790, "x": 12000, "theta": -2100, "flags": 0x60}},
    {"direction": "device", "line": line("ACK", 3, "START"), "type": "ACK", "fields": {"seq": 3, "command": "START"}},
    {"direction": "device", "line": line("ERR", 9, "state"), "type": "ERR", "fields": {"seq": 9, "code": "state"}},
    {"direction": "device", "line": line("ERR", None, "checksum"), "type": "ERR",
     "fields": {"seq": None, "code": "checksum"}},
    {"direction": "device", "line": line("EVENT", 1500, "WATCHDOG"), "type": "EVENT",
     "fields": {"t_us": 1500, "name": "WATCHDOG"}},
    # host -> device
    {"direction": "host", "line": line("PING", 7), "type": "PING", "fields": {"seq": 7}},
    {"direction": "host", "line": line("U", 4, 350), "type": "U", "fields": {"seq": 4, "u": 350}},
    {"direction": "host", "line": line("U", 5, -1000), "type": "U", "fields": {"seq": 5, "u": -1000}},
    {"direction": "host", "line": line("U", 6, 0), "type": "U", "fields": {"seq": 6, "u": 0}},
    {"direction": "host", "line": line("PERIOD", 1, 20), "type": "PERIOD", "fields": {"seq": 1, "ms": 20}},
    {"direction": "host", "line": line("START", 3), "type": "START", "fields": {"seq": 3}},
    {"direction": "host", "line": line("STOP", 4294967295), "type": "STOP", "fields": {"seq": 4294967295}},
    {"direction": "host", "line": line("ZERO", 2), "type": "ZERO", "fields": {"seq": 2}},
    {"direction": "host", "line": line("SELFTEST", 8, 1), "type": "SELFTEST", "fields": {"seq": 8, "on": 1}},
    {"direction": "host", "line": line("WATCHDOG", 9, 500), "type": "WATCHDOG", "fields": {"seq": 9, "ms": 500}},
    {"direction": "host", "line": line("DEADBAND", 10, 80), "type": "DEADBAND", "fields": {"seq": 10, "u": 80}},
    {"direction": "host", "line": line("HELLO", 0), "type": "HELLO", "fields": {"seq": 0}},
]
good_u = line("U", 4, 350)
lower_cc = next(c[:-2] + c[-2:].lower() for c in (with_cc(f"U,4,{u}") for u in range(1000)) if not c[-2:].isdigit())
invalid = [
    {"direction": "host", "line": "U,4,350", "reason": "no_checksum", "why": "no *CC"},
    {"direction": "host", "line": "U,4,350*", "reason": "no_checksum", "why": "one hex digit short"},
    {"direction": "host", "line": lower_cc, "reason": "no_checksum", "why": "lower-case checksum digits"},
    {"direction": "host", "line": good_u[:-2] + ("00" if good_u[-2:] != "00" else "01"), "reason": "checksum",
     "why": "wrong checksum"},
    {"direction": "host", "line": "U,4,351" + good_u[-3:], "reason": "checksum", "why": "a changed digit"},
    {"direction": "host", "line": with_cc("U,4,+350"), "reason": "syntax", "why": "a + sign"},
    {"direction": "host", "line": with_cc("U,4,0350"), "reason": "syntax", "why": "a leading zero"},
    {"direction": "host", "line": with_cc("U,4,3.5"), "reason": "syntax", "why": "not an integer"},
    {"direction": "host", "line": with_cc("U,4, 350"), "reason": "syntax", "why": "a space"},
    {"direction": "host", "line": with_cc("U,4"), "reason": "syntax", "why": "a field missing"},
    {"direction": "host", "line": with_cc("U,,350"), "reason": "syntax", "why": "seq is empty"},
    {"direction": "host", "line": with_cc("U,4,-0"), "reason": "syntax", "why": "-0 is not a number here"},
    {"direction": "host", "line": with_cc("u,4,350"), "reason": "syntax", "why": "a lower-case type"},
    {"direction": "host", "line": with_cc("U,4,1001"), "reason": "range", "why": "u above 1000"},
    {"direction": "host", "line": with_cc("U,4294967296,0"), "reason": "range", "why": "seq above 2^32-1"},
    {"direction": "host", "line": with_cc("U,-1,0"), "reason": "range", "why": "a negative seq"},
    {"direction": "host", "line": with_cc("PERIOD,1,4"), "reason": "range", "why": "period below 5 ms"},
    {"direction": "host", "line": with_cc("SELFTEST,1,2"), "reason": "range", "why": "on is 0 or 1"},
    {"direction": "host", "line": with_cc("JUMP,1"), "reason": "unknown_type", "why": "no such command"},
    {"direction": "host", "line": with_cc("F,1,2,3,4,,,,,,,,,0"), "reason": "unknown_type",
     "why": "a device frame sent to the device"},
    {"direction": "host", "line": with_cc("U,4," + "1" * 120), "reason": "too_long", "why": "more than 120 bytes"},
    {"direction": "device", "line": with_cc("F,17,340000,350,16,312,288,-15,120,-40,9790,12000,-2100,6g"),
     "reason": "syntax", "why": "flags not hexadecimal"},
    {"direction": "device", "line": with_cc("F,17,340000,350,16,312,288,-15,120,-40,9790,12000,-2100,060"),
     "reason": "syntax", "why": "flags with a leading zero"},
    {"direction": "device", "line": with_cc("F,17,340000,350,16,312,288,-15,120,-40,9790,12000,-2100"),
     "reason": "syntax", "why": "flags missing"},
    {"direction": "device", "line": with_cc("F,17,340000,350,16,10001,288,-15,120,-40,9790,12000,-2100,60"),
     "reason": "range", "why": "range_neg above 10000 mm"},
    {"direction": "device", "line": with_cc("F,17,340000,350,,312,288,-15,120,-40,9790,12000,-2100,60"),
     "reason": "syntax", "why": "cmd_seq may not be empty"},
    {"direction": "device", "line": with_cc("F,17,340000,350,16,312,288,-15,120,-40,9790,12000,-2100,10000"),
     "reason": "range", "why": "flags above FFFF"},
    {"direction": "device", "line": with_cc("HELLO,1,s2r uno,0.1.0,run"), "reason": "syntax",
     "why": "a space in the device name"},
    {"direction": "device", "line": with_cc("HELLO,1,s2r-uno,0.1.0,debug"), "reason": "range",
     "why": "mode is run or selftest"},
    {"direction": "device", "line": with_cc("HELLO,0,s2r-uno,0.1.0,run"), "reason": "range",
     "why": "protocol version 0"},
    {"direction": "device", "line": with_cc("ACK,3,start"), "reason": "syntax", "why": "a lower-case type echoed"},
    {"direction": "device", "line": with_cc("PING,7"), "reason": "unknown_type", "why": "a host command sent by the device"},
    {"direction": "device", "line": with_cc("F,1\x01,2"), "reason": "syntax", "why": "a control character"},
    {"direction": "device", "line": with_cc("F,1\xe9,2"), "reason": "syntax", "why": "a byte that is not ASCII"},
]
doc = {"protocol": "s2r-serial/1", "crc": "CRC-8/SMBUS (poly 0x07, init 0x00): CRC('123456789') = F4",
       "note": "line: the bytes before the \\n, as latin-1 text; fields: the values of a valid line "
               "(null: an empty field); reason: why an invalid line is dropped (docs/serial-protocol.md)",
       "valid": valid, "invalid": invalid}
out = Path(__file__).with_name("vectors.json")
out.write_text(json.dumps(doc, indent=1, ensure_ascii=True) + "\n")
print(f"wrote {out}: {len(valid)} valid, {len(invalid)} invalid lines")
