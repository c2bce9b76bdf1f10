"""``s2r-sysid rig serve``: the virtual rig as an ``s2r-serial/1`` device, through a real pty.

Every test talks to the device with pyserial on the pty's slave side and reads what comes
back with the host's own ``LineReader``. Where timing is not the point the device runs at
``speed`` > 1 with short periods; wall-clock checks have generous slack (the tests run in
parallel on loaded cores), and ``HANG`` only guards against a hang.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

serial = pytest.importorskip("serial")

from s2r_sysid.protocol import Ack, Err, Event, Frame, Hello, LineReader, ProtocolError, encode  # noqa: E402
from s2r_sysid.errors import S2RError  # noqa: E402
from s2r_sysid.rig.serve import ServeConfig, VirtualDevice, serve_in_thread  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HANG = 10.0  # s: a hang guard, not a speed requirement
MAIN = "import sys; from s2r_sysid.cli import main; sys.exit(main())"


class Link:
    """The host's end: pyserial on the slave, a ``LineReader``, numbered commands."""

    def __init__(self, path: str):
        self.ser = serial.Serial(path, 115200, timeout=0.02)
        self.reader = LineReader()
        self.seq = 0
        self.seen: list = []  # every message (or ProtocolError) read, in order
        self.raw: list[bytes] = []  # every line read, in order
        self._pending: list = []  # read but not yet returned by read/expect

    def send(self, type_: str, *args, seq: int | None = None) -> int:
        if seq is None:
            self.seq += 1
            seq = self.seq
        self.ser.write(encode(type_, seq, *args))
        return seq

    def write(self, data: bytes) -> None:
        self.ser.write(data)

    def _pump(self) -> list:
        new, self._pending = self._pending, []
        if new:
            return new
        for line, msg in self.reader.feed(self.ser.read(self.ser.in_waiting or 1)):
            self.raw.append(line)
            self.seen.append(msg)
            new.append(msg)
        return new

    def read(self, seconds: float) -> list:
        """Messages read during ``seconds`` of wall time."""
        out = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            out += self._pump()
        return out

    def expect(self, predicate, what: str, timeout: float = HANG) -> tuple[list, object]:
        """Read until a message satisfies ``predicate``: (the messages before it, it)."""
        before = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            new = self._pump()
            for i, m in enumerate(new):
                if predicate(m):
                    self._pending = new[i + 1:]
                    return before, m
                before.append(m)
        pytest.fail(f"no {what} within {timeout:g} s; read {before[-5:]}")

    def drain(self) -> None:
        """Read everything that has arrived so far (then none of it is pending)."""
        self._pump()
        while self.ser.in_waiting:
            self._pump()
        self._pending = []

    def frames(self, n: int, timeout: float = HANG) -> list[Frame]:
        out = []
        while len(out) < n:
            _, f = self.expect(lambda m: isinstance(m, Frame), f"frame {len(out)} of {n}", timeout)
            out.append(f)
        return out

    def quiet(self, gap: float = 0.3, timeout: float = HANG) -> None:
        """Read until nothing arrives for ``gap`` s."""
        t0 = time.monotonic()
        last = time.monotonic()
        while time.monotonic() - last < gap:
            if self._pump():
                last = time.monotonic()
            if time.monotonic() - t0 > timeout:
                pytest.fail("the device never went quiet")

    def close(self) -> None:
        try:
            self.ser.close()
        except Exception:
            pass


def is_ack(seq: int):
    return lambda m: isinstance(m, Ack) and m.seq == seq


@pytest.fixture
def device():
    """``device(preset, **options)``: a served device and an open ``Link`` whose banner
    has been read; everything is closed after the test."""
    started = []

    def start(preset: str = "ideal", *, banner: bool = True, **kw):
        h = serve_in_thread(ServeConfig(preset, **kw))
        link = Link(h.path)
        started.append((h, link))
        if banner:
            _, hello = link.expect(lambda m: isinstance(m, Hello), "HELLO banner")
            assert hello == Hello(1, f"virtual-{preset}", "0.1.0", "run")
        return h, link

    yield start
    for h, link in started:
        link.close()
        h.stop()
        h.join(HANG)


def start_streaming(link: Link, period_ms: int, *, watchdog_ms: int | None = None) -> int:
    """PERIOD, optional WATCHDOG, START; the START's seq (its ACK read)."""
    link.expect(is_ack(link.send("PERIOD", period_ms)), "ACK PERIOD")
    if watchdog_ms is not None:
        link.expect(is_ack(link.send("WATCHDOG", watchdog_ms)), "ACK WATCHDOG")
    s = link.send("START")
    before, _ = link.expect(is_ack(s), "ACK START")
    assert any(isinstance(m, Event) and m.name == "STARTED" for m in before)
    return s


def test_config_is_checked():
    with pytest.raises(S2RError, match="--preset 'nope'"):
        ServeConfig("nope")
    for kw, opt in [({"noise": 1.5}, "--noise 1.5"), ({"drop": -0.1}, "--drop -0.1"), ({"speed": 0}, "--speed 0"),
                    ({"speed": 101}, "--speed 101"), ({"disconnect_after": 0.0}, "--disconnect-after 0.0"),
                    ({"seed": -1}, "--seed -1"), ({"speed": 1.02}, "--speed 1.02: within 5% of real time")]:
        with pytest.raises(S2RError, match=re.escape(opt)) as e:
            ServeConfig("bench", **kw)
        assert "\n" not in str(e.value)
    with pytest.raises(TypeError):
        ServeConfig("bench", 3)  # options are keyword-only
    with pytest.raises(Exception):
        ServeConfig("bench").seed = 2  # frozen


def test_banner_ping_hello_and_refusals(device):
    h, link = device("ideal")
    s = link.send("PING")
    _, ack = link.expect(lambda m: isinstance(m, (Ack, Err)), "a reply to PING")
    assert ack == Ack(s, "PING")
    s = link.send("HELLO")
    before, _ = link.expect(is_ack(s), "ACK HELLO")
    assert Hello(1, "virtual-ideal", "0.1.0", "run") in before
    # U while stopped: refused with state
    s = link.send("U", 300)
    _, err = link.expect(lambda m: isinstance(m, (Ack, Err)), "a reply to U")
    assert err == Err(s, "state") and h.device.motor_u == 0.0
    # invalid lines: the reason; the seq only where the checksum held
    cases = [(b"PING,7*00\n", Err(None, "checksum")), (b"PING,8\n", Err(None, "no_checksum")),
             (encode("PERIOD", 9, 2), Err(9, "range")), (encode("FOO", 10), Err(10, "unknown_type")),
             (encode("PERIOD", 11, "x"), Err(11, "syntax")), (b"P" * 200 + b"\n", Err(None, "too_long"))]
    for line, want in cases:
        link.write(line)
        _, got = link.expect(lambda m: isinstance(m, (Ack, Err)), f"a reply to {line[:20]!r}")
        assert got == want, line
    # the device goes on: no frames (stopped), still answers
    s = link.send("PING")
    before, _ = link.expect(is_ack(s), "ACK PING")
    assert not any(isinstance(m, Frame) for m in link.seen)


def test_start_streams_frames_at_the_period(device):
    h, link = device("ideal")
    start_streaming(link, 20, watchdog_ms=10000)
    t0 = time.monotonic()
    frames = link.frames(3)
    t_first = time.monotonic()
    frames += link.read(1.0)
    wall = time.monotonic() - t_first
    frames = [f for f in frames if isinstance(f, Frame)]
    assert [f.seq for f in frames] == list(range(len(frames)))  # from 0, no gaps
    dts = [b.t_us - a.t_us for a, b in zip(frames, frames[1:])]
    assert all(abs(d - 20000) <= 1 for d in dts), dts  # ideal: no jitter
    assert 0.5 * 50 * wall <= len(frames) - 3 <= 1.5 * 50 * wall + 3  # about 50 frames per wall s
    assert time.monotonic() - t0 < HANG
    f = frames[0]
    assert f.u == 0 and f.cmd_seq == 0 and f.flag("motor_enabled") and not f.flag("watchdog")
    assert (f.ax, f.ay, f.az) == (0, 0, 9810)
    for f in frames:  # encoders preset: ranges from x, x = (range_neg - range_pos) / 2
        assert f.x == (f.range_neg - f.range_pos) * 500
        assert abs(f.range_neg + f.range_pos - 820) <= 1 and not f.flag("disagree")
    assert abs(frames[0].x) <= 0.1 * 0.4e6 + 1000  # a fresh balance start: x near 0
    assert abs(frames[0].theta) <= 0.1e6  # theta small


def test_jittered_preset_at_speed(device):
    h, link = device("bench", speed=4.0)
    start_streaming(link, 20, watchdog_ms=10000)
    frames = link.frames(60)
    dts = [b.t_us - a.t_us for a, b in zip(frames, frames[1:])]
    assert all(18900 <= d <= 21100 for d in dts), dts  # 20 ms +- 5% jitter, in device (simulated) time
    assert len(set(dts)) > 5  # jittered
    assert abs(sum(dts) / len(dts) - 20000) < 500


def test_u_shows_in_the_next_frames_and_deadband(device):
    h, link = device("ideal")
    start_streaming(link, 20, watchdog_ms=10000)
    link.frames(2)
    link.drain()
    s = link.send("U", 350)
    before, f = link.expect(lambda m: isinstance(m, Frame) and m.cmd_seq == s, "a frame showing the U")
    assert len([m for m in before if isinstance(m, Frame)]) <= 2  # applied at once (one in flight, or two)
    assert all(m.u == 0 for m in before if isinstance(m, Frame))
    assert f.u == 350 and f.flag("motor_enabled")
    assert h.device.motor_u == pytest.approx(0.35)
    assert all(m.u == 350 and m.cmd_seq == s for m in link.frames(5))
    link.expect(is_ack(link.send("DEADBAND", 100)), "ACK DEADBAND")
    assert h.device.motor_u == pytest.approx((100 + 350 * 0.9) / 1000)  # compensated; the frame echoes u
    s2 = link.send("U", -200)
    _, f = link.expect(lambda m: isinstance(m, Frame) and m.cmd_seq == s2, "a frame showing the second U")
    assert f.u == -200 and h.device.motor_u == pytest.approx(-(100 + 200 * 0.9) / 1000)
    assert [u for _, u in h.device.motor_history][-3:] == pytest.approx([0.35, 0.415, -0.28])


def test_watchdog_stops_the_motor_once(device):
    h, link = device("ideal", speed=4.0)
    start_streaming(link, 20, watchdog_ms=200)
    s = link.send("U", 500)
    before, f_u = link.expect(lambda m: isinstance(m, Frame) and m.cmd_seq == s, "a frame showing the U")
    assert f_u.u == 500
    before, ev = link.expect(lambda m: isinstance(m, Event), "EVENT WATCHDOG")
    assert ev.name == "WATCHDOG"
    # the U came between the frame before f_u and f_u, so the watchdog fires 180-200 ms after f_u
    assert 179_000 <= (ev.t_us - f_u.t_us) % 2**32 <= 200_001
    after = link.frames(8)
    assert all(f.flag("watchdog") and not f.flag("motor_enabled") and f.u == 0 for f in after)
    assert h.device.motor_u == 0.0
    assert not any(isinstance(m, Event) for m in link.seen[link.seen.index(ev) + 1:])  # once
    s = link.send("U", 100)  # the next U clears it
    _, f = link.expect(lambda m: isinstance(m, Frame) and m.cmd_seq == s, "a frame after the second U")
    assert not f.flag("watchdog") and f.flag("motor_enabled") and f.u == 100
    assert h.device.motor_u == pytest.approx(0.1)
    assert h.device.stats is None  # still serving
    link.close()
    stats = h.join(HANG)
    assert stats.watchdog_fired >= 1 and stats.ended == "hangup"
    assert h.device.motor_u == 0.0


def test_stop_ends_frames_and_the_motor(device):
    h, link = device("bench", speed=2.0)
    start_streaming(link, 10, watchdog_ms=10000)
    link.frames(3)
    link.send("U", 400)
    link.expect(lambda m: isinstance(m, Frame) and m.u == 400, "a frame with u")
    assert h.device.motor_u == pytest.approx(0.4)
    s = link.send("STOP")
    before, _ = link.expect(is_ack(s), "ACK STOP")
    assert any(isinstance(m, Event) and m.name == "STOPPED" for m in before)
    assert h.device.motor_u == 0.0
    assert not any(isinstance(m, Frame) for m in link.read(0.3))
    s = link.send("U", 100)
    _, err = link.expect(lambda m: isinstance(m, Err), "ERR state")
    assert err == Err(s, "state")


def test_zero_and_selftest(device):
    h, link = device("ideal", speed=2.0)
    start_streaming(link, 20, watchdog_ms=10000)
    link.frames(10)
    link.expect(is_ack(link.send("ZERO")), "ACK ZERO")
    f = link.frames(1)[0]
    assert abs(f.theta) < 20_000  # zeroed within one frame of the pole's motion
    link.expect(is_ack(link.send("SELFTEST", 1)), "ACK SELFTEST")
    s = link.send("U", 500)
    _, f = link.expect(lambda m: isinstance(m, Frame) and m.cmd_seq == s, "a self-test frame with the U")
    assert f.flag("selftest") and f.u == 500 and h.device.motor_u == 0.0  # pins low, u echoed
    assert abs(f.gyro) <= 500 and (f.ax, f.ay, f.az) == (0, 0, 9810)
    link.send("HELLO")
    _, hello = link.expect(lambda m: isinstance(m, Hello), "HELLO")
    assert hello.mode == "selftest"
    link.expect(is_ack(link.send("SELFTEST", 0)), "ACK SELFTEST 0")
    assert h.device.motor_u == pytest.approx(0.5)


def test_drop_gives_seq_gaps_at_the_rate(device):
    h, link = device("ideal", speed=5.0, drop=0.3, seed=3)
    start_streaming(link, 10, watchdog_ms=10000)
    frames = link.frames(600)
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs))
    missing = seqs[-1] - seqs[0] + 1 - len(seqs)
    rate = missing / (seqs[-1] - seqs[0] + 1)
    assert 0.22 <= rate <= 0.38, rate
    assert link.reader.dropped == 0  # dropped frames are absent, not garbled
    assert h.device._counts["frames_dropped"] >= missing


def test_noise_corrupts_lines_and_the_rest_stays_valid(device):
    h, link = device("bench", banner=False, speed=5.0, noise=0.3, seed=4)
    link.read(0.3)  # the banner, maybe corrupted
    link.send("PERIOD", 10)
    link.send("WATCHDOG", 10000)
    link.send("START")
    t0 = time.monotonic()
    while sum(isinstance(m, Frame) for m in link.seen) < 300 and time.monotonic() - t0 < HANG:
        link.read(0.1)
    link.send("STOP")
    link.quiet()
    c = h.device._counts
    r = link.reader
    # a device starved of CPU (a loaded machine) may still be sending what it owes after a
    # quiet gap: read until every line it sent has arrived (a burst arrives as a line of its own)
    t0 = time.monotonic()
    while r.messages + r.dropped < c["lines_sent"] + c["bursts"] and time.monotonic() - t0 < HANG:
        link.quiet()
    assert r.dropped == c["lines_corrupted"] + c["bursts"]  # every corrupted line fails, every other parses
    assert r.messages == c["lines_sent"] - c["lines_corrupted"]
    assert 0.2 <= r.dropped / r.lines <= 0.45
    assert r.counts["checksum"] > 0
    frames = [m for m in link.seen if isinstance(m, Frame)]
    assert len(frames) >= 200
    for f in frames:  # the valid ones are genuine frames
        assert f.x == (f.range_neg - f.range_pos) * 500
        assert abs(f.range_neg + f.range_pos - 820) <= 1
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs))
    assert any(isinstance(m, ProtocolError) for m in link.seen)


def test_disconnect_after_closes_the_line(device):
    h, link = device("ideal", disconnect_after=0.5)
    start_streaming(link, 20, watchdog_ms=10000)
    t0 = time.monotonic()
    s = link.send("U", 500)
    link.expect(lambda m: isinstance(m, Frame) and m.cmd_seq == s, "a frame with the U")
    assert h.device.motor_u == pytest.approx(0.5)
    gone = False
    while time.monotonic() - t0 < HANG:
        try:
            data = link.ser.read(4096)
        except serial.SerialException:
            gone = True
            break
        if data == b"" and h.stats is not None:
            gone = True
            break
        link.reader.feed(data)
    assert gone, "the line stayed open"
    assert time.monotonic() - t0 >= 0.3  # not before disconnect_after (less the START round trip)
    stats = h.join(HANG)
    assert stats.ended == "disconnect" and stats.frames_sent > 5
    assert h.device.motor_u == 0.0 and h.device.motor_history[-1][1] == 0.0


def _session(seed: int, n_lines: int = 150) -> list:
    h = serve_in_thread(ServeConfig("bench", seed=seed, speed=5.0, noise=0.2, drop=0.2))
    link = Link(h.path)
    try:
        link.read(0.3)  # the banner (maybe corrupted)
        link.send("PERIOD", 10)
        link.send("ZERO")
        link.send("START")
        t0 = time.monotonic()
        while len(link.seen) < n_lines and time.monotonic() - t0 < HANG:
            link.read(0.05)
    finally:
        link.close()
        h.stop()
        h.join(HANG)
    out = []
    for m in link.seen[:n_lines]:  # t_us depends on when START arrived: left out
        if isinstance(m, Frame):
            out.append(m._replace(t_us=0))
        elif isinstance(m, Event):
            out.append(("EVENT", m.name))
        elif isinstance(m, ProtocolError):
            out.append(("invalid",))
        else:
            out.append(m)
    assert len(out) == n_lines
    return out


def test_same_seed_same_physics_and_corruption():
    a, b, c = _session(7), _session(7), _session(8)
    assert a == b
    assert a != c
    assert any(m == ("invalid",) for m in a) and sum(isinstance(m, Frame) for m in a) > 50


def test_virtual_device_serves_a_given_fd():
    """``VirtualDevice.serve`` on a pty master of one's own; ``stop`` ends it."""
    from s2r_sysid.rig.serve import open_pty

    fd, path = open_pty()
    dev = VirtualDevice(ServeConfig("study"))
    stop = threading.Event()
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("stats", dev.serve(fd, stop=stop)), daemon=True)
    t.start()
    link = Link(path)
    try:
        _, hello = link.expect(lambda m: isinstance(m, Hello), "HELLO")
        assert hello.device == "virtual-study"
        link.expect(is_ack(link.send("PING")), "ACK PING")
    finally:
        stop.set()
        t.join(HANG)
        link.close()
        os.close(fd)
    assert result["stats"].ended == "stop" and result["stats"].commands == 1


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_prints_the_device_and_exits_130(tmp_path, sig):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", MAIN, "rig", "serve", "--preset", "ideal", "--speed", "2"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=_default_sigint)
    link = None
    try:
        line = proc.stdout.readline().decode()  # blocks until the line (flushed) or the end
        m = re.fullmatch(r"serving preset ideal on (/dev/pts/\d+)\n", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else b"")
        link = Link(m.group(1))
        link.expect(lambda msg: isinstance(msg, Hello), "HELLO from the CLI's device")
        start_streaming(link, 20)
        link.frames(2)
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # Ctrl-C goes to the group
        else:
            os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=3 * HANG)
    finally:
        if link is not None:
            link.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    err = err.decode()
    assert proc.returncode == 130, err
    assert f"s2r-sysid: interrupted ({signal.Signals(sig).name})" in err
    assert re.search(r"rig serve: \d+ frames sent", err) and "Traceback" not in err
    assert out == b""  # exactly the one line on stdout


def test_serve_set_overrides_the_truth_and_refuses_unknown_names():
    from s2r_sysid.errors import S2RError
    from s2r_sysid.loop.run import LoopConfig
    from s2r_sysid.rig.serve import ServeConfig, VirtualDevice

    dev = VirtualDevice(ServeConfig("lagged", overrides={"latency": 0.06}))
    assert dev.truth["latency"] == pytest.approx(0.06)
    assert VirtualDevice(ServeConfig("lagged")).truth["latency"] != pytest.approx(0.06)
    with pytest.raises(S2RError, match="latencyy"):
        ServeConfig("lagged", overrides={"latencyy": 0.06})
    with pytest.raises(S2RError, match="latencyy"):
        LoopConfig(rig="lagged", out="never-made", overrides={"latencyy": 0.06})
