"""``s2r-sysid rig serve``: the virtual rig as an ``s2r-serial/1`` device.

``VirtualDevice.serve(fd)`` speaks the protocol of ``docs/serial-protocol.md`` on a file
descriptor (a pseudo-terminal's master side, or a real serial port), so that the host
runtime can be tested end to end with real serial I/O. ``serve_in_thread(config)`` opens a
pty and serves it in a daemon thread; the returned ``ServeHandle.path`` is the slave device
(``/dev/pts/N``) to open with pyserial.

Time. The device has one clock, *simulated time*: ``speed`` simulated seconds pass per wall
second (``speed`` 1: real time). Everything the protocol times is simulated time: the
frame period (``PERIOD``, ms), the watchdog timeout (``WATCHDOG``, ms), the device clock
``t_us`` of frames and events (µs since ``serve`` began, wrapping at 2^32) and the
physics. Frames are therefore ``period / speed`` apart in wall time. Only
``disconnect_after`` and ``ServeStats.wall_s`` / ``motor_history`` are wall time.

The rig. Until ``START`` the device is stopped and the pole is *held* at the next start
state (a fresh balance start as ``rig run`` draws it: x within 10% of the track, theta
within 0.08 rad); the physics does not run. ``START`` starts the physics from that state
(the frame counter, ``cmd_seq`` and the sensor chain's drift start from 0), streams frames
and enables the motor at u = 0; ``STOP`` turns the motor off, stops the frames and holds a
new start state. ``ZERO`` sets the angle's zero: while stopped, the operator is taken to
hold the pole upright, so the zero is the true vertical (the released start state then
shows its true small angle); while started, the zero is the angle of the last frame
(within one period of "now"). A ``U`` is applied at once, between frames, after deadband compensation
(``motor_u``, ``motor_history``); a frame's ``u`` echoes the last ``U`` command's value
(0 when stopped or after the watchdog).

Frames show the preset's sensor chain (``rig run``'s ``_sense``): ``sonar_gyro`` presets
send the corrupted ranges (whole mm) and gyro, and x = (range_neg - range_pos) / 2;
``encoders`` presets send the chain's x and theta, ranges computed from the measured x and
a gyro differenced from the measured theta per frame. ax, ay, az are ``0,0,9810`` (an IMU
at rest). Flag ``1`` is set when range_neg + range_pos differs from the calibrated span by
more than 20 mm (a spike), ``10`` after the watchdog, ``20`` in self-test, ``40`` while the
motor is enabled.

Line faults (``noise``, ``drop``) come from their own seeded streams, one draw per line
sent (or per frame), so one seed and one sequence of lines give the same bytes.

A peer hang-up ends ``serve``. On a pty, the device waits for the first peer to open the
slave and sends its ``HELLO`` banner ``BOOT_S`` (0.1 s) later (an Arduino Uno resets when
its port is opened); a hang-up after that (``EIO`` on the master) ends ``serve`` cleanly.

Departures from ``docs/serial-protocol.md``: the default frame period is the preset's
(its clock period in whole ms, clamped to [5, 1000]; the document says 20 ms), and the
preset's frame jitter (as a fraction of its period) is applied around whatever period is
set. ``START`` resets ``cmd_seq`` to 0 (the firmware keeps it; the document lets a host rely on
neither). The line has no baud-rate limit: at 5 ms periods a frame stream (~60 bytes a frame,
about 12 kB/s) is more than 115200 baud 8N1 (11.5 kB/s) would carry.
"""

from __future__ import annotations

import errno
import math
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass, field
from typing import NamedTuple

import numpy as np

from s2r_sysid.protocol import (
    FLAGS,
    REALTIME_TOLERANCE,
    U32,
    Frame,
    LineReader,
    ProtocolError,
    encode,
    encode_frame,
    split_line,
)
from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.errors import S2RError, check_range
from s2r_sysid.rig.engine import ENGINES, command_map, make_engine
from s2r_sysid.rig.presets import get_preset, resolve_truth
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY
from s2r_sysid.sim.rollout import measure_hooks

try:
    from s2r_sysid import __version__ as FIRMWARE
except ImportError:  # pragma: no cover
    FIRMWARE = "0.1.0"

BAUD = 115200
DEFAULT_WATCHDOG_MS = 500
#: Longest wait in one select() (wall s): how soon ``stop`` is noticed.
POLL_S = 0.05
#: While no peer has opened the pty yet: how often to look (wall s).
PEER_POLL_S = 0.01
#: From the peer opening the pty to the banner (wall s): the device "boots" (pyserial
#: flushes its input while it opens the port; a banner sent before would be lost).
BOOT_S = 0.1
#: Bytes kept for a peer that does not read (older output beyond this is discarded, as a
#: USB-serial adapter's buffer overflows).
MAX_PENDING = 1 << 18
#: Ranges of the frame fields (protocol units), for clamping.
_RANGE_MM = (0, 10000)
_GYRO = (-100000, 100000)
_X_UM = (-10_000_000, 10_000_000)
_THETA_URAD = (-1_000_000_000, 1_000_000_000)
_SPAN_TOLERANCE_MM = 20


@dataclass(frozen=True)
class ServeConfig:
    """Options of ``s2r-sysid rig serve`` (times in s, rates as probabilities).

    ``noise``: per line sent, the probability of corrupting it (garbage bytes inserted, or
    a character changed so the checksum fails); with probability ``noise / 10`` per line a
    burst of random bytes (its own invalid line) comes before it. ``drop``: per frame, the
    probability of not sending it (``seq`` still advances). ``disconnect_after``: wall s
    after the first ``START`` at which the device closes the line. ``speed``: simulated s
    per wall s. ``port``: serve on an existing serial device instead of a new pty.
    ``engine``: the physics engine (``mujoco`` or ``analytic``). ``overrides``: ``--set``
    parameter values of the truth (``presets.resolve_truth``: a parameter of an effect the
    preset has off switches it on)."""

    preset: str
    _: KW_ONLY
    seed: int = 0
    noise: float = 0.0
    drop: float = 0.0
    disconnect_after: float | None = None
    speed: float = 1.0
    port: str | None = None
    engine: str = "mujoco"
    overrides: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "overrides", dict(self.overrides))
        resolve_truth(get_preset(self.preset), overrides=self.overrides)  # unknown names, bounds: one line
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise S2RError(f"--seed {self.seed!r}: must be an integer >= 0")
        check_range("--noise", self.noise, low=0.0, high=1.0)
        check_range("--drop", self.drop, low=0.0, high=1.0)
        check_range("--speed", self.speed, low=0.0, high=100.0, low_open=True)
        if self.speed != 1 and abs(float(self.speed) - 1.0) <= REALTIME_TOLERANCE:
            raise S2RError(f"--speed {self.speed!r}: within {REALTIME_TOLERANCE:.0%} of real time a host cannot tell "
                           "it from 1 (its logs would be that far off); use 1, or a speed further from it")
        if self.disconnect_after is not None:
            check_range("--disconnect-after", self.disconnect_after, low=0.0, low_open=True, unit="s")
            if not math.isfinite(float(self.disconnect_after)):
                raise S2RError(f"--disconnect-after {self.disconnect_after!r}: must be a finite number of s > 0")
        if self.port is not None and (not isinstance(self.port, str) or not self.port):
            raise S2RError(f"--port {self.port!r}: must be a serial device path")
        if self.engine not in ENGINES:
            raise S2RError(f"--engine {self.engine!r}: unknown engine; known: {', '.join(ENGINES)}")


class ServeStats(NamedTuple):
    """What one ``serve`` did. ``commands``: valid command lines received;
    ``commands_refused``: ``ERR`` replies (invalid lines and refused commands);
    ``lines_corrupted``: lines sent corrupted by ``noise`` (bursts not included);
    ``ended``: ``stop``, ``hangup`` or ``disconnect``."""

    frames_sent: int
    frames_dropped: int
    lines_corrupted: int
    commands: int
    commands_refused: int
    watchdog_fired: int
    wall_s: float
    lines_sent: int = 0
    bursts: int = 0
    bytes_sent: int = 0
    bytes_discarded: int = 0
    invalid_lines: int = 0
    ended: str = ""

    def summary(self) -> str:
        return (f"{self.frames_sent} frames sent, {self.frames_dropped} dropped, {self.lines_corrupted} lines "
                f"corrupted, {self.bursts} bursts, {self.commands} commands ({self.commands_refused} refused, "
                f"{self.invalid_lines} invalid lines), watchdog fired {self.watchdog_fired}x; "
                f"ended by {self.ended or '?'} after {self.wall_s:.2f} s")


class _Hangup(Exception):
    """The peer closed the line."""


def _clamp_int(v: float | None, lo_hi: tuple[int, int]) -> int | None:
    if v is None or not math.isfinite(v):
        return None
    return int(min(max(round(v), lo_hi[0]), lo_hi[1]))


class VirtualDevice:
    """A preset rig behind an ``s2r-serial/1`` line (see the module docstring)."""

    def __init__(self, config: ServeConfig):
        if not isinstance(config, ServeConfig):
            raise S2RError(f"VirtualDevice needs a ServeConfig, not {type(config).__name__}")
        self.config = config
        self.preset = p = get_preset(config.preset)
        cat = builtin_catalogue()
        self.truth, self.active = resolve_truth(p, overrides=config.overrides, catalogue=cat)
        self.effects = cat.active(self.active)
        self.hooks = measure_hooks(self.effects)  # sensor effects on the true x, theta
        self.engine = make_engine(config.engine, self.truth, self.active, track_half_length=p.track_half_length,
                                  catalogue=cat)
        self.chain = p.sensor_chain(self.truth, self.active)
        self.h = float(p.track_half_length)
        self.range_offset = float(p.cart_range_offset)
        self.span_mm = round(2.0 * (self.h + self.range_offset) * 1000.0)
        self.default_period_ms = int(min(max(round(p.clock.period * 1000.0), 5), 1000))
        self.jitter_frac = float(p.clock.jitter) / float(p.clock.period)
        self.name = f"virtual-{p.name}"
        self.motor_u = 0.0
        self.motor_history: list[tuple[float, float]] = []
        self.stats: ServeStats | None = None
        self.fd_closed = False

    # -- state -------------------------------------------------------------------------------

    def _begin(self) -> None:
        seeds = np.random.SeedSequence(self.config.seed).spawn(5)
        self._rng_init, rng_sensor, self._rng_clock, self._rng_noise, self._rng_drop = (
            np.random.default_rng(s) for s in seeds)
        self._sensor = self.chain.stream(rng_sensor)
        self._wall0 = time.monotonic()
        self._started = False
        self._selftest = False
        self._period_ms = self.default_period_ms
        self._watchdog_ms = DEFAULT_WATCHDOG_MS
        self._deadband = 0
        self._u_cmd = 0  # 1/1000, the last U's value
        self._cmd_seq = 0
        self._seq = 0
        self._zero = 0.0  # rad subtracted from the measured theta
        self._held = self._draw_start()
        self._t_start = 0.0  # simulated s of the last START
        self._next_frame = math.inf
        self._last_feed = 0.0
        self._wd_fired = False
        self._last_theta: float | None = None  # measured theta (continuous) of the last frame
        self._prev_frame: tuple[float, float] | None = None  # (t episode, theta measured) for encoders gyro
        self._hist: deque = deque(maxlen=64)
        self._first_start_wall: float | None = None
        self._out = bytearray()
        self._counts = dict(frames_sent=0, frames_dropped=0, lines_corrupted=0, commands=0, commands_refused=0,
                            watchdog_fired=0, lines_sent=0, bursts=0, bytes_sent=0, bytes_discarded=0,
                            invalid_lines=0)
        self.motor_u = 0.0
        self.motor_history = [(0.0, 0.0)]

    def _draw_start(self) -> tuple[float, float, float, float]:
        """A fresh balance start, as ``_Episode._initial("balance")``: (x, theta, x_dot, theta_dot)."""
        r = self._rng_init
        return (float(r.uniform(-0.1, 0.1)) * self.h, float(r.uniform(-0.08, 0.08)), 0.0,
                float(r.normal(0.0, 0.05)))

    def _wall(self) -> float:
        return time.monotonic() - self._wall0

    def _sim(self) -> float:
        return self._wall() * float(self.config.speed)

    @staticmethod
    def _us(t_sim: float) -> int:
        return int(round(t_sim * 1e6)) % (1 << 32)

    # -- output ------------------------------------------------------------------------------

    def _send(self, line: bytes) -> None:
        c = self._counts
        noise = float(self.config.noise)
        if noise > 0:
            r = self._rng_noise
            corrupt = r.random() < noise
            burst = r.random() < noise / 10.0
            if burst:
                n = int(r.integers(4, 40))
                junk = r.integers(0, 256, size=n).astype(np.uint8)
                junk[junk == 0x0A] = 0x0B
                self._queue(junk.tobytes() + b"\n")
                c["bursts"] += 1
            if corrupt:
                line = self._corrupt(line, r)
                c["lines_corrupted"] += 1
        c["lines_sent"] += 1
        self._queue(line)

    @staticmethod
    def _corrupt(line: bytes, r: np.random.Generator) -> bytes:
        """``line`` (with its ``\\n``) made invalid: garbage inserted, or one character
        before the ``*`` changed (CRC-8 catches every single-byte change)."""
        body = bytearray(line[:-1])
        star = body.rfind(b"*")
        if r.random() < 0.5:
            n = int(r.integers(1, 6))
            junk = r.integers(0, 256, size=n).astype(np.uint8)
            junk[junk == 0x0A] = 0x0B
            pos = int(r.integers(0, len(body) + 1))
            body[pos:pos] = junk.tobytes()
        else:
            pos = int(r.integers(0, max(star, 1)))
            old = body[pos]
            new = int(r.integers(0x20, 0x7E))
            body[pos] = new if new != old else (0x7E if old != 0x7E else 0x21)
        try:  # still a valid line by chance (1 in 256 for inserted bytes): break its checksum
            split_line(bytes(body))
        except ProtocolError:
            pass
        else:
            body[-1] = ord("0") if body[-1] != ord("0") else ord("1")
        return bytes(body) + b"\n"

    def _queue(self, data: bytes) -> None:
        self._out += data
        over = len(self._out) - MAX_PENDING
        if over > 0:
            del self._out[:over]
            self._counts["bytes_discarded"] += over

    def _flush(self, fd: int) -> None:
        while self._out:
            try:
                n = os.write(fd, self._out)
            except BlockingIOError:
                return
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EPIPE, errno.ENXIO, errno.EBADF):
                    raise _Hangup() from None
                raise
            if n <= 0:
                return
            self._counts["bytes_sent"] += n
            del self._out[:n]

    def _hello(self) -> None:
        self._send(encode("HELLO", 1, self.name, FIRMWARE, "selftest" if self._selftest else "run"))

    def _event(self, t_sim: float, name: str) -> None:
        self._send(encode("EVENT", self._us(t_sim), name))

    def _err(self, seq: int | None, code: str) -> None:
        self._counts["commands_refused"] += 1
        self._send(encode("ERR", seq, code))

    # -- the motor and the physics -------------------------------------------------------------

    def _motor_enabled(self) -> bool:
        return self._started and not self._wd_fired

    def _apply_motor(self) -> None:
        """Send the command the motor should have now to the engine (``motor_u``)."""
        u = 0.0
        if self._motor_enabled() and not self._selftest and self._u_cmd != 0:
            d = self._deadband
            a = abs(self._u_cmd)
            u = math.copysign(d + a * (1000 - d) / 1000.0, self._u_cmd) / 1000.0
        if self._started:
            self.engine.send(command_map(u, self.truth, self.effects))
        self._set_motor(u)

    def _set_motor(self, u: float) -> None:
        if u != self.motor_u:
            self.motor_u = u
            self.motor_history.append((self._wall(), u))

    def _step_to(self, t_sim: float) -> None:
        """Advance the physics to simulated time ``t_sim`` (whole engine steps)."""
        if not self._started:
            return
        eng = self.engine
        target = t_sim - self._t_start
        dt = eng.dt
        while eng.time + dt <= target + 1e-9:
            eng.step()
            self._clamp()
            self._hist.append((eng.time, *eng.state()))

    def _clamp(self) -> None:
        """The cart stays at the end stop (MuJoCo's slide range does this; the analytic
        model needs it)."""
        eng = self.engine
        s = getattr(eng, "s", None)
        if s is None or abs(s[0]) < self.h:
            return
        x, xd, th, thd = s
        side = math.copysign(1.0, x)
        eng.s = (side * self.h, 0.0 if xd * side > 0 else xd, th, thd)

    def _state_at(self, t_ep: float) -> tuple[float, float, float]:
        """(x, theta, theta_dot) the sensors see at episode time ``t_ep`` (sensing latency)."""
        lat = float(self.preset.sensing_latency)
        _t, x, _xd, th, thd = self._hist[-1] if self._hist else (0.0, *self.engine.state())
        if lat <= 0 or len(self._hist) < 2:
            return x, th, thd
        want = t_ep - lat
        hist = self._hist
        if want <= hist[0][0]:
            _, x, _, th, thd = hist[0]
            return x, th, thd
        for (t0, x0, _, th0, w0), (t1, x1, _, th1, w1) in zip(list(hist)[:-1], list(hist)[1:]):
            if t0 <= want <= t1:
                a = (want - t0) / (t1 - t0) if t1 > t0 else 0.0
                return x0 + a * (x1 - x0), th0 + a * (th1 - th0), w0 + a * (w1 - w0)
        return x, th, thd

    # -- frames --------------------------------------------------------------------------------

    def _schedule(self, base: float) -> None:
        period = self._period_ms / 1000.0
        j = self.jitter_frac * period
        step = period + (float(self._rng_clock.uniform(-j, j)) if j > 0 else 0.0)
        self._next_frame = base + step

    def _frame(self, tf: float) -> None:
        """Sense and send (or drop) the frame of simulated time ``tf``."""
        t_ep = tf - self._t_start
        fields = self._selftest_fields(tf) if self._selftest else self._sensor_fields(t_ep)
        rn, rp, gyro, x_um, th_urad, az = fields
        flags = 0
        if rn is None:
            flags |= FLAGS["range_neg_missing"]
        if rp is None:
            flags |= FLAGS["range_pos_missing"]
        if rn is not None and rp is not None and abs(rn + rp - self.span_mm) > _SPAN_TOLERANCE_MM:
            flags |= FLAGS["disagree"]
        if self._wd_fired:
            flags |= FLAGS["watchdog"]
        if self._selftest:
            flags |= FLAGS["selftest"]
        if self._motor_enabled():
            flags |= FLAGS["motor_enabled"]
        u = self._u_cmd if self._motor_enabled() else 0
        frame = Frame(self._seq, self._us(tf), u, self._cmd_seq, rn, rp, gyro, 0, 0, az, x_um, th_urad, flags)
        self._seq = (self._seq + 1) % (1 << 32)
        drop = float(self.config.drop)
        if drop > 0 and self._rng_drop.random() < drop:
            self._counts["frames_dropped"] += 1
            return
        self._counts["frames_sent"] += 1
        self._send(encode_frame(frame))

    def _sensor_fields(self, t_ep: float):
        x, th, thd = self._state_at(t_ep)
        if self.hooks:
            x, th = (float(v) for v in analytic.measure(NUMPY, x, th, t_ep, self.truth, self.hooks))
        p = self.preset
        c = self.range_offset
        if p.sensing == "sonar_gyro":
            out = self._sensor.corrupt({"x": x, "theta": th, "range_neg": x + self.h + c,
                                        "range_pos": self.h + c - x,
                                        "gyro": thd + float(self.truth["gyro_bias"])}, t_ep)
            rn = _clamp_int(out["range_neg"] * 1000.0, _RANGE_MM)
            rp = _clamp_int(out["range_pos"] * 1000.0, _RANGE_MM)
            gyro = _clamp_int(out["gyro"] * 1000.0, _GYRO)
            thm = float(out["theta"])
        else:
            out = self._sensor.corrupt({"x": x, "theta": th}, t_ep)
            xm, thm = float(out["x"]), float(out["theta"])
            rn = _clamp_int((xm + self.h + c) * 1000.0, _RANGE_MM)
            rp = _clamp_int((self.h + c - xm) * 1000.0, _RANGE_MM)
            if self._prev_frame is None or t_ep <= self._prev_frame[0]:
                rate = 0.0
            else:
                rate = (thm - self._prev_frame[1]) / (t_ep - self._prev_frame[0])
            gyro = _clamp_int(rate * 1000.0, _GYRO)
        self._prev_frame = (t_ep, thm)
        self._last_theta = thm
        x_um = None if rn is None or rp is None else _clamp_int((rn - rp) * 500.0, _X_UM)
        th_urad = _clamp_int((thm - self._zero) * 1e6, _THETA_URAD)
        return rn, rp, gyro, x_um, th_urad, 9810

    def _selftest_theta(self, t: float) -> float:
        return 0.5 / (2 * math.pi) * (1.0 - math.cos(2 * math.pi * t))

    def _selftest_fields(self, t: float):
        """Synthetic values: x a 4 s triangle over +-100 mm, gyro a 1 Hz sine of 500
        mrad/s, theta its integral (``t``: simulated s since serve began)."""
        phase = (t % 4.0) / 4.0
        tri = 4.0 * phase - 1.0 if phase < 0.5 else 3.0 - 4.0 * phase
        x = 0.1 * tri
        c = self.range_offset
        rn = _clamp_int((x + self.h + c) * 1000.0, _RANGE_MM)
        rp = _clamp_int((self.h + c - x) * 1000.0, _RANGE_MM)
        gyro = _clamp_int(500.0 * math.sin(2 * math.pi * t), _GYRO)
        th = self._selftest_theta(t)
        x_um = _clamp_int((rn - rp) * 500.0, _X_UM)
        return rn, rp, gyro, x_um, _clamp_int((th - self._zero) * 1e6, _THETA_URAD), 9810

    def _advance(self, now: float) -> None:
        """Run the device up to simulated time ``now``: frames and the watchdog in time order."""
        while self._started:
            wd = self._last_feed + self._watchdog_ms / 1000.0 if not self._wd_fired else math.inf
            t = min(self._next_frame, wd)
            if t > now:
                break
            self._step_to(t)
            if wd <= self._next_frame:
                self._wd_fired = True
                self._counts["watchdog_fired"] += 1
                self._apply_motor()
                self._event(wd, "WATCHDOG")
            else:
                self._frame(self._next_frame)
                self._schedule(self._next_frame)
        self._step_to(now)

    def _next_deadline(self) -> float:
        if not self._started:
            return math.inf
        wd = self._last_feed + self._watchdog_ms / 1000.0 if not self._wd_fired else math.inf
        return min(self._next_frame, wd)

    # -- commands ------------------------------------------------------------------------------

    def _line(self, line: bytes, msg) -> None:
        if isinstance(msg, ProtocolError):
            self._counts["invalid_lines"] += 1
            self._err(self._readable_seq(line, msg.reason), msg.reason)
            return
        self._counts["commands"] += 1
        now = self._sim()
        self._advance(now)
        getattr(self, f"_cmd_{msg.type.lower()}")(msg, now)

    @staticmethod
    def _readable_seq(line: bytes, reason: str) -> int | None:
        """The seq of an invalid command, if its checksum held (else it cannot be trusted)."""
        if reason in ("no_checksum", "checksum", "too_long"):
            return None
        try:
            _, fields = split_line(line)
            v = int(fields[0]) if fields and fields[0].lstrip("-").isdigit() else None
        except (ProtocolError, ValueError):
            return None
        if v is None or not (U32[0] <= v <= U32[1]) or str(v) != fields[0]:
            return None
        return v

    def _ack(self, msg) -> None:
        self._send(encode("ACK", msg.seq, msg.type))

    def _cmd_u(self, msg, now: float) -> None:
        if not self._started:
            self._err(msg.seq, "state")
            return
        self._u_cmd = msg.arg("u")
        self._cmd_seq = msg.seq
        self._last_feed = now
        self._wd_fired = False
        self._apply_motor()

    def _cmd_period(self, msg, now: float) -> None:
        self._period_ms = msg.arg("ms")
        if self._started:
            last = self._next_frame - self._period_ms / 1000.0  # roughly the last frame
            self._schedule(max(min(last, now), self._t_start))
            self._next_frame = max(self._next_frame, now)
        self._ack(msg)

    def _cmd_start(self, msg, now: float) -> None:
        if self._first_start_wall is None:
            self._first_start_wall = self._wall()
        if self._held is None:
            self._held = self._draw_start()
        self.engine.reset(*self._held)
        self._held = None
        self._hist.clear()
        self._hist.append((self.engine.time, *self.engine.state()))
        self._sensor.reset()
        self._prev_frame = None
        self._last_theta = None
        self._t_start = now
        self._started = True
        self._wd_fired = False
        self._seq = 0
        self._u_cmd = 0
        self._cmd_seq = 0
        self._last_feed = now
        self._schedule(now)
        self._apply_motor()
        self._event(now, "STARTED")
        self._ack(msg)

    def _cmd_stop(self, msg, now: float) -> None:
        was = self._started
        self._u_cmd = 0
        self._apply_motor()  # u = 0 to the engine while it still runs
        self._started = False
        self._next_frame = math.inf
        self._held = self._draw_start()
        self._set_motor(0.0)
        if was:
            self._event(now, "STOPPED")
        self._ack(msg)

    def _cmd_zero(self, msg, now: float) -> None:
        if self._selftest:
            self._zero = self._selftest_theta(now)
        elif self._started:
            self._zero = self._last_theta if self._last_theta is not None else float(self.engine.state()[2])
        else:
            # the operator holds the pole upright for ZERO and lets go at START: the
            # angle's zero is the true vertical, whatever angle the release then has
            self._zero = 0.0
        self._event(now, "ZEROED")
        self._ack(msg)

    def _cmd_selftest(self, msg, now: float) -> None:
        self._selftest = bool(msg.arg("on"))
        self._apply_motor()
        self._ack(msg)

    def _cmd_watchdog(self, msg, now: float) -> None:
        self._watchdog_ms = msg.arg("ms")
        self._ack(msg)

    def _cmd_deadband(self, msg, now: float) -> None:
        self._deadband = msg.arg("u")
        self._apply_motor()
        self._ack(msg)

    def _cmd_hello(self, msg, now: float) -> None:
        self._hello()
        self._ack(msg)

    def _cmd_ping(self, msg, now: float) -> None:
        self._ack(msg)

    # -- the loop ------------------------------------------------------------------------------

    def serve(self, fd: int, *, stop: threading.Event | None = None) -> ServeStats:
        """Speak the protocol on file descriptor ``fd`` (a pty master or a serial port; made
        non-blocking) until ``stop`` is set, the peer hangs up, or ``disconnect_after`` wall
        s after the first ``START`` have passed (then ``fd`` is closed). A pty's banner is
        sent when a peer first opens the slave."""
        self._begin()
        self.fd_closed = False
        os.set_blocking(fd, False)
        reader = LineReader(direction="host")
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        peer = False
        ended = "stop"
        speed = float(self.config.speed)
        after = self.config.disconnect_after
        try:
            while True:
                if stop is not None and stop.is_set():
                    ended = "stop"
                    break
                if after is not None and self._first_start_wall is not None and \
                        self._wall() >= self._first_start_wall + float(after):
                    ended = "disconnect"
                    break
                if not peer:  # a pty without a peer reports POLLHUP
                    if any(ev & select.POLLHUP for _, ev in poller.poll(0)):
                        time.sleep(PEER_POLL_S)
                        continue
                    peer = True
                    if stop is not None:
                        stop.wait(BOOT_S)
                    else:
                        time.sleep(BOOT_S)
                    self._hello()
                now = self._sim()
                self._advance(now)
                self._flush(fd)
                timeout = POLL_S
                nxt = self._next_deadline()
                if nxt < math.inf:
                    timeout = min(timeout, max(0.0, (nxt - now) / speed))
                if after is not None and self._first_start_wall is not None:
                    timeout = min(timeout, max(0.0, self._first_start_wall + float(after) - self._wall()))
                r, w, _ = select.select([fd], [fd] if self._out else [], [], timeout)
                if r:
                    try:
                        data = os.read(fd, 4096)
                    except BlockingIOError:
                        data = None
                    except OSError as exc:
                        if exc.errno in (errno.EIO, errno.ENXIO, errno.EBADF):
                            raise _Hangup() from None
                        raise
                    if data == b"":
                        raise _Hangup()
                    if data:
                        for line, msg in reader.feed(data):
                            self._line(line, msg)
                        self._flush(fd)
                if w:
                    self._flush(fd)
        except _Hangup:
            ended = "hangup"
        finally:
            self._started = False
            self._set_motor(0.0)
            if ended == "disconnect":
                try:
                    os.close(fd)
                except OSError:
                    pass
                self.fd_closed = True
            c = self._counts
            self.stats = ServeStats(c["frames_sent"], c["frames_dropped"], c["lines_corrupted"], c["commands"],
                                    c["commands_refused"], c["watchdog_fired"], self._wall(), c["lines_sent"],
                                    c["bursts"], c["bytes_sent"], c["bytes_discarded"], c["invalid_lines"], ended)
        return self.stats


def open_pty() -> tuple[int, str]:
    """A new pseudo-terminal: ``(master fd, slave device path)``. The slave is set to raw
    mode (no echo, no line editing) and closed here, so that the master sees the peer's
    hang-up when the last opener of the slave closes it."""
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        tty.setraw(slave)
    finally:
        os.close(slave)
    os.set_blocking(master, False)
    return master, path


class ServeHandle:
    """A device served in a daemon thread: ``path`` to open, ``stop()``, ``join()``."""

    def __init__(self, config: ServeConfig):
        self.config = config
        self.device = VirtualDevice(config)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._serial = None
        # done, not Thread.join/is_alive: a Ctrl-C that interrupts Thread.join leaves the
        # thread marked as stopped on Python 3.11 (gh-90882)
        self._done = threading.Event()
        if config.port is None:
            self._fd, self.path = open_pty()
        else:
            self._fd, self.path = self._open_port(config.port)
        self._thread = threading.Thread(target=self._run, name=f"s2r-serve {self.path}", daemon=True)
        self._thread.start()

    def _open_port(self, port: str) -> tuple[int, str]:
        import serial

        try:
            self._serial = serial.Serial(port, BAUD, timeout=0, bytesize=8, parity="N", stopbits=1)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise S2RError(f"--port {port}: cannot open it ({' '.join(str(exc).split())})") from None
        return self._serial.fileno(), port

    def _run(self) -> None:
        try:
            self.device.serve(self._fd, stop=self._stop)
        except BaseException as exc:  # re-raised by join()
            self._error = exc
        finally:
            self._close()
            self._done.set()

    def _close(self) -> None:
        if self._serial is not None:
            if self.device.fd_closed:
                self._serial.fd = None
            try:
                self._serial.close()
            except Exception:
                pass
        elif not self.device.fd_closed:
            try:
                os.close(self._fd)
            except OSError:
                pass
        self.device.fd_closed = True

    @property
    def stats(self) -> ServeStats | None:
        return self.device.stats if self._done.is_set() else None

    @property
    def running(self) -> bool:
        return not self._done.is_set()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> ServeStats | None:
        """Wait for the device to end; its stats (``None`` if still running at ``timeout``).
        An error inside the device thread is raised here."""
        if not self._done.wait(timeout):
            return None
        if self._error is not None:
            raise self._error
        return self.device.stats


def serve_in_thread(config: ServeConfig) -> ServeHandle:
    """Open a pty (or ``config.port``) and serve it in a daemon thread; returns at once."""
    return ServeHandle(config)


__all__ = ["ServeConfig", "ServeHandle", "ServeStats", "VirtualDevice", "open_pty", "serve_in_thread"]
