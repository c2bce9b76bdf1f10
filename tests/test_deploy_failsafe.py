"""The hardware path fails safe (issue 21 section 5): ``deploy`` and ``record`` against an
independent fake device, written from ``docs/serial-protocol.md`` alone (its own CRC,
parser and frames; it imports nothing of ``s2r_sysid.protocol``), over a real
pseudo-terminal (``os.openpty``). The fake can go silent while still reading, reboot
mid-episode, drop the ``START`` acknowledgement, announce another protocol version, send
frames without a range, and delay its first frame.

Times are kept short (20 ms frames, episodes under a second, timeouts of a few tenths).
"""

from __future__ import annotations

import dataclasses
import math
import os
import select
import threading
import time
import tty
from types import MappingProxyType

import numpy as np
import pytest

pytest.importorskip("serial")

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig  # noqa: E402
from s2r_sysid.deploy import runtime  # noqa: E402
from s2r_sysid.deploy.runtime import RuntimeConfig, run_deploy, run_episodes, run_record  # noqa: E402
from s2r_sysid.errors import S2RError  # noqa: E402
from s2r_sysid.logio.reader import read_log  # noqa: E402
from tests.test_deploy import _motor_stopped, device, truth_fit  # noqa: E402,F401 - fixtures reused

HANG = 10.0  # s: a hang guard only


# -- the fake device, from docs/serial-protocol.md -------------------------------------------

def crc8(data: bytes) -> int:
    """CRC-8/SMBUS as the document gives it in C."""
    c = 0
    for b in data:
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c


def line(*fields) -> bytes:
    body = ",".join("" if f is None else str(f) for f in fields).encode()
    return body + b"*%02X\n" % crc8(body)


@dataclasses.dataclass
class Behaviour:
    protocol: str = "1"  # HELLO's protocol field, as text
    hello_extra: tuple = ()  # fields appended to HELLO (a newer minor revision's)
    ack_start: bool = True  # False: neither ACK nor EVENT STARTED for START
    silent_after: float | None = None  # s after START: send nothing more, keep reading
    reboot_after: float | None = None  # s after START: restart (HELLO, stopped)
    mute_after_stops: int | None = None  # after this many STOPs: answer nothing, keep reading
    missing_range_every: int = 0  # every n-th frame: no echo on range_pos (and no x)
    first_frame_delay: float = 0.0  # s: the first frame of an episode is sent this late
    theta_urad: int = 1000  # the angle the device reports (0 at ZERO) ...
    theta_rate: int = 0  # ... plus this many urad per s since START
    event_after_stop: float | None = None  # s after STOP: send an EVENT with a name the host does not know


class FakeDevice:
    """A tiny s2r-serial/1 device on a pty master; ``received`` holds every valid command
    ``(wall time, TYPE, fields)`` in order."""

    def __init__(self, behaviour: Behaviour | None = None):
        self.b = behaviour or Behaviour()
        master, slave = os.openpty()
        self.path = os.ttyname(slave)
        tty.setraw(slave)
        os.close(slave)
        self.fd = master
        self.received: list[tuple[float, str, list[str]]] = []
        self.sent: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._boot = time.monotonic()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # state
    def _reset_state(self):
        self.started = False
        self.period = 0.02
        self.watchdog = 0.5
        self.u = 0
        self.cmd_seq = 0
        self.seq = 0
        self.next_frame = math.inf
        self.last_u = 0.0
        self.wd_fired = False
        self.started_at = None
        self.silent = False
        self.muted = False
        self.stops = 0
        self.event_at = None

    def us(self) -> int:
        return int((time.monotonic() - self._boot) * 1e6) % (1 << 32)

    def send(self, data: bytes):
        if self.silent:
            return
        self.sent.append((time.monotonic(), data))
        try:
            os.write(self.fd, data)
        except OSError:
            pass

    def hello(self):
        self.send(line("HELLO", self.b.protocol, "fake-dev", "0.0.1", "run", *self.b.hello_extra))

    def commands(self, type_: str) -> list:
        return [(t, f) for t, ty, f in self.received if ty == type_]

    def _run(self):
        self._reset_state()
        buf = b""
        peer = False
        while not self._stop.is_set():
            if not peer:
                p = select.poll()
                p.register(self.fd, select.POLLIN)
                if any(ev & select.POLLHUP for _, ev in p.poll(0)):
                    time.sleep(0.01)
                    continue
                peer = True
                time.sleep(0.05)
                self.hello()
            now = time.monotonic()
            self._tick(now)
            r, _, _ = select.select([self.fd], [], [], 0.002)
            if r:
                try:
                    data = os.read(self.fd, 4096)
                except OSError:
                    peer = False
                    continue
                buf += data
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    self._command(raw.rstrip(b"\r"))

    def _tick(self, now: float):
        b = self.b
        if self.event_at is not None and now >= self.event_at:
            self.event_at = None
            self.send(line("EVENT", self.us(), "BROWNOUT"))
        if not self.started:
            return
        since = now - self.started_at
        if b.silent_after is not None and since >= b.silent_after:
            self.silent = True
        if b.reboot_after is not None and since >= b.reboot_after:
            b.reboot_after = None
            self._reset_state()
            self.hello()  # a restarted device: its banner, then stopped
            return
        if not self.wd_fired and now - self.last_u > self.watchdog:
            self.wd_fired = True
            self.u = 0
            self.send(line("EVENT", self.us(), "WATCHDOG"))
        if now >= self.next_frame:
            self._frame()
            self.next_frame += self.period

    def _frame(self):
        b = self.b
        missing = b.missing_range_every and self.seq % b.missing_range_every == b.missing_range_every - 1
        rn, rp = 300, (None if missing else 300)
        x = None if missing else (rn - rp) * 500
        flags = 0x40 if not self.wd_fired else 0x10
        if missing:
            flags |= 0x4
        theta = b.theta_urad + int(b.theta_rate * (time.monotonic() - self.started_at))
        self.send(line("F", self.seq, self.us(), self.u, self.cmd_seq, rn, rp, 0, 0, 0, 9810, x, theta,
                       f"{flags:X}"))
        self.seq += 1

    def _command(self, raw: bytes):
        if b"*" not in raw:
            return
        body, cc = raw.rsplit(b"*", 1)
        if cc != b"%02X" % crc8(body):
            self.send(line("ERR", None, "checksum"))
            return
        type_, *fields = body.decode().split(",")
        self.received.append((time.monotonic(), type_, fields))
        if self.muted:
            return
        seq = fields[0]
        now = time.monotonic()
        if type_ == "U":
            if not self.started:
                self.send(line("ERR", seq, "state"))
                return
            self.u, self.cmd_seq, self.last_u, self.wd_fired = int(fields[1]), int(seq), now, False
            return
        if type_ == "HELLO":
            self.hello()
        elif type_ == "PERIOD":
            self.period = int(fields[1]) / 1000
        elif type_ == "WATCHDOG":
            self.watchdog = int(fields[1]) / 1000
        elif type_ == "ZERO":
            self.send(line("EVENT", self.us(), "ZEROED"))
        elif type_ == "START":
            self.started, self.seq, self.u, self.wd_fired = True, 0, 0, False
            self.started_at = self.last_u = now
            self.next_frame = now + self.period + self.b.first_frame_delay
            if not self.b.ack_start:
                return
            self.send(line("EVENT", self.us(), "STARTED"))
        elif type_ == "STOP":
            was = self.started
            self.started, self.u, self.next_frame = False, 0, math.inf
            self.stops += 1
            if was:
                self.send(line("EVENT", self.us(), "STOPPED"))
            if self.b.event_after_stop is not None:
                self.event_at = now + self.b.event_after_stop
        self.send(line("ACK", seq, type_))
        if self.b.mute_after_stops is not None and type_ == "STOP" and self.stops >= self.b.mute_after_stops:
            self.muted = True

    def close(self):
        self._stop.set()
        self._thread.join(HANG)
        try:
            os.close(self.fd)
        except OSError:
            pass


@pytest.fixture
def fake():
    made = []

    def make(**kw):
        made.append(FakeDevice(Behaviour(**kw)))
        return made[-1]

    yield make
    for d in made:
        d.close()


def _config(port, log, **kw):
    kw.setdefault("reset_s", 0.0)
    kw.setdefault("duration", 0.6)
    kw.setdefault("timeout", 0.3)
    kw.setdefault("ack_timeout", 0.1)
    kw.setdefault("policy", "x")
    return RuntimeConfig(port=port, log=str(log), **kw)


def _run(config, u=0.1, **kw):
    def factory():
        return lambda t, x, theta: u

    kw.setdefault("rig", {"track_half_length_m": 0.4})
    return run_episodes(config, factory, control_period=0.02, kind="balance", balance=True, stream=None, **kw)


def _stopped_after(dev: FakeDevice, t0: float) -> bool:
    """U 0 and then STOP reached the device after ``t0`` (wall s)."""
    u0 = [t for t, f in dev.commands("U") if t >= t0 and f[1] == "0"]
    stops = [t for t, _ in dev.commands("STOP") if t >= t0]
    return bool(u0) and bool(stops) and min(u0) <= min(stops)


# -- 1. exit status ---------------------------------------------------------------------------

def test_a_line_lost_mid_episode_is_not_a_success_and_still_gets_u0_then_stop(fake, tmp_path):
    dev = fake(silent_after=0.2)  # stops sending, still reads
    res = _run(_config(dev.path, tmp_path / "a.mcap", duration=5.0))
    assert [e.reason for e in res.episodes] == ["serial_loss"]
    assert res.status == "line_lost" and res.exit_code == runtime.EXIT_CODES["line_lost"] == 4
    assert _stopped_after(dev, dev.started_at + 0.2)  # item 2: the silent device was still told
    log = read_log(res.log)
    assert log.episodes[0].end_reason == "serial_loss"
    assert log.episodes[0].u[-1] == 0.0  # item 8: the safe stop's U 0 is logged


def test_a_line_lost_between_episodes_is_not_a_success(fake, tmp_path):
    dev = fake(mute_after_stops=1)  # answers nothing after the first episode's STOP
    res = _run(_config(dev.path, tmp_path / "b.mcap", episodes=3))
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    assert res.error and res.exit_code == 4
    assert "2 of 3" not in res.summary() and "1 of 3 episode(s); the line was lost" in res.summary()


def test_a_device_that_reboots_mid_episode_gets_u0_then_stop(fake, tmp_path):
    dev = fake(reboot_after=0.2)
    t0 = time.monotonic()
    res = _run(_config(dev.path, tmp_path / "c.mcap", duration=5.0, episodes=2))
    assert [e.reason for e in res.episodes] == ["device_reset"]
    assert res.exit_code == 4
    assert _stopped_after(dev, t0 + 0.2)
    assert res.episodes[0].seconds < 1.0  # at the banner, not after the frame timeout


def test_a_safety_stop_exits_3_and_a_full_run_0(fake, tmp_path):
    assert _run(_config(fake().path, tmp_path / "ok.mcap")).exit_code == 0
    res = _run(_config(fake(theta_urad=0, theta_rate=200_000).path, tmp_path / "fall.mcap", angle_limit=0.05,
                       duration=5.0))
    assert [e.reason for e in res.episodes] == ["fall"] and res.exit_code == 3


def test_the_cli_exit_codes(fake, truth_fit, tmp_path):
    from s2r_sysid.cli import main

    base = ["--policy", f"lqr:{truth_fit}", "--reset", "0", "--timeout", "0.3", "--ack-timeout", "0.1"]
    assert main(["deploy", "--port", fake().path, "--log", str(tmp_path / "ok.mcap"), "--duration", "0.4",
                 *base]) == 0
    assert main(["deploy", "--port", fake(silent_after=0.2).path, "--log", str(tmp_path / "lost.mcap"),
                 "--duration", "5", *base]) == 4
    assert main(["deploy", "--port", fake(theta_urad=900_000).path, "--log", str(tmp_path / "fall.mcap"),
                 "--duration", "5", *base]) == 3  # |theta| 0.9 rad at once: no command sent
    assert read_log(tmp_path / "fall.mcap").episodes[0].end_reason == "no_command"


# -- 3. a lost START acknowledgement -------------------------------------------------------------

def test_a_frame_acknowledges_start(fake, tmp_path):
    dev = fake(ack_start=False)  # neither ACK nor EVENT STARTED: only frames
    res = _run(_config(dev.path, tmp_path / "s.mcap", duration=0.8, ack_timeout=0.3))
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    assert len(dev.commands("START")) == 1  # never sent again: that would restart the device
    assert res.counts.commands > 20 and res.counts.watchdog_events == 0


def test_rig_serve_with_noise_does_not_lose_its_start(device, truth_fit, tmp_path):
    """The issue's reproduction: ``rig serve --preset bench --noise 0.2 --seed 0`` gave 40
    frames, 0 commands, logged as a fall."""
    dev = device(noise=0.2, seed=0)
    res = run_deploy(RuntimeConfig(port=dev.path, log=str(tmp_path / "n.mcap"), policy=f"lqr:{truth_fit}",
                                   duration=1.5, reset_s=0.0), stream=None)
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    assert res.counts.commands > 40 and res.counts.watchdog_events == 0
    assert _motor_stopped(dev)


def test_an_episode_without_a_command_is_logged_as_such(fake, tmp_path):
    res = _run(_config(fake(theta_urad=700_000).path, tmp_path / "nc.mcap"))
    assert [e.reason for e in res.episodes] == ["no_command"] and res.counts.commands == 0
    assert read_log(res.log).episodes[0].end_reason == "no_command"


# -- 4. protocol versions ------------------------------------------------------------------------

def test_a_newer_minor_version_is_accepted(fake, tmp_path):
    res = _run(_config(fake(hello_extra=(3, "more")).path, tmp_path / "m.mcap"))
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    assert read_log(res.log).metadata["device"]["minor"] == "3"


def test_a_newer_major_version_is_refused_by_name(fake, tmp_path):
    with pytest.raises(S2RError, match=r"speaks s2r-serial/2 .*major version is not compatible"):
        _run(_config(fake(protocol="2").path, tmp_path / "v2.mcap"))
    assert not (tmp_path / "v2.mcap").exists()  # nothing ran: no log to block the retry


@pytest.mark.parametrize("version", ["1.1", "one"])
def test_an_unparseable_version_is_reported_as_such(fake, tmp_path, version):
    with pytest.raises(S2RError) as info:
        _run(_config(fake(protocol=version).path, tmp_path / "bad.mcap"))
    msg = str(info.value)
    assert "no reply" not in msg and f"HELLO,{version}," in msg and "field protocol" in msg
    assert not isinstance(info.value, runtime.LineLostError)


# -- 5. publish times ----------------------------------------------------------------------------

def test_no_frame_is_stamped_as_sampled_after_it_arrived(fake, tmp_path):
    from s2r_sysid.logio.info import suspicious as log_warnings

    res = _run(_config(fake(first_frame_delay=0.05).path, tmp_path / "p.mcap"))
    ep = read_log(res.log).episodes[0]
    assert np.all(ep.fields["publish_time"] <= ep.t_meas + 1e-9)
    assert not [w for w in log_warnings(read_log(res.log)) if "before they were sampled" in w]


def test_rig_serve_logs_have_no_clock_warning(device, truth_fit, tmp_path):
    from s2r_sysid.logio.info import suspicious as log_warnings

    dev = device()
    res = run_deploy(RuntimeConfig(port=dev.path, log=str(tmp_path / "r.mcap"), policy=f"lqr:{truth_fit}",
                                   duration=1.0, reset_s=0.0), stream=None)
    assert not [w for w in log_warnings(read_log(res.log)) if "before they were sampled" in w]


# -- 8. the log is what was sent -------------------------------------------------------------------

def test_logged_u_is_the_sent_thousandth(fake, tmp_path):
    dev = fake()
    res = _run(_config(dev.path, tmp_path / "u.mcap"), u=0.12345)
    u = read_log(res.log).episodes[0].u
    assert u[0] == 0.0 and set(u[1:-1]) == {0.123} and u[-1] == 0.0  # U 0 while the period is checked
    assert {f[1] for _, f in dev.commands("U")} == {"123", "0"}


def test_a_missing_range_is_not_logged_as_a_position(fake, tmp_path):
    dev = fake(missing_range_every=3)
    res = _run(_config(dev.path, tmp_path / "r.mcap"))
    c = res.counts
    assert c.incomplete > 5
    log = read_log(res.log)
    assert log.messages["/cartpole/measurement"] == c.frames - c.incomplete
    assert np.all(np.isfinite(log.episodes[0].fields["range_pos"]))  # every logged frame had its echo
    assert log.messages["/cartpole/raw"] >= c.frames  # the incomplete frames are kept raw


def test_lines_read_between_episodes_are_stamped_when_they_arrive(fake, tmp_path):
    dev = fake(event_after_stop=0.1)
    res = _run(_config(dev.path, tmp_path / "z.mcap", episodes=2, reset_s=1.0))
    assert [e.reason for e in res.episodes] == ["end_of_run", "end_of_run"]
    from mcap.reader import make_reader

    with open(res.log, "rb") as fh:
        topics = ["/cartpole/raw", "/cartpole/episode"]
        msgs = [(m.log_time, bytes(m.data)) for _, _ch, m in make_reader(fh).iter_messages(topics=topics)]
    end = next(t for t, d in msgs if b'"end"' in d)
    brown = next(t for t, d in msgs if b"BROWNOUT" in d)  # an EVENT name the host does not know: kept raw
    assert 0.0 < (brown - end) * 1e-9 < 0.5  # sent 0.1 s after STOP; the pause is 1 s


# -- 6, 7. record: the angle at ZERO, the track -----------------------------------------------------

def test_record_logs_a_hanging_pole_as_pi_and_no_unmeasured_track(fake, tmp_path):
    res = run_record(_config(fake(theta_urad=0).path, tmp_path / "h.mcap", experiment="step", policy=None),
                     stream=None)
    log = read_log(res.log)
    assert np.allclose(log.episodes[0].theta, math.pi)
    assert "track_half_length_m" not in log.rig and log.rig["zero"] == "hanging"
    res = run_record(_config(fake(theta_urad=0).path, tmp_path / "u.mcap", experiment="step", policy=None,
                             zero="upright", track_half_length=0.4), stream=None)
    log = read_log(res.log)
    assert np.allclose(log.episodes[0].theta, 0.0)
    assert float(log.rig["track_half_length_m"]) == 0.4


def test_deploy_logs_the_policys_track_as_the_policys(fake, truth_fit, tmp_path):
    res = run_deploy(_config(fake().path, tmp_path / "t.mcap", policy=f"lqr:{truth_fit}"), stream=None)
    rig = read_log(res.log).rig
    assert "track_half_length_m" not in rig and float(rig["policy_track_half_length_m"]) == 0.4


# -- late checks and leftovers ----------------------------------------------------------------------

def test_the_port_is_checked_before_the_policy_and_leaves_no_log(fake, tmp_path):
    log = tmp_path / "never.mcap"
    with pytest.raises(S2RError, match="--port /nonexistent/tty"):
        run_deploy(_config("/nonexistent/tty", log, policy=str(tmp_path / "missing.zip")), stream=None)
    assert not log.exists() and not list(tmp_path.iterdir())
    log.write_bytes(b"old")
    with pytest.raises(S2RError, match="refusing to overwrite"):  # the log before the port
        run_deploy(_config("/nonexistent/tty", log, policy=str(tmp_path / "missing.zip")), stream=None)
    assert log.read_bytes() == b"old"


def test_a_device_that_never_answers_leaves_no_log(fake, tmp_path):
    dev = fake(mute_after_stops=0)  # muted from the start
    dev.b.mute_after_stops = None
    dev.muted = True
    log = tmp_path / "quiet.mcap"
    with pytest.raises(runtime.LineLostError, match="no reply to"):
        _run(_config(dev.path, log))
    assert not log.exists() and not list(tmp_path.iterdir())


# -- 9. the gyro drift: sign and time origin ---------------------------------------------------------

def test_the_estimator_removes_drift_from_the_angles_zero_not_the_first_frame():
    cfg = EstimatorConfig(params={"gyro_bias": 0.1}, effects=("gyro_bias",), predictor="none", history=0)
    e = Estimator(cfg)
    o = e.observe(0.5, 0.0, 0.05)  # first frame 0.5 s after the zero: 0.05 rad of it is drift
    assert o[2] == pytest.approx(0.0, abs=1e-6)


def test_the_lqr_runner_estimates_the_drift_from_the_fitted_bias(truth_fit, tmp_path):
    from s2r_sysid.deploy.runner import DriftEstimating, load_policy
    from s2r_sysid.identify.result import read_fit
    from tests.conftest import fit_result

    fit = read_fit(truth_fit)
    path = tmp_path / "drift.json"
    dataclasses.replace(fit_result({**dict(fit.values), "gyro_bias": 0.05}, tuple(fit.effects) + ("gyro_bias",)),
                        track_half_length=fit.track_half_length).write(path)
    runner = load_policy(f"lqr:{path}")
    assert isinstance(runner, DriftEstimating) and not isinstance(load_policy(f"lqr:{truth_fit}"), DriftEstimating)
    runner.act(0.02, 0.0, 0.05 * 0.02)
    est = runner.estimator
    i = est._kalman.states.index("drift_rate")
    assert est.mean[i] == pytest.approx(0.05, rel=1e-6)  # its prior: the fitted bias
    assert est.mean[i - 1] == pytest.approx(0.05 * 0.02, rel=1e-3)  # the drift since the angle's zero
    runner.reset()
    assert runner.estimator.mean is None


def _deploy_lqr_on_a_drifting_bench(truth_fit, tmp_path, monkeypatch, *, fitted_bias: float):
    """One 2.5 s ``lqr:`` episode on the served bench rig drifting at 0.1 rad/s, from the
    truth fit with ``gyro_bias`` = ``fitted_bias``: the ``RuntimeResult``."""
    import s2r_sysid.rig.serve as S
    from s2r_sysid.identify.result import read_fit
    from s2r_sysid.rig.presets import get_preset
    from tests.conftest import fit_result

    bench = get_preset("bench")
    drifting = dataclasses.replace(bench, truth=MappingProxyType({**bench.truth, "gyro_bias": 0.1}),
                                   effects=tuple(bench.effects) + ("gyro_bias",))
    monkeypatch.setattr(S, "get_preset", lambda name: drifting)
    fit = read_fit(truth_fit)
    path = tmp_path / "fit.json"
    dataclasses.replace(fit_result({**dict(fit.values), "gyro_bias": fitted_bias}, tuple(fit.effects) + ("gyro_bias",)),
                        track_half_length=fit.track_half_length).write(path)
    # served at half speed and logged on the device's clock: the rig's thread and the host
    # share this process (and a busy CI machine), and a host late by a frame lets a rig
    # drifting this fast fall whatever the estimate; at half speed it has two frames' time
    h = S.serve_in_thread(S.ServeConfig(preset="bench", speed=0.5))
    try:
        return run_deploy(RuntimeConfig(port=h.path, log=str(tmp_path / "d.mcap"), policy=f"lqr:{path}",
                                        duration=2.5, reset_s=0.0, clock="device"), stream=None)
    finally:
        h.stop()
        h.join(HANG)


def test_deploy_holds_a_drifting_rig_with_the_fitted_bias(truth_fit, tmp_path, monkeypatch):
    """The bench rig with a 0.1 rad/s gyro drift: ``lqr:`` of a fit that has it stays up
    (without removing it the cart ran into the track limit after about 1.2 s)."""
    res = _deploy_lqr_on_a_drifting_bench(truth_fit, tmp_path, monkeypatch, fitted_bias=0.1)
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    ep = read_log(res.log).episodes[0]
    assert np.max(np.abs(ep.x)) < 0.15
    assert ep.theta[-1] > 0.2  # the logged (measured) angle drifted: 0.1 rad/s for 2.5 s


def test_deploy_holds_a_drifting_rig_whose_fitted_bias_is_off(truth_fit, tmp_path, monkeypatch):
    """The bench rig drifting at 0.1 rad/s, ``lqr:`` of a fit that says 0.06: the LQR's
    Kalman filter estimates the drift (subtracting the fitted 0.06 open loop, the cart ran into
    the track limit; through the firmware in simavr a fit's bias 0.0015 rad/s off did so in
    10 of 10 episodes of 10 s)."""
    res = _deploy_lqr_on_a_drifting_bench(truth_fit, tmp_path, monkeypatch, fitted_bias=0.06)
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    assert np.max(np.abs(read_log(res.log).episodes[0].x)) < 0.2
