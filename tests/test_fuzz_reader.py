"""Seeded fuzzing of the log reader: valid small logs, mutated (bit flips, cuts, zeroed
ranges, records shuffled, duplicated, dropped or spliced, garbage inserted), are read
with ``read_log`` and summarised as ``log info`` does. Every outcome must be a result or
an ``S2RError``: never another exception."""

from __future__ import annotations

import json
import struct
import traceback

import numpy as np
import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.jsonio import write_json
from s2r_sysid.logio.info import file_info, format_info, info_json
from s2r_sysid.logio.reader import read_log
from s2r_sysid.logio.writer import LogWriter

MAGIC = b"\x89MCAP0\r\n"
T0 = 1_700_000_000 * 10**9
#: Mutated files per source log and per test run (seeded: the same files every run).
N_MUTATIONS = 150


def write_plain_log(path):
    """An uncompressed log with small chunks: mutations reach the records inside them."""
    with LogWriter(path, rig={"track_half_length_m": 0.3, "control_period_s": 0.02}, compression="none",
                   chunk_size=2048, flush_every_s=0.5) as w:
        for e in range(3):
            t0 = T0 + e * 5 * 10**9
            w.start_episode(t0, "balance")
            for k in range(120):
                t = t0 + k * 20_000_000
                w.command(t, u=0.3 * np.sin(0.1 * k))
                w.measurement(t, x=0.001 * k, theta=0.01 * np.cos(0.05 * k), x_dot=0.05, theta_dot=-0.1)
            w.end_episode(t0 + 120 * 20_000_000, "fell")
    return path


@pytest.fixture(scope="module")
def plain_log(tmp_path_factory):
    return write_plain_log(tmp_path_factory.mktemp("fuzz") / "plain.mcap")


def _records(data: bytes) -> list[bytes]:
    """The top-level records of a valid MCAP file (between the magic bytes)."""
    out, pos = [], len(MAGIC)
    while pos < len(data) - len(MAGIC):
        _, length = struct.unpack_from("<BQ", data, pos)
        out.append(data[pos:pos + 9 + length])
        pos += 9 + length
    assert pos == len(data) - len(MAGIC)
    return out


def _mutate(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    b = bytearray(data)
    n = len(b)
    kind = str(rng.choice(["flip", "cut", "zero", "shuffle", "duplicate", "drop", "splice", "garbage",
                           "cut_flip", "length"]))
    if kind in ("flip", "cut_flip"):
        for _ in range(int(rng.integers(1, 9))):
            b[int(rng.integers(0, n))] ^= 1 << int(rng.integers(0, 8))
        if kind == "cut_flip":
            b = b[:int(rng.integers(0, n))]
    elif kind == "cut":
        b = b[:int(rng.integers(0, n))]
    elif kind == "zero":
        i, m = int(rng.integers(0, n)), int(rng.integers(1, 512))
        b[i:i + m] = bytes(len(b[i:i + m]))
    elif kind == "garbage":
        i = int(rng.integers(0, n))
        b[i:i] = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    elif kind == "length":  # a record's length field made wrong
        recs = _records(data)
        k = int(rng.integers(0, len(recs)))
        pos = len(MAGIC) + sum(len(r) for r in recs[:k])
        lengths = [0, 1, 2**63 - 1, 2**64 - 1, int(rng.integers(0, 4 * n))]
        struct.pack_into("<Q", b, pos + 1, lengths[int(rng.integers(0, len(lengths)))])
    else:
        recs = _records(data)
        k = int(rng.integers(0, len(recs)))
        if kind == "shuffle":
            order = rng.permutation(len(recs))
            recs = [recs[i] for i in order]
        elif kind == "duplicate":
            recs.insert(int(rng.integers(0, len(recs) + 1)), recs[k])
        elif kind == "drop":
            del recs[k]
        else:  # splice: half of one record glued to the rest of the file
            r = recs[k]
            recs[k] = r[:int(rng.integers(1, len(r) + 1))]
        b = bytearray(MAGIC + b"".join(recs) + MAGIC)
    return kind, bytes(b)


def _read_and_summarise(path, *, reread: bool = True) -> str:
    """``log info``'s summary of ``path`` (``file_info`` reads it with ``read_log``);
    ``reread``: read it again with ``read_log`` and compare (the reader is deterministic)."""
    try:
        info = file_info(path)
        format_info(info)
        json.loads(write_json(path.with_suffix(".json"), info_json([info])).read_text())  # as log info --json
        if reread:
            assert file_info(path, log=read_log(path)).messages == info.messages
        return "ok"
    except S2RError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, msg
        return "error"


@pytest.mark.parametrize("source", ["plain_log", "small_log"])
def test_mutated_logs_give_a_result_or_an_s2r_error(source, request, tmp_path):
    data = request.getfixturevalue(source).read_bytes()
    assert _read_and_summarise(request.getfixturevalue(source)) == "ok"
    rng = np.random.default_rng(20261216)
    outcomes: dict[str, int] = {}
    crashes = []
    for i in range(N_MUTATIONS):
        kind, mutated = _mutate(data, rng)
        path = tmp_path / f"m{i}.mcap"
        path.write_bytes(mutated)
        try:
            outcome = _read_and_summarise(path, reread=i % 10 == 0)  # every 10th read twice: half the time
        except Exception as exc:  # noqa: BLE001 - any other exception is the bug looked for
            crashes.append(f"mutation {i} ({kind}): {type(exc).__name__}: {exc}\n"
                           f"{''.join(traceback.format_tb(exc.__traceback__)[-3:])}")
            continue
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        path.unlink()
    assert not crashes, "\n".join(crashes[:5])
    assert outcomes.get("ok", 0) > 0 and sum(outcomes.values()) == N_MUTATIONS, outcomes


def test_empty_and_tiny_files(tmp_path):
    for i, data in enumerate([b"", MAGIC[:3], MAGIC, MAGIC + MAGIC, MAGIC + b"\x00" * 9, b"\x00" * 64,
                              MAGIC + b"\x02" + b"\xff" * 8 + MAGIC]):
        path = tmp_path / f"t{i}.mcap"
        path.write_bytes(data)
        assert _read_and_summarise(path) in ("ok", "error")


def test_times_beyond_int64_are_an_error_or_dropped(tmp_path):
    """MCAP times are u64, the reader's int64 ns: a time with the top bit set (a bit flip
    the fuzzer found) was an OverflowError traceback."""
    from mcap.writer import CompressionType, Writer

    from s2r_sysid.logio import contract as C

    path = tmp_path / "far.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start("s2r-log/1", "test")
        m = w.register_channel(C.TOPIC_MEASUREMENT, "json", 0)
        for k in range(5):
            t = T0 + k * 20_000_000
            w.add_message(m, log_time=t, publish_time=t + (2**63 if k == 3 else 0), data=b'{"x": 0, "theta": 0}')
        w.finish()
    with pytest.raises(S2RError, match="publish_time .* out of range"):
        read_log(path)
    # in a damaged file, where salvaged records may be garbage, such a message is dropped
    data = bytearray(path.read_bytes())
    i = data.find(b'"theta"')
    data[i + 1] ^= 0x01  # the chunk's CRC fails: its records are salvaged
    bad = tmp_path / "far_bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    assert log.recovered and log.messages[C.TOPIC_MEASUREMENT] == 3 and log.lost_messages == 2
