"""``run_rig``: simulate a physical rig and write an ``s2r-log/1`` log.

The rig is a closed loop, as on real hardware:

1. the physics engine steps every ``dt`` = 0.002 s with the truth parameters and the
   preset's active effects (``s2r_sysid.rig.engine``);
2. frames arrive at the host at the preset's ``FrameClock`` times (jitter included);
   each shows the true state ``sensing_latency`` s earlier, through the sensor chain
   (catalogue sensor effects such as the gyro drift, then the preset's noise, spikes
   and quantisation); it is logged on ``/cartpole/measurement`` at its arrival time;
3. the controller (``s2r_sysid.rig.experiments``) sees only measured frames, with
   velocities differenced from them; its command is sent at the next step boundary
   (a compute time of under 2 ms), logged on ``/cartpole/command`` at that time, passed
   through command-side effects (deadband) and reaches the motor ``latency`` s later;
4. a limit switch ``LIMIT_SWITCH_MARGIN`` before the travel limit ends an episode
   (``track_limit``); balance episodes also end at a fall; the rig then resets for
   ``reset_s`` s of log time (no messages) and a new episode starts.

Every random draw comes from ``numpy.random.default_rng`` streams spawned from the seed,
and log times start at a fixed epoch (``start_time_ns``), so one seed gives one file,
byte for byte.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from s2r_sysid.effects import Catalogue, builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.writer import LogWriter
from s2r_sysid.rig import experiments as X
from s2r_sysid.rig.engine import ENGINES, command_map, make_engine
from s2r_sysid.rig.presets import LIMIT_SWITCH_MARGIN, PRESET_NAMES, RigPreset, get_preset, resolve_truth
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY
from s2r_sysid.sim.rollout import measure_hooks

#: Default log epoch: 2023-11-14T22:13:20Z, in ns (no wall-clock time enters a file).
DEFAULT_START_NS = 1_700_000_000 * 10**9
MAX_DURATION_S = 24 * 3600.0
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class RigConfig:
    """Options of ``s2r-sysid rig run`` (SI units).

    ``overrides``: ``--set`` parameter values; ``effects``: ``--effects all|none|a,b``
    (None: the preset's); ``engine``: ``mujoco`` or ``analytic``; ``start_time_ns``:
    log_time of the first message; ``raw``: also log ``/cartpole/raw`` frame lines;
    ``metadata_error``: the builder's relative measurement error, so each hand-measured
    ``rig`` value (masses, pole length, force) is off by a factor ``1 + e``,
    ``e ~ N(0, metadata_error)`` (its own seeded stream; the ``truth_*`` keys stay exact).
    ``metadata_scale``: ``{key: factor}`` for hand-measured keys (``HAND_MEASURED``) the
    builder got wrong, e.g. ``{"mass_cart_kg": 1.2}`` for a scale reading 20% high
    (``--metadata-scale``; applied after ``metadata_error``, whose draws it leaves alone).
    """

    out: Path
    preset: str = "bench"
    experiment: str = "mixed"
    duration: float = 60.0
    seed: int = 0
    overrides: Mapping[str, float] = field(default_factory=dict)
    effects: str | None = None
    engine: str = "mujoco"
    start_time_ns: int = DEFAULT_START_NS
    raw: bool = False
    metadata_error: float = 0.0
    metadata_scale: Mapping[str, float] = field(default_factory=dict)
    #: replace an existing file at ``out`` (``--force``); without it, one is refused
    force: bool = False
    #: the truth's effect catalogue (default: the built-in one); plug-in effects in it can be
    #: switched on with ``effects``/``overrides`` (the MuJoCo engine applies their forces)
    catalogue: Catalogue | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "overrides", dict(self.overrides))
        object.__setattr__(self, "metadata_scale", dict(self.metadata_scale))
        for key, factor in self.metadata_scale.items():
            if key not in HAND_MEASURED:
                raise S2RError(f"--metadata-scale {key}: not a hand-measured metadata key; known: "
                               f"{', '.join(HAND_MEASURED)}")
            f = float(factor)
            if not math.isfinite(f) or not (0.2 <= f <= 5.0):
                raise S2RError(f"--metadata-scale {key}={factor!r}: the factor must be in [0.2, 5]")
        if self.preset not in PRESET_NAMES:
            get_preset(self.preset)
        X.check_experiment(self.experiment)
        if self.engine not in ENGINES:
            raise S2RError(f"--engine {self.engine!r}: unknown engine; known: {', '.join(ENGINES)}")
        d = float(self.duration)
        if not math.isfinite(d) or not (0 < d <= MAX_DURATION_S):
            raise S2RError(f"--duration {self.duration!r}: must be in (0, {MAX_DURATION_S:g}] s")
        me = float(self.metadata_error)
        if not math.isfinite(me) or not (0.0 <= me <= 0.5):
            raise S2RError(f"--metadata-error {self.metadata_error!r}: must be a fraction in [0, 0.5]")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise S2RError(f"--seed {self.seed!r}: must be an integer >= 0")
        if not isinstance(self.start_time_ns, int) or not (0 <= self.start_time_ns < 2**63 - 10**18):
            raise S2RError(f"--start-time {self.start_time_ns!r}: must be integer ns in [0, 2^63 - 1e18)")


@dataclass(frozen=True)
class RigResult:
    """What a run wrote: the log, its episodes' end reasons, message counts, timing."""

    path: Path
    episodes: tuple[tuple[str, str, float], ...]  # (start reason, end reason, length s)
    measurements: int
    commands: int
    active_effects: tuple[str, ...]
    truth: Mapping[str, float]
    wall_s: float


#: Metadata keys a builder measures by hand (scale, ruler, datasheet): ``metadata_error`` applies.
HAND_MEASURED = ("mass_cart_kg", "mass_pole_kg", "pole_length_m", "force_max_n")


def rig_metadata(config: RigConfig, preset: RigPreset, truth: Mapping[str, float],
                 active: tuple[str, ...], *, rng: np.random.Generator | None = None) -> dict[str, object]:
    """The ``rig`` metadata: the keys the preset's builder measured (hand-measured ones off
    by ``config.metadata_error``, drawn from ``rng``), then the truth."""
    known = {
        "mass_cart_kg": truth["mass_cart"],
        "mass_pole_kg": truth["mass_pole"],
        "pole_length_m": truth["pole_length"],
        "track_half_length_m": preset.track_half_length,
        "force_max_n": truth["force_max"],
        "control_period_s": preset.clock.period,
    }
    rig: dict[str, object] = {k: known[k] for k in preset.measured}
    if config.metadata_error > 0:
        if rng is None:
            raise S2RError("rig_metadata: metadata_error needs a random generator")
        for k in HAND_MEASURED:  # one draw per key, in a fixed order, measured or not
            e = float(rng.normal(0.0, config.metadata_error))
            if k in rig:
                rig[k] = float(rig[k]) * max(0.5, 1.0 + e)
        rig["metadata_error"] = float(config.metadata_error)
    for k, factor in config.metadata_scale.items():
        if k in rig:
            rig[k] = float(rig[k]) * float(factor)
    rig.update({
        "rig": "s2r-sysid virtual rig",
        "preset": preset.name,
        "experiment": config.experiment,
        "engine": config.engine,
        "seed": config.seed,
        "duration_s": float(config.duration),
        "sensing": preset.sensing,
        "frame_period_s": preset.clock.period,
        "frame_jitter_s": preset.clock.jitter,
        "sensing_latency_s": preset.sensing_latency,
        "truth_effects": ",".join(active),
        "truth_track_half_length_m": preset.track_half_length,
    })
    for name, value in truth.items():
        rig[f"truth_{name}"] = float(value)
    return rig


class _Episode:
    """Runs one episode of the closed loop and writes its messages."""

    def __init__(self, *, engine, writer: LogWriter, preset: RigPreset, truth, active_effects,
                 chain, rng_init, rng_ctrl, rng_sensor, gain, raw: bool):
        self.engine = engine
        self.writer = writer
        self.preset = preset
        self.truth = truth
        self.effects = active_effects
        self.hooks = measure_hooks(active_effects)  # sensor effects on the true x, theta
        self.chain = chain
        self.rng_init = rng_init
        self.rng_ctrl = rng_ctrl
        self.rng_sensor = rng_sensor
        self.gain = gain
        self.raw = raw
        self.h = preset.track_half_length
        self.gyro_bias = float(truth["gyro_bias"])
        self.counts = [0, 0]
        delay = (float(truth["latency"]) + float(truth["motor_tau"]) + 0.5 * preset.clock.period
                 + preset.sensing_latency)
        self.hold = X.hold_gains(truth, track_half_length=self.h, amplitude=max(preset.swing_amplitude),
                                 loop_delay=delay)

    def _initial(self, kind: str):
        r = self.rng_init
        if kind in X.EXCITATIONS:
            return (float(r.uniform(-0.02, 0.02)), math.pi + float(r.normal(0.0, 0.05)), 0.0,
                    float(r.normal(0.0, 0.05)))
        return (float(r.uniform(-0.1, 0.1)) * self.h, float(r.uniform(-0.08, 0.08)), 0.0,
                float(r.normal(0.0, 0.05)))

    def _controller(self, kind: str):
        p = self.preset
        if kind in X.EXCITATIONS:
            return X.excitation(kind, self.rng_ctrl, track_half_length=self.h, amplitude=p.swing_amplitude,
                                switch_s=p.swing_switch_s, gains=self.hold)
        return X.BalanceController(self.gain, self.rng_ctrl, dither=p.dither)

    def _sense(self, real, j: int, t: float, x: float, theta: float, theta_dot: float):
        """Measured ``(x, theta wrapped, fields)`` of frame ``j`` (``t`` s into the episode)
        for the true state: the catalogue's sensor hooks (e.g. ``angle_nonlinearity``),
        then the sensor chain."""
        p = self.preset
        if self.hooks:
            x, theta = (float(v) for v in analytic.measure(NUMPY, x, theta, t, self.truth, self.hooks))
        if p.sensing == "sonar_gyro":
            c = p.cart_range_offset
            vals = {"x": x, "theta": theta, "range_neg": x + self.h + c, "range_pos": self.h + c - x,
                    "gyro": theta_dot + self.gyro_bias}
            out = real.corrupt(vals, j)
            rn, rp = float(out["range_neg"]), float(out["range_pos"])
            fields = {"range_neg": rn, "range_pos": rp, "gyro": float(out["gyro"])}
            xm = 0.5 * (rn - rp)
        else:
            out = real.corrupt({"x": x, "theta": theta}, j)
            fields = {}
            xm = float(out["x"])
        return xm, math.remainder(float(out["theta"]), TWO_PI), fields

    def run(self, kind: str, t_start_ns: int, max_len: float, *, final: bool, controller=None,
            fall_angle: float | None = None) -> tuple[str, float]:
        eng = self.engine
        w = self.writer
        p = self.preset
        x0 = self._initial(kind)
        eng.reset(*x0)
        frames = p.clock.times(max_len, self.rng_sensor)
        real = self.chain.realise(frames, self.rng_sensor)
        ctrl = controller if controller is not None else self._controller(kind)
        w.start_episode(t_start_ns, kind)
        dt = eng.dt
        n_steps = int(math.floor(max_len / dt + 1e-9))
        limit = self.h - LIMIT_SWITCH_MARGIN
        lat = p.sensing_latency
        keep = int(math.ceil(lat / dt)) + 3  # steps of history a delayed frame can need
        hx: deque = deque(maxlen=keep)
        hth: deque = deque(maxlen=keep)
        hw: deque = deque(maxlen=keep)
        nf = frames.size
        frames_l = frames.tolist()
        j = 0
        prev = None  # (t, x, theta_continuous, theta_wrapped)
        fall = (p.fall_angle if fall_angle is None else fall_angle) if kind == "balance" else math.inf
        reason = "end_of_run" if final else "time_limit"
        end_t = n_steps * dt
        state = eng.state
        for k in range(n_steps + 1):
            t = k * dt
            x, _xd, th, thd = state()
            hx.append(x)
            hth.append(th)
            hw.append(thd)
            if abs(x) >= limit:
                reason, end_t = "track_limit", t
                break
            stop = False
            while j < nf and frames_l[j] <= t + 1e-9:
                tf = frames_l[j]
                tau = (tf - lat) / dt
                i0 = int(math.floor(tau + 1e-9))
                base = k - len(hx) + 1  # step of hx[0]
                if i0 >= k:
                    sx, sth, sw = x, th, thd
                elif i0 < base:
                    sx, sth, sw = hx[0], hth[0], hw[0]
                else:
                    a = tau - i0
                    j0 = i0 - base
                    sx = hx[j0] + a * (hx[j0 + 1] - hx[j0])
                    sth = hth[j0] + a * (hth[j0 + 1] - hth[j0])
                    sw = hw[j0] + a * (hw[j0 + 1] - hw[j0])
                xm, thm, fields = self._sense(real, j, tf, sx, sth, sw)
                t_meas_ns = t_start_ns + int(round(tf * 1e9))
                w.measurement(t_meas_ns, xm, thm, **fields)
                self.counts[0] += 1
                if self.raw:
                    w.raw(t_meas_ns, _raw_line(tf, xm, thm, fields))
                if prev is None:
                    thc, vx, vth = thm, 0.0, 0.0
                else:
                    thc = prev[2] + math.remainder(thm - prev[3], TWO_PI)
                    dtf = max(tf - prev[0], 1e-6)
                    vx, vth = (xm - prev[1]) / dtf, (thc - prev[2]) / dtf
                prev = (tf, xm, thc, thm)
                j += 1
                if abs(thc) > fall:
                    reason, end_t, stop = "fall", tf, True
                    break
                u = ctrl(tf, xm, vx, thc, vth)
                w.command(t_start_ns + int(round(t * 1e9)), u)
                self.counts[1] += 1
                eng.send(command_map(u, self.truth, self.effects))
            if stop or k == n_steps:
                break
            eng.step()
        w.end_episode(t_start_ns + int(round(end_t * 1e9)), reason)
        return reason, end_t


def _raw_line(t: float, x: float, theta: float, fields: Mapping[str, float]) -> str:
    """A serial line as a rig would send it (ms, mm, mrad, mrad/s)."""
    if "range_neg" in fields:
        return (f"F {t * 1e3:.0f} {fields['range_neg'] * 1e3:.0f} {fields['range_pos'] * 1e3:.0f} "
                f"{fields['gyro'] * 1e3:.1f}")
    return f"F {t * 1e3:.0f} {x * 1e3:.3f} {theta * 1e3:.2f}"


def simulate(config: RigConfig) -> RigResult:
    """Run the rig of ``config`` and write ``config.out``; a summary of what was written.
    An existing file at ``config.out`` is refused before any work unless ``config.force``;
    the log is written as ``OUT.partial`` and renamed when it is complete."""
    from s2r_sysid.outputs import check_output_file

    wall0 = time.perf_counter()
    preset = get_preset(config.preset)
    cat = config.catalogue or builtin_catalogue()
    truth, active = resolve_truth(preset, overrides=config.overrides, effects=config.effects, catalogue=cat)
    check_output_file(config.out, option="--out", force=config.force, force_flag="--force", keep_existing=True)
    effects = cat.active(active)
    engine = make_engine(config.engine, truth, active, track_half_length=preset.track_half_length,
                         catalogue=cat)
    chain = preset.sensor_chain(truth, active)
    # spawn(5) keeps the first four streams of spawn(4): old seeds give the same files
    seeds = np.random.SeedSequence(config.seed).spawn(5)
    rng_plan, rng_init, rng_ctrl, rng_sensor, rng_meta = (np.random.default_rng(s) for s in seeds)
    del rng_plan  # reserved for future schedule randomisation
    needs_gain = config.experiment in ("balance", "mixed")
    gain = X.lqr_gain(truth, effects, preset.clock.period) if needs_gain else None
    rig = rig_metadata(config, preset, truth, active, rng=rng_meta)
    out = config.out
    episodes = []
    min_len = max(1.0, 5 * preset.clock.period)
    with LogWriter(out, rig=rig) as writer:
        ep = _Episode(engine=engine, writer=writer, preset=preset, truth=truth, active_effects=effects,
                      chain=chain, rng_init=rng_init, rng_ctrl=rng_ctrl, rng_sensor=rng_sensor,
                      gain=gain, raw=config.raw)
        t_run = 0.0
        duration = float(config.duration)
        for block in X.blocks(config.experiment, duration):
            while block.end_s - t_run >= min(min_len, duration):
                max_len = block.end_s - t_run
                if block.kind == "balance":
                    max_len = min(max_len, preset.max_balance_s)
                final = t_run + max_len >= duration - 1e-9
                t_ns = config.start_time_ns + int(round(t_run * 1e9))
                reason, length = ep.run(block.kind, t_ns, max_len, final=final)
                episodes.append((block.kind, reason, length))
                t_run += length + preset.reset_s
            if t_run >= duration:
                break
    return RigResult(path=out, episodes=tuple(episodes), measurements=ep.counts[0],
                     commands=ep.counts[1], active_effects=active, truth=truth.to_dict(),
                     wall_s=time.perf_counter() - wall0)


class _NoLog:
    """A writer that keeps nothing (closed-loop runs that need no log)."""

    def start_episode(self, *a, **k):
        pass

    measurement = command = raw = end_episode = start_episode


def run_controller(preset: str, controller_factory, *, episodes: int, duration: float, seed: int,
                   overrides: Mapping[str, float] | None = None, fall_angle: float | None = None,
                   engine: str = "mujoco", out: Path | None = None) -> list[tuple[str, float]]:
    """Balance episodes of ``duration`` s on the virtual rig ``preset`` under the controller
    ``controller_factory()`` makes for each episode (called as ``u = c(t, x, x_dot, theta,
    theta_dot)`` on each measured frame, velocities differenced as the rig's own
    controller sees them). Returns ``(end reason, length s)`` per episode: ``fall`` (the
    measured angle beyond ``fall_angle``, default the preset's), ``track_limit`` or
    ``end_of_run`` (it lasted the duration). ``out``: also write the episodes as a log."""
    p = get_preset(preset)
    cat = builtin_catalogue()
    truth, active = resolve_truth(p, overrides=overrides, catalogue=cat)
    effects = cat.active(active)
    eng = make_engine(engine, truth, active, track_half_length=p.track_half_length, catalogue=cat)
    chain = p.sensor_chain(truth, active)
    seeds = np.random.SeedSequence(seed).spawn(5)
    _, rng_init, rng_ctrl, rng_sensor, _ = (np.random.default_rng(s) for s in seeds)
    results = []

    def loop(writer):
        ep = _Episode(engine=eng, writer=writer, preset=p, truth=truth, active_effects=effects, chain=chain,
                      rng_init=rng_init, rng_ctrl=rng_ctrl, rng_sensor=rng_sensor, gain=None, raw=False)
        t_run = 0.0
        for _ in range(episodes):
            reason, length = ep.run("balance", DEFAULT_START_NS + int(round(t_run * 1e9)), duration, final=True,
                                    controller=controller_factory(), fall_angle=fall_angle)
            results.append((reason, length))
            t_run += length + p.reset_s

    if out is None:
        loop(_NoLog())
    else:
        cfg = RigConfig(preset=preset, experiment="balance", duration=episodes * (duration + p.reset_s),
                        seed=seed, out=Path(out), overrides=dict(overrides or {}))
        with LogWriter(out, rig=rig_metadata(cfg, p, truth, active, rng=np.random.default_rng(seeds[4]))) as w:
            loop(w)
    return results


def run_rig(config: RigConfig) -> Path:
    """Simulate the rig of ``config``; returns the written log's path."""
    return simulate(config).path


def default_out(preset: str, experiment: str, seed: int) -> Path:
    return Path(os.path.join("logs", f"rig-{preset}-{experiment}-{seed}.mcap"))
