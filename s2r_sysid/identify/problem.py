"""The identification problem, shared by the CasADi and scipy solvers.

Unknowns, both scaled to order 1:

* free parameters ``xi``: ``value = start + scale * xi`` (``scale`` from the parameter
  definition or the start value, whichever is larger);
* every window's initial state ``zeta`` (N, 4): ``state0 = guess + STATE_SCALE * zeta``,
  tied to the measurements by the residuals at the window's first nodes.

Residuals are ``(model - measured) / sigma`` for x and theta at every node of every
window, under a soft-L1 loss of scale ``loss_scale`` (in sigma units: sensor spikes cost
linearly, not quadratically). Two quadratic priors are added to the objective:

* a weak one, ``prior_weight * |xi|^2``, keeps directions nothing determines at the start
  values (``identifiability`` reports them);
* Gaussian priors ``((value - mean) / std)^2`` for measured values (rig metadata,
  ``--prior``): the same units as the residuals, so a prior of 5% weighs as much as the
  data say about that parameter and no more.

``prior_residuals(xi)`` gives both as least-squares rows (``a * (xi - c)``), for any solver.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from s2r_sysid.effects.base import Catalogue, Effect
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.windows import WindowSet
from s2r_sysid.params import ParameterSet

#: Scales of the window initial-state corrections (m, m/s, rad, rad/s).
STATE_SCALE = np.array([0.01, 0.1, 0.02, 0.5])
#: Smallest motor time constant when motor lag is fitted, s (keeps exp(-h/tau) finite).
MIN_MOTOR_TAU = 1e-4


@dataclass(frozen=True)
class FitProblem:
    """Everything a solver needs; numbers only (no solver objects)."""

    catalogue: Catalogue
    effects: tuple[str, ...]
    start: ParameterSet  # fixed parameters hold their fixed values here
    free: tuple[str, ...]
    windows: WindowSet
    guess: np.ndarray  # (N, 4) initial-state guesses
    sigma: np.ndarray  # (2,) residual scale for x (m) and theta (rad)
    loss_scale: float | None = 3.0  # None: plain least squares
    prior_weight: float = 1e-3
    latency_bracket: tuple[float, float] = (0.0, 0.0)
    scales: Mapping[str, float] = field(default_factory=dict)
    lower: Mapping[str, float] = field(default_factory=dict)
    upper: Mapping[str, float] = field(default_factory=dict)
    #: Gaussian priors on free parameters: name -> (mean, std), SI units.
    priors: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def active(self) -> tuple[Effect, ...]:
        return self.catalogue.active(self.effects)

    @property
    def names(self) -> tuple[str, ...]:
        """Every parameter, in catalogue order (the solvers' full parameter vector)."""
        return tuple(p.name for p in self.catalogue.parameters)

    @property
    def n_free(self) -> int:
        return len(self.free)

    def xi_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([(self.lower[n] - self.start[n]) / self.scales[n] for n in self.free])
        hi = np.array([(self.upper[n] - self.start[n]) / self.scales[n] for n in self.free])
        return lo, hi

    def prior_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The priors as least-squares rows ``a * (xi[index] - c)``: ``(index, a, c)``.

        First the weak prior on every free parameter (``a = sqrt(prior_weight)``, ``c = 0``),
        then one row per Gaussian prior (``a = scale / std``, ``c = (mean - start) / scale``).
        """
        idx = list(range(self.n_free))
        a = [np.sqrt(self.prior_weight)] * self.n_free
        c = [0.0] * self.n_free
        for n, (mean, std) in self.priors.items():
            j = self.free.index(n)
            idx.append(j)
            a.append(self.scales[n] / std)
            c.append((mean - self.start[n]) / self.scales[n])
        return np.array(idx, dtype=int), np.array(a, float), np.array(c, float)

    def prior_residuals(self, xi: np.ndarray) -> np.ndarray:
        """The prior rows at ``xi`` (their squares add to the objective)."""
        idx, a, c = self.prior_rows()
        return a * (np.asarray(xi, float)[idx] - c)

    def prior_information(self) -> np.ndarray:
        """(P, P) information of the Gaussian priors alone, in ``xi`` coordinates."""
        info = np.zeros((self.n_free, self.n_free))
        for n, (_mean, std) in self.priors.items():
            j = self.free.index(n)
            info[j, j] += (self.scales[n] / std) ** 2
        return info

    def values(self, xi: np.ndarray) -> dict[str, float]:
        """All parameter values for scaled free values ``xi``."""
        out = self.start.to_dict()
        for n, v in zip(self.free, np.asarray(xi, float)):
            # IPOPT may step a hair outside a bound (bound_relax_factor): clip
            out[n] = float(np.clip(self.start[n] + self.scales[n] * v, self.lower[n], self.upper[n]))
        return out

    def xi_of(self, values: Mapping[str, float]) -> np.ndarray:
        return np.array([(values[n] - self.start[n]) / self.scales[n] for n in self.free])

    def measured_states(self, zeta: np.ndarray) -> np.ndarray:
        """(N, 4) window initial states as the sensors would see them."""
        return self.guess + STATE_SCALE * np.asarray(zeta).reshape(self.guess.shape)

    def states(self, zeta: np.ndarray, values: Mapping[str, float]) -> np.ndarray:
        """(N, 4) true window initial states for parameter ``values``."""
        from s2r_sysid.sim.ops import NUMPY

        g = self.measured_states(zeta)
        true = measured_to_true(NUMPY, tuple(g.T), self.windows.t[:, 0], values, self.active)
        return np.stack(true, axis=-1)

    def zeta_of(self, states: np.ndarray, values: Mapping[str, float]) -> np.ndarray:
        """Inverse of ``states``: scaled corrections for true initial states."""
        from s2r_sysid.sim.ops import NUMPY

        zero = np.zeros_like(states)
        # measured_to_true subtracts additive sensor offsets: add them back
        offs = np.stack(measured_to_true(NUMPY, tuple(zero.T), self.windows.t[:, 0], values, self.active), -1)
        measured = np.asarray(states) - offs
        return (measured - self.guess) / STATE_SCALE


def measured_to_true(ops, state, t0, p, effects):
    """Invert the sensor-side effects (additive offsets, e.g. gyro drift) at ``t0`` s:
    the true ``(x, x_dot, theta, theta_dot)`` whose measurement is ``state``."""
    from s2r_sysid.sim import analytic

    x, xd, th, thd = state
    dt = 1e-3
    xm0, thm0 = analytic.measure(ops, x, th, t0, p, effects)
    xm1, thm1 = analytic.measure(ops, x, th, t0 + dt, p, effects)
    off_x, off_th = xm0 - x, thm0 - th
    rate_x, rate_th = (xm1 - xm0) / dt, (thm1 - thm0) / dt
    return (x - off_x, xd - rate_x, th - off_th, thd - rate_th)


def build_problem(catalogue: Catalogue, windows: WindowSet, *, effects: tuple[str, ...],
                  start: ParameterSet, free: tuple[str, ...], guess: np.ndarray, sigma: np.ndarray,
                  latency_bracket: tuple[float, float] | None = None, loss_scale: float | None = 3.0,
                  prior_weight: float = 1e-3,
                  priors: Mapping[str, tuple[float, float]] | None = None) -> FitProblem:
    """Scales and effective bounds for the free parameters, checked. ``priors`` on
    parameters that are not free are dropped (they are fixed or switched off)."""
    scales, lower, upper = {}, {}, {}
    for n in free:
        d = catalogue.parameter(n)
        if d.effect is not None and d.effect not in effects:
            raise S2RError(f"parameter {n} belongs to effect {d.effect}, which is not in --effects")
        lo, hi = d.lower, d.upper
        if n == "motor_tau":
            lo = max(lo, MIN_MOTOR_TAU)
        if n == "latency" and latency_bracket is not None:
            lo, hi = max(lo, latency_bracket[0]), min(hi, latency_bracket[1])
        lower[n], upper[n] = lo, hi
        scales[n] = max(abs(start[n]), d.scale)
    st = dict(start.to_dict())
    for n in free:
        st[n] = float(np.clip(st[n], lower[n], upper[n]))
    start = start.replace(st)
    bracket = latency_bracket if latency_bracket is not None else (start["latency"], start["latency"])
    pri = {}
    for n, (mean, std) in dict(priors or {}).items():
        if n in free:
            if not (np.isfinite(mean) and np.isfinite(std) and std > 0):
                raise S2RError(f"prior {n} = {mean!r} +- {std!r}: the std must be a positive number")
            pri[n] = (float(mean), float(std))
    return FitProblem(catalogue, tuple(effects), start, tuple(free), windows, np.asarray(guess, float),
                      np.asarray(sigma, float), loss_scale, prior_weight, tuple(bracket), scales, lower, upper,
                      pri)


def noise_sigma(windows: WindowSet, *, floor=(1e-4, 5e-4)) -> np.ndarray:
    """Robust per-channel noise level (m, rad): the scatter of the measurements about a
    local cubic (Savitzky-Golay, 9 frames), with a floor."""
    from scipy.signal import savgol_filter

    out = []
    for c in range(2):
        vals = []
        for ep in windows.episodes:
            v = np.asarray(ep.x if c == 0 else ep.theta_unwrapped, float)
            v = v[np.isfinite(v)]
            if v.size > 9:
                vals.append(v - savgol_filter(v, 9, 3))
        res = np.concatenate(vals) if vals else np.zeros(1)
        mad = 1.4826 * np.median(np.abs(res - np.median(res))) * np.sqrt(9.0 / 5.0)
        out.append(max(mad, floor[c]))
    return np.array(out)


def soft_l1(r: np.ndarray, c: float | None) -> np.ndarray:
    """The soft-L1 loss ``2 c^2 (sqrt(1 + (r/c)^2) - 1)`` (quadratic near 0); ``r^2``
    for ``c = None``."""
    if c is None:
        return r**2
    return 2.0 * c * c * (np.sqrt(1.0 + (r / c) ** 2) - 1.0)


def robust_weights(r: np.ndarray, c: float | None) -> np.ndarray:
    """Gauss-Newton weights of the soft-L1 loss: ``d rho / d(r^2)``, 1 near 0."""
    if c is None:
        return np.ones_like(r)
    return 1.0 / np.sqrt(1.0 + (r / c) ** 2)
