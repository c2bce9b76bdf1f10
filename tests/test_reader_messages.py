"""Honest reader and ``log info`` messages (issue 9, section 7): empty files, lost-message
estimates of cut files, a bad file among many, duplicate timestamps, effect lists, MJCF
parse errors, subcommand usage."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.logio.info import file_info, format_info, info_json
from s2r_sysid.logio.reader import read_log
from s2r_sysid.logio.writer import LogWriter
from tests.conftest import write_foreign_mcap

T0 = 1_700_000_000 * 10**9
MS = 1_000_000


def _sample(path: Path, *, episodes: int = 3, frames: int = 500) -> Path:
    with LogWriter(path, rig={"track_half_length_m": 0.3}) as w:
        t = T0
        for e in range(episodes):
            w.start_episode(t, "swing")
            for k in range(frames):
                tk = t + k * 20 * MS
                w.measurement(tk, x=0.1 * math.sin(k / 20), theta=math.pi - 0.2 * math.cos(k / 15))
                w.command(tk + MS, u=math.sin(k / 7 + e))
            w.end_episode(tk + MS, "fall")
            t = tk + 10**9
    return path


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    return _sample(tmp_path_factory.mktemp("msgs") / "sample.mcap")


def _messages_per_chunk(path: Path) -> list[tuple[int, int, int]]:
    """(start, end, number of messages) of each chunk, from the file's message indexes."""
    with open(path, "rb") as f:
        data = f.read()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    for ci in summary.chunk_indexes:
        a = ci.chunk_start_offset
        b = a + ci.chunk_length
        n = 0
        for off in ci.message_index_offsets.values():
            length = int.from_bytes(data[off + 1:off + 9], "little")
            mi = MessageIndex.read(ReadDataStream(io.BytesIO(data[off + 9:off + 9 + length])))
            n += len(mi.records)
        out.append((a, b, n))
    return out


# --- empty and header-only files -----------------------------------------------------


def test_empty_file_is_reported_as_empty(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    log = read_log(empty)
    assert log.episodes == () and log.n_messages == 0
    text = " ".join(log.warnings)
    assert "empty" in text and "cut short" not in text
    shown = format_info(file_info(empty))
    assert "EMPTY" in shown and "RECOVERED" not in shown


@pytest.mark.parametrize("nbytes", [5, 8, 20])
def test_file_cut_in_its_header_says_it_holds_no_messages(tmp_path, sample, nbytes):
    cut = tmp_path / "tiny.mcap"
    cut.write_bytes(sample.read_bytes()[:nbytes])
    log = read_log(cut)
    assert log.recovered and log.episodes == ()
    assert any("holds no messages" in w for w in log.warnings), log.warnings


# --- lost-message estimates -----------------------------------------------------------


def test_lost_messages_of_a_cut_chunk_are_its_messages_not_the_bytes_left(tmp_path):
    """A foreign writer (message indexes after each chunk): cut early inside a chunk, the
    whole chunk is lost, not the few bytes of it that were written."""
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8000, compression=CompressionType.ZSTD)
        w.start()
        m = w.register_channel(C.TOPIC_MEASUREMENT, "json", 0)
        c = w.register_channel(C.TOPIC_COMMAND, "json", 0)
        for k in range(3000):
            t = T0 + k * 20 * MS
            w.add_message(m, log_time=t, publish_time=t,
                          data=json.dumps({"x": 0.1 * math.sin(k / 20), "theta": 0.2 * math.cos(k / 15)}).encode())
            w.add_message(c, log_time=t + MS, publish_time=t + MS, data=json.dumps({"u": math.sin(k / 7)}).encode())
        w.finish()
    data = path.read_bytes()
    chunks = _messages_per_chunk(path)
    assert len(chunks) >= 5
    for a, b, n in (chunks[1], chunks[len(chunks) // 2], chunks[-2]):
        for cut_at in (a + 40, a + (b - a) // 10, b - 10):
            cut = tmp_path / "cut.mcap"
            cut.write_bytes(data[:cut_at])
            log = read_log(cut)
            assert abs(log.lost_messages - n) <= max(2, 0.1 * n), (cut_at - a, log.lost_messages, n)
            assert log.lost_messages_known and not log.lost_messages_exact
            assert any(f"about {log.lost_messages} messages" in w for w in log.warnings)


def test_a_cut_in_an_index_record_loses_no_messages(tmp_path):
    """Cut inside the message index that follows the last chunk: every message was read."""
    path = write_foreign_mcap(tmp_path / "foreign.mcap", chunk_size=4000, compression=CompressionType.LZ4)
    data = path.read_bytes()
    full = read_log(path)
    a, b, _ = _messages_per_chunk(path)[-1]
    for extra in (12, 20):  # inside the message index records right after the last chunk
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:b + extra])
        log = read_log(cut)
        assert log.n_messages == full.n_messages
        assert log.lost_messages == 0 and log.lost_messages_known, log.warnings
        assert "0 messages" in " ".join(log.warnings) and "about" not in " ".join(log.warnings)


def test_a_cut_chunk_header_gives_an_unknown_count_not_a_wrong_one(tmp_path, sample):
    data = sample.read_bytes()
    chunks = _our_chunk_starts(sample)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:chunks[2] + 15])  # the chunk's size is not in the file
    log = read_log(cut)
    assert any("an unknown number of messages" in w for w in log.warnings), log.warnings
    assert not log.lost_messages_known
    info = file_info(cut)
    assert info.lost_messages is None and "unknown" in format_info(info)
    assert info_json([info])["files"][0]["lost_messages"] is None


def _our_chunk_starts(path: Path) -> list[int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)


def test_cut_files_of_our_writer_estimate_the_cut_chunk(tmp_path, sample):
    data = sample.read_bytes()
    starts = _our_chunk_starts(sample)
    full = read_log(sample)
    for i in (1, len(starts) // 2):
        a, b = starts[i], starts[i + 1]
        whole = tmp_path / "whole.mcap"
        whole.write_bytes(data[:b])  # ends exactly after chunk i: nothing is cut
        before = read_log(whole).n_messages
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:a + 60])
        log = read_log(cut)
        n = before - log.n_messages  # what chunk i held
        assert n > 50
        assert abs(log.lost_messages - n) <= max(2, 0.1 * n), (log.lost_messages, n)
    assert full.lost_messages == 0


# --- log info over many files ----------------------------------------------------------


def test_log_info_reports_a_bad_file_and_goes_on(tmp_path, sample, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    out = tmp_path / "info.json"
    rc = main(["log", "info", str(sample), str(bad), str(tmp_path / "missing.mcap"), str(sample),
               "--json", str(out)])
    cap = capsys.readouterr()
    assert rc != 0
    assert cap.out.count(str(sample)) >= 2  # both good files were summarised
    assert "bad.mcap" in cap.err and "not an MCAP file" in cap.err
    assert "missing.mcap" in cap.err
    doc = json.loads(out.read_text())
    paths = [f["path"] for f in doc["files"]]
    assert paths.count(str(sample)) == 2
    errors = {Path(f["path"]).name: f["error"] for f in doc["files"] if "error" in f}
    assert set(errors) == {"bad.mcap", "missing.mcap"}


# --- duplicate timestamps ------------------------------------------------------------


def test_duplicate_timestamps_are_named_as_such(tmp_path):
    from s2r_sysid.identify.windows import make_windows

    path = tmp_path / "dup.mcap"
    with LogWriter(path, rig={"track_half_length_m": 0.3}) as w:
        w.start_episode(T0, "swing")
        for k in range(400):
            tk = T0 + (k // 2) * 20 * MS  # every frame time twice
            w.measurement(tk, x=0.001 * k, theta=0.1)
            w.command(tk + MS, u=0.1)
        w.end_episode(T0 + 200 * 20 * MS, "fall")
    eps = read_log(path).episodes
    with pytest.raises(S2RError) as exc:
        make_windows(eps, window_s=0.5)
    msg = str(exc.value)
    assert "timestamp" in msg and "gappy" not in msg


# --- effects ---------------------------------------------------------------------------


def _plugin():
    from s2r_sysid.effects import Effect, EffectKind
    from s2r_sysid.params import Parameter

    return Effect("cart_drag", EffectKind.DYNAMICS, "quadratic air drag on the cart",
                  (Parameter("cart_drag", "N s^2/m^2", 0.0, 0.0, 10.0, "quadratic drag coefficient",
                             effect="cart_drag", off_value=0.0, scale=0.5),),
                  cart_force=lambda ops, s, p: -p["cart_drag"] * s[1] * ops.fabs(s[1]))


def test_effects_all_plus_a_plugin_name(monkeypatch):
    from s2r_sysid.effects import builtin, default_catalogue

    class EP:
        name = "cart_drag"
        value = "tests:drag"

        def load(self):
            return _plugin

    monkeypatch.setattr(builtin.metadata, "entry_points", lambda group=None: [EP()])
    cat = default_catalogue()
    assert "cart_drag" in cat.names
    assert cat.resolve("all,cart_drag") == cat.all_names  # a plug-in is in "all" already
    assert cat.resolve("cart_drag,all") == cat.all_names
    assert "cart_drag" in cat.all_names and "pole_inertia" not in cat.all_names
    assert cat.resolve("all,pole_inertia") == tuple(n for n in cat.names if n in cat.all_names + ("pole_inertia",))
    assert cat.resolve("latency, cart_drag") == ("latency", "cart_drag")
    with pytest.raises(S2RError, match="'none' cannot be combined"):
        cat.resolve("none,latency")


@pytest.mark.parametrize("spec", ["", " ", ",", " , "])
def test_an_empty_effects_list_is_an_error(spec):
    from s2r_sysid.effects import default_catalogue

    with pytest.raises(S2RError) as exc:
        default_catalogue().resolve(spec)
    assert "empty" in str(exc.value) and "\n" not in str(exc.value)
    assert default_catalogue().resolve("none") == ()


# --- MJCF errors -----------------------------------------------------------------------


def test_broken_mjcf_error_names_file_and_line(tmp_path, monkeypatch):
    from s2r_sysid.sim.mujoco_model import load_spec

    bad = tmp_path / "broken.xml"
    bad.write_text('<mujoco>\n  <worldbody>\n    <body name="cart">\n  </worldbody>\n</mujoco>\n')
    monkeypatch.setenv("S2R_MODEL", str(bad))
    with pytest.raises(S2RError) as exc:
        load_spec()
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(bad) in msg and "Line number=" in msg and "MISMATCHED_ELEMENT" in msg
    bad.write_text('<mujoco>\n  <worldbody>\n    <geom type="box" size="1" colour="red"/>\n'
                   '  </worldbody>\n</mujoco>\n')
    with pytest.raises(S2RError) as exc:
        load_spec()
    msg = str(exc.value)
    assert "colour" in msg and "line 3" in msg and "\n" not in msg


# --- usage -----------------------------------------------------------------------------


@pytest.mark.parametrize("argv, usage", [
    (["fit", "a.mcap", "--bogus"], "usage: s2r-sysid fit"),
    (["log", "info", "a.mcap", "--bogus"], "usage: s2r-sysid log info"),
    (["compare", "a.mcap", "--windw", "3"], "usage: s2r-sysid compare"),
])
def test_unknown_flags_show_the_subcommand_usage(argv, usage, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert usage in err and "unrecognized arguments" in err
    assert "usage: s2r-sysid [-h] COMMAND" not in err
