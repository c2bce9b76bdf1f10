"""Experiments of the virtual rig: what the controller does in each episode.

* ``swing``: the pole hangs (theta = pi plus a small random perturbation); the cart is
  driven by a pseudo-random binary sequence (amplitude and switching interval drawn from
  the preset's ranges) under a weak PD position hold; when the cart is far from centre
  the next PRBS level points back toward it, so it stays on the track.
* ``balance``: episodes start near upright (|theta| < 0.08 rad) under an LQR computed
  from the linearised analytic model of the truth (rigid body and friction), with PRBS
  dither; an episode ends at a fall (|theta| > the preset's fall angle) or at the track
  limit switch, then the rig resets.
* ``mixed``: alternating blocks of ``swing`` (20 s) and ``balance`` (20 s).
* ``step``: as ``swing``, but the excitation is a square wave: +-amplitude (the middle of
  the preset's swing amplitudes), switched every ``STEP_S`` s.
* ``chirp``: as ``swing``, but the excitation is a sine sweeping from ``CHIRP_HZ[0]`` to
  ``CHIRP_HZ[1]`` Hz (linear in frequency) over ``CHIRP_S`` s, then again.

Controllers see only measured frames; velocities come from differencing them, as on a
real rig.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from s2r_sysid.control import linearise, zoh
from s2r_sysid.errors import S2RError

EXPERIMENTS = ("swing", "balance", "mixed", "step", "chirp")
#: experiments whose episodes start hanging under an excitation and a PD position hold
EXCITATIONS = ("swing", "step", "chirp")
STEP_S = 1.5  # s between the steps' switches
CHIRP_HZ = (0.2, 3.0)
CHIRP_S = 20.0

#: Block lengths of the ``mixed`` experiment, s of log time.
MIXED_BLOCK_S = {"swing": 20.0, "balance": 20.0}


def check_experiment(name: str) -> str:
    if name not in EXPERIMENTS:
        raise S2RError(f"--experiment {name!r}: unknown experiment; known: {', '.join(EXPERIMENTS)}")
    return name


@dataclass(frozen=True)
class Block:
    """A stretch of the run doing one kind of episode: ``kind`` until ``end_s``."""

    kind: str
    end_s: float


def blocks(experiment: str, duration: float):
    """The run's blocks in order (an endless sequence for ``mixed``)."""
    check_experiment(experiment)
    if experiment != "mixed":
        yield Block(experiment, duration)
        return
    t = 0.0
    kinds = ("swing", "balance")
    i = 0
    while t < duration:
        kind = kinds[i % 2]
        t = min(duration, t + MIXED_BLOCK_S[kind])
        yield Block(kind, t)
        i += 1


class Prbs:
    """A random binary level: +-amplitude, held for random intervals (s)."""

    def __init__(self, rng: np.random.Generator, amplitude: tuple[float, float], switch_s: tuple[float, float]):
        self.rng = rng
        self.amp = amplitude
        self.switch = switch_s
        self.t_next = -1.0
        self.level = 0.0

    def value(self, t: float, *, prefer: float = 0.0) -> float:
        """Level at ``t``; at a switch the new sign is random, or ``prefer``'s sign if set."""
        if t >= self.t_next:
            sign = math.copysign(1.0, prefer) if prefer else (1.0 if self.rng.random() < 0.5 else -1.0)
            lo, hi = self.amp
            self.level = sign * (lo if lo == hi else self.rng.uniform(lo, hi))
            self.t_next = t + self.rng.uniform(*self.switch)
        return self.level


def hold_gains(params: Mapping[str, float], *, track_half_length: float, amplitude: float,
               loop_delay: float) -> tuple[float, float]:
    """PD position-hold gains ``(kp u/m, kd u/(m/s))`` for the swing experiment.

    The hold is a damped spring (damping ratio 0.7) stiff enough that a PRBS level of
    ``amplitude`` settles within 0.4 of the half-length, but no faster than
    ``0.5 / loop_delay`` rad/s so that the loop stays stable with the rig's delays."""
    m = float(params["mass_cart"]) + float(params["mass_pole"])
    fmax = float(params["force_max"])
    w_needed = math.sqrt(amplitude * fmax / (m * 0.4 * track_half_length))
    w = min(w_needed, 0.5 / max(loop_delay, 1e-3))
    kp = m * w**2 / fmax
    kd = max(0.0, 2 * 0.7 * w * m - float(params["cart_viscous"])) / fmax
    return kp, kd


class SwingController:
    """PRBS excitation plus a PD hold of the cart near the centre; when the cart is
    heading out (``x + 0.3 s * x_dot`` beyond 0.35 of the half-length) the next PRBS
    level points back toward the centre."""

    def __init__(self, rng: np.random.Generator, *, track_half_length: float,
                 amplitude: tuple[float, float], switch_s: tuple[float, float],
                 gains: tuple[float, float]):
        self.prbs = Prbs(rng, amplitude, switch_s)
        self.h = float(track_half_length)
        self.kp, self.kd = gains

    def __call__(self, t: float, x: float, x_dot: float, theta: float, theta_dot: float) -> float:
        ahead = x + 0.3 * x_dot
        prefer = -ahead if abs(ahead) > 0.35 * self.h else 0.0
        u = self.prbs.value(t, prefer=prefer) - self.kp * x - self.kd * x_dot
        return max(-1.0, min(1.0, u))


class StepController:
    """A square wave of +-``amplitude`` switched every ``switch_s`` s, plus the PD hold."""

    def __init__(self, *, amplitude: float, switch_s: float, gains: tuple[float, float]):
        self.amp = float(amplitude)
        self.switch = float(switch_s)
        self.kp, self.kd = gains

    def __call__(self, t: float, x: float, x_dot: float, theta: float, theta_dot: float) -> float:
        level = self.amp if int(math.floor(t / self.switch)) % 2 == 0 else -self.amp
        return max(-1.0, min(1.0, level - self.kp * x - self.kd * x_dot))


class ChirpController:
    """``amplitude * sin(phase)``, the frequency sweeping linearly over ``hz`` in
    ``sweep_s`` s (then again), plus the PD hold."""

    def __init__(self, *, amplitude: float, hz: tuple[float, float], sweep_s: float, gains: tuple[float, float]):
        self.amp = float(amplitude)
        self.f0, self.f1 = (float(f) for f in hz)
        self.sweep = float(sweep_s)
        self.kp, self.kd = gains

    def __call__(self, t: float, x: float, x_dot: float, theta: float, theta_dot: float) -> float:
        tau = t % self.sweep
        phase = 2 * math.pi * (self.f0 * tau + 0.5 * (self.f1 - self.f0) / self.sweep * tau**2)
        return max(-1.0, min(1.0, self.amp * math.sin(phase) - self.kp * x - self.kd * x_dot))


def excitation(kind: str, rng: np.random.Generator, *, track_half_length: float, amplitude: tuple[float, float],
               switch_s: tuple[float, float], gains: tuple[float, float]):
    """The controller of an excitation experiment (``EXCITATIONS``): ``u = c(t, x, x_dot,
    theta, theta_dot)``; ``rig run`` and ``record`` use the same ones."""
    if kind == "swing":
        return SwingController(rng, track_half_length=track_half_length, amplitude=amplitude, switch_s=switch_s,
                               gains=gains)
    if kind == "step":
        return StepController(amplitude=0.5 * (amplitude[0] + amplitude[1]), switch_s=STEP_S, gains=gains)
    if kind == "chirp":
        return ChirpController(amplitude=0.5 * (amplitude[0] + amplitude[1]), hz=CHIRP_HZ, sweep_s=CHIRP_S,
                               gains=gains)
    raise S2RError(f"--experiment {kind!r}: not an excitation; known: {', '.join(EXCITATIONS)}")


def lqr_gain(params: Mapping[str, float], effects: Sequence, period: float) -> np.ndarray:
    """Discrete LQR gain ``K`` (u = -K s, u normalised) at frame period ``period`` s."""
    from scipy.linalg import solve_discrete_are

    a, b = linearise(params, effects)
    ad, bd = zoh(a, b * float(params["force_max"]), period)
    q = np.diag([1 / 0.2**2, 1 / 1.0**2, 1 / 0.05**2, 1 / 1.0**2])
    r = np.array([[1 / 0.5**2]])
    try:
        p = solve_discrete_are(ad, bd, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise S2RError(f"cannot compute a balancing controller for these parameters: {exc}") from None
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    return k.ravel()


class BalanceController:
    """LQR on the measured state plus PRBS dither."""

    def __init__(self, gain: np.ndarray, rng: np.random.Generator, *, dither: float):
        self.k = [float(v) for v in gain]
        self.dither = Prbs(rng, (dither, dither), (0.05, 0.3)) if dither > 0 else None

    def __call__(self, t: float, x: float, x_dot: float, theta: float, theta_dot: float) -> float:
        k = self.k
        u = -(k[0] * x + k[1] * x_dot + k[2] * theta + k[3] * theta_dot)
        if self.dither is not None:
            u += self.dither.value(t)
        return max(-1.0, min(1.0, u))
