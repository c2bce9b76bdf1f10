"""The identified model as a stochastic forecaster: ``compare --model ensemble``.

A point forecast of an unstable system stops meaning much past a few of its time
constants: from a pole balanced by the rig's controller, the model's pole falls one way
or the other after about 0.5 s of open loop, and its RMSE then counts which way it fell.
A least-squares predictor such as the ARX anchor estimates the *mean* of what follows
instead. The fair physical counterpart is the mean of the identified model under the
noise the data show, which this module computes.

The stochastic model: the identified model (its parameters and effects unchanged) with
white process noise on the two accelerations, ``dv = a dt + q_x dW`` and
``dw = alpha dt + q_theta dW`` (``q`` in m/s^1.5 and rad/s^1.5), applied as a kick of
``q sqrt(dt) N(0, 1)`` to the velocities after each measurement interval
(``sim.analytic.integrate``'s ``disturb``). Each window's initial state is the point
estimate of the scoring protocol (``identify.score.estimate_states``).

The two intensities are chosen on the training logs alone, like the ARX's orders: on
their windows (the compare's length and stride), by the ensemble's mean CRPS (the
continuous ranked probability score, a proper score: it rewards a spread that matches the
errors, not a small or a large one) over every node, ``q_theta`` on theta's CRPS and
``q_x`` on x's, coordinate by coordinate over ``THETA_GRID`` and ``X_GRID`` (theta, then
x, then theta again), with common random numbers for every candidate.

The forecast scored by ``compare`` is the mean of ``members`` runs (seeded): row
``identified_ensemble``. Its JSON entry carries an ``ensemble`` key: the intensities, the
calibration table, and the CRPS of the point and the ensemble forecast on the scored
windows (the point forecast's CRPS is its mean absolute error).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from s2r_sysid.effects.base import Effect
from s2r_sysid.errors import check_range
from s2r_sysid.identify.score import WindowErrors, estimate_states, window_errors
from s2r_sysid.identify.windows import WindowSet, predict

#: Candidate ``q_theta`` (rad/s^1.5) and ``q_x`` (m/s^1.5) of the calibration.
THETA_GRID = (0.0, 0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0)
X_GRID = (0.0, 0.003, 0.01, 0.03, 0.1, 0.3)
#: Errors beyond this (m or rad) are clipped, as ``compare`` clips diverged runs.
CLIP = 1e3
#: Most window runs (windows x members) simulated in one batch.
BATCH_RUNS = 20000
#: Allowed run counts (``members``, ``calibration_members``; ``compare --members``).
MEMBERS_RANGE = (2, 1000)
#: Largest process-noise intensity accepted (m/s^1.5 or rad/s^1.5).
MAX_NOISE = 1e3


@dataclass(frozen=True)
class EnsembleOptions:
    """``members``: runs averaged for the scored forecast; ``calibration_members``: runs
    per candidate while the intensities are chosen; ``seed``: every draw."""

    members: int = 64
    calibration_members: int = 16
    seed: int = 0

    def __post_init__(self):
        lo, hi = MEMBERS_RANGE
        for name in ("members", "calibration_members"):
            object.__setattr__(self, name, int(check_range(f"ensemble {name}", getattr(self, name), low=lo, high=hi,
                                                           integer=True)))
        object.__setattr__(self, "seed", int(check_range("ensemble seed", self.seed, low=0, integer=True)))


@dataclass(frozen=True)
class ProcessNoise:
    """White-noise intensities on the cart (``x``, m/s^1.5) and pole (``theta``,
    rad/s^1.5) accelerations."""

    x: float
    theta: float

    def __post_init__(self):
        for name in ("x", "theta"):
            check_range(f"process noise {name}", getattr(self, name), low=0.0, high=MAX_NOISE)

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.theta], float)


def _runs(windows: WindowSet, p: Mapping[str, float], effects: Sequence[Effect], states0: np.ndarray,
          noise: ProcessNoise, xi: np.ndarray, *, gravity: float) -> np.ndarray:
    """(K, N, M+1, 2) predictions of ``K = xi.shape[0]`` runs with the noise draws ``xi``
    (K, N, M, 2), in batches of at most ``BATCH_RUNS`` window runs."""
    k, n = xi.shape[:2]
    sq = np.sqrt(np.diff(windows.t, axis=1))  # (N, M)
    out = np.empty((k, n) + windows.y.shape[1:])
    per = max(1, BATCH_RUNS // max(1, n))
    for a in range(0, k, per):
        b = min(k, a + per)
        idx = np.tile(np.arange(n), b - a)
        w = windows.subset(idx)
        kick = (xi[a:b] * noise.as_array()).reshape((b - a) * n, -1, 2) * sq[idx][..., None]

        def disturb(i, st, kick=kick):
            x, xd, th, thd = st
            return x, xd + kick[:, i, 0], th, thd + kick[:, i, 1]

        with np.errstate(all="ignore"):
            pr = predict(w, p, effects, states0[idx], gravity=gravity, disturb=disturb)
        pr = np.clip(np.nan_to_num(pr, nan=CLIP, posinf=CLIP, neginf=-CLIP), -CLIP, CLIP)
        out[a:b] = pr.reshape((b - a, n) + pr.shape[1:])
    return out


def crps(windows: WindowSet, runs: np.ndarray) -> tuple[float, float]:
    """Mean CRPS of x (m) and theta (rad) of an ensemble ``runs`` (K, N, M+1, 2) over
    the measured nodes (the fair estimator; one run: its mean absolute error)."""
    k = runs.shape[0]
    y = windows.y[None]
    spread_term = 0.0
    if k > 1:
        s = np.sort(runs, axis=0)
        w = (2.0 * np.arange(1, k + 1) - k - 1).reshape((k,) + (1,) * (runs.ndim - 1))
        spread_term = np.sum(w * s, axis=0) / (k * (k - 1))
    c = np.mean(np.abs(runs - y), axis=0) - spread_term
    m = windows.mask
    return float(np.mean(c[..., 0][m])), float(np.mean(c[..., 1][m]))


@dataclass(frozen=True)
class Calibration:
    """The chosen intensities and every candidate's CRPS on the training windows."""

    noise: ProcessNoise
    table: tuple[tuple[float, float, float, float], ...]  # (q_x, q_theta, crps_x m, crps_theta rad)
    windows: int

    def to_json(self) -> dict:
        return {"windows": self.windows,
                "candidates": [{"q_x": a, "q_theta": b, "crps_x": c, "crps_theta": d} for a, b, c, d in self.table]}


def calibrate(windows: WindowSet, p: Mapping[str, float], effects: Sequence[Effect], *,
              options: EnsembleOptions = EnsembleOptions(), n_init: int | None = None,
              gravity: float, tilt: float = 0.0) -> Calibration:
    """The process-noise intensities by CRPS on the training ``windows`` (module doc;
    ``tilt``: the initial-state fit's, ``identify.score.estimate_states``)."""
    states0 = estimate_states(windows, p, effects, n_init=n_init, gravity=gravity, tilt=tilt)
    rng = np.random.default_rng(options.seed)
    xi = rng.standard_normal((options.calibration_members, windows.n, windows.n_intervals, 2))
    seen: dict[tuple[float, float], tuple[float, float]] = {}

    def score(q):
        if q not in seen:
            seen[q] = crps(windows, _runs(windows, p, effects, states0, ProcessNoise(*q), xi, gravity=gravity))
        return seen[q]

    def best_theta(qx):
        return min(THETA_GRID, key=lambda v: (score((qx, v))[1], v))

    qt = best_theta(0.0)
    qx = min(X_GRID, key=lambda v: (score((v, qt))[0], v))
    qt = best_theta(qx)
    table = tuple((a, b, c, d) for (a, b), (c, d) in sorted(seen.items()))
    return Calibration(ProcessNoise(qx, qt), table, windows.n)


@dataclass(frozen=True)
class EnsembleForecast:
    """The identified model with calibrated process noise (module doc)."""

    values: Mapping[str, float]
    effects: tuple[Effect, ...]
    gravity: float
    calibration: Calibration
    options: EnsembleOptions
    name: str = "identified_ensemble"

    @property
    def noise(self) -> ProcessNoise:
        return self.calibration.noise

    @property
    def note(self) -> str:
        q = self.noise
        return (f"the identified model with white process noise on the accelerations (x {q.x:g} m/s^1.5, "
                f"theta {q.theta:g} rad/s^1.5, chosen on {self.calibration.windows} training windows by CRPS): "
                f"the mean of {self.options.members} runs (seed {self.options.seed})")

    def window_errors(self, windows: WindowSet, *, n_init: int | None = None,
                      point: WindowErrors | None = None, tilt: float = 0.0) -> tuple[WindowErrors, dict]:
        """The ensemble mean's errors on ``windows``, and its CRPS there next to the point
        forecast's (``{"point": {...}, "ensemble": {...}}``, m and rad). ``point``: the
        point forecast's ``identify.score.window_errors`` on ``windows`` when the caller
        has them (its initial states are the ensemble's)."""
        if point is None:
            point = window_errors(windows, self.values, self.effects, n_init=n_init, gravity=self.gravity,
                                  tilt=tilt)
        rng = np.random.default_rng(self.options.seed + 1)
        xi = rng.standard_normal((self.options.members, windows.n, windows.n_intervals, 2))
        runs = _runs(windows, self.values, self.effects, point.states0, self.noise, xi, gravity=self.gravity)
        err = np.where(windows.mask[..., None], runs.mean(axis=0) - windows.y, np.nan)
        point_runs = np.clip(np.nan_to_num(point.error, nan=CLIP), -CLIP, CLIP)[None] + windows.y
        scores = {}
        for key, r in (("point", point_runs), ("ensemble", runs)):
            cx, ct = crps(windows, r)
            scores[key] = {"x": cx, "theta": ct}
        return WindowErrors(err, point.t_rel, point.states0), scores

    def to_json(self, scored_crps: dict | None = None) -> dict:
        doc = {"q_x": self.noise.x, "q_theta": self.noise.theta, "members": self.options.members,
               "calibration_members": self.options.calibration_members, "seed": self.options.seed,
               "calibration": self.calibration.to_json()}
        if scored_crps is not None:
            doc["crps"] = scored_crps
        return doc


def fit_ensemble(train: WindowSet, values: Mapping[str, float], effects: Sequence[Effect], *, gravity: float,
                 n_init: int | None = None, options: EnsembleOptions | None = None,
                 tilt: float = 0.0) -> EnsembleForecast:
    """Calibrate the process noise of the identified model on the training windows."""
    options = options if options is not None else EnsembleOptions()
    cal = calibrate(train, values, effects, options=options, n_init=n_init, gravity=gravity, tilt=tilt)
    return EnsembleForecast(dict(values), tuple(effects), float(gravity), cal, options)
