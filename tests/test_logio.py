"""The s2r-log/1 contract: writer, recovering reader, foreign writers, log info."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Chunk
from mcap.writer import CompressionType, Writer

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.logio.info import file_info, format_info, info_json
from s2r_sysid.logio.reader import read_log
from s2r_sysid.logio.writer import MAX_CHUNK_SIZE, LogWriter, available_compression
from s2r_sysid.outputs import partial_path
from tests.conftest import REPO, write_foreign_mcap

T0 = 1_700_000_000 * 10**9
MS = 1_000_000


def write_sample(path: Path, *, episodes: int = 3, frames: int = 500, period_ms: int = 20,
                 gap_s: float = 1.0, **kwargs) -> Path:
    """A contract log: ``episodes`` episodes of ``frames`` frames at ``period_ms``."""
    with LogWriter(path, rig={"track_half_length_m": 0.3, "mass_cart_kg": 0.5, "note": "hand"},
                   **kwargs) as w:
        t = T0
        for e in range(episodes):
            w.start_episode(t, "swing")
            for k in range(frames):
                tk = t + k * period_ms * MS
                w.measurement(tk, x=0.1 * math.sin(k / 20), theta=math.pi - 0.2 * math.cos(k / 15),
                              gyro=0.01 * k)
                w.command(tk + MS, u=math.sin(k / 7 + e))
            w.end_episode(tk + MS, "fall")
            t = tk + int(gap_s * 1e9)
    return path


def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    return write_sample(tmp_path_factory.mktemp("logs") / "sample.mcap")


# --- round trip --------------------------------------------------------------------


def test_round_trip(sample):
    log = read_log(sample)
    assert not log.recovered and log.complete and log.warnings == ()
    assert log.profile == C.VERSION
    assert dict(log.messages) == {C.TOPIC_COMMAND: 1500, C.TOPIC_MEASUREMENT: 1500, C.TOPIC_EPISODE: 6}
    assert log.rig["track_half_length_m"] == "0.3" and log.rig["note"] == "hand"
    assert log.rig_value("mass_cart_kg") == 0.5
    assert len(log.episodes) == 3
    for e, ep in enumerate(log.episodes):
        assert ep.index == e and ep.start_reason == "swing" and ep.end_reason == "fall"
        assert ep.t_meas.size == 500 and ep.t_cmd.size == 500
        assert ep.t_meas[0] == 0.0 and ep.t_cmd[0] == pytest.approx(0.001)
        np.testing.assert_allclose(np.diff(ep.t_meas), 0.02)
        k = np.arange(500)
        np.testing.assert_array_equal(ep.x, 0.1 * np.sin(k / 20))
        np.testing.assert_array_equal(ep.u, np.sin(k / 7 + e))
        np.testing.assert_allclose(ep.fields["gyro"], 0.01 * k)
        assert "publish_time" not in ep.fields  # publish_time == log_time
        assert ep.rig["note"] == "hand"
    assert log.episodes[1].t0_ns - log.episodes[0].t0_ns == 499 * 20 * MS + 10**9


def test_chunks_are_small_and_compressed(sample):
    chunks = [r for r in StreamReader(open(sample, "rb"), emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) >= 3
    assert max(c.uncompressed_size for c in chunks) <= MAX_CHUNK_SIZE
    expect = {"zstd": "zstd", "lz4": "lz4", "none": ""}[available_compression()]
    assert {c.compression for c in chunks} == {expect}


def test_big_log_chunks_stay_under_64k(tmp_path):
    path = write_sample(tmp_path / "big.mcap", episodes=1, frames=20000, flush_every_s=1000.0)
    chunks = [r for r in StreamReader(open(path, "rb"), emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) > 10
    assert max(c.uncompressed_size for c in chunks) <= MAX_CHUNK_SIZE


def test_our_logs_read_by_the_mcap_library(sample):
    reader = make_reader(open(sample, "rb"))
    summary = reader.get_summary()
    topics = {ch.topic: ch for ch in summary.channels.values()}
    assert set(topics) == {C.TOPIC_COMMAND, C.TOPIC_MEASUREMENT, C.TOPIC_EPISODE}
    for ch in topics.values():
        assert ch.message_encoding == "json"
        assert summary.schemas[ch.schema_id].encoding == "jsonschema"
    assert reader.get_header().profile == C.VERSION
    n = sum(1 for _ in reader.iter_messages())
    assert n == 3006
    rig = [m for m in reader.iter_metadata() if m.name == "rig"]
    assert rig and rig[0].metadata["track_half_length_m"] == "0.3"


def test_schema_files_match_contract():
    for topic in C.TOPICS:
        assert json.loads(C.schema_file(topic).read_text()) == C.SCHEMAS[topic][1]


# --- other writers ----------------------------------------------------------------


def _foreign_log(path: Path, *, use_chunking: bool = True, out_of_order: bool = False) -> Path:
    """A contract log written with the plain ``mcap`` Writer (not ours)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096 if use_chunking else 1024 * 1024,
                   compression=CompressionType.LZ4, use_chunking=use_chunking)
        w.start(profile="", library="someone-elses-rig/0.1")
        w.add_metadata("rig", {"pole_length_m": "0.42", "builder": "me"})
        w.add_metadata("calibration", {"x_offset_mm": "3"})
        meas_schema = w.register_schema("my.Measurement", "jsonschema", b'{"type":"object"}')
        meas = w.register_channel("/cartpole/measurement", "json", meas_schema)
        cmd = w.register_channel("/cartpole/command", "json", 0)  # no schema
        imu_schema = w.register_schema("imu", "jsonschema", b"{}")
        imu = w.register_channel("/imu/raw", "json", imu_schema)
        msgs = []
        t = T0
        for seg in range(2):
            for k in range(300):
                tk = t + k * 10 * MS  # 100 Hz
                doc = {"theta": 0.01 * k, "x": -0.001 * k, "temperature": 21.5, "status": "ok",
                       "x_dot": 0.5}
                msgs.append((meas, tk, tk - 3 * MS, json.dumps(doc).encode()))
                msgs.append((cmd, tk + 2 * MS, tk + 2 * MS, json.dumps({"u": -0.25, "seq": k}).encode()))
                msgs.append((imu, tk, tk, b'{"ax": 1}'))
            t = tk + 2 * 10**9  # a 2 s gap: a second episode
        if out_of_order:
            msgs[10], msgs[40] = msgs[40], msgs[10]
        for cid, tl, tp, data in msgs:
            w.add_message(cid, log_time=tl, data=data, publish_time=tp)
        w.finish()
    return path


def test_reads_logs_from_other_writers(tmp_path):
    log = read_log(_foreign_log(tmp_path / "foreign.mcap"))
    assert not log.recovered and log.warnings == ()
    assert log.messages["/imu/raw"] == 600
    assert log.rig == {"pole_length_m": "0.42", "builder": "me"}
    assert log.metadata["calibration"]["x_offset_mm"] == "3"
    assert log.library == "someone-elses-rig/0.1"
    assert len(log.episodes) == 2  # split by the gap
    for ep in log.episodes:
        assert ep.t_meas.size == 300 and ep.t_cmd.size == 300
        np.testing.assert_allclose(np.diff(ep.t_meas), 0.01)
        np.testing.assert_allclose(ep.t_cmd - ep.t_meas, 0.002, atol=1e-12)
        np.testing.assert_allclose(ep.fields["publish_time"], ep.t_meas - 0.003, atol=1e-12)
        np.testing.assert_allclose(ep.fields["temperature"], 21.5)
        np.testing.assert_allclose(ep.fields["x_dot"], 0.5)
        assert "status" not in ep.fields  # non-numeric unknown field ignored
        np.testing.assert_allclose(ep.theta, 0.01 * np.arange(300))
        assert ep.start_reason == "" and ep.end_reason == ""
    assert log.episodes[0].t0_ns == T0


def test_reads_unchunked_out_of_order_logs(tmp_path):
    log = read_log(_foreign_log(tmp_path / "flat.mcap", use_chunking=False, out_of_order=True))
    assert len(log.episodes) == 2
    assert all(np.all(np.diff(e.t_meas) > 0) for e in log.episodes)  # sorted by log_time
    assert any("backwards" in w for w in log.warnings)
    assert file_info(log.path, log=log).warnings  # non-monotonic time is reported


# --- recovery ---------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.6, 0.9, 0.999])
def test_truncated_logs_are_recovered(tmp_path, sample, fraction):
    full = read_log(sample)
    data = sample.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    log = read_log(cut)
    assert log.recovered and not log.complete
    assert log.warnings and log.warnings[0].startswith("recovered:")
    # only the record cut in two is lost: at most one chunk
    assert 0 < log.lost_bytes <= MAX_CHUNK_SIZE + 1024
    assert log.rig == full.rig  # metadata is written before the data
    # what was read is exactly the start of the full log
    assert len(log.episodes) <= len(full.episodes)
    for ep, ref in zip(log.episodes, full.episodes):
        n = ep.t_meas.size
        np.testing.assert_array_equal(ep.t_meas, ref.t_meas[:n])
        np.testing.assert_array_equal(ep.x, ref.x[:n])
        np.testing.assert_array_equal(ep.u, ref.u[:ep.u.size])
    read = log.n_messages
    assert read <= full.n_messages
    if fraction >= 0.3:
        assert read >= 0.8 * fraction * full.n_messages


@pytest.mark.parametrize("nbytes", [0, 5, 8, 20, 60])
def test_log_cut_inside_its_header_reads_empty(tmp_path, sample, nbytes):
    cut = tmp_path / "tiny.mcap"
    cut.write_bytes(sample.read_bytes()[:nbytes])
    log = read_log(cut)
    assert log.recovered and log.episodes == () and log.warnings


def test_corrupted_middle_is_skipped(tmp_path, sample):
    full = read_log(sample)
    data = bytearray(sample.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(range(64))
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    assert log.recovered
    assert any("damaged" in w for w in log.warnings)
    assert log.lost_messages_exact and log.lost_messages == full.n_messages - log.n_messages > 0
    assert log.n_messages > 0.8 * full.n_messages
    # the data after the damage is still there: the last episode is complete
    last, ref = log.episodes[-1], full.episodes[-1]
    np.testing.assert_array_equal(last.t_meas[-100:], ref.t_meas[-100:])
    np.testing.assert_array_equal(last.x[-100:], ref.x[-100:])


def test_corrupted_length_field_resyncs(tmp_path, sample):
    data = bytearray(sample.read_bytes())
    offsets = [ci.chunk_start_offset for ci in make_reader(open(sample, "rb")).get_summary().chunk_indexes]
    assert len(offsets) >= 3
    start = offsets[1]
    assert data[start] == 0x06  # a chunk record
    data[start + 1:start + 9] = (2**40).to_bytes(8, "little")  # its length: nonsense
    bad = tmp_path / "badlen.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    full = read_log(sample)
    assert log.recovered and any("damaged" in w for w in log.warnings)
    assert full.n_messages > log.n_messages > 0.8 * full.n_messages
    assert log.lost_messages == full.n_messages - log.n_messages


def test_garbage_in_a_damaged_uncompressed_chunk_is_dropped_not_raised(tmp_path):
    path = write_foreign_mcap(tmp_path / "plain.mcap", chunk_size=2000, compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    i = data.find(b'"x"', len(data) // 2)
    data[i:i + 3] = b'"#"'  # the chunk's CRC fails; its records are salvaged, one is garbage
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    assert log.recovered and log.messages[C.TOPIC_MEASUREMENT] == 1999 and log.lost_messages == 1
    assert any("garbled" in w for w in log.warnings)


_CHILD = textwrap.dedent("""
    import signal, sys, time
    # A job started in the background by a shell without job control inherits SIGINT
    # ignored, and Python then never raises KeyboardInterrupt: restore Ctrl-C's meaning.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from s2r_sysid.logio.writer import LogWriter
    T0 = 1_700_000_000 * 10**9
    with LogWriter(sys.argv[1], rig={"track_half_length_m": 0.3}, flush_every_s=0.2) as w:
        w.start_episode(T0, "balance")
        k = 0
        while True:
            t = T0 + k * 20_000_000
            w.measurement(t, x=0.001 * k, theta=0.0)
            w.command(t, u=0.1)
            k += 1
            if k == 2000:
                w.flush()
                print(k, flush=True)
            if k == 2025:  # 0.5 s of log time on: chunks closed since, one in progress
                print("ready", flush=True)
            if k > 2000:
                time.sleep(0.0005)
""")


def _read_lines(stream, n: int, timeout: float) -> list[str]:
    """The first ``n`` lines of ``stream``; a hang guard only: fails after ``timeout`` s."""
    import queue
    import threading

    q: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [q.put(stream.readline()) for _ in range(n)], daemon=True).start()
    try:
        return [q.get(timeout=timeout) for _ in range(n)]
    except queue.Empty:
        pytest.fail(f"the writer process gave no sign of life within {timeout} s")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_killed_writer_loses_at_most_the_last_chunk(tmp_path, sig):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, env=env, text=True)
    try:
        lines = _read_lines(proc.stdout, 2, timeout=300)
        assert [ln.strip() for ln in lines] == ["2000", "ready"]
        proc.send_signal(sig)
        proc.wait(timeout=300)  # a hang guard: it ends at once
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # a writer that did not close leaves NAME.partial (finished on Ctrl-C) and no NAME
    assert not path.exists()
    log = read_log(partial_path(path))
    n = log.messages.get(C.TOPIC_MEASUREMENT, 0)
    # chunks close every 0.2 s of log time (10 frames): at most those of the last one are lost
    assert n >= 2025 if sig == signal.SIGINT else n >= 2025 - 11
    ep = log.episodes[0]
    np.testing.assert_allclose(np.diff(ep.t_meas), 0.02)
    np.testing.assert_allclose(ep.x, 0.001 * np.arange(n))
    if sig == signal.SIGKILL:
        assert log.recovered and not log.complete
    else:  # Ctrl-C: the context manager finishes the file
        assert proc.returncode != 0 and log.complete and not log.recovered


# --- validation -------------------------------------------------------------------


def _raw_log(path: Path, topic: str, payload: bytes, *, encoding: str = "json",
             rig: dict | None = None) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if rig is not None:
            w.add_metadata("rig", rig)
        cid = w.register_channel(topic, encoding, 0)
        ok = w.register_channel(C.TOPIC_MEASUREMENT, "json", 0)
        w.add_message(ok, log_time=T0, data=b'{"x": 0, "theta": 0}', publish_time=T0)
        w.add_message(cid, log_time=T0 + MS, data=payload, publish_time=T0 + MS)
        w.finish()
    return path


@pytest.mark.parametrize("topic,payload,words", [
    (C.TOPIC_COMMAND, b'{"u": "fast"}', ["/cartpole/command", "'u'", "'fast'", "not a number"]),
    (C.TOPIC_COMMAND, b'{"v": 1}', ["/cartpole/command", "'u'", "missing"]),
    (C.TOPIC_COMMAND, b'{"u": true}', ["/cartpole/command", "'u'", "True"]),
    (C.TOPIC_MEASUREMENT, b'{"x": 1}', ["/cartpole/measurement", "'theta'", "missing"]),
    (C.TOPIC_MEASUREMENT, b'{"x": 1, "theta": 0, "x_dot": "a"}', ["'x_dot'", "'a'"]),
    (C.TOPIC_MEASUREMENT, b'not json', ["/cartpole/measurement", "not valid JSON"]),
    (C.TOPIC_MEASUREMENT, b'[1, 2]', ["/cartpole/measurement", "not a JSON object"]),
    (C.TOPIC_EPISODE, b'{"event": "begin", "reason": ""}', ["/cartpole/episode", "'event'", "'begin'"]),
])
def test_invalid_messages_give_one_line_errors(tmp_path, topic, payload, words):
    path = _raw_log(tmp_path / "bad.mcap", topic, payload)
    with pytest.raises(S2RError) as exc:
        read_log(path)
    msg = one_line(exc)
    assert str(path) in msg
    for w in words:
        assert w in msg


def test_bad_rig_metadata_and_encoding(tmp_path):
    path = _raw_log(tmp_path / "rig.mcap", C.TOPIC_COMMAND, b'{"u": 0}', rig={"mass_cart_kg": "heavy"})
    with pytest.raises(S2RError) as exc:
        read_log(path)
    assert "mass_cart_kg" in one_line(exc) and "'heavy'" in str(exc.value) and "rig" in str(exc.value)
    path = _raw_log(tmp_path / "enc.mcap", C.TOPIC_COMMAND, b"\x01", encoding="protobuf")
    with pytest.raises(S2RError) as exc:
        read_log(path)
    assert "protobuf" in one_line(exc) and C.TOPIC_COMMAND in str(exc.value)


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("time,x,theta\n1,2,3\n")
    with pytest.raises(S2RError) as exc:
        read_log(p)
    assert "not an MCAP file" in one_line(exc)
    with pytest.raises(S2RError):
        read_log(tmp_path / "missing.mcap")


def test_writer_rejects_bad_values(tmp_path):
    with LogWriter(tmp_path / "w.mcap") as w:
        with pytest.raises(S2RError, match="x"):
            w.measurement(T0, x=float("nan"), theta=0.0)
        with pytest.raises(S2RError, match="u"):
            w.command(T0, u="fast")
        with pytest.raises(S2RError, match="integer nanoseconds"):
            w.command(1.5, u=0.0)
        with pytest.raises(S2RError, match="event"):
            w.episode(T0, "begin")
        w.measurement(T0, x=0.0, theta=0.0, gyro=float("nan"))  # optional NaN: left out
    assert "gyro" not in read_log(tmp_path / "w.mcap").episodes[0].fields
    with pytest.raises(S2RError, match="chunk_size"):
        LogWriter(tmp_path / "c.mcap", chunk_size=10**6)
    with pytest.raises(S2RError, match="mass_pole_kg"):
        LogWriter(tmp_path / "r.mcap", rig={"mass_pole_kg": -1})


# --- episodes -------------------------------------------------------------------


def test_episode_events_rules(tmp_path):
    path = tmp_path / "ev.mcap"
    with LogWriter(path) as w:
        # implicit episode closed by an end without start
        for k in range(5):
            w.measurement(T0 + k * 20 * MS, x=0.0, theta=0.0)
        w.end_episode(T0 + 100 * MS, "fall")
        # frames during the reset, outside any episode
        w.measurement(T0 + 500 * MS, x=0.0, theta=0.0)
        w.start_episode(T0 + 10**9, "balance")
        for k in range(5):
            w.measurement(T0 + 10**9 + k * 20 * MS, x=0.0, theta=0.0)
            w.command(T0 + 10**9 + k * 20 * MS, u=0.0)
        # a start without an end: the previous episode ends here
        w.start_episode(T0 + 2 * 10**9, "swing")
        for k in range(3):
            w.measurement(T0 + 2 * 10**9 + k * 20 * MS, x=0.0, theta=0.0)
    log = read_log(path)
    assert [(e.start_reason, e.end_reason, e.t_meas.size) for e in log.episodes] == [
        ("", "fall", 5), ("balance", "", 5), ("swing", "", 3)]
    assert log.outside_episodes == 1 and any("outside" in w for w in log.warnings)
    assert log.episodes[1].t0_ns == T0 + 10**9


# --- log info -------------------------------------------------------------------


def test_log_info_json_and_text(tmp_path, sample):
    out = tmp_path / "info.json"
    assert main(["log", "info", str(sample), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    f = doc["files"][0]
    assert f["path"] == str(sample)
    assert f["messages"] == {C.TOPIC_COMMAND: 1500, C.TOPIC_MEASUREMENT: 1500, C.TOPIC_EPISODE: 6}
    assert f["episodes"] == 3 and f["recovered"] is False and f["warnings"] == []
    assert f["duration_s"] == pytest.approx(2 * (499 * 0.02 + 1) + 499 * 0.02 + 0.001)
    assert f["timing"]["frame_period_s"] == pytest.approx(0.02)
    assert f["rig"]["track_half_length_m"] == "0.3"
    assert (tmp_path / "info.json.config.json").is_file()
    text = format_info(file_info(sample))
    assert "3 episodes" in text and "/cartpole/command" in text


def test_log_info_flags_suspicious_content(tmp_path):
    path = tmp_path / "sus.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("rig", {"track_half_length_m": "0.3"})
        m = w.register_channel(C.TOPIC_MEASUREMENT, "json", 0)
        c = w.register_channel(C.TOPIC_COMMAND, "json", 0)
        for k in range(100):
            t = T0 + k * 20 * MS
            theta = "NaN" if k == 50 else str(170.0 + k * 0.1)  # degrees, one NaN
            w.add_message(m, log_time=t, publish_time=t,
                          data=f'{{"x": {120.0 + k}, "theta": {theta}}}'.encode())  # millimetres
            w.add_message(c, log_time=t, publish_time=t, data=f'{{"u": {255 if k % 2 else 0}}}'.encode())
        w.finish()
    warnings = " | ".join(file_info(path).warnings)
    assert "degrees" in warnings
    assert "millimetres" in warnings
    assert "NaN" in warnings
    assert "outside [-1, 1]" in warnings
    doc = info_json([file_info(path)])
    json.dumps(doc, allow_nan=False)  # valid strict JSON even with NaN in the data


def test_log_info_reports_recovery(tmp_path, sample):
    cut = tmp_path / "cut.mcap"
    data = sample.read_bytes()
    cut.write_bytes(data[:int(0.6 * len(data))])
    info = file_info(cut)
    assert info.recovered and info.lost_bytes > 0
    assert "RECOVERED" in format_info(info)
    assert main(["log", "info", str(tmp_path / "nope.mcap")]) == 2
