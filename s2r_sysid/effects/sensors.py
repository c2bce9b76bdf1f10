"""Pluggable sensor models: what happens between the true state and a logged frame.

A sensor model corrupts named channels of measurement frames (``x`` m, ``theta`` rad,
``x_dot`` m/s, ``theta_dot`` rad/s, ``range_neg``/``range_pos`` m, ``gyro`` rad/s, ...).
Each model draws its random numbers once for all frame times (``draw``), then corrupts
frames by index (``corrupt``), so the same realisation serves a whole recorded series
(``index = slice(None)``) and a closed-loop rig that needs frame ``k`` now
(``index = k``). Same seed, same corruption.

Models: ``GaussianNoise``, ``GyroDrift`` (integrated-gyro bias drift: the MuJoCo-side
realisation of the ``gyro_bias`` effect), ``RandomWalk`` (integrated gyro noise),
``Quantise`` (ultrasonic sensors give whole millimetres), ``Outliers`` (spikes).
Timing: ``FrameClock`` (frame period with jitter) and ``SensorTiming`` (sensing latency:
a frame at ``t`` shows the state at ``t - latency``).

A user model is any object with ``channel``, ``draw(t, rng)`` and
``corrupt(values, draws, index)``; put it in a ``SensorChain``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from s2r_sysid.errors import S2RError


@runtime_checkable
class SensorModel(Protocol):
    """Corrupts one channel. ``draw`` returns per-frame random numbers (or ``None``)."""

    channel: str

    def draw(self, t: np.ndarray, rng: np.random.Generator) -> Any: ...

    def corrupt(self, values, draws, index): ...


def _check_nonneg(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise S2RError(f"{name} = {value!r} must be a finite number >= 0")
    return v


@dataclass(frozen=True)
class GaussianNoise:
    """Additive white noise of standard deviation ``std`` (channel units)."""

    channel: str
    std: float

    def __post_init__(self):
        _check_nonneg(f"GaussianNoise({self.channel}).std", self.std)

    def draw(self, t, rng):
        return rng.normal(0.0, self.std, size=np.shape(t)) if self.std > 0 else None

    def corrupt(self, values, draws, index):
        return values if draws is None else values + draws[index]


@dataclass(frozen=True)
class GyroDrift:
    """Integrated-gyro bias: ``value + rate * t`` (rad/s times s since episode start)."""

    channel: str = "theta"
    rate: float = 0.0

    def draw(self, t, rng):
        return np.asarray(t, dtype=float)

    def corrupt(self, values, draws, index):
        return values + self.rate * draws[index]


@dataclass(frozen=True)
class RandomWalk:
    """Integrated white gyro noise: a random walk of ``density`` (channel units / sqrt(s))."""

    channel: str = "theta"
    density: float = 0.0

    def __post_init__(self):
        _check_nonneg(f"RandomWalk({self.channel}).density", self.density)

    def draw(self, t, rng):
        t = np.asarray(t, dtype=float)
        if self.density == 0 or t.size == 0:
            return None
        dt = np.diff(t, prepend=t[0])
        return np.cumsum(rng.normal(0.0, 1.0, size=t.shape) * self.density * np.sqrt(np.maximum(dt, 0)))

    def corrupt(self, values, draws, index):
        return values if draws is None else values + draws[index]

    def advance(self, state, dt: float, rng):
        """One frame of the walk ``dt`` s after the last (``SensorChain.stream``):
        ``(new state, draws for that frame)``."""
        walk = 0.0 if state is None else state
        if self.density > 0:
            walk += float(rng.normal()) * self.density * float(np.sqrt(max(dt, 0.0)))
        return walk, np.array([walk])


@dataclass(frozen=True)
class Quantise:
    """Rounds to whole multiples of ``step`` (e.g. 0.001 m for an ultrasonic sensor)."""

    channel: str
    step: float

    def __post_init__(self):
        if not (float(self.step) > 0):
            raise S2RError(f"Quantise({self.channel}).step = {self.step!r} must be > 0")

    def draw(self, t, rng):
        return None

    def corrupt(self, values, draws, index):
        return np.round(np.asarray(values) / self.step) * self.step


@dataclass(frozen=True)
class Outliers:
    """With ``probability`` per frame, adds a spike of +-``magnitude`` x U(0.5, 1.5)."""

    channel: str
    probability: float
    magnitude: float

    def __post_init__(self):
        if not (0.0 <= float(self.probability) <= 1.0):
            raise S2RError(f"Outliers({self.channel}).probability = {self.probability!r} is outside [0, 1]")
        _check_nonneg(f"Outliers({self.channel}).magnitude", self.magnitude)

    def draw(self, t, rng):
        n = np.shape(t)
        hit = rng.random(n) < self.probability
        size = rng.choice([-1.0, 1.0], size=n) * self.magnitude * rng.uniform(0.5, 1.5, size=n)
        return np.where(hit, size, 0.0)

    def corrupt(self, values, draws, index):
        return values + draws[index]


@dataclass(frozen=True)
class FrameClock:
    """Frame times: period ``period`` s with uniform jitter of +-``jitter`` s per frame."""

    period: float
    jitter: float = 0.0

    def __post_init__(self):
        if not (float(self.period) > 0):
            raise S2RError(f"frame period = {self.period!r} s must be > 0")
        if not (0 <= float(self.jitter) < float(self.period)):
            raise S2RError(f"frame jitter = {self.jitter!r} s must be in [0, period {self.period:g} s)")

    def times(self, duration: float, rng: np.random.Generator, *, start: float = 0.0) -> np.ndarray:
        """Frame times in ``[start, start + duration]`` s (exact multiples of the period
        when there is no jitter)."""
        if self.jitter == 0:
            n = int(np.floor(duration / self.period + 1e-9)) + 1
            return start + self.period * np.arange(n, dtype=float)
        n = int(np.ceil(duration / max(self.period - self.jitter, 1e-9))) + 2
        steps = self.period + rng.uniform(-self.jitter, self.jitter, size=n)
        t = start + np.concatenate([[0.0], np.cumsum(steps)])
        return t[t <= start + duration + 1e-12]


@dataclass(frozen=True)
class SensorTiming:
    """When frames are taken (``clock``) and how stale they are (``latency`` s)."""

    clock: FrameClock
    latency: float = 0.0

    def __post_init__(self):
        _check_nonneg("sensing latency", self.latency)


@dataclass(frozen=True)
class SensorChain:
    """Sensor models applied in order to frames of named channels."""

    models: tuple = ()

    def __post_init__(self):
        for m in self.models:
            if not isinstance(m, SensorModel):
                raise S2RError(f"{m!r} is not a sensor model (needs channel, draw, corrupt)")

    def with_model(self, model) -> SensorChain:
        return SensorChain(tuple(self.models) + (model,))

    def realise(self, t, rng: np.random.Generator) -> Realisation:
        """Draw every model's random numbers for frames at ``t`` (s since episode start)."""
        t = np.asarray(t, dtype=float)
        return Realisation(self, t, tuple(m.draw(t, rng) for m in self.models))

    def apply(self, t, values: Mapping[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Corrupt whole series at once."""
        return self.realise(t, rng).corrupt(values)

    def stream(self, rng: np.random.Generator) -> Stream:
        """The chain realised one frame at a time, for a device that learns its frame
        times only as they come (``rig serve``)."""
        return Stream(self, rng)


class Stream:
    """``SensorChain.stream``: ``corrupt(values, t)`` for one frame at ``t`` (s since the
    episode start, increasing). Each model draws for that one frame; a model with an
    ``advance(state, dt, rng)`` method (``RandomWalk``) carries its state from frame to
    frame. ``reset()`` starts a new episode."""

    def __init__(self, chain: SensorChain, rng: np.random.Generator):
        self.chain = chain
        self.rng = rng
        self.reset()

    def reset(self) -> None:
        self._state: list = [None] * len(self.chain.models)
        self._t: float | None = None

    def corrupt(self, values: Mapping[str, float], t: float) -> dict[str, float]:
        out = dict(values)
        dt = 0.0 if self._t is None else max(t - self._t, 0.0)
        self._t = t
        ta = np.array([t])
        for i, m in enumerate(self.chain.models):
            advance = getattr(m, "advance", None)
            if advance is not None:
                self._state[i], draws = advance(self._state[i], dt, self.rng)
            else:
                draws = m.draw(ta, self.rng)
            if m.channel in out:
                out[m.channel] = float(np.asarray(m.corrupt(out[m.channel], draws, 0)))
        return out


@dataclass(frozen=True)
class Realisation:
    """One random realisation of a chain for fixed frame times."""

    chain: SensorChain
    t: np.ndarray
    draws: tuple = field(repr=False)

    def corrupt(self, values: Mapping[str, Any], index: Any = slice(None)) -> dict[str, Any]:
        """Corrupted copy of ``values`` (channel -> frame value(s) at ``t[index]``)."""
        out = dict(values)
        for model, draws in zip(self.chain.models, self.draws):
            if model.channel in out:
                out[model.channel] = model.corrupt(out[model.channel], draws, index)
        return out


def sample_delayed(t_hist: np.ndarray, values: np.ndarray, t_frames, latency: float) -> np.ndarray:
    """Values of a sampled history at ``t_frames - latency`` (linear interpolation)."""
    return np.interp(np.asarray(t_frames, dtype=float) - latency, t_hist, values)


def chain_from_effects(params: Mapping[str, float], effects: Sequence[str],
                       extra: Sequence = ()) -> SensorChain:
    """The sensor chain that realises the active sensor-side catalogue effects on MuJoCo
    readings (``gyro_bias`` -> ``GyroDrift``), followed by ``extra`` models."""
    models = []
    if "gyro_bias" in effects:
        models.append(GyroDrift("theta", float(params["gyro_bias"])))
    return SensorChain(tuple(models) + tuple(extra))
