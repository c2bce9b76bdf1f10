"""The serial protocol s2r-serial/1 on the host: test vectors, fuzzing, the line reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid import protocol as P

VECTORS = json.loads((Path(__file__).resolve().parents[1] / "firmware" / "protocol" / "vectors.json").read_text())


def _fields(msg) -> dict:
    return {"seq": msg.seq, **dict(msg.args)} if isinstance(msg, P.Command) else msg._asdict()


def test_crc_check_value_and_the_worked_example():
    assert P.crc8(b"123456789") == 0xF4
    assert P.encode("PING", 7) == b"PING,7*43\n"


@pytest.mark.parametrize("v", VECTORS["valid"], ids=lambda v: v["line"][:40])
def test_valid_vectors(v):
    msg = P.parse_line(v["line"].encode("latin-1"), direction=v["direction"])
    kind = msg.type if isinstance(msg, P.Command) else next(k for k, c in P.DEVICE_TYPES.items() if isinstance(msg, c))
    assert kind == v["type"]
    assert _fields(msg) == v["fields"]


@pytest.mark.parametrize("v", VECTORS["invalid"], ids=lambda v: v["why"])
def test_invalid_vectors(v):
    with pytest.raises(P.ProtocolError) as info:
        P.parse_line(v["line"].encode("latin-1"), direction=v["direction"])
    assert info.value.reason == v["reason"]
    assert v["reason"] in P.REASONS


def test_every_reason_has_a_vector_each_way():
    for reason in P.REASONS:
        assert any(v["reason"] == reason for v in VECTORS["invalid"]), reason
    assert {v["direction"] for v in VECTORS["valid"]} == {"device", "host"}
    assert set(P.DEVICE_MESSAGES) <= {v["type"] for v in VECTORS["valid"] if v["direction"] == "device"}
    assert set(P.HOST_COMMANDS) <= {v["type"] for v in VECTORS["valid"] if v["direction"] == "host"}


def test_frames_round_trip():
    f = P.Frame(5, 123456, -250, 4, 300, None, -12, 0, 0, 9810, None, 1500, 0x41)
    line = P.encode_frame(f)
    assert line.endswith(b"\n") and len(line) - 1 <= P.MAX_LINE
    assert P.parse_line(line[:-1]) == f


def test_the_reader_splits_a_stream_and_counts_what_it_drops():
    good = [P.encode_frame(P.Frame(i, i * 20000, 0, 0, 300, 300, 0, 0, 0, 9810, 0, 0, 0x40)) for i in range(5)]
    stream = b"".join(good[:2]) + b"\x00\xffgarbage\n" + good[2][:10] + b"\n" + b"X" * 300 + b"\n" + b"".join(good[2:])
    r = P.LineReader()
    out = []
    for k in range(0, len(stream), 7):  # arbitrary chunking
        out.extend(r.feed(stream[k:k + 7]))
    frames = [m for _, m in out if isinstance(m, P.Frame)]
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert r.counts["too_long"] == 1 and r.counts["no_checksum"] == 2
    assert r.lines == r.messages + r.dropped == 8


def test_fuzz_random_bytes_never_raise_and_the_counts_add_up():
    rng = np.random.default_rng(0)
    good = P.encode_frame(P.Frame(1, 20000, 100, 1, 310, 290, 5, 0, 0, 9810, 10000, 2000, 0x40))
    for trial in range(200):
        r = P.LineReader()
        chunks = []
        for _ in range(int(rng.integers(1, 40))):
            kind = rng.integers(4)
            if kind == 0:
                chunks.append(rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes())
            elif kind == 1:
                chunks.append(good)
            elif kind == 2:  # a frame with one byte changed
                b = bytearray(good)
                b[int(rng.integers(len(b) - 1))] = int(rng.integers(256))
                chunks.append(bytes(b))
            else:
                chunks.append(good[: int(rng.integers(len(good)))])
        data = b"".join(chunks)
        seen = 0
        for line, msg in r.feed(data):
            seen += 1
            assert isinstance(msg, (P.ProtocolError, *P.DEVICE_TYPES.values()))
            if isinstance(msg, P.Frame):
                assert P.encode_frame(msg)[:-1] == line.rstrip(b"\r")  # a valid frame is exactly what was sent
        assert seen == r.lines == r.messages + r.dropped
        assert sum(r.counts.values()) == r.dropped
        assert r.bytes == len(data)
