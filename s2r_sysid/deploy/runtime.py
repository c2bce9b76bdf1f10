"""The host runtime on the rig's computer: ``s2r-sysid deploy`` and ``s2r-sysid record``.

Both speak ``s2r-serial/1`` (``docs/serial-protocol.md``) to the device over pyserial and
log everything in the contract ``s2r-log/1``:

* ``/cartpole/measurement`` for each frame (x m, theta rad, and the raw ``range_neg``,
  ``range_pos`` m, ``gyro`` rad/s, ``seq``);
* ``/cartpole/command`` for each motor command written (``u`` as sent, in the protocol's
  1/1000 steps, and ``latency_s``: from the frame's line received to the command written;
  the safe stop's ``U 0`` too, with ``stop`` 1);
* ``/cartpole/episode``: start, and end with its reason;
* ``/cartpole/raw``: every line received, valid or not;
* the ``rig`` metadata, and a ``deploy`` record with the counts at the end.

**The loop.** Per frame: read the line, turn the raw values into ``x`` and ``theta``
(``RawConverter``: the device's own x and theta when it sends them, else x from the two
ranges and theta by integrating the gyro), call the runner (``act(t, x, theta)``; ``t`` is
the device clock since the episode's ``ZERO``, the time origin of the angle and of its
drift) and write ``U``. A frame without a position (no echo) or angle is not a
measurement: it is kept in ``/cartpole/raw``, counted as ``incomplete``, and not acted on.
Lines are read as they come; when more than one frame is waiting after a command was computed, only the newest is acted on and the
older ones are logged and counted as ``skipped`` (a late frame's command would be stale).

**Time.** Before the first episode two ``ZERO`` requests 0.1 s apart measure the device
clock against the host's (``device_rate``). A device in real time (within 5 %, or not shown
to be off it): the log is on the host's clock, a frame at its line's arrival with its own
``t_us`` as ``publish_time``. A device that is not (``rig serve --speed 2``, the firmware
under simavr): the log follows the device clock, on which the physics ran (``LogClock``):
frames at their ``t_us``, each host instant after a frame at the frame's time plus the host
time since its line arrived times the rate; the ``clock`` metadata record says so.
``--clock device`` (``RuntimeConfig.clock``) follows the device clock whatever the probe
says: for a device whose speed varies, which can pass the probe and then run off real time
(an episode on the host's clock whose frames show that is warned about). The runner's ``t``
is the device clock either way; ``latency_s`` is host (wall) time.

**Bad lines** (garbage, partial, checksum failures) and dropped frames (gaps in ``seq``)
are counted and logged, never fatal.

**Safe stop.** The motor is stopped (``U 0`` then ``STOP``, where the line still works;
the device's watchdog otherwise) and the log finished, readable, on each of these, which
is also the episode's end reason:
* ``serial_loss``: the line closed or failed, or no usable frame for ``timeout`` s;
* ``watchdog``: the device's watchdog stopped the motor (no ``U`` reached it in time);
* ``device_reset``: the device restarted (a ``HELLO`` banner mid-episode);
* ``track_limit``: ``|x|`` reached the track limit;
* ``fall``: ``|theta|`` beyond the angle limit;
* ``runner_error``: the runner raised;
* ``no_command``: a limit was reached before a single command was sent (the pole was not
  driven: not the policy's fall);
* ``interrupted``: Ctrl-C or SIGTERM (the command then exits with 130).
An episode that lasts its duration ends with ``end_of_run``.

**Exit status** (``RuntimeResult.exit_code``, ``EXIT_CODES``): 0 every episode ran its
duration; 3 a safety stop ended one (``fall``, ``track_limit``, ``runner_error``,
``no_command``); 4 the line was lost (``serial_loss``, ``watchdog``, ``device_reset``, or
a command unanswered between episodes); 2 refused input (the CLI's ``S2RError``); 130
interrupted.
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

END_REASONS = ("end_of_run", "fall", "track_limit", "serial_loss", "runner_error", "interrupted", "watchdog",
               "device_reset", "no_command", "period_mismatch")
SAFETY_STOPS = ("fall", "track_limit", "runner_error", "no_command")
LINE_LOST = ("serial_loss", "watchdog", "device_reset")
#: exit status of ``deploy`` and ``record`` (``docs/deploy.md``)
EXIT_CODES = {"ok": 0, "refused": 2, "safety_stop": 3, "line_lost": 4, "interrupted": 130}
#: which way the pole is at ``ZERO``: the angle the device's 0 stands for (the log contract:
#: 0 upright, +-pi hanging)
ZERO_ANGLES = {"upright": 0.0, "hanging": math.pi}
#: ``record``'s default ``--zero`` per experiment: swing, step and chirp run hanging
RECORD_ZERO = {"swing": "hanging", "step": "hanging", "chirp": "hanging"}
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
    #: wait this long for a command's ACK before sending it again (``docs/serial-protocol.md``)
    ack_timeout: float = 0.25
    #: tries of a command before the line counts as lost
    ack_attempts: int = 4
    #: the track's measured half length, m (written to the log as measured; None: unknown)
    track_half_length: float | None = None
    #: ``record``: which way the pole is at ``ZERO`` (``upright`` or ``hanging``; None: the experiment's default)
    zero: str | None = None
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
    #: the log's clock: ``auto`` (the device's when the rate probe shows it off real time, else the
    #: host's) or ``device`` (always the device's: a simulated or emulated device whose speed varies)
    clock: str = "auto"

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
        check_range("--ack-timeout", self.ack_timeout, low=0.01, high=10.0, unit="s")
        check_range("ack_attempts", self.ack_attempts, low=1, high=100, integer=True)
        if self.track_half_length is not None:
            check_range("--track-half-length", self.track_half_length, low=0.0, high=10.0, low_open=True, unit="m")
        if self.clock not in LOG_CLOCKS:
            raise S2RError(f"--clock {self.clock!r}: expected one of {', '.join(LOG_CLOCKS)}")
        if self.zero is not None and self.zero not in ZERO_ANGLES:
            raise S2RError(f"--zero {self.zero!r}: expected one of {', '.join(ZERO_ANGLES)}")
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
    incomplete: int = 0  # frames without a position or an angle: logged raw, not acted on
    stop_commands: int = 0  # the safe stop's U 0 (also in /cartpole/command)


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
    #: episodes asked for
    planned: int = 0

    @property
    def status(self) -> str:
        """``ok``, ``safety_stop``, ``line_lost`` or ``interrupted`` (see ``EXIT_CODES``)."""
        reasons = [e.reason for e in self.episodes]
        if self.interrupted or "interrupted" in reasons:
            return "interrupted"
        if self.error or any(r in LINE_LOST for r in reasons):
            return "line_lost"
        if any(r != "end_of_run" for r in reasons):
            return "safety_stop"
        if len(self.episodes) < self.planned:
            return "line_lost"
        return "ok"

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status]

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
        status = {"ok": "", "safety_stop": "; a safety stop ended an episode",
                  "line_lost": "; the line was lost", "interrupted": "; interrupted"}[self.status]
        return (f"{lost}{len(self.episodes)} of {self.planned or len(self.episodes)} episode(s){status}: {ends}\n"
                f"frames {c.frames} (acted on {c.frames - c.skipped - c.incomplete}, skipped {c.skipped}, "
                f"incomplete {c.incomplete}), dropped {c.dropped}, "
                f"bad lines {c.bad_lines} ({bad}), commands {c.commands}, device errors {c.device_errors}, "
                f"watchdog {c.watchdog_events}\n"
                f"loop latency median {med * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms; wrote {self.log}")


class RawConverter:
    """Raw frame values -> ``(x m, theta rad)``, or ``None`` for a frame without a usable
    position or angle. The device's own ``x``/``theta`` are taken when present; else x
    is half the difference of the ranges and theta the integral of the gyro since the
    first frame (trapezoidal, over the device clock). A frame without an echo has no
    position: ``None`` (the previous x is not a measurement of this frame).
    ``theta_zero``: the angle the device's 0 stands for (0 upright, pi hanging)."""

    def __init__(self, *, theta_zero: float = 0.0):
        self._theta = 0.0
        self._last: tuple[float, float] | None = None  # (t, gyro)
        self._zero = float(theta_zero)

    def __call__(self, f: P.Frame, t: float) -> tuple[float, float] | None:
        if f.x is not None:
            x = f.x * 1e-6
        elif f.range_neg is not None and f.range_pos is not None:
            x = 0.5 * (f.range_neg - f.range_pos) * 1e-3
        else:
            x = None  # no echo: no position in this frame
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
        return x, theta + self._zero


class _Clock:
    """Device microseconds (wrapping at 2^32) -> seconds since the first frame."""

    def __init__(self, origin_us: int | None = None):
        self._first: int | None = origin_us
        self._prev: int | None = origin_us
        self._wraps = 0

    def __call__(self, t_us: int) -> float:
        if self._first is None:
            self._first = self._prev = t_us
        if t_us < self._prev:
            self._wraps += 1
        self._prev = t_us
        return (t_us + self._wraps * U_WRAP - self._first) * 1e-6


#: ``|device s per host s - 1|`` within which the device keeps real time: the log is on the
#: host's clock (``rig serve`` refuses a ``--speed`` this close to 1 but not 1)
REALTIME_TOLERANCE = P.REALTIME_TOLERANCE
#: host s between the two ``ZERO`` requests that measure the device clock's rate
RATE_PROBE_S = 0.1
#: ``--clock``: what the log's times follow (``LogClock``)
LOG_CLOCKS = ("auto", "device")
#: an episode on the host's clock is checked against the device's over at least this many host s
DRIFT_CHECK_S = 1.0


class DeviceRate(NamedTuple):
    """The device clock against the host's: ``rate`` device s per host s, within
    ``[low, high]`` (the events happened between a request's sending and their arrival)."""

    rate: float
    low: float
    high: float

    @property
    def real_time(self) -> bool:
        """Not shown to be off real time by more than ``REALTIME_TOLERANCE``."""
        return self.low <= 1.0 + REALTIME_TOLERANCE and self.high >= 1.0 - REALTIME_TOLERANCE


class LogClock:
    """Host instants (``time.time_ns()``) -> the log's times (ns).

    ``rate``: the device clock's (``device_rate``). A device in real time (``rate`` None, or
    ``DeviceRate.real_time``): the host's clock itself, and frames are stamped when their
    line arrived (the contract's ``log_time``). A device shown not to be (``rig serve --speed
    4``, the firmware under simavr at 0.1-0.5 of real time): the log follows the device clock,
    on which the physics ran: a frame is stamped with its own ``t_us`` (on the log's epoch),
    a host instant after it with the frame's stamp plus the host time since its line arrived
    times the rate; each stamp of the clock is later than the one before. ``device``: follow
    the device clock whatever the rate (``--clock device``; rate 1 when it was not measured).
    The probe is one instant: an emulation whose speed varies (the firmware under simavr,
    near real time while the host is idle, slower under the episodes' load) can pass it and
    then run off real time; ``_episode`` warns when it does."""

    def __init__(self, rate: DeviceRate | None = None, *, device: bool = False):
        self.device = device or (rate is not None and not rate.real_time)
        self.rate = rate.rate if self.device and rate is not None else 1.0
        self._ref: tuple[int, int] | None = None  # (host ns, log ns)
        self._last = -1

    def __call__(self, host_ns: int | None = None) -> int:
        w = time.time_ns() if host_ns is None else int(host_ns)
        if not self.device:
            return w
        if self._ref is None:
            self._ref = (w, w)
        t = max(self._ref[1] + int(round((w - self._ref[0]) * self.rate)), self._last + 1)
        self._last = t
        return t

    def follow(self, host_ns: int, log_ns: int) -> None:
        """The device's ``log_ns`` was at host instant ``host_ns`` (a frame's line arrived)."""
        if self.device:
            self._ref = (int(host_ns), int(log_ns))


def device_rate(link: Link, *, probe_s: float = RATE_PROBE_S) -> DeviceRate | None:
    """The device clock's rate: the device times of the ``EVENT ZEROED`` of two ``ZERO``
    requests ``probe_s`` host s apart, each between its request's sending and its arrival
    (None when an event was lost; the device is stopped, and each episode's own ``ZERO``
    sets the angle's zero again)."""
    marks = []
    for k in range(2):
        if k:
            link.drain(probe_s)
        sent = time.time_ns()
        link.request("ZERO")
        ev = [(t_ns, msg.t_us) for t_ns, _line, msg in link.take_pending()
              if isinstance(msg, P.Event) and msg.name == "ZEROED"]
        if not ev:
            return None
        marks.append((sent, *ev[-1]))
    (s0, a0, d0), (s1, a1, d1) = marks
    dev_s = ((d1 - d0) % U_WRAP) * 1e-6
    shortest, longest = (s1 - a0) * 1e-9, (a1 - s0) * 1e-9
    if shortest <= 0 or dev_s <= 0:
        return None
    mid = 0.5 * ((s1 + a1) - (s0 + a0)) * 1e-9
    return DeviceRate(dev_s / mid, dev_s / longest, dev_s / shortest)


@dataclass
class _Tally:
    frames: int = 0
    skipped: int = 0
    dropped: int = 0
    commands: int = 0
    incomplete: int = 0
    stop_commands: int = 0
    device_errors: int = 0
    watchdog_events: int = 0
    latency: list = field(default_factory=list)


class LineLostError(S2RError):
    """The line was lost before an episode could start (``deploy`` exits 4)."""

    exit_code = 4


class _DeviceReset(Exception):
    """A ``HELLO`` banner mid-episode: the device restarted."""


class Link:
    """The serial line: pyserial underneath, ``s2r-serial/1`` lines on top.

    A command is sent again when its ``ACK`` has not come within ``ack_timeout`` s, up to
    ``attempts`` times in all; ``START`` is also acknowledged by a frame or an ``EVENT
    STARTED`` after it, and is never sent again once one has arrived. ``HELLO`` waits
    ``max(ack_timeout, timeout)`` per try: the device may be booting."""

    def __init__(self, port: str, *, baud: int, timeout: float, ack_timeout: float = 0.25, attempts: int = 4,
                 writer=None):
        import serial

        #: what a failed read or write raises: pyserial's flush (tcdrain) on a pty whose other end
        #: closed raises termios.error, which is no OSError
        self._serial_error: tuple = (serial.SerialException, OSError)
        try:
            import termios

            self._serial_error += (termios.error,)
        except ImportError:  # not POSIX
            pass
        try:
            self.ser = serial.serial_for_url(port, baudrate=baud, timeout=0.01, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise S2RError(f"--port {port}: cannot open the serial port ({' '.join(str(exc).split())})") from None
        self.port = port
        self.timeout = timeout
        self.ack_timeout = ack_timeout
        self.attempts = attempts
        self.reader = P.LineReader(direction="device")
        self.writer = writer  # LogWriter for /cartpole/raw, or None
        self.seq = 0
        self._pending: list = []  # (t_received_ns, line, message)
        self.closed = False
        self.started = False  # START sent and not yet stopped
        self.hello_line = b""  # the raw line of the last valid HELLO
        self.clock = LogClock()  # host instants -> log times (run_episodes sets the device's rate)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.ser.close()
            except Exception:  # noqa: BLE001 - closing a failed port
                pass

    def send(self, type_: str, *args: int) -> int:
        """Write a command; its ``seq``."""
        if self.closed:
            raise SerialLoss(f"writing {type_}: the port is closed")
        self.seq = (self.seq + 1) % U_WRAP
        line = P.encode_command(type_, self.seq, *args)
        try:
            self.ser.write(line)
            self.ser.flush()
        except self._serial_error as exc:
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
            except self._serial_error + (TypeError,) as exc:
                raise SerialLoss(f"reading: {exc}") from None
            if data:
                now = time.time_ns()
                for line, msg in self.reader.feed(data):
                    if self.writer is not None:
                        self.writer.raw(self.clock(now), line.decode("latin-1"))
                    out.append((now, line, msg))
            if out or time.monotonic() >= end:
                return out

    def drain(self, seconds: float) -> None:
        """Read (and log, stamped as they arrive) the lines of the next ``seconds`` s; their
        messages are dropped (a pause between episodes: no frame of it is acted on)."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.poll(min(left, 0.05))
        self._pending = []

    def request(self, type_: str, *args: int, expect: str | None = None) -> object:
        """Send a command and wait for its ``ACK`` (with ``expect="HELLO"``, the banner too);
        a reply lost on a noisy line is asked for again (see the class docstring). Other
        messages are kept for the loop."""
        got = None
        bad_hello = None
        # the banner may wait for a device that boots when its port is opened (an Uno resets)
        wait = max(self.ack_timeout, self.timeout) if expect == "HELLO" else self.ack_timeout
        for _ in range(self.attempts):
            seq = self.send(type_, *args)
            end = time.monotonic() + wait
            while time.monotonic() < end:
                for item in self.poll(0.02):
                    _t, line, msg = item
                    if isinstance(msg, P.Err) and msg.seq == seq:
                        raise S2RError(f"--port {self.port}: the device refused {type_} ({msg.code})")
                    if expect == "HELLO" and isinstance(msg, P.Hello):
                        got = msg
                        self.hello_line = line
                    elif isinstance(msg, P.Ack) and msg.seq == seq and (expect is None or got is not None):
                        return got if got is not None else msg
                    elif type_ == "START" and (isinstance(msg, P.Frame) or (
                            isinstance(msg, P.Event) and msg.name == "STARTED")):
                        # the device has started: its ACK was lost, and a second START would restart it
                        if isinstance(msg, P.Frame):
                            self._pending.append(item)
                        return msg
                    elif isinstance(msg, P.ProtocolError):
                        if (expect == "HELLO" and line.startswith(b"HELLO,")
                                and msg.reason not in ("no_checksum", "checksum", "too_long")):
                            bad_hello = (line, msg)
                    elif not isinstance(msg, P.Ack):
                        self._pending.append(item)
            if got is None and bad_hello is not None:
                line, msg = bad_hello
                raise S2RError(f"--port {self.port}: the device replied {line.decode('latin-1')!r} to HELLO, which is "
                               f"not a valid s2r-serial/{P.VERSION} banner ({msg})")
            if got is not None and expect == "HELLO":
                return got  # the banner came; its ACK was lost
        raise SerialLoss(f"no reply to {type_} in {self.attempts} tries of {wait:g} s")

    def take_pending(self) -> list:
        out, self._pending = self._pending, []
        return out


def open_link(config: RuntimeConfig) -> Link:
    """The port of ``config``, open (an ``S2RError`` naming it if it cannot be)."""
    return Link(config.port, baud=config.baud, timeout=config.timeout, ack_timeout=config.ack_timeout,
                attempts=config.ack_attempts)


def check_hello(hello: P.Hello, line: bytes, *, port: str) -> dict:
    """The ``device`` metadata of a ``HELLO``; an ``S2RError`` for a major version this host
    does not speak. Minor revisions of the major version (the optional 5th field) only add
    message types, trailing fields, flag bits and event names, which this host ignores."""
    if hello.protocol != P.VERSION:
        raise S2RError(f"--port {port}: the device speaks s2r-serial/{hello.protocol} "
                       f"({line.decode('latin-1')!r}); this host speaks s2r-serial/{P.VERSION} and its minor "
                       f"revisions, and a different major version is not compatible")
    return {**hello._asdict(), "minor": P.hello_minor(line)}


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
                 rig: dict, balance: bool, stream=sys.stderr, link: Link | None = None,
                 theta_zero: float = 0.0) -> RuntimeResult:
    """Run ``config.episodes`` episodes on the device: ``controller_factory()`` returns a
    ``(t, x, theta) -> u`` for each. ``kind``: the episodes' start reason (``balance``,
    ``swing``, ...). ``balance``: stop at the angle limit. ``link``: the port, already open
    (default: open ``config.port``). ``theta_zero``: the angle the device's 0 stands for.

    A line lost before the first episode raises ``LineLostError`` and leaves no log; a
    device of another major protocol version an ``S2RError``."""
    from s2r_sysid import interrupt
    from s2r_sysid.logio.writer import LogWriter
    from s2r_sysid.outputs import check_output_file

    check_output_file(config.log, option="--log", force=config.force, force_flag="--force", keep_existing=True)
    wall0 = time.perf_counter()
    period_ms = int(round(control_period * 1000))
    if not (5 <= period_ms <= 1000) or abs(period_ms / 1000 - control_period) > 1e-6:
        raise S2RError(f"control period {control_period:g} s: the protocol's frame period is whole ms in [5, 1000]")
    half = rig.get("track_half_length_m", rig.get("policy_track_half_length_m", 0.3))
    limit = config.track_limit if config.track_limit is not None else 0.95 * float(half)
    if link is None:
        link = open_link(config)  # before the log exists: a port that cannot be opened leaves nothing
    tally = _Tally()
    episodes: list[EpisodeResult] = []
    interrupted = False
    error = ""
    failure: BaseException | None = None
    try:
        writer = LogWriter(config.log, rig={**rig, "control_period_s": control_period, "source": "s2r-sysid deploy"})
    except BaseException:
        link.close()
        raise
    link.writer = writer
    try:
        hello = link.request("HELLO", expect="HELLO")
        writer.metadata("device", check_hello(hello, link.hello_line, port=config.port))
        link.request("WATCHDOG", int(config.watchdog_ms))
        link.request("DEADBAND", int(round(config.deadband * P.U_SCALE)))
        link.request("PERIOD", period_ms)
        rate = device_rate(link)
        link.clock = LogClock(rate, device=config.clock == "device")
        if link.clock.device:
            writer.metadata("clock", {"device_s_per_host_s": f"{link.clock.rate:.4g}",
                                      "log_time": "the device clock (frames at their t_us)"})
            if stream is not None:
                print(f"deploy: the device's clock runs {link.clock.rate:.3g} times the host's: the log follows the "
                      "device clock", file=stream, flush=True)
        if stream is not None:
            print(f"deploy: {hello.device} {hello.firmware} ({hello.mode}) on {config.port}, {period_ms} ms frames",
                  file=stream, flush=True)
        for k in range(config.episodes):
            if k and config.reset_s > 0:
                link.drain(config.reset_s)
            episodes.append(_episode(link, writer, controller_factory(), tally, config=config, limit=limit,
                                     kind=kind, balance=balance, stream=stream, theta_zero=theta_zero,
                                     control_period=control_period))
            if episodes[-1].reason in ("interrupted", "runner_error") + LINE_LOST:
                interrupted = episodes[-1].reason == "interrupted"
                break
    except KeyboardInterrupt:
        interrupted = True
    except SerialLoss as exc:
        error = f"serial line lost: {exc}"
        if stream is not None and episodes:
            print(f"deploy: {error}", file=stream, flush=True)
    except S2RError as exc:
        failure = exc
    finally:
        _stop_motor(link, writer=writer, tally=tally)
        link.close()
        bad = link.reader.counts
        counts = Counts(tally.frames, tally.skipped, tally.dropped, sum(bad.values()), dict(bad), tally.commands,
                        tally.device_errors, tally.watchdog_events, tally.incomplete, tally.stop_commands)
        writer.metadata("deploy", {**counts._asdict(), "bad_by_reason": ",".join(f"{k}={v}" for k, v in bad.items()),
                                   "interrupted": interrupted, "error": error or str(failure or "")})
        if episodes or writer.counts.get("/cartpole/episode"):
            path = writer.close()
        else:  # nothing happened on the rig: leave no log to block the retry
            Path(writer.abort()).unlink(missing_ok=True)
            path = None
    result = RuntimeResult(path, tuple(episodes), counts, tuple(tally.latency), time.perf_counter() - wall0,
                           interrupted, error, config.episodes)
    if interrupted or interrupt.requested():
        if stream is not None:
            print(result.summary(), file=stream, flush=True)
        raise KeyboardInterrupt
    if path is None:
        if failure is not None:
            raise S2RError(f"{failure}; no log written") from None
        raise LineLostError(f"--port {config.port}: {error}; no episode ran and no log was written")
    if failure is not None:
        raise failure
    return result


def _stop_motor(link: Link, *, writer=None, tally: _Tally | None = None) -> None:
    """``U 0`` then ``STOP`` if the device was started, each tried whatever became of the
    other, as long as a write can succeed (a device that went silent may still read); the
    ``U 0`` is logged. ``STOP`` is sent again until acknowledged (``Link.request``), but a
    device that does not answer is not waited for beyond that: its watchdog stops the motor."""
    if link.closed or not link.started:
        return
    link.started = False
    try:
        link.send("U", 0)
    except SerialLoss:
        pass
    else:
        if tally is not None:
            tally.stop_commands += 1
        if writer is not None:
            writer.command(link.clock(), 0.0, stop=1)
    try:
        link.request("STOP")
    except (SerialLoss, S2RError):
        pass


#: A device frame interval may differ from the period asked for (``PERIOD``) by this
#: fraction: wider than ``deploy.evaluate.PERIOD_TOLERANCE`` (a nominal period) because one
#: interval of a jittery rig is checked (the slow preset's are 300 +- 100 ms), narrow enough
#: to tell a device that did not take the period (20 ms asked, 300 ms streamed).
DEVICE_PERIOD_TOLERANCE = 0.5


def check_device_period(first: tuple[float, int], second: tuple[float, int], control_period: float, *,
                        port: str) -> float:
    """The device's frame interval (s) from two frames ``(t s, seq)`` (lost frames between
    them counted); a one-line ``S2RError`` when it is not the ``control_period`` the policy
    runs at (within ``DEVICE_PERIOD_TOLERANCE``)."""
    frames = (second[1] - first[1]) % U_WRAP or 1
    interval = (second[0] - first[0]) / frames
    if not abs(interval - control_period) <= DEVICE_PERIOD_TOLERANCE * control_period:
        raise S2RError(f"--port {port}: the device sends frames {interval * 1e3:.0f} ms apart, but the control "
                       f"period is {control_period * 1e3:g} ms (PERIOD was asked and acknowledged); the motor was "
                       "not driven")
    return interval


def _episode(link: Link, writer, controller, tally: _Tally, *, config: RuntimeConfig, limit: float, kind: str,
             balance: bool, stream, theta_zero: float = 0.0, control_period: float | None = None) -> EpisodeResult:
    # no command before the device's frame period is checked on its first two frames
    period_checked = control_period is None
    first = None  # (t, seq) of the episode's first frame
    link.take_pending()  # nothing read before this episode's ZERO is of it
    link.request("ZERO")  # the pole is held still now (upright, or hanging for record): the angle's zero
    zero_us = None
    log_clock = link.clock
    zero_log = None  # the log time of ZEROED (device clock: the episode's frames count from it)
    for t_ns, _line, msg in link.take_pending():
        if isinstance(msg, P.Event) and msg.name == "ZEROED":
            zero_us = msg.t_us
            zero_log = log_clock(t_ns)
            log_clock.follow(t_ns, zero_log)
    clock = _Clock(zero_us)  # t: device s since ZERO (since the first frame if its event was lost)
    convert = RawConverter(theta_zero=theta_zero)
    link.started = True  # from here on a stop sends U 0 and STOP, even if START's ACK is lost
    link.request("START")  # ... and released
    # on the device clock the episode starts at ZERO, the origin of its frames' t
    t_start_ns = zero_log if log_clock.device and zero_log is not None else log_clock()
    writer.start_episode(t_start_ns, kind)
    if zero_log is None:
        zero_log = t_start_ns
    last_usable = time.monotonic()
    last_seq = None
    offset_ns = None
    span = None  # host-clock log: ((host ns, device s) of the first frame, of the last)
    t = 0.0
    frames = 0
    sent = 0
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
                elif isinstance(msg, P.Hello):
                    raise _DeviceReset()
                elif isinstance(msg, P.Event) and msg.name == "WATCHDOG":
                    tally.watchdog_events += 1
            acted = False
            for i, (t_ns, f) in enumerate(frames_now):
                if f.flag("watchdog"):  # the motor is off: the policy is no longer in control
                    reason = "watchdog"
                    if stream is not None:
                        print("deploy: the device's watchdog stopped the motor (no U reached it in time)",
                              file=stream, flush=True)
                    return EpisodeResult(reason, t, frames)
                if last_seq is not None:
                    tally.dropped += (f.seq - last_seq - 1) % U_WRAP
                last_seq = f.seq
                t = clock(f.t_us)
                if log_clock.device:  # the log follows the device clock: the frame at its t_us
                    t_log = zero_log + int(round(t * 1e9))
                    log_clock.follow(t_ns, t_log)
                    published = t_log
                else:
                    # the device clock on the host's epoch: the smallest delay seen so far, so that
                    # no frame is stamped as sampled after it was received
                    t_log = t_ns
                    span = ((t_ns, t), (t_ns, t)) if span is None else (span[0], (t_ns, t))
                    off = t_ns - int(round(t * 1e9))
                    offset_ns = off if offset_ns is None else min(offset_ns, off)
                    published = offset_ns + int(round(t * 1e9))
                state = convert(f, t)
                tally.frames += 1
                frames += 1
                if state is None:
                    tally.incomplete += 1  # no position or angle: in /cartpole/raw only
                    continue
                last_usable = time.monotonic()
                x, theta = state
                writer.measurement(t_log, x, theta, publish_time_ns=published, **_frame_fields(f))
                if i < len(frames_now) - 1:
                    tally.skipped += 1  # a newer frame is waiting: act on that one
                    continue
                acted = True
                if abs(x) >= limit:
                    reason = "track_limit" if sent else "no_command"
                    return EpisodeResult(reason, t, frames)
                if balance and abs(theta) > config.angle_limit:
                    reason = "fall" if sent else "no_command"
                    return EpisodeResult(reason, t, frames)
                if t >= config.duration:
                    return EpisodeResult(reason, t, frames)
                if not period_checked:  # the first frame gets U 0 (it feeds the watchdog, drives nothing)
                    if first is None:
                        first = (t, f.seq)
                        link.send("U", 0)
                        done_ns = time.time_ns()
                        tally.commands += 1
                        tally.latency.append((done_ns - t_ns) * 1e-9)
                        writer.command(log_clock(done_ns), 0.0, latency_s=(done_ns - t_ns) * 1e-9, period_check=1)
                        continue
                    reason = "period_mismatch"
                    check_device_period(first, (t, f.seq), control_period, port=config.port)
                    reason, period_checked = "end_of_run", True
                try:
                    u = float(controller(t, x, theta))
                    if not math.isfinite(u):
                        raise ValueError(f"u = {u!r} is not finite")
                except Exception as exc:  # noqa: BLE001 - the runner's fault: stop safely, say why
                    reason = "runner_error"
                    if stream is not None:
                        print(f"deploy: the runner raised {type(exc).__name__}: {exc}", file=stream, flush=True)
                    return EpisodeResult(reason, t, frames)
                q = int(round(max(-1.0, min(1.0, u)) * P.U_SCALE))
                link.send("U", q)
                done_ns = time.time_ns()
                tally.commands += 1
                sent += 1
                tally.latency.append((done_ns - t_ns) * 1e-9)
                writer.command(log_clock(done_ns), q / P.U_SCALE, latency_s=(done_ns - t_ns) * 1e-9)  # as sent
            if not acted and time.monotonic() - last_usable > config.timeout:
                raise SerialLoss(f"no frame with a position and an angle for {config.timeout:g} s")
    except SerialLoss as exc:
        reason = "serial_loss"
        if stream is not None:
            print(f"deploy: serial line lost: {exc}", file=stream, flush=True)
        return EpisodeResult(reason, t, frames)
    except _DeviceReset:
        reason = "device_reset"
        if stream is not None:
            print("deploy: the device restarted mid-episode (HELLO banner)", file=stream, flush=True)
        return EpisodeResult(reason, t, frames)
    except KeyboardInterrupt:
        reason = "interrupted"
        return EpisodeResult(reason, t, frames)
    finally:
        _stop_motor(link, writer=writer, tally=tally)
        writer.end_episode(log_clock(), reason)
        _check_drift(span, stream=stream)


def _check_drift(span, *, stream) -> float | None:
    """An episode logged on the host's clock: the device clock's rate over its frames (device s
    per host s between its first and last frame's arrival), and a warning when it is off real
    time by more than ``REALTIME_TOLERANCE`` over ``DRIFT_CHECK_S`` or more (None: too short)."""
    if span is None:
        return None
    (h0, d0), (h1, d1) = span
    host_s = (h1 - h0) * 1e-9
    if host_s < DRIFT_CHECK_S:
        return None
    rate = (d1 - d0) / host_s
    if abs(rate - 1.0) > REALTIME_TOLERANCE and stream is not None:
        print(f"deploy: warning: the device clock ran {rate:.3g} times the host's in this episode, but the log is "
              "on the host's clock (the rate probe found the device in real time): its times are not the "
              "physics'; for a simulated or emulated device use --clock device", file=stream, flush=True)
    return rate


__all__ = ["DRIFT_CHECK_S", "END_REASONS", "EXIT_CODES", "LOG_CLOCKS", "RATE_PROBE_S", "REALTIME_TOLERANCE",
           "RECORD_ZERO", "ZERO_ANGLES", "Counts", "DeviceRate", "EpisodeResult", "Link", "LineLostError", "LogClock", "RawConverter", "RuntimeConfig",
           "RuntimeResult", "check_hello", "device_rate", "open_link", "run_deploy", "run_episodes", "run_record"]


def run_deploy(config: RuntimeConfig, *, stream=sys.stderr) -> RuntimeResult:
    """``s2r-sysid deploy``: the policy's runner drives the device (see the module docstring).
    The log path and the port are checked before the policy is loaded."""
    from s2r_sysid.deploy.runner import load_policy, policy_track_half_length
    from s2r_sysid.outputs import check_output_file

    check_output_file(config.log, option="--log", force=config.force, force_flag="--force", keep_existing=True)
    link = open_link(config)
    try:
        runner = load_policy(config.policy, control_period=config.period)
        if config.period is not None and abs(config.period - runner.control_period) > 1e-9:
            raise S2RError(f"--period {config.period:g}: the policy {config.policy} was trained for "
                           f"{runner.control_period:g} s frames (--period is for lqr: policies)")
        track = policy_track_half_length(config.policy)
    except BaseException:
        link.close()
        raise

    def factory():
        runner.reset()
        return runner.act

    from s2r_sysid.logio.contract import PROGRAM_RIG_LABELS

    rig = {"rig": PROGRAM_RIG_LABELS[0], "policy": str(config.policy)}
    if config.track_half_length is not None:  # measured by the user
        rig["track_half_length_m"] = float(config.track_half_length)
    if track is not None:  # what the policy was made for: not a measurement of this rig
        rig["policy_track_half_length_m"] = float(track)
    return run_episodes(config, factory, control_period=runner.control_period, kind="balance", rig=rig,
                        balance=True, stream=stream, link=link)


def run_record(config: RuntimeConfig, *, stream=sys.stderr) -> RuntimeResult:
    """``s2r-sysid record``: an excitation of ``rig run`` (swing, step, chirp) drives the
    device, for system identification; velocities are differenced from the frames.

    The pole is taken to be still at ``ZERO`` the way ``config.zero`` says (default
    ``RECORD_ZERO``: hanging for every excitation), so that the log's theta is +-pi hanging.
    The track half length written to the log is the measured one (``--track-half-length``,
    or the fit's of ``--params``); without either, the excitation uses 0.3 m (or
    ``--track-limit`` / 0.95) and the log says nothing about the track."""
    from s2r_sysid.identify.model import identified_model, nominal_model
    from s2r_sysid.outputs import check_output_file
    from s2r_sysid.rig import experiments as X
    from s2r_sysid.rig.presets import RigPreset

    check_output_file(config.log, option="--log", force=config.force, force_flag="--force", keep_existing=True)
    measured = config.track_half_length
    if config.params:
        from s2r_sysid.identify.result import read_fit

        model = identified_model(config.params)
        if measured is None and read_fit(config.params).track_half_length is not None:
            measured = float(read_fit(config.params).track_half_length)
    else:
        model = nominal_model()
    period = config.period if config.period is not None else 0.02
    if measured is not None:
        track = measured
    else:
        track = config.track_limit / 0.95 if config.track_limit is not None else 0.3
    zero = config.zero or RECORD_ZERO[config.experiment]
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

    from s2r_sysid.logio.contract import PROGRAM_RIG_LABELS

    rig = {"rig": PROGRAM_RIG_LABELS[1], "experiment": config.experiment, "zero": zero}
    if measured is not None:
        rig["track_half_length_m"] = float(measured)
    return run_episodes(config, factory, control_period=period, kind=config.experiment, rig=rig, balance=False,
                        stream=stream, theta_zero=ZERO_ANGLES[zero])
