"""The serial protocol ``s2r-serial/1`` (``docs/serial-protocol.md``): the host's side.

``parse_line(line)`` turns one line (without its ``\\n``) into a typed message (``Hello``,
``Frame``, ``Ack``, ``Err``, ``Event`` from the device; ``Command`` from the host) or raises
``ProtocolError`` whose ``reason`` is one of ``REASONS``. ``encode(TYPE, *fields)`` is a
line with its checksum. ``LineReader`` splits a byte stream into messages and counts every
line it drops by reason, so that garbage on the line is counted and never fatal.

The field tables ``DEVICE_MESSAGES`` and ``HOST_COMMANDS`` are the document's tables; the
firmware's C++ parser (``firmware/protocol/``) and this one pass the same test vectors
(``firmware/protocol/vectors.json``).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import NamedTuple

PROTOCOL = "s2r-serial/1"
VERSION = 1
BAUD = 115200
MAX_LINE = 120  # bytes before the \n
REASONS = ("no_checksum", "checksum", "syntax", "range", "too_long", "unknown_type")
U_SCALE = 1000  # u field: 1/1000 of full command
#: a device clock within this fraction of the host's keeps real time: the host logs on its own
#: clock (beyond it, on the device's); a virtual device refuses a speed this close to 1 but not 1
REALTIME_TOLERANCE = 0.05

U32 = (0, 2**32 - 1)


class Field(NamedTuple):
    name: str
    kind: str  # "int", "hex", "name", "text", "mode", "type"
    low: int | None = None
    high: int | None = None
    optional: bool = False


def _i(name, low, high, optional=False):
    return Field(name, "int", low, high, optional)


#: device -> host: TYPE -> fields
DEVICE_MESSAGES: dict[str, tuple[Field, ...]] = {
    "HELLO": (_i("protocol", 1, 65535), Field("device", "name"), Field("firmware", "text"), Field("mode", "mode")),
    "F": (_i("seq", *U32), _i("t_us", *U32), _i("u", -1000, 1000), _i("cmd_seq", *U32),
          _i("range_neg", 0, 10000, True), _i("range_pos", 0, 10000, True), _i("gyro", -100000, 100000, True),
          _i("ax", -200000, 200000, True), _i("ay", -200000, 200000, True), _i("az", -200000, 200000, True),
          _i("x", -10_000_000, 10_000_000, True), _i("theta", -1_000_000_000, 1_000_000_000, True),
          Field("flags", "hex", 0, 0xFFFF)),
    "ACK": (_i("seq", *U32), Field("command", "type")),
    "ERR": (_i("seq", *U32, True), Field("code", "name")),
    "EVENT": (_i("t_us", *U32), Field("name", "name")),
}
#: host -> device: TYPE -> fields after ``seq``
HOST_COMMANDS: dict[str, tuple[Field, ...]] = {
    "U": (_i("u", -1000, 1000),),
    "PERIOD": (_i("ms", 5, 1000),),
    "START": (),
    "STOP": (),
    "ZERO": (),
    "SELFTEST": (_i("on", 0, 1),),
    "WATCHDOG": (_i("ms", 50, 10000),),
    "DEADBAND": (_i("u", 0, 500),),
    "HELLO": (),
    "PING": (),
}
FLAGS = {"disagree": 0x1, "range_neg_missing": 0x2, "range_pos_missing": 0x4, "imu_failed": 0x8,
         "watchdog": 0x10, "selftest": 0x20, "motor_enabled": 0x40}
EVENTS = ("WATCHDOG", "STARTED", "STOPPED", "ZEROED")

_TYPE = re.compile(r"[A-Z]{1,8}\Z")
_INT = re.compile(r"(0|-?[1-9][0-9]*)\Z")
_HEX = re.compile(r"(0|[1-9A-F][0-9A-F]*)\Z")
_NAME = re.compile(r"[A-Za-z0-9_-]+\Z")
_TEXT = re.compile(r"[\x20-\x7e]+\Z")
_CC = re.compile(r"[0-9A-F]{2}\Z")


class ProtocolError(ValueError):
    """An invalid line; ``reason`` is one of ``REASONS``."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class Hello(NamedTuple):
    protocol: int
    device: str
    firmware: str
    mode: str


class Frame(NamedTuple):
    """A sensor frame in the protocol's integer units (None: an empty, absent field)."""

    seq: int
    t_us: int
    u: int  # 1/1000
    cmd_seq: int
    range_neg: int | None  # mm
    range_pos: int | None  # mm
    gyro: int | None  # mrad/s
    ax: int | None  # mm/s^2
    ay: int | None
    az: int | None
    x: int | None  # um
    theta: int | None  # urad
    flags: int

    def flag(self, name: str) -> bool:
        return bool(self.flags & FLAGS[name])


class Ack(NamedTuple):
    seq: int
    command: str


class Err(NamedTuple):
    seq: int | None
    code: str


class Event(NamedTuple):
    t_us: int
    name: str


class Command(NamedTuple):
    """A host -> device command: ``type``, ``seq`` and its other fields by name."""

    type: str
    seq: int
    args: tuple[tuple[str, int], ...] = ()

    def arg(self, name: str) -> int:
        return dict(self.args)[name]


DEVICE_TYPES = {"HELLO": Hello, "F": Frame, "ACK": Ack, "ERR": Err, "EVENT": Event}


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS: polynomial 0x07, initial 0, no reflection, no final XOR."""
    c = 0
    for b in data:
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c


def _text(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(int(value))
    return str(value)


def encode(type_: str, *fields) -> bytes:
    """``TYPE,FIELD,...*CC\\n`` (``None``: an empty field; ints as decimal)."""
    body = ",".join([type_, *(_text(f) for f in fields)]).encode("ascii")
    return body + b"*%02X\n" % crc8(body)


def encode_frame(frame: Frame) -> bytes:
    return encode("F", *frame[:-1], f"{frame.flags:X}")


def encode_command(type_: str, seq: int, *args: int) -> bytes:
    return encode(type_, seq, *args)


def _value(f: Field, text: str, where: str):
    if text == "":
        if f.optional:
            return None
        raise ProtocolError("syntax", f"{where}: field {f.name} is empty")
    if f.kind == "int":
        if not _INT.match(text):
            raise ProtocolError("syntax", f"{where}: field {f.name} = {text!r} is not a decimal integer")
        v = int(text)
    elif f.kind == "hex":
        if not _HEX.match(text):
            raise ProtocolError("syntax", f"{where}: field {f.name} = {text!r} is not upper-case hexadecimal")
        v = int(text, 16)
    elif f.kind == "type":
        if not _TYPE.match(text):
            raise ProtocolError("syntax", f"{where}: field {f.name} = {text!r} is not a message type")
        return text
    elif f.kind == "mode":
        if text not in ("run", "selftest"):
            raise ProtocolError("range", f"{where}: field {f.name} = {text!r}; expected run or selftest")
        return text
    else:
        pattern = _NAME if f.kind == "name" else _TEXT
        if not pattern.match(text):
            raise ProtocolError("syntax", f"{where}: field {f.name} = {text!r} has characters it may not have")
        return text
    if (f.low is not None and v < f.low) or (f.high is not None and v > f.high):
        raise ProtocolError("range", f"{where}: field {f.name} = {text} is outside [{f.low}, {f.high}]")
    return v


def split_line(line: bytes | str) -> tuple[str, list[str]]:
    """Check length, characters and checksum; ``(TYPE, fields)``."""
    raw = line.encode("latin-1") if isinstance(line, str) else bytes(line)
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    if len(raw) > MAX_LINE:
        raise ProtocolError("too_long", f"{len(raw)} bytes, more than {MAX_LINE}")
    star = raw.rfind(b"*")
    if star < 0 or not _CC.match(raw[star + 1:].decode("latin-1")):
        raise ProtocolError("no_checksum", "the line does not end in *CC (two upper-case hex digits)")
    body = raw[:star]
    want = int(raw[star + 1:], 16)
    got = crc8(body)
    if want != got:
        raise ProtocolError("checksum", f"*{want:02X} but the CRC-8 of the line is {got:02X}")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError("syntax", "a byte that is not ASCII") from None
    if not all(" " <= c <= "~" for c in text):
        raise ProtocolError("syntax", "a control character in the line")
    type_, *fields = text.split(",")
    if not _TYPE.match(type_):
        raise ProtocolError("syntax", f"message type {type_!r} is not 1 to 8 upper-case letters")
    return type_, fields


def _fields(spec: tuple[Field, ...], fields: list[str], where: str) -> list:
    if len(fields) < len(spec):
        raise ProtocolError("syntax", f"{where}: {len(fields)} fields, expected {len(spec)}")
    return [_value(f, t, where) for f, t in zip(spec, fields)]  # extra fields: a later version's


def parse_line(line: bytes | str, *, direction: str = "device"):
    """One line (no ``\\n``) as a message. ``direction``: ``"device"`` (a line the device
    sent: what the host reads) or ``"host"`` (a command the host sent: what the device reads)."""
    if direction not in ("device", "host"):
        raise ValueError(f"direction = {direction!r}; expected 'device' or 'host'")
    type_, fields = split_line(line)
    if direction == "device" and type_ in DEVICE_MESSAGES:
        return DEVICE_TYPES[type_](*_fields(DEVICE_MESSAGES[type_], fields, type_))
    if direction == "host" and type_ in HOST_COMMANDS:
        seq, *args = _fields((_i("seq", *U32),) + HOST_COMMANDS[type_], fields, type_)
        return Command(type_, seq, tuple(zip((f.name for f in HOST_COMMANDS[type_]), args)))
    raise ProtocolError("unknown_type", f"message type {type_!r} is not known")


def hello_minor(line: bytes | str) -> int:
    """The minor revision a valid ``HELLO`` line announces in its optional 5th field (0
    without it, or if it is not a number: a field a /1 host may ignore)."""
    _, fields = split_line(line)
    text = fields[4] if len(fields) > 4 else ""
    return int(text) if _INT.match(text) and not text.startswith("-") else 0


class LineReader:
    """Bytes in, messages out; every dropped line counted by reason (``counts``).

    ``lines`` counts the non-empty lines seen (valid or not), so that
    ``lines == messages + sum(counts.values())`` always holds."""

    def __init__(self, *, direction: str = "device"):
        self.direction = direction
        self._buf = bytearray()
        self._skipping = False
        self.lines = 0
        self.messages = 0
        self.counts = dict.fromkeys(REASONS, 0)
        self.bytes = 0

    def feed(self, data: bytes) -> Iterator[tuple[bytes, object | ProtocolError]]:
        """``(line, message or ProtocolError)`` for each line ``data`` completes."""
        self.bytes += len(data)
        for b in data:
            if b == 0x0A:
                line = bytes(self._buf)
                self._buf.clear()
                if self._skipping:
                    self._skipping = False
                    continue
                if not line or line == b"\r":
                    continue
                yield line, self._parse(line)
            elif not self._skipping:
                self._buf.append(b)
                if len(self._buf) > MAX_LINE + 1:  # +1: a \r before the \n may follow
                    line = bytes(self._buf)
                    self._buf.clear()
                    self._skipping = True
                    yield line, self._drop(ProtocolError("too_long", f"more than {MAX_LINE} bytes without a \\n"))

    def _drop(self, exc: ProtocolError) -> ProtocolError:
        self.lines += 1
        self.counts[exc.reason] += 1
        return exc

    def _parse(self, line: bytes):
        try:
            msg = parse_line(line, direction=self.direction)
        except ProtocolError as exc:
            return self._drop(exc)
        self.lines += 1
        self.messages += 1
        return msg

    @property
    def dropped(self) -> int:
        return sum(self.counts.values())


__all__ = ["BAUD", "DEVICE_MESSAGES", "EVENTS", "FLAGS", "HOST_COMMANDS", "MAX_LINE", "PROTOCOL", "REALTIME_TOLERANCE", "REASONS",
           "U_SCALE", "VERSION", "Ack", "Command", "Err", "Event", "Frame", "Hello", "LineReader", "ProtocolError",
           "crc8", "encode", "encode_command", "encode_frame", "hello_minor", "parse_line", "split_line"]
