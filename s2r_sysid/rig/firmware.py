"""``s2r-sysid rig serve --firmware``: the shipped Uno firmware, in simavr, on the virtual rig.

The firmware ELF (``firmware/build/s2r_uno.elf``, the build ``make -C firmware`` flashes)
runs unmodified in the simavr harness ``firmware/hil/s2r_hil`` (C, against Debian's
``libsimavr-dev``), which models the rig's parts around the ATmega328P: an MPU6050 on the
TWI bus, two US-100 on the echo pins, the motor driver's PWM and direction pins and the
UART. This module is the harness's driver: it runs it as a subprocess and exchanges one
binary record each way per plant step (``STEP_S``, 2 ms of emulated time: the MuJoCo
engine's step) over its stdin/stdout:

* to the harness: the sensor truths of the plant now (the two ranges in m, the gyro in
  rad/s and the accelerometer in m/s^2 in the sensor's axes), the bytes the host wrote,
  and the fault switches;
* back: the cycle count, the PWM duty (OCR1A / (ICR1 + 1) while OC1A is connected) and the
  direction pin, the echo pulses it sent and the bytes the firmware sent.

**The plant** is the virtual rig's physics (``s2r_sysid.rig.engine``, the preset's truth and
effects: the same engine ``rig run`` and ``rig serve`` use, not a port): the PWM command
``u = ±duty`` goes through ``command_map`` (deadband) to the engine's motor (lag, latency,
force limit). While the firmware is stopped the operator holds the pole upright and still
with the cart at a drawn start position (so ``ZERO`` is the true vertical, as
``docs/deploy.md`` asks); the firmware's ``EVENT STARTED`` releases it with a small nudge
(theta_dot uniform in +-``NUDGE`` rad/s), its ``ACK STOP`` catches it again.

**The sensors.** The US-100s sit ``span_mm / 2`` from the track centre (the firmware's
``S2R_TRACK_SPAN_MM``, 1000 by default), looking at the cart: range_neg = span/2 + x,
range_pos = span/2 - x, with Gaussian noise ``range_noise`` m and, on demand, spikes. The
MPU6050 is on the pole at the pivot with its X axis along the hinge, the sign as
``firmware/README.md`` wires it (gyro X > 0 when theta grows): gyro X = theta_dot + bias +
white noise, through the DLPF the firmware selects (44 Hz, a first-order lag here); the
accelerometer reads the specific force at the pivot in the pole's frame.

**Time.** The emulated cycle count is the only clock of the harness and the plant. The
driver paces emulated time to at most ``speed`` times the wall clock (``Pacer``: time the
emulation lost is given up, never caught up in a faster burst); when simavr is
slower than that (it is, on a loaded 2-core machine: ~0.4-0.5 of real time) the plant
stays in emulated time and the host's clock simply follows the frames (the protocol's
times are the device's). ``FirmwareStats.ratio`` is emulated s per wall s.

**Faults** (``Fault``), at emulated times after the first ``STARTED``: ``imu_nack`` (the
MPU6050 stops acknowledging its address), ``imu_stall`` (it holds the bus: the TWI step
never completes), ``echo_neg`` / ``echo_pos`` (no echo), ``spikes`` (ranges off by
5-30 cm, 1 in 10 readings), ``reset`` (the AVR's reset pin, once) and ``mute`` (the host's
bytes are no longer delivered: the host "goes silent").

The harness's own record (``HilRecord``) keeps, per step, the emulated time, the PWM
command the motor driver saw, the plant's state and whether the pole was held; and each
echo pulse with the range it encoded.
"""

from __future__ import annotations

import errno
import math
import os
import select
import shutil
import struct
import subprocess
import threading
import time
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from s2r_sysid.protocol import Ack, Event, Frame, Hello, LineReader
from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.errors import S2RError, check_range
from s2r_sysid.rig.engine import ENGINES, command_map, make_engine
from s2r_sysid.rig.presets import get_preset, resolve_truth

F_CPU = 16_000_000
#: Emulated s per exchange with the harness: one plant step (the MuJoCo engine's dt).
STEP_S = 0.002
#: Release nudge: theta_dot uniform in +- this, rad/s.
NUDGE = 0.25
#: The firmware's MPU6050 low-pass (CONFIG 3: 44 Hz), modelled as a first-order lag.
DLPF_HZ = 44.0
GRAVITY = 9.81
#: How far (wall s) the emulation may fall behind its pace before the pace gives up the lost time
#: (two plant steps: a catch-up burst is then at most 4 % over the host's 0.1 s rate probe).
PACE_SLACK_S = 0.004
FAULTS = ("imu_nack", "imu_stall", "echo_neg", "echo_pos", "spikes", "reset", "mute")
_FLAG = {"reset": 1, "imu_nack": 2, "imu_stall": 4, "echo_neg": 8, "echo_pos": 16}
_QUIT = 32
REPO = Path(__file__).resolve().parents[2]
FIRMWARE_DIR = REPO / "firmware"
PACKAGES = "gcc-avr avr-libc libsimavr-dev libsimavrparts1 make gcc"
_REQ = struct.Struct("<4sII8dI")
_REP = struct.Struct("<4sQ7I")
_ECHO = struct.Struct("<IIQd")
_TX = struct.Struct("<QI")


@dataclass(frozen=True)
class Fault:
    """A fault from emulated time ``at`` s after the first ``STARTED``, for ``duration`` s
    (``None``: to the end; ``reset`` is instantaneous)."""

    kind: str
    at: float
    duration: float | None = None

    def __post_init__(self):
        if self.kind not in FAULTS:
            raise S2RError(f"--fault {self.kind!r}: unknown fault; known: {', '.join(FAULTS)}")
        check_range("--fault time", self.at, low=0.0, high=1e6, unit="s")
        if self.duration is not None:
            check_range("--fault duration", self.duration, low=0.0, high=1e6, low_open=True, unit="s")

    @classmethod
    def parse(cls, text: str) -> Fault:
        """``KIND@T`` or ``KIND@T+D`` (s), e.g. ``imu_nack@2+1``."""
        kind, sep, when = str(text).partition("@")
        if not sep:
            raise S2RError(f"--fault {text!r}: expected KIND@T or KIND@T+D (s), e.g. imu_nack@2+1")
        at, plus, dur = when.partition("+")
        try:
            t, d = float(at), (float(dur) if plus else None)
        except ValueError:
            raise S2RError(f"--fault {text!r}: T and D must be numbers of s") from None
        return cls(kind, t, d)

    def active(self, t: float) -> bool:
        return t >= self.at and (self.duration is None or t < self.at + self.duration)


@dataclass(frozen=True)
class FirmwareConfig:
    """Options of ``rig serve --firmware`` (SI units). ``elf``: the firmware (None: build
    ``firmware/build/s2r_uno.elf`` with make); ``speed``: at most this many emulated s per
    wall s; ``gyro_bias`` rad/s (None: the preset's ``gyro_bias`` if it has that effect,
    else 0.001); ``gyro_noise`` rad/s rms per sample; ``range_noise`` m rms;
    ``span_mm``: the sensors' span, as the firmware was built (``S2R_TRACK_SPAN_MM``)."""

    preset: str
    _: KW_ONLY
    elf: Path | None = None
    seed: int = 0
    speed: float = 1.0
    engine: str = "mujoco"
    span_mm: int = 1000
    gyro_bias: float | None = None
    gyro_noise: float = 0.0007
    range_noise: float = 0.0003
    faults: tuple[Fault, ...] = ()
    harness: Path | None = None
    build_dir: Path | None = None

    def __post_init__(self):
        get_preset(self.preset)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise S2RError(f"--seed {self.seed!r}: must be an integer >= 0")
        check_range("--speed", self.speed, low=0.0, high=100.0, low_open=True)
        if self.engine not in ENGINES:
            raise S2RError(f"--engine {self.engine!r}: unknown engine; known: {', '.join(ENGINES)}")
        check_range("span_mm", self.span_mm, low=100, high=9000, integer=True, unit="mm")
        if self.gyro_bias is not None:
            check_range("gyro_bias", self.gyro_bias, low=-1.0, high=1.0, unit="rad/s")
        check_range("gyro_noise", self.gyro_noise, low=0.0, high=1.0, unit="rad/s")
        check_range("range_noise", self.range_noise, low=0.0, high=0.1, unit="m")
        for f in self.faults:
            if not isinstance(f, Fault):
                raise S2RError(f"faults: {f!r} is not a Fault")
        if self.elf is not None and not Path(self.elf).is_file():
            raise S2RError(f"--firmware {self.elf}: no such file (build it with make -C firmware)")


class FirmwareStats(NamedTuple):
    emulated_s: float
    wall_s: float
    steps: int
    bytes_to_host: int
    bytes_from_host: int
    frames: int
    watchdog_events: int
    boots: int
    twi_reads: int
    ended: str

    @property
    def ratio(self) -> float:
        return self.emulated_s / self.wall_s if self.wall_s > 0 else math.nan

    def summary(self) -> str:
        return (f"{self.emulated_s:.2f} s emulated in {self.wall_s:.2f} s wall (x{self.ratio:.2f} of real time), "
                f"{self.frames} frames, {self.bytes_to_host} bytes sent, {self.bytes_from_host} received, "
                f"{self.boots} boots, watchdog fired {self.watchdog_events}x, {self.twi_reads} IMU reads; "
                f"ended by {self.ended or '?'}")


@dataclass
class HilRecord:
    """The harness's own record (emulated s). ``steps``: rows of (t, u_pwm, x, x_dot,
    theta, theta_dot, held, gyro): the state at the end of the step, and the hinge gyro
    (rad/s) served during it; ``echoes``: rows of (t_rise, sensor 0 neg / 1 pos, range m);
    ``starts``: emulated times of ``EVENT STARTED``; ``boots``: of ``HELLO`` banners (the
    first ``HELLO`` after power-on and after each reset; a reply to the host's is not one)."""

    steps: list = field(default_factory=list)
    echoes: list = field(default_factory=list)
    starts: list = field(default_factory=list)
    boots: list = field(default_factory=list)
    watchdogs: list = field(default_factory=list)
    #: (emulated s the line ended, the parsed ``Frame``) of each frame the firmware sent
    frames: list = field(default_factory=list)
    #: (t, x, x_dot, theta, theta_dot) at each release: the engine's reset state
    releases: list = field(default_factory=list)
    #: emulated times the AVR's reset was asserted (the ``reset`` fault)
    resets: list = field(default_factory=list)
    #: (t the host's ``U`` line began to enter the AVR, t the last frame line before it ended):
    #: the loop latency on the emulated clock
    commands: list = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        s = np.array(self.steps, dtype=float).reshape(-1, 8)
        e = np.array(self.echoes, dtype=float).reshape(-1, 3)
        return s, e


class Pacer:
    """Emulated time at most ``speed`` x the wall clock, over any stretch of more than
    ``slack`` wall s: ``wait(t_emul)`` is the wall s to wait before going on from emulated
    time ``t_emul``. When the emulation falls more than ``slack`` behind (simavr slower than
    ``speed``, the machine busy), the lost time is given up, not caught up: a burst faster
    than ``speed`` would change the device clock's rate under the host, which measures it
    once (``deploy.runtime.device_rate``), and a real device never runs fast."""

    def __init__(self, speed: float, *, slack: float = PACE_SLACK_S, now=time.monotonic):
        self.speed = float(speed)
        self.slack = float(slack)
        self._now = now
        self._t0_wall = now()  # the wall instant emulated time 0 is paced to

    def wait(self, t_emul: float) -> float:
        ahead = t_emul / self.speed - (self._now() - self._t0_wall)
        if ahead < -self.slack:
            self._t0_wall += -self.slack - ahead
            return 0.0
        return max(ahead, 0.0)


def _run_make(args: list[str], what: str) -> None:
    if shutil.which("make") is None:
        raise S2RError(f"{what}: make not found; install the Debian packages {PACKAGES}")
    r = subprocess.run(["make", "--no-print-directory", *args], capture_output=True, text=True)
    if r.returncode != 0:
        tail = " | ".join((r.stderr or r.stdout).strip().splitlines()[-3:])
        raise S2RError(f"{what}: make {' '.join(args)} failed ({tail}); the Debian packages {PACKAGES} are needed")


def build_harness(build_dir: Path | None = None) -> Path:
    """``make -C firmware/hil`` (into ``build_dir``): the harness binary's path."""
    args = ["-C", str(FIRMWARE_DIR / "hil")]
    if build_dir is not None:
        args.append(f"BUILD={Path(build_dir)}")
    _run_make(args, "the firmware-in-the-loop harness")
    out = (Path(build_dir) if build_dir is not None else FIRMWARE_DIR / "hil" / "build") / "s2r_hil"
    if not out.is_file():
        raise S2RError(f"the firmware-in-the-loop harness: {out} was not built")
    return out


def build_firmware(build_dir: Path | None = None) -> Path:
    """``make -C firmware`` (into ``build_dir``): the ELF that is flashed, its path."""
    args = ["-C", str(FIRMWARE_DIR)]
    if build_dir is not None:
        args.append(f"BUILD={Path(build_dir)}")
    args.append("all")
    _run_make(args, "the firmware")
    out = (Path(build_dir) if build_dir is not None else FIRMWARE_DIR / "build") / "s2r_uno.elf"
    if not out.is_file():
        raise S2RError(f"the firmware: {out} was not built")
    return out


class FirmwareRig:
    """The harness with the plant, serving the firmware's UART on a file descriptor."""

    def __init__(self, config: FirmwareConfig):
        if not isinstance(config, FirmwareConfig):
            raise S2RError(f"FirmwareRig needs a FirmwareConfig, not {type(config).__name__}")
        self.config = config
        self.preset = p = get_preset(config.preset)
        cat = builtin_catalogue()
        self.truth, self.active = resolve_truth(p, catalogue=cat)
        self.effects = cat.active(self.active)
        self.engine = make_engine(config.engine, self.truth, self.active, track_half_length=p.track_half_length,
                                  catalogue=cat)
        if abs(self.engine.dt - STEP_S) > 1e-12:
            raise S2RError(f"the {config.engine} engine steps {self.engine.dt} s; the harness needs {STEP_S} s")
        self.h = float(p.track_half_length)
        if config.span_mm / 2000.0 <= self.h:
            raise S2RError(f"span_mm {config.span_mm}: the sensors must be beyond the track's ends (+-{self.h} m)")
        if config.gyro_bias is not None:
            self.gyro_bias = float(config.gyro_bias)
        elif "gyro_bias" in self.active:
            self.gyro_bias = float(self.truth["gyro_bias"])
        else:
            self.gyro_bias = 0.001
        self.elf = Path(config.elf) if config.elf is not None else build_firmware(config.build_dir)
        self.harness = Path(config.harness) if config.harness is not None else build_harness(config.build_dir)
        self.record = HilRecord()
        self.stats: FirmwareStats | None = None
        self.fd_closed = False

    # -- the plant ------------------------------------------------------------------------------

    def _hold(self) -> None:
        """The operator holds the pole upright and still, the cart at a new start position."""
        self._held = True
        self._held_x = float(self._rng_init.uniform(-0.1, 0.1)) * self.h
        self._state = (self._held_x, 0.0, 0.0, 0.0)
        self._xdd = 0.0

    def _release(self) -> None:
        self._held = False
        thd0 = float(self._rng_init.uniform(-NUDGE, NUDGE))
        self.engine.reset(self._held_x, 0.0, 0.0, thd0)
        self._state = tuple(float(v) for v in self.engine.state())
        self.record.releases.append((self._t_now, self._held_x, 0.0, 0.0, thd0))
        self._u_sent = None

    def _step_plant(self, u: float) -> None:
        if self._held:
            return
        if u != self._u_sent:
            self.engine.send(command_map(u, self.truth, self.effects))
            self._u_sent = u
        xd0 = self._state[1]
        self.engine.step()
        s = getattr(self.engine, "s", None)
        if s is not None and abs(s[0]) >= self.h:  # the analytic model: the end stop
            side = math.copysign(1.0, s[0])
            self.engine.s = (side * self.h, 0.0 if s[1] * side > 0 else s[1], s[2], s[3])
        x, xd, th, thd = self.engine.state()
        self._state = (float(x), float(xd), float(th), float(thd))
        self._xdd = (self._state[1] - xd0) / STEP_S

    def _sensors(self, t_ep: float | None) -> tuple[list[float], list[float], list[float], int]:
        x, xd, th, thd = self._state
        cfg = self.config
        r = self._rng_sensor
        half = cfg.span_mm / 2000.0
        ranges = [half + x + float(r.normal(0.0, cfg.range_noise)), half - x + float(r.normal(0.0, cfg.range_noise))]
        flags = 0
        active = {f.kind for f in cfg.faults if t_ep is not None and f.active(t_ep)}
        if "spikes" in active:
            for k in range(2):
                if r.random() < 0.1:
                    ranges[k] += float(r.choice([-1.0, 1.0]) * r.uniform(0.05, 0.3))
        for kind in ("imu_nack", "imu_stall", "echo_neg", "echo_pos"):
            if kind in active:
                flags |= _FLAG[kind]
        # gyro X on the hinge (> 0 when theta grows), through the DLPF; Y, Z see no rotation
        a = 1.0 - math.exp(-2.0 * math.pi * DLPF_HZ * STEP_S)
        raw = thd + self.gyro_bias + float(r.normal(0.0, cfg.gyro_noise))
        self._gyro_f += a * (raw - self._gyro_f)
        gyro = [self._gyro_f, float(r.normal(0.0, cfg.gyro_noise)), float(r.normal(0.0, cfg.gyro_noise))]
        # specific force at the pivot, (xdd, 0, g) in the world, in the pole's frame (Z up the pole)
        c, s = math.cos(th), math.sin(th)
        acc = [0.0, self._xdd * c - GRAVITY * s, self._xdd * s + GRAVITY * c]
        return ranges, gyro, acc, flags

    # -- the harness ----------------------------------------------------------------------------

    def _exchange(self, proc, cycles: int, flags: int, ranges, gyro, acc, rx: bytes):
        proc.stdin.write(_REQ.pack(b"S2RQ", cycles, flags, *ranges, *gyro, *acc, len(rx)) + rx)
        proc.stdin.flush()
        head = proc.stdout.read(_REP.size)
        if len(head) != _REP.size or head[:4] != b"S2RP":
            raise S2RError(f"the harness {self.harness} stopped answering ({head[:40]!r})")
        _, cycle, state, pins, ocr, icr, reads, n_echo, n_tx = _REP.unpack(head)
        body = proc.stdout.read(n_echo * _ECHO.size + n_tx * _TX.size)
        echoes = [_ECHO.unpack_from(body, k * _ECHO.size) for k in range(n_echo)]
        off = n_echo * _ECHO.size
        tx = [_TX.unpack_from(body, off + k * _TX.size) for k in range(n_tx)]
        return cycle, state, pins, ocr, icr, reads, echoes, tx

    def serve(self, fd: int, *, stop: threading.Event | None = None) -> FirmwareStats:
        """Run the firmware with the plant, its UART on ``fd`` (a pty master), until ``stop``
        is set or the peer hangs up. The AVR comes out of reset when a peer first opens the
        line (an Uno resets when its port is opened)."""
        seeds = np.random.SeedSequence(self.config.seed).spawn(2)
        self._rng_init, self._rng_sensor = (np.random.default_rng(s) for s in seeds)
        self._gyro_f = self.gyro_bias
        self._t_now = 0.0
        self._hold()
        os.set_blocking(fd, False)
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        while not (stop is not None and stop.is_set()):  # wait for a peer (a pty without one reports POLLHUP)
            if not any(ev & select.POLLHUP for _, ev in poller.poll(0)):
                break
            time.sleep(0.01)
        proc = subprocess.Popen([str(self.harness), str(self.elf)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, bufsize=1 << 16)
        reader = LineReader(direction="device")
        host_reader = LineReader(direction="host")
        t_last_frame = math.nan
        out = bytearray()
        rx_pending = bytearray()
        counts = dict(to_host=0, from_host=0, frames=0, watchdog=0, boots=0)
        cycles = int(round(STEP_S * F_CPU))
        t_emul = 0.0
        t_first_start: float | None = None
        reset_done: set[int] = set()
        banner_due = True  # the AVR (re)started and its HELLO banner has not come yet
        wall0 = time.monotonic()
        pacer = Pacer(self.config.speed)
        ended = "stop"
        steps = 0
        reads = 0
        rec = self.record
        try:
            while not (stop is not None and stop.is_set()):
                # the host's bytes
                try:
                    data = os.read(fd, 4096)
                    if data == b"":
                        raise _Hangup()
                    rx_pending += data
                except BlockingIOError:
                    pass
                except OSError as exc:
                    if exc.errno in (errno.EIO, errno.ENXIO, errno.EBADF):
                        raise _Hangup() from None
                    raise
                t_ep = None if t_first_start is None else t_emul - t_first_start
                ranges, gyro, acc, flags = self._sensors(t_ep)
                if t_ep is not None:
                    for i, f in enumerate(self.config.faults):
                        if f.kind == "reset" and i not in reset_done and t_ep >= f.at:
                            reset_done.add(i)
                            flags |= _FLAG["reset"]
                            rec.resets.append(t_emul)
                            banner_due = True
                    muted = any(f.kind == "mute" and f.active(t_ep) for f in self.config.faults)
                else:
                    muted = False
                rx = b"" if muted else bytes(rx_pending)
                rx_pending.clear()
                counts["from_host"] += len(rx)
                if rx:
                    for _line, cmd in host_reader.feed(rx):
                        if getattr(cmd, "type", None) == "U":
                            rec.commands.append((t_emul, t_last_frame))
                cycle, state, pins, ocr, icr, reads, echoes, tx = self._exchange(proc, cycles, flags, ranges, gyro,
                                                                                 acc, rx)
                steps += 1
                self._t_now = cycle / F_CPU
                duty = min(1.0, ocr / (icr + 1.0)) if (pins & 2) and icr > 0 else 0.0
                u = duty if pins & 1 else -duty
                for sensor, _pad, rise, width in echoes:
                    rec.echoes.append((rise / F_CPU, sensor, width * 0.1715e-3))
                if tx:
                    data = bytes(b for _, b in tx)
                    out += data
                    counts["to_host"] += len(data)
                    for line, msg, t_line in _lines_with_times(reader, data, tx):
                        if isinstance(msg, Event) and msg.name == "STARTED":
                            self._release()
                            rec.starts.append(t_line)
                            if t_first_start is None:
                                t_first_start = t_line
                        elif isinstance(msg, Event) and msg.name == "WATCHDOG":
                            counts["watchdog"] += 1
                            rec.watchdogs.append(t_line)
                        elif isinstance(msg, Ack) and msg.command == "STOP":
                            if not self._held:
                                self._hold()
                        elif isinstance(msg, Hello):
                            if banner_due:  # the first after power-on or a reset: the boot's banner
                                banner_due = False
                                counts["boots"] += 1
                                rec.boots.append(t_line)
                            # else the reply to a host's HELLO
                        elif isinstance(msg, Frame):
                            counts["frames"] += 1
                            rec.frames.append((t_line, msg))
                            t_last_frame = t_line
                self._step_plant(u)
                t_emul = cycle / F_CPU
                x, xd, th, thd = self._state
                rec.steps.append((t_emul, u, x, xd, th, thd, 1.0 if self._held else 0.0, gyro[0]))
                if out:
                    out = self._flush(fd, out)
                # pace: emulated time at most `speed` x the wall clock, the lost time given up
                ahead = pacer.wait(t_emul)
                if ahead > 0:
                    select.select([fd], [], [], ahead)
        except _Hangup:
            ended = "hangup"
        finally:
            try:
                proc.stdin.write(_REQ.pack(b"S2RQ", 0, _QUIT, *([0.0] * 8), 0))
                proc.stdin.close()
            except (OSError, ValueError):
                pass
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            self.stats = FirmwareStats(t_emul, time.monotonic() - wall0, steps, counts["to_host"],
                                       counts["from_host"], counts["frames"], counts["watchdog"], counts["boots"],
                                       reads, ended)
        return self.stats

    @staticmethod
    def _flush(fd: int, out: bytearray) -> bytearray:
        try:
            n = os.write(fd, out)
        except BlockingIOError:
            return out
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EPIPE, errno.ENXIO, errno.EBADF):
                raise _Hangup() from None
            raise
        del out[:n]
        if len(out) > 1 << 18:  # a peer that does not read: older bytes are lost, as a USB adapter's
            del out[:len(out) - (1 << 18)]
        return out


class _Hangup(Exception):
    """The peer closed the line."""


def _lines_with_times(reader: LineReader, data: bytes, tx: list):
    """``reader.feed`` by line: (line, message, emulated s its ``\n`` left the UART)."""
    start = 0
    while start < len(data):
        end = data.find(b"\n", start)
        stop = len(data) if end < 0 else end + 1
        t = tx[stop - 1][0] / F_CPU
        for line, msg in reader.feed(data[start:stop]):
            yield line, msg, t
        start = stop


class FirmwareHandle:
    """A ``FirmwareRig`` served on a new pty in a daemon thread: ``path``, ``stop()``, ``join()``."""

    def __init__(self, config: FirmwareConfig):
        from s2r_sysid.rig.serve import open_pty

        self.config = config
        self.rig = FirmwareRig(config)
        self._stop = threading.Event()
        self._done = threading.Event()
        self._error: BaseException | None = None
        self._fd, self.path = open_pty()
        self._thread = threading.Thread(target=self._run, name=f"s2r-firmware {self.path}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.rig.serve(self._fd, stop=self._stop)
        except BaseException as exc:  # re-raised by join()
            self._error = exc
        finally:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._done.set()

    @property
    def running(self) -> bool:
        return not self._done.is_set()

    @property
    def record(self) -> HilRecord:
        return self.rig.record

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> FirmwareStats | None:
        if not self._done.wait(timeout):
            return None
        if self._error is not None:
            raise self._error
        return self.rig.stats


def serve_firmware_in_thread(config: FirmwareConfig) -> FirmwareHandle:
    """Build what is missing, open a pty and run the firmware in the loop behind it."""
    return FirmwareHandle(config)


__all__ = ["FAULTS", "PACE_SLACK_S", "Fault", "FirmwareConfig", "FirmwareHandle", "FirmwareRig", "FirmwareStats",
           "HilRecord", "Pacer", "build_firmware", "build_harness", "serve_firmware_in_thread"]
