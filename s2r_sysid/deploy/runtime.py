"""The host runtime on the rig's computer: ``s2r-sysid deploy`` and ``s2r-sysid record``.

Both speak ``s2r-serial/1`` (``docs/serial-protocol.md``) to the device over pyserial and
log everything in the contract ``s2r-log/1``:

* ``/cartpole/measurement`` for each frame (x m, theta rad, and the raw ``range_neg``,
  ``range_pos`` m, ``gyro`` rad/s, ``seq``);
* ``/cartpole/command`` for each motor command written (``u``, and ``latency_s``: from the
  frame's line received to the command written);
* ``/cartpole/episode``: start, and end with its reason;
* ``/cartpole/raw``: every line received, valid or not;
* the ``rig`` metadata, and a ``deploy`` record with the counts at the end.

**The loop.** Per frame: read the line, turn the raw values into ``x`` and ``theta``
(``RawConverter``: the device's own x and theta when it sends them, else x from the two
ranges and theta by integrating the gyro), call the runner (``act(t, x, theta)``; ``t`` is
the device clock since START) and write ``U``. Lines are read as they come; when more than
one frame is waiting after a command was computed, only the newest is acted on and the
older ones are logged and counted as ``skipped`` (a late frame's command would be stale).

**Bad lines** (garbage, partial, checksum failures) and dropped frames (gaps in ``seq``)
are counted and logged, never fatal.

**Safe stop.** The motor is stopped (``U 0`` then ``STOP``, where the line still works;
the device's watchdog otherwise) and the log finished, readable, on each of these, which
is also the episode's end reason:
* ``serial_loss``: the line closed or failed, or no valid frame for ``timeout`` s;
* ``track_limit``: ``|x|`` reached the track limit;
* ``fall``: ``|theta|`` beyond the angle limit;
* ``runner_error``: the runner raised;
* ``interrupted``: Ctrl-C or SIGTERM (the command then exits with 130).
An episode that lasts its duration ends with ``end_of_run``.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from s2r_sysid import protocol as P
from s2r_sysid.errors import S2RError, check_range

END_REASONS = ("end_of_run", "fall", "track_limit", "serial_loss", "runner_error", "interrupted")
U_WRAP = 2**32


class SerialLoss(Exception):
    """The line closed, failed or went quiet."""


@dataclass(frozen=True)
class RuntimeConfig:
    """Resolved options of ``deploy`` and ``record`` (times in s, lengths in m)."""

    port: str
    log: str
    baud: int = P.BAUD
    episodes: int = 1
    duration: float = 30.0
    #: ``|x|`` at which an episode stops (None: 0.95 of the track half length the policy knows, else 0.3 m)
    track_limit: float | None = None
    #: ``|theta|`` at which a balance episode stops, rad
    angle_limit: float = 0.6
    #: no valid frame for this long: the line is lost
    timeout: float = 1.0
    watchdog_ms: int = 500
    deadband: float = 0.0
    #: the pause between episodes, for the pole to be put back upright
    reset_s: float = 3.0
    force: bool = False
    #: ``deploy``: policy.zip, or ``lqr:identified.json``
    policy: str | None = None
    #: ``record``: an excitation (``rig.experiments.EXCITATIONS``)
    experiment: str | None = None
    #: ``record``: identified.json for the position hold's gains (default: the nominal model)
    params: str | None = None
    #: frame period, s (``record``, and ``lqr:`` policies; a trained policy has its own)
    period: float | None = None
    seed: int = 0

    def __post_init__(self):
        if (self.policy is None) == (self.experiment is None):
            raise S2RError("give either a policy (deploy --policy) or an experiment (record --experiment)")
        if self.experiment is not None:
            from s2r_sysid.rig.experiments import EXCITATIONS

            if self.experiment not in EXCITATIONS:
                raise S2RError(f"--experiment {self.experiment!r}: expected one of {', '.join(EXCITATIONS)}")
        if self.period is not None:
            check_range("--period", self.period, low=0.005, high=1.0, unit="s")
        check_range("--baud", self.baud, low=300, high=4_000_000, integer=True)
        check_range("--episodes", self.episodes, low=1, high=100_000, integer=True)
        check_range("--duration", self.duration, low=0.0, high=86_400.0, low_open=True, unit="s")
        if self.track_limit is not None:
            check_range("--track-limit", self.track_limit, low=0.0, high=10.0, low_open=True, unit="m")
        check_range("--angle-limit", self.angle_limit, low=0.0, high=math.pi, low_open=True, unit="rad")
        check_range("--timeout", self.timeout, low=0.05, high=60.0, unit="s")
        check_range("--watchdog", self.watchdog_ms, low=50, high=10000, integer=True, unit="ms")
        check_range("--deadband", self.deadband, low=0.0, high=0.5, unit="")
        check_range("--reset", self.reset_s, low=0.0, high=600.0, unit="s")
        if Path(self.log).suffix.lower() != ".mcap":
            raise S2RError(f"--log {self.log}: the log must be a .mcap file")


class Counts(NamedTuple):
    frames: int
    skipped: int  # frames logged but not acted on (a newer one was waiting)
    dropped: int  # frames missing (seq gaps)
    bad_lines: int  # lines dropped by the parser, all reasons
    bad_by_reason: dict
    commands: int
    device_errors: int  # ERR replies
    watchdog_events: int


class EpisodeResult(NamedTuple):
    reason: str
    seconds: float
    frames: int


class RuntimeResult(NamedTuple):
    log: Path
    episodes: tuple[EpisodeResult, ...]
    counts: Counts
    latency_s: tuple[float, ...]  # per command written: line received -> command written
    wall_s: float
    interrupted: bool = False
    error: str = ""

    def latency_quantiles(self) -> tuple[float, float]:
        """(median, 99th percentile) loop latency, s (NaN without commands)."""
        if not self.latency_s:
            return math.nan, math.nan
        a = np.asarray(self.latency_s)
        return float(np.median(a)), float(np.quantile(a, 0.99))

    def summary(self) -> str:
        c = self.counts
        med, p99 = self.latency_quantiles()
        ends = ", ".join(f"{e.reason} after {e.seconds:.1f} s" for e in self.episodes) or "none"
        bad = ", ".join(f"{k} {v}" for k, v in c.bad_by_reason.items() if v) or "none"
        lost = f"stopped early: {self.error}\n" if self.error else ""
        return (f"{lost}{len(self.episodes)} episode(s): {ends}\n"
                f"frames {c.frames} (acted on {c.frames - c.skipped}, skipped {c.skipped}), dropped {c.dropped}, "
                f"bad lines {c.bad_lines} ({bad}), commands {c.commands}, device errors {c.device_errors}, "
                f"watchdog {c.watchdog_events}\n"
                f"loop latency median {med * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms; wrote {self.log}")


class RawConverter:
    """Raw frame values -> ``(x m, theta rad)``, or ``None`` for a frame without a usable
    position or angle. The device's own ``x``/``theta`` are taken when present; else x
    is half the difference of the ranges and theta the integral of the gyro since the
    first frame (trapezoidal, over the device clock)."""

    def __init__(self):
        self._theta = 0.0
        self._last: tuple[float, float] | None = None  # (t, gyro)
        self._x: float | None = None

    def __call__(self, f: P.Frame, t: float) -> tuple[float, float] | None:
        if f.x is not None:
            x = f.x * 1e-6
        elif f.range_neg is not None and f.range_pos is not None:
            x = 0.5 * (f.range_neg - f.range_pos) * 1e-3
        else:
            x = self._x  # hold the last position through a missing echo
        if f.gyro is not None:
            g = f.gyro * 1e-3
            if self._last is not None:
                self._theta += 0.5 * (g + self._last[1]) * (t - self._last[0])
            self._last = (t, g)
        if f.theta is not None:
            theta = f.theta * 1e-6
            self._theta = theta
        elif self._last is not None:
            theta = self._theta
        else:
            return None
        if x is None:
            return None
        self._x = x
        return x, theta


class _Clock:
    """Device microseconds (wrapping at 2^32) -> seconds since the first frame."""

    def __init__(self):
        self._first: int | None = None
        self._prev: int | None = None
        self._wraps = 0

    def __call__(self, t_us: int) -> float:
        if self._first is None:
            self._first = self._prev = t_us
        if t_us < self._prev:
            self._wraps += 1
        self._prev = t_us
        return (t_us + self._wraps * U_WRAP - self._first) * 1e-6


@dataclass
class _Tally:
    frames: int = 0
    skipped: int = 0
    dropped: int = 0
    commands: int = 0
    device_errors: int = 0
    watchdog_events: int = 0
    latency: list = field(default_factory=list)


class Link:
    """The serial line: pyserial underneath, ``s2r-serial/1`` lines on top."""

    def __init__(self, port: str, *, baud: int, timeout: float, writer=None):
        import serial

        self._serial_error = serial.SerialException
        try:
            self.ser = serial.serial_for_url(port, baudrate=baud, timeout=0.01, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise S2RError(f"--port {port}: cannot open the serial port ({exc})") from None
        self.port = port
        self.timeout = timeout
        self.reader = P.LineReader(direction="device")
        self.writer = writer  # LogWriter for /cartpole/raw, or None
        self.seq = 0
        self._pending: list = []  # (t_received_ns, line, message)
        self.closed = False
        self.started = False  # START sent and not yet stopped

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.ser.close()
            except Exception:  # noqa: BLE001 - closing a failed port
                pass

    def send(self, type_: str, *args: int) -> int:
        """Write a command; its ``seq``."""
        self.seq = (self.seq + 1) % U_WRAP
        line = P.encode_command(type_, self.seq, *args)
        try:
            self.ser.write(line)
            self.ser.flush()
        except (self._serial_error, OSError) as exc:
            raise SerialLoss(f"writing {type_}: {exc}") from None
        return self.seq

    def poll(self, wait: float) -> list:
        """The messages that arrived within ``wait`` s (at least one read)."""
        end = time.monotonic() + wait
        out = []
        while True:
            try:
                n = self.ser.in_waiting
                data = self.ser.read(n or 1)
            except (self._serial_error, OSError, TypeError) as exc:
                raise SerialLoss(f"reading: {exc}") from None
            if data:
                now = time.time_ns()
                for line, msg in self.reader.feed(data):
                    if self.writer is not None:
                        self.writer.raw(now, line.decode("latin-1"))
                    out.append((now, line, msg))
            if out or time.monotonic() >= end:
                return out

    def request(self, type_: str, *args: int, expect: str | None = None, attempts: int = 4) -> object:
        """Send a command and wait for its ``ACK`` (with ``expect="HELLO"``, the banner too);
        a reply lost on a noisy line is asked for again, up to ``attempts`` times, each
        waiting ``timeout`` s. Other messages are kept for the loop."""
        got = None
        for _ in range(attempts):
            seq = self.send(type_, *args)
            end = time.monotonic() + self.timeout
            while time.monotonic() < end:
                for item in self.poll(0.05):
                    msg = item[2]
                    if isinstance(msg, P.Err) and msg.seq == seq:
                        raise S2RError(f"--port {self.port}: the device refused {type_} ({msg.code})")
                    if expect == "HELLO" and isinstance(msg, P.Hello):
                        got = msg
                    elif isinstance(msg, P.Ack) and msg.seq == seq and (expect is None or got is not None):
                        return got if got is not None else msg
                    elif not isinstance(msg, (P.ProtocolError, P.Ack)):
                        self._pending.append(item)
        raise SerialLoss(f"no reply to {type_} in {attempts} tries of {self.timeout:g} s")

    def take_pending(self) -> list:
        out, self._pending = self._pending, []
        return out


def _frame_fields(f: P.Frame) -> dict:
    fields = {"seq": f.seq}
    if f.range_neg is not None:
        fields["range_neg"] = f.range_neg * 1e-3
    if f.range_pos is not None:
        fields["range_pos"] = f.range_pos * 1e-3
    if f.gyro is not None:
        fields["gyro"] = f.gyro * 1e-3
    return fields


def run_episodes(config: RuntimeConfig, controller_factory, *, control_period: float, kind: str,
                 rig: dict, balance: bool, stream=sys.stderr) -> RuntimeResult:
    """Run ``config.episodes`` episodes on the device: ``controller_factory()`` returns a
    ``(t, x, theta) -> u`` for each. ``kind``: the episodes' start reason (``balance``,
    ``swing``, ...). ``balance``: stop at the angle limit."""
    from s2r_sysid import interrupt
    from s2r_sysid.logio.writer import LogWriter
    from s2r_sysid.outputs import check_output_file

    check_output_file(config.log, option="--log", force=config.force, force_flag="--force", keep_existing=True)
    wall0 = time.perf_counter()
    period_ms = int(round(control_period * 1000))
    if not (5 <= period_ms <= 1000) or abs(period_ms / 1000 - control_period) > 1e-6:
        raise S2RError(f"control period {control_period:g} s: the protocol's frame period is whole ms in [5, 1000]")
    limit = config.track_limit if config.track_limit is not None else 0.95 * float(rig.get("track_half_length_m", 0.3))
    tally = _Tally()
    episodes: list[EpisodeResult] = []
    interrupted = False
    error = ""
    writer = LogWriter(config.log, rig={**rig, "control_period_s": control_period, "source": "s2r-sysid deploy"})
    link = None
    try:
        link = Link(config.port, baud=config.baud, timeout=config.timeout, writer=writer)
        hello = link.request("HELLO", expect="HELLO")
        if not isinstance(hello, P.Hello) or hello.protocol != P.VERSION:
            raise S2RError(f"--port {config.port}: the device did not introduce itself as s2r-serial/{P.VERSION} "
                           f"({hello!r})")
        writer.metadata("device", hello._asdict())
        link.request("WATCHDOG", int(config.watchdog_ms))
        link.request("DEADBAND", int(round(config.deadband * P.U_SCALE)))
        link.request("PERIOD", period_ms)
        if stream is not None:
            print(f"deploy: {hello.device} {hello.firmware} ({hello.mode}) on {config.port}, {period_ms} ms frames",
                  file=stream, flush=True)
        for k in range(config.episodes):
            if k and config.reset_s > 0:
                time.sleep(config.reset_s)
            episodes.append(_episode(link, writer, controller_factory(), tally, config=config, limit=limit,
                                     kind=kind, balance=balance, stream=stream))
            if episodes[-1].reason in ("serial_loss", "runner_error", "interrupted"):
                interrupted = episodes[-1].reason == "interrupted"
                break
    except KeyboardInterrupt:
        interrupted = True
    except SerialLoss as exc:
        error = f"serial line lost: {exc}"
    finally:
        if link is not None:
            _stop_motor(link)
            link.close()
        bad = link.reader.counts if link is not None else dict.fromkeys(P.REASONS, 0)
        counts = Counts(tally.frames, tally.skipped, tally.dropped, sum(bad.values()), dict(bad), tally.commands,
                        tally.device_errors, tally.watchdog_events)
        writer.metadata("deploy", {**counts._asdict(), "bad_by_reason": ",".join(f"{k}={v}" for k, v in bad.items()),
                                   "interrupted": interrupted, "error": error})
        path = writer.close()
    result = RuntimeResult(path, tuple(episodes), counts, tuple(tally.latency), time.perf_counter() - wall0,
                           interrupted, error)
    if interrupted or interrupt.requested():
        if stream is not None:
            print(result.summary(), file=stream, flush=True)
        raise KeyboardInterrupt
    if error and not episodes:
        raise S2RError(f"--port {config.port}: {error}; the motor was stopped and {path} written")
    return result


def _stop_motor(link: Link) -> None:
    """``U 0`` and ``STOP`` if the device was started and the line still works; otherwise
    the device's watchdog stops the motor."""
    if link.closed or not link.started:
        return
    link.started = False
    for type_, args in (("U", (0,)), ("STOP", ())):
        try:
            link.send(type_, *args)
        except SerialLoss:
            return


def _episode(link: Link, writer, controller, tally: _Tally, *, config: RuntimeConfig, limit: float, kind: str,
             balance: bool, stream) -> EpisodeResult:
    clock = _Clock()
    convert = RawConverter()
    link.request("ZERO")  # the pole is held upright now: the angle's zero
    link.started = True  # from here on a stop sends U 0 and STOP, even if START's ACK is lost
    link.request("START")  # ... and released
    t_start_ns = time.time_ns()
    writer.start_episode(t_start_ns, kind)
    last_frame = time.monotonic()
    last_seq = None
    offset_ns = None
    t = 0.0
    frames = 0
    reason = "end_of_run"
    pending = link.take_pending()
    try:
        while True:
            items = pending or link.poll(0.02)
            pending = []
            frames_now = []
            for t_ns, _line, msg in items:
                if isinstance(msg, P.Frame):
                    frames_now.append((t_ns, msg))
                elif isinstance(msg, P.Err):
                    tally.device_errors += 1
                elif isinstance(msg, P.Event) and msg.name == "WATCHDOG":
                    tally.watchdog_events += 1
            if not frames_now:
                if time.monotonic() - last_frame > config.timeout:
                    raise SerialLoss(f"no valid frame for {config.timeout:g} s")
                continue
            last_frame = time.monotonic()
            for i, (t_ns, f) in enumerate(frames_now):
                if last_seq is not None:
                    tally.dropped += (f.seq - last_seq - 1) % U_WRAP
                last_seq = f.seq
                t = clock(f.t_us)
                if offset_ns is None:
                    offset_ns = t_ns - int(round(t * 1e9))
                state = convert(f, t)
                tally.frames += 1
                frames += 1
                if state is None:
                    tally.skipped += 1
                    continue
                x, theta = state
                writer.measurement(t_ns, x, theta, publish_time_ns=offset_ns + int(round(t * 1e9)), **_frame_fields(f))
                if i < len(frames_now) - 1:
                    tally.skipped += 1  # a newer frame is waiting: act on that one
                    continue
                if abs(x) >= limit:
                    reason = "track_limit"
                    return EpisodeResult(reason, t, frames)
                if balance and abs(theta) > config.angle_limit:
                    reason = "fall"
                    return EpisodeResult(reason, t, frames)
                if t >= config.duration:
                    return EpisodeResult(reason, t, frames)
                try:
                    u = float(controller(t, x, theta))
                    if not math.isfinite(u):
                        raise ValueError(f"u = {u!r} is not finite")
                except Exception as exc:  # noqa: BLE001 - the runner's fault: stop safely, say why
                    reason = "runner_error"
                    if stream is not None:
                        print(f"deploy: the runner raised {type(exc).__name__}: {exc}", file=stream, flush=True)
                    return EpisodeResult(reason, t, frames)
                u = max(-1.0, min(1.0, u))
                link.send("U", int(round(u * P.U_SCALE)))
                done_ns = time.time_ns()
                tally.commands += 1
                tally.latency.append((done_ns - t_ns) * 1e-9)
                writer.command(done_ns, u, latency_s=(done_ns - t_ns) * 1e-9)
    except SerialLoss as exc:
        reason = "serial_loss"
        if stream is not None:
            print(f"deploy: serial line lost: {exc}", file=stream, flush=True)
        link.close()
        return EpisodeResult(reason, t, frames)
    except KeyboardInterrupt:
        reason = "interrupted"
        return EpisodeResult(reason, t, frames)
    finally:
        _stop_motor(link)
        writer.end_episode(time.time_ns(), reason)


__all__ = ["END_REASONS", "Counts", "EpisodeResult", "Link", "RawConverter", "RuntimeConfig", "RuntimeResult",
           "run_deploy", "run_episodes", "run_record"]


def _rig_metadata(track_half_length: float | None, extra: dict) -> dict:
    rig = {"rig": "s2r-sysid deploy", **extra}
    if track_half_length is not None:
        rig["track_half_length_m"] = float(track_half_length)
    return rig


def run_deploy(config: RuntimeConfig, *, stream=sys.stderr) -> RuntimeResult:
    """``s2r-sysid deploy``: the policy's runner drives the device (see the module docstring)."""
    from s2r_sysid.deploy.runner import load_policy, policy_track_half_length

    runner = load_policy(config.policy, control_period=config.period)
    if config.period is not None and abs(config.period - runner.control_period) > 1e-9:
        raise S2RError(f"--period {config.period:g}: the policy {config.policy} was trained for "
                       f"{runner.control_period:g} s frames (--period is for lqr: policies)")
    track = policy_track_half_length(config.policy)

    def factory():
        runner.reset()
        return runner.act

    rig = _rig_metadata(track, {"policy": str(config.policy)})
    return run_episodes(config, factory, control_period=runner.control_period, kind="balance", rig=rig,
                        balance=True, stream=stream)


def run_record(config: RuntimeConfig, *, stream=sys.stderr) -> RuntimeResult:
    """``s2r-sysid record``: an excitation of ``rig run`` (swing, step, chirp) drives the
    device, for system identification; velocities are differenced from the frames."""
    from s2r_sysid.identify.model import identified_model, nominal_model
    from s2r_sysid.rig import experiments as X
    from s2r_sysid.rig.presets import RigPreset

    model = identified_model(config.params) if config.params else nominal_model()
    period = config.period if config.period is not None else 0.02
    track = config.track_limit / 0.95 if config.track_limit is not None else 0.3
    amplitude = RigPreset.__dataclass_fields__["swing_amplitude"].default
    switch = RigPreset.__dataclass_fields__["swing_switch_s"].default
    gains = X.hold_gains(model.values, track_half_length=track, amplitude=max(amplitude),
                         loop_delay=float(model.values.get("latency", 0.0)) + 1.5 * period)
    rng = np.random.default_rng(config.seed)

    def factory():
        excite = X.excitation(config.experiment, rng, track_half_length=track, amplitude=amplitude,
                              switch_s=switch, gains=gains)
        prev = [None]

        def act(t, x, theta):
            p = prev[0]
            dt = max(t - p[0], 1e-6) if p else 1.0
            xd, thd = ((x - p[1]) / dt, (theta - p[2]) / dt) if p else (0.0, 0.0)
            prev[0] = (t, x, theta)
            return excite(t, x, xd, theta, thd)

        return act

    rig = _rig_metadata(track, {"experiment": config.experiment})
    return run_episodes(config, factory, control_period=period, kind=config.experiment, rig=rig, balance=False,
                        stream=stream)
