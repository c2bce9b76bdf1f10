"""``read_log``: an ``s2r-log/1`` MCAP file as episodes of aligned arrays.

The reader walks the file record by record (``mcap``'s record classes and chunk
decompression, with chunk CRCs checked) instead of trusting the summary at its end, so
it reads a file that was cut short or partly overwritten up to the last intact message,
skips a damaged stretch and resynchronises on the next intact chunk, and says in
``Log.warnings`` how much was lost (bytes, and messages: exactly when the file's
statistics survive, else estimated). It never raises on truncation or corruption.

It validates as it goes: a contract message with a missing or non-numeric field raises
an ``S2RError`` naming the file, topic, message, field and value. Unknown topics and
fields are ignored (numeric measurement fields are kept in ``Episode.fields``).

Episodes: ``/cartpole/episode`` ``start``/``end`` events delimit them; without events,
a measurement gap longer than ``contract.GAP_PERIODS`` median frame periods splits them.
A non-finite value (a NaN or infinite ``x``, ``theta`` or ``u``, which JSON writers other
than ``LogWriter`` can produce) splits its episode there too, with a warning that counts
them (``logio.episode.split_nonfinite``).
Times in an ``Episode`` are seconds since its start (``t0_ns``): the ``start`` event's
log_time if there is one, else the first message's.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Metadata, Schema, Statistics
from mcap.stream_reader import get_chunk_data_stream

from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.logio.episode import Episode, split_nonfinite

MAGIC = b"\x89MCAP0\r\n"
_HDR = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log_time, publish_time
_KNOWN_OPCODES = frozenset(int(o) for o in Opcode)
# A plausible record start: a known opcode and a length below 4 GiB (high bytes zero).
_CANDIDATE = re.compile(rb"(?=[\x01-\x0f][\x00-\xff]{4}\x00\x00\x00\x00)", re.DOTALL)


@dataclass(frozen=True)
class EpisodeEvent:
    """One ``/cartpole/episode`` message: log_time ns, ``start``/``end``, reason."""

    t_ns: int
    event: str
    reason: str


@dataclass(frozen=True)
class Log:
    """A read log. ``messages``: messages read per topic (unknown topics included).
    ``recovered``: the file was incomplete or damaged and was read as far as possible;
    ``lost_bytes``/``lost_messages`` say how much was lost (``lost_messages_exact``
    False: an estimate, from the cut chunk's header or the damaged bytes;
    ``lost_messages_known`` False: unknown). ``outside_episodes``: data messages that fall in
    no episode (warned). Times ``start_ns``/``end_ns``: first and last message log_time."""

    path: str
    episodes: tuple[Episode, ...]
    rig: Mapping[str, str]
    messages: Mapping[str, int]
    recovered: bool
    warnings: tuple[str, ...]
    lost_bytes: int = 0
    lost_messages: int = 0
    lost_messages_exact: bool = True
    #: False: how many messages were lost is unknown (``lost_messages`` counts only the known part)
    lost_messages_known: bool = True
    size_bytes: int = 0
    profile: str = ""
    library: str = ""
    complete: bool = True
    start_ns: int | None = None
    end_ns: int | None = None
    events: tuple[EpisodeEvent, ...] = ()
    outside_episodes: int = 0
    out_of_order: Mapping[str, int] = field(default_factory=dict)
    metadata: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    chunks: int = 0
    frame_period: float = float("nan")

    @property
    def duration_s(self) -> float:
        """Span from the first to the last message, s."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def n_messages(self) -> int:
        return int(sum(self.messages.values()))

    def rig_value(self, key: str) -> float | None:
        """A numeric rig metadata value, or ``None`` if the key is absent."""
        s = self.rig.get(key)
        return None if s is None else float(s)


# --- record scanning ----------------------------------------------------------------


#: log_time and publish_time are u64 in MCAP; the reader's times are int64 ns.
_TIME_LIMIT = 2**63


class _Bad(Exception):
    """A record at this offset is not intact."""


@dataclass
class _Scan:
    size: int
    header: Header | None = None
    footer: bool = False
    channels: dict = field(default_factory=dict)
    schemas: dict = field(default_factory=dict)
    metadata: list = field(default_factory=list)
    # (channel id, log_time, publish_time, data) in file order
    messages: list = field(default_factory=list)
    statistics: Statistics | None = None
    damaged: list = field(default_factory=list)  # (start, end, index into messages)
    truncated_at: int | None = None
    data_end: bool = False
    chunks: int = 0
    chunk_bytes: int = 0
    chunk_messages: int = 0
    chunk_raw_bytes: int = 0  # uncompressed bytes of the message records of the intact chunks
    #: the record cut in two at ``truncated_at``: (opcode or None, message_start_time,
    #: message_end_time, uncompressed_size) as far as its header survives
    cut_record: tuple | None = None


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _inner_records(data: bytes, scan: _Scan, out: list) -> None:
    """Records inside a decompressed chunk: schemas, channels, messages."""
    n = len(data)
    pos = 0
    channels = {}
    schemas = {}
    while pos < n:
        if n - pos < 9:
            raise _Bad("chunk records end mid-record")
        opcode, length = _HDR.unpack_from(data, pos)
        end = pos + 9 + length
        if end > n:
            raise _Bad("chunk record runs past the chunk")
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _Bad("message record too short")
            cid, _seq, log_time, pub = _MSG.unpack_from(data, pos + 9)
            out.append((cid, log_time, pub, data[pos + 31:end]))
        elif opcode == Opcode.CHANNEL:
            ch = Channel.read(_stream(data[pos + 9:end]))
            channels[ch.id] = ch
        elif opcode == Opcode.SCHEMA:
            sc = Schema.read(_stream(data[pos + 9:end]))
            schemas[sc.id] = sc
        pos = end
    scan.channels.update(channels)
    scan.schemas.update(schemas)


def _record(data: bytes, pos: int, scan: _Scan | None) -> tuple[int, int, object]:
    """Parse the record at ``pos``: ``(opcode, end offset, parsed)``; ``_Bad`` if it is
    not intact. With ``scan`` the record's content is added to it."""
    n = len(data)
    if n - pos < 9:
        raise _Bad("file ends inside a record header")
    opcode, length = _HDR.unpack_from(data, pos)
    end = pos + 9 + length
    if opcode not in _KNOWN_OPCODES and not (0x80 <= opcode <= 0xFF):
        raise _Bad(f"unknown record opcode 0x{opcode:02x}")
    if end > n:
        raise _Bad("file ends inside a record")
    body = data[pos + 9:end]
    try:
        if opcode == Opcode.CHUNK:
            chunk = Chunk.read(_stream(body))
            if chunk.compression not in ("", "zstd", "lz4"):
                raise _Bad(f"unknown chunk compression {chunk.compression!r}")
            if chunk.uncompressed_size > 1 << 31:
                raise _Bad("implausible chunk size")
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
            raw = stream.read(size) if size else b""
            if len(raw) != chunk.uncompressed_size:
                raise _Bad("chunk size mismatch")
            msgs: list = []
            tmp = _Scan(size=0)
            _inner_records(raw, tmp, msgs)
            if scan is not None:
                scan.channels.update(tmp.channels)
                scan.schemas.update(tmp.schemas)
                scan.messages.extend(msgs)
                scan.chunks += 1
                scan.chunk_bytes += end - pos
                scan.chunk_messages += len(msgs)
                scan.chunk_raw_bytes += sum(31 + len(m[3]) for m in msgs)
            return opcode, end, chunk
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _Bad("message record too short")
            cid, _seq, log_time, pub = _MSG.unpack_from(data, pos + 9)
            if scan is not None:
                scan.messages.append((cid, log_time, pub, data[pos + 31:end]))
            return opcode, end, None
        if opcode == Opcode.CHANNEL:
            ch = Channel.read(_stream(body))
            if scan is not None:
                scan.channels[ch.id] = ch
            return opcode, end, ch
        if opcode == Opcode.SCHEMA:
            sc = Schema.read(_stream(body))
            if scan is not None:
                scan.schemas[sc.id] = sc
            return opcode, end, sc
        if opcode == Opcode.METADATA:
            md = Metadata.read(_stream(body))
            if scan is not None:
                scan.metadata.append((md.name, dict(md.metadata)))
            return opcode, end, md
        if opcode == Opcode.HEADER:
            hd = Header.read(_stream(body))
            if scan is not None:
                scan.header = hd
            return opcode, end, hd
        if opcode == Opcode.STATISTICS:
            st = Statistics.read(_stream(body))
            if scan is not None:
                scan.statistics = st
            return opcode, end, st
        if opcode == Opcode.FOOTER:
            Footer.read(_stream(body))
            return opcode, end, None
        if opcode == Opcode.DATA_END:
            DataEnd.read(_stream(body))
            return opcode, end, None
        return opcode, end, None  # indexes, attachments, summary offsets: not needed
    except _Bad:
        raise
    except Exception as exc:  # struct.error, EndOfFile, decompression and CRC errors
        raise _Bad(f"{type(exc).__name__}: {exc}") from None


def _valid_start(data: bytes, pos: int) -> bool:
    """Is ``pos`` the start of intact records (a CRC-checked chunk, or two records in a
    row, or a record ending the file)?"""
    try:
        opcode, end, chunk = _record(data, pos, None)
    except _Bad:
        return False
    if opcode == Opcode.CHUNK and chunk.uncompressed_crc != 0:
        return True
    if end == len(data):
        return True
    try:
        _record(data, end, None)
    except _Bad:
        return False
    return True


def _resync(data: bytes, start: int) -> int | None:
    """Offset of the next intact record after ``start``, or ``None``."""
    for m in _CANDIDATE.finditer(data, start):
        if _valid_start(data, m.start()):
            return m.start()
    return None


def _cut_header(data: bytes, pos: int) -> tuple:
    """What survives of the header of the record cut in two at ``pos``: (opcode or None,
    and for a chunk message_start_time, message_end_time and uncompressed_size, else None)."""
    if len(data) - pos < 1:
        return (None, None, None, None)
    opcode = data[pos]
    if opcode == Opcode.CHUNK and len(data) - pos >= 9 + 24:
        start, end, size = struct.unpack_from("<QQQ", data, pos + 9)
        return (opcode, start, end, size)
    return (opcode, None, None, None)


def _cut_estimate(scan: _Scan) -> tuple[int | None, str]:
    """Messages lost in the record cut in two (``None``: unknown) and why."""
    opcode, t_a, t_b, raw = scan.cut_record or (None, None, None, None)
    if opcode == Opcode.MESSAGE:
        return 1, "a message record was cut in two"
    if opcode == Opcode.CHUNK:
        if raw is not None and scan.chunk_messages and scan.chunk_raw_bytes and raw <= 1 << 31:
            n = int(round(raw * scan.chunk_messages / scan.chunk_raw_bytes))
            span = f", log_time {t_a}..{t_b} ns" if t_b is not None and t_b >= t_a else ""
            return n, f"the chunk cut in two held {raw} bytes of records{span}"
        return None, "a chunk was cut in two"
    if opcode is not None and opcode in _KNOWN_OPCODES:
        return 0, f"the record cut in two is a {Opcode(opcode).name.lower()} record, which holds no messages"
    return None, "the record cut in two is unreadable"


def _scan(data: bytes, path: str) -> _Scan:
    scan = _Scan(size=len(data))
    n = len(data)
    if n < len(MAGIC):
        if MAGIC.startswith(data):
            scan.truncated_at = 0
            return scan
        raise S2RError(f"{path}: not an MCAP file (bad magic bytes)")
    if data[:8] != MAGIC:
        raise S2RError(f"{path}: not an MCAP file (bad magic bytes)")
    pos = 8
    while pos < n:
        try:
            opcode, end, _ = _record(data, pos, scan)
        except _Bad:
            nxt = _resync(data, pos + 1)
            if nxt is None:
                scan.truncated_at = pos
                scan.cut_record = _cut_header(data, pos)
                break
            scan.damaged.append((pos, nxt, len(scan.messages)))
            pos = nxt
            continue
        pos = end
        if opcode == Opcode.DATA_END:
            scan.data_end = True
        if opcode == Opcode.FOOTER:
            scan.footer = True
            if data[pos:pos + 8] != MAGIC:
                scan.damaged.append((pos, n, len(scan.messages)))
            break
    return scan


# --- decoding and validation -------------------------------------------------------


def _number(path, topic, i, t, doc, name, *, required: bool) -> float:
    v = doc.get(name)
    if v is None:
        if required:
            raise S2RError(f"{path}: {topic} message {i} (log_time {t} ns): field {name!r} is missing")
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise S2RError(f"{path}: {topic} message {i} (log_time {t} ns): field {name!r} = {v!r} is not a number")
    return float(v)


def _decode(path, topic, i, t, data: bytes) -> dict:
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        snippet = bytes(data[:40]).decode("utf-8", "replace")
        raise S2RError(f"{path}: {topic} message {i} (log_time {t} ns) is not valid JSON: {snippet!r}") from None
    if not isinstance(doc, dict):
        raise S2RError(f"{path}: {topic} message {i} (log_time {t} ns) = {doc!r} is not a JSON object")
    return doc


def _decode_all(path, topic, items: list) -> list:
    """JSON objects of all ``(log_time, publish_time, payload)`` items, in file order.

    Decodes them in one call as a JSON array when possible (fast), else one by one so
    an error names the offending message."""
    if not items:
        return []
    try:
        docs = json.loads(b"[" + b",".join(it[2] for it in items) + b"]")
    except (ValueError, UnicodeDecodeError):
        docs = None
    if docs is None or len(docs) != len(items) or not all(type(d) is dict for d in docs):
        docs = [_decode(path, topic, i, it[0], it[2]) for i, it in enumerate(items)]
    return docs


def _intact(path, topic, item) -> bool:
    """Is this message valid for its contract topic?"""
    t, pub, payload = item
    if t >= _TIME_LIMIT or pub >= _TIME_LIMIT:
        return False
    try:
        doc = _decode(path, topic, 0, t, payload)
        if topic == C.TOPIC_COMMAND:
            _number(path, topic, 0, t, doc, "u", required=True)
        elif topic == C.TOPIC_MEASUREMENT:
            for name in ("x", "theta"):
                _number(path, topic, 0, t, doc, name, required=True)
            for name in C.MEASUREMENT_OPTIONAL:
                _number(path, topic, 0, t, doc, name, required=False)
        elif doc.get("event") not in C.EPISODE_EVENTS:
            return False
    except S2RError:
        return False
    return True


def _rig(path: str, metadata: list, warnings: list) -> dict[str, str]:
    rig: dict[str, str] = {}
    for name, data in metadata:
        if name != C.RIG_METADATA:
            continue
        for k, v in data.items():
            if k in rig and rig[k] != v:
                warnings.append(f"rig metadata {k} given twice ({rig[k]!r}, then {v!r}); using the last")
            rig[k] = v
    for k in C.RIG_KEYS:
        if k in rig:
            try:
                v = float(rig[k])
            except ValueError:
                raise S2RError(f"{path}: metadata rig: {k} = {rig[k]!r} is not a number") from None
            if not math.isfinite(v) or v <= 0:
                raise S2RError(f"{path}: metadata rig: {k} = {rig[k]!r} must be a positive finite number")
    return rig


def _sorted(path: str, topic: str, items: list, warnings: list, out_of_order: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(order, log_times, publish_times)``: items sorted by log_time (stable)."""
    t = np.fromiter((it[0] for it in items), dtype=np.uint64, count=len(items))
    p = np.fromiter((it[1] for it in items), dtype=np.uint64, count=len(items))
    for what, v in (("log_time", t), ("publish_time", p)):
        big = v >= np.uint64(_TIME_LIMIT)
        if big.any():
            i = int(np.argmax(big))
            raise S2RError(f"{path}: {topic} message {i}: {what} {int(v[i])} ns is out of range (beyond 2^63 - 1)")
    t, p = t.astype(np.int64), p.astype(np.int64)
    back = int(np.count_nonzero(np.diff(t) < 0)) if t.size > 1 else 0
    if back:
        out_of_order[topic] = back
        warnings.append(f"{topic}: log_time goes backwards {back} times; messages sorted by log_time")
        order = np.argsort(t, kind="stable")
    else:
        order = np.arange(t.size)
    return order, t[order], p[order]


def read_log(path: str | os.PathLike, *, gap_periods: float = C.GAP_PERIODS) -> Log:
    """Read, validate and split one ``s2r-log/1`` file (see the module docstring)."""
    p = Path(path)
    spath = str(p)
    from s2r_sysid.outputs import check_input_file

    check_input_file(p, what="log")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise S2RError(f"{spath}: cannot read: {exc.strerror}") from None
    scan = _scan(data, spath)
    warnings: list[str] = []

    # which channel is which topic (channels may be defined after messages, in the summary)
    topic_of: dict[int, str] = {}
    for cid, ch in scan.channels.items():
        topic_of[cid] = ch.topic
        if ch.topic in C.TOPICS and ch.message_encoding != C.MESSAGE_ENCODING:
            raise S2RError(f"{spath}: topic {ch.topic} has message encoding {ch.message_encoding!r}; "
                           f"{C.VERSION} needs {C.MESSAGE_ENCODING!r}")

    by_topic: dict[str, list] = {}
    unknown_channel = 0
    for cid, log_time, pub, payload in scan.messages:
        topic = topic_of.get(cid)
        if topic is None:
            unknown_channel += 1
            continue
        by_topic.setdefault(topic, []).append((log_time, pub, payload))
    garbled = 0
    if scan.damaged:  # a damaged file: salvaged records may hold garbage; drop, don't raise
        for topic in (C.TOPIC_COMMAND, C.TOPIC_MEASUREMENT, C.TOPIC_EPISODE):
            items = by_topic.get(topic)
            if items:
                keep = [it for it in items if _intact(spath, topic, it)]
                garbled += len(items) - len(keep)
                by_topic[topic] = keep
    counts = {t: len(v) for t, v in by_topic.items()}

    # --- losses -------------------------------------------------------------------
    lost_bytes = 0
    lost_exact = True
    lost_messages = 0
    if unknown_channel:
        warnings.append(f"{unknown_channel} messages on channels whose definition was lost; not read")
        lost_messages += unknown_channel
    read_total = sum(counts.values())
    expected = None
    if scan.statistics is not None:
        expected = int(scan.statistics.message_count)
    per_msg = (scan.chunk_bytes / scan.chunk_messages) if scan.chunk_messages else None
    damaged_desc = []
    for a, b, idx in scan.damaged:
        lost_bytes += b - a
        before = scan.messages[idx - 1][1] if idx > 0 else None
        after = scan.messages[idx][1] if idx < len(scan.messages) else None
        span = ""
        if before is not None and after is not None and after >= before:
            span = f", {(after - before) / 1e9:.3g} s of log time between intact messages"
        damaged_desc.append(f"bytes {a}-{b} damaged and skipped ({b - a} bytes{span})")
    damaged_bytes = lost_bytes
    if scan.truncated_at is not None:
        lost_bytes += scan.size - scan.truncated_at
    lost_known = True
    cut_why = ""
    if expected is not None:
        lost_messages = max(0, expected - len(scan.messages)) + unknown_channel
    elif scan.data_end and not scan.damaged:
        pass  # cut in the summary section: the data section is complete
    elif lost_bytes:
        if damaged_bytes:
            lost_exact = False
            if per_msg:
                lost_messages += int(round(damaged_bytes / per_msg))
            else:
                lost_known = False
        if scan.truncated_at is not None:
            # what the file held after the cut is gone without trace; what is known is
            # the record cut in two (a chunk's header gives its size)
            cut_lost, cut_why = _cut_estimate(scan)
            if cut_lost is None:
                lost_known = False
            else:
                lost_messages += cut_lost
                lost_exact = lost_exact and scan.cut_record[0] != Opcode.CHUNK
    if garbled:
        warnings.append(f"recovered: {garbled} salvaged messages are garbled (invalid content); not read")
        lost_messages += garbled
    recovered = bool(scan.damaged or scan.truncated_at is not None or not scan.footer or lost_messages)
    about = "" if lost_exact else "about "
    n_lost = f"{about}{lost_messages}" if lost_known else "an unknown number of"
    for d in damaged_desc:
        warnings.append(f"recovered: {d}")
    if scan.truncated_at is not None and scan.data_end and not scan.damaged:
        warnings.append(f"recovered: file is cut short at byte {scan.truncated_at} of {scan.size}, "
                        f"in its summary section: all data was read, no messages lost")
    elif scan.size == 0:
        warnings.append("empty file (0 bytes): it holds no MCAP data")
    elif scan.header is None and not scan.messages:
        warnings.append(f"file is cut short at byte {scan.truncated_at or scan.size} of {scan.size}, in "
                        "its MCAP header: it holds no messages")
    elif scan.truncated_at is not None:
        last = max((m[1] for m in scan.messages), default=None)
        upto = "" if last is None else f"; last intact message at log_time {last} ns"
        warnings.append(
            f"recovered: file is cut short at byte {scan.truncated_at} of {scan.size}: "
            f"{scan.size - scan.truncated_at} bytes lost, {n_lost} messages ({cut_why}{upto})")
    elif not scan.footer:
        warnings.append(f"recovered: file has no footer (writer did not finish); read all "
                        f"{read_total} intact messages, any unflushed chunk is lost")
    elif lost_messages and not scan.damaged:
        warnings.append(f"recovered: {lost_messages} messages counted in the file's statistics were not found")
    if scan.damaged and lost_messages:
        warnings.append(f"recovered: {n_lost} messages lost in damaged parts")

    profile = scan.header.profile if scan.header is not None else ""
    library = scan.header.library if scan.header is not None else ""
    if profile.startswith("s2r-log/") and profile != C.VERSION:
        warnings.append(f"file is written for contract {profile!r}; this reader implements {C.VERSION}")

    rig = _rig(spath, scan.metadata, warnings)
    meta: dict[str, dict] = {}
    for name, d in scan.metadata:
        meta.setdefault(name, {}).update(d)

    out_of_order: dict[str, int] = {}

    # --- commands -------------------------------------------------------------------
    cmd_items = by_topic.get(C.TOPIC_COMMAND, [])
    order, cmd_t, _ = _sorted(spath, C.TOPIC_COMMAND, cmd_items, warnings, out_of_order)
    cmd_u = np.empty(len(cmd_items))
    docs = _decode_all(spath, C.TOPIC_COMMAND, cmd_items)
    for k, i in enumerate(order.tolist()):
        doc = docs[i]
        u = doc.get("u")
        if type(u) is not float:
            u = _number(spath, C.TOPIC_COMMAND, i, cmd_items[i][0], doc, "u", required=True)
        cmd_u[k] = u

    # --- measurements ---------------------------------------------------------------
    meas_items = by_topic.get(C.TOPIC_MEASUREMENT, [])
    order, meas_t, meas_pub = _sorted(spath, C.TOPIC_MEASUREMENT, meas_items, warnings, out_of_order)
    nm = len(meas_items)
    mx = np.empty(nm)
    mth = np.empty(nm)
    extra: dict[str, np.ndarray] = {}
    docs = _decode_all(spath, C.TOPIC_MEASUREMENT, meas_items)
    for k, i in enumerate(order.tolist()):
        doc = docs[i]
        t = meas_items[i][0]
        xv = doc.get("x")
        tv = doc.get("theta")
        if type(xv) is not float:
            xv = _number(spath, C.TOPIC_MEASUREMENT, i, t, doc, "x", required=True)
        if type(tv) is not float:
            tv = _number(spath, C.TOPIC_MEASUREMENT, i, t, doc, "theta", required=True)
        mx[k] = xv
        mth[k] = tv
        if len(doc) > 2:
            for name, v in doc.items():
                if name in ("x", "theta"):
                    continue
                if name in C.MEASUREMENT_OPTIONAL:
                    v = _number(spath, C.TOPIC_MEASUREMENT, i, t, doc, name, required=False)
                elif isinstance(v, bool) or not isinstance(v, (int, float)):
                    continue  # unknown non-numeric field: ignored
                arr = extra.get(name)
                if arr is None:
                    arr = extra[name] = np.full(nm, np.nan)
                arr[k] = float(v)

    # --- episode events -------------------------------------------------------------
    ev_items = by_topic.get(C.TOPIC_EPISODE, [])
    order, ev_t, _ = _sorted(spath, C.TOPIC_EPISODE, ev_items, warnings, out_of_order)
    events = []
    docs = _decode_all(spath, C.TOPIC_EPISODE, ev_items)
    for k, i in enumerate(order.tolist()):
        t = ev_items[i][0]
        doc = docs[i]
        ev = doc.get("event")
        if ev not in C.EPISODE_EVENTS:
            raise S2RError(f"{spath}: {C.TOPIC_EPISODE} message {i} (log_time {t} ns): "
                           f"field 'event' = {ev!r}; expected 'start' or 'end'")
        reason = doc.get("reason", "")
        events.append(EpisodeEvent(int(t), ev, reason if isinstance(reason, str) else str(reason)))

    all_times = [a for a in (cmd_t, meas_t, ev_t) if a.size]
    for topic, items in by_topic.items():
        if topic not in (C.TOPIC_COMMAND, C.TOPIC_MEASUREMENT, C.TOPIC_EPISODE) and items:
            all_times.append(np.array([items[0][0], items[-1][0]], dtype=np.int64))
    start_ns = int(min(a.min() for a in all_times)) if all_times else None
    end_ns = int(max(a.max() for a in all_times)) if all_times else None

    d = np.diff(meas_t)
    period = float(np.median(d[d > 0]) / 1e9) if np.any(d > 0) else float("nan")

    episodes, outside = _split(
        spath, rig, events, cmd_t, cmd_u, meas_t, meas_pub, mx, mth, extra,
        gap_ns=(gap_periods * period * 1e9) if math.isfinite(period) else None,
        warnings=warnings)

    return Log(
        path=spath, episodes=tuple(episodes), rig=MappingProxyType(rig),
        messages=MappingProxyType(counts), recovered=recovered, warnings=tuple(warnings),
        lost_bytes=int(lost_bytes), lost_messages=int(lost_messages), lost_messages_exact=lost_exact,
        lost_messages_known=lost_known,
        size_bytes=scan.size, profile=profile, library=library, complete=scan.footer,
        start_ns=start_ns, end_ns=end_ns, events=tuple(events), outside_episodes=outside,
        out_of_order=MappingProxyType(out_of_order),
        metadata=MappingProxyType({k: MappingProxyType(v) for k, v in meta.items()}),
        chunks=scan.chunks, frame_period=period,
    )


def _intervals(events: list[EpisodeEvent]):
    """Episode intervals ``(a_ns, b_ns, b_inclusive, start_reason, end_reason, explicit)``
    from the events (``a_ns`` None: starts at the first data message after the previous
    end)."""
    out = []
    open_ev = None
    prev_end = None
    for ev in events:
        if ev.event == "start":
            if open_ev is not None:
                out.append((open_ev.t_ns, ev.t_ns, False, open_ev.reason, "", True))
            open_ev = ev
        else:
            if open_ev is not None:
                out.append((open_ev.t_ns, ev.t_ns, True, open_ev.reason, ev.reason, True))
                open_ev = None
            else:
                out.append((prev_end, ev.t_ns, True, "", ev.reason, False))
            prev_end = ev.t_ns
    if open_ev is not None:
        out.append((open_ev.t_ns, None, True, open_ev.reason, "", True))
    return out


def _split(path, rig, events, cmd_t, cmd_u, meas_t, meas_pub, mx, mth, extra, *, gap_ns,
           warnings):
    """Episodes and the number of data messages outside any episode."""
    n_cmd, n_meas = cmd_t.size, meas_t.size
    cmd_ep = np.full(n_cmd, -1)
    meas_ep = np.full(n_meas, -1)
    specs = []  # (t0_ns or None, start_reason, end_reason)
    if events:
        for a, b, incl, r0, r1, explicit in _intervals(events):
            k = len(specs)
            for times, ep in ((cmd_t, cmd_ep), (meas_t, meas_ep)):
                if a is None:
                    lo_mask = np.ones(times.size, bool)
                else:
                    lo_mask = times >= a if explicit else times > a
                if b is None:
                    hi_mask = np.ones(times.size, bool)
                else:
                    hi_mask = times <= b if incl else times < b
                sel = lo_mask & hi_mask & (ep < 0)
                ep[sel] = k
            specs.append((a if explicit else None, r0, r1))
    else:
        if n_meas:
            bounds = [int(meas_t[0])]
            if gap_ns is not None and n_meas > 1:
                gaps = np.nonzero(np.diff(meas_t) > gap_ns)[0]
                bounds += [int(meas_t[g + 1]) for g in gaps]
            edges = np.array(bounds[1:], dtype=np.int64)
            meas_ep[:] = np.searchsorted(edges, meas_t, side="right")
            cmd_ep[:] = np.searchsorted(edges, cmd_t, side="right")
            specs = [(None, "", "") for _ in bounds]
    outside = int(np.count_nonzero(cmd_ep < 0) + np.count_nonzero(meas_ep < 0))
    if outside:
        warnings.append(f"{outside} commands/measurements fall outside every episode "
                        f"(between an end and the next start); not in any episode")
    episodes = []
    dropped_cmds = 0
    for k, (t0, r0, r1) in enumerate(specs):
        cm = cmd_ep == k
        mm = meas_ep == k
        if not mm.any():
            dropped_cmds += int(cm.sum())
            continue
        if t0 is None:
            t0 = int(min(meas_t[mm][0], cmd_t[cm][0] if cm.any() else meas_t[mm][0]))
        t_meas = (meas_t[mm] - t0) / 1e9
        fields = {}
        for name, arr in extra.items():
            vals = arr[mm]
            if np.any(~np.isnan(vals)):
                fields[name] = vals
        pub = meas_pub[mm]
        differs = (pub != 0) & (pub != meas_t[mm])
        if differs.any():
            fields["publish_time"] = np.where(pub != 0, (pub - t0) / 1e9, np.nan)
        episodes.append(Episode(
            source=path, index=len(episodes), t0_ns=int(t0),
            t_cmd=(cmd_t[cm] - t0) / 1e9, u=cmd_u[cm].copy(),
            t_meas=t_meas, x=mx[mm].copy(), theta=mth[mm].copy(),
            fields=MappingProxyType(fields), rig=MappingProxyType(dict(rig)),
            start_reason=r0, end_reason=r1,
        ))
    if dropped_cmds:
        warnings.append(f"{dropped_cmds} commands in episodes without any measurement; not in any episode")
    # a non-finite sample splits its episode there (logio.episode.split_nonfinite)
    pieces = []
    for ep in episodes:
        split = split_nonfinite(ep)
        if split.bad:
            warnings.append(split.describe(ep))
        for piece in split.pieces:
            pieces.append(piece if piece.index == len(pieces) else replace(piece, index=len(pieces)))
    return pieces, outside


def read_logs(paths: Iterable[str | os.PathLike], **kwargs) -> tuple[Log, ...]:
    """``read_log`` for each path."""
    return tuple(read_log(p, **kwargs) for p in paths)


def read_episodes(paths: Iterable[str | os.PathLike], **kwargs) -> tuple[Episode, ...]:
    """All episodes of all given logs, in order."""
    out = []
    for log in read_logs(paths, **kwargs):
        out.extend(log.episodes)
    return tuple(out)
