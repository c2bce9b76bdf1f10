"""Scoring a model on windows: initial-state estimation and open-loop errors.

The protocol, shared by ``fit`` metrics, ``compare`` and ``diagnose``: for each window,
the model's own initial state is estimated by least squares on the window's first
``n_init`` intervals (Gauss-Newton on the 4 states, the parameters held); the model then
runs open loop under the logged commands over the whole window, and its errors against
the measurements are scored at every node. No parameter is fitted on the window.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from s2r_sysid.effects.base import Effect
from s2r_sysid.identify.problem import STATE_SCALE, measured_to_true
from s2r_sysid.identify.windows import WindowSet, predict, predict_batch
from s2r_sysid.sim.analytic import GRAVITY
from s2r_sysid.sim.ops import NUMPY

#: Initial-state fitting span, s: ``init_intervals`` turns it into measurement intervals.
INIT_SPAN_S = 0.1
#: The span in intervals at 50 Hz.
N_INIT = 5


def init_intervals(period: float, *, span_s: float = INIT_SPAN_S) -> int:
    """Intervals of the initial-state fit: about ``span_s`` s, at least 2."""
    return max(2, int(round(span_s / period)))


def windows_init_intervals(windows: WindowSet) -> int:
    """``init_intervals`` for the windows' median frame period."""
    return init_intervals(float(np.median(np.diff(windows.t, axis=1))))


def stretch_weights(n_init: int, tilt: float = 0.0) -> np.ndarray:
    """(n_init+1,) weights of the stretch's nodes in the initial-state fit: node ``k`` of
    ``0..n_init`` counts ``((k + 1) / (n_init + 1)) ** tilt`` (``tilt`` 0: all alike; above
    0 the fit leans on the stretch's end, where the open loop starts)."""
    return ((np.arange(n_init + 1) + 1.0) / (n_init + 1.0)) ** float(tilt)


def estimate_states(windows: WindowSet, p: Mapping[str, float], effects: Sequence[Effect], *,
                    n_init: int | None = None, iterations: int = 6, gravity: float = GRAVITY,
                    sigma=(1e-3, 1e-2), tilt: float = 0.0) -> np.ndarray:
    """(N, 4) true initial states fitted to the first ``n_init`` intervals of each window
    (default: about 0.1 s, at least 2 intervals: ``windows_init_intervals``), each node
    weighted by ``stretch_weights(n_init, tilt)``."""
    if n_init is None:
        n_init = windows_init_intervals(windows)
    head = windows.head(n_init)
    guess = windows.initial_guess()
    z = np.zeros((windows.n, 4))
    sig = np.asarray(sigma, float)
    w = head.mask[..., None] / sig
    if tilt:
        w = w * stretch_weights(head.mask.shape[1] - 1, tilt)[None, :, None]

    def resid(*zs):
        # one batch for several state sets (the Jacobian's columns): the same arithmetic
        # per window, one pass of the integrator
        st = []
        for zz in zs:
            g = guess + STATE_SCALE * zz
            st.append(np.stack(measured_to_true(NUMPY, tuple(g.T), head.t[:, 0], p, effects), axis=-1))
        pred = predict_batch(head, [p], effects, np.stack(st), gravity=gravity)
        return [((pr - head.y) * w).reshape(windows.n, -1) for pr in pred]

    lam = 1e-3
    r = resid(z)[0]
    cost = np.sum(r**2, axis=1)
    for _ in range(iterations):
        jac = np.empty(r.shape + (4,))
        steps = []
        for i in range(4):
            dz = np.zeros(4)
            dz[i] = 1e-4
            steps.append(z + dz)
        for i, ri in enumerate(resid(*steps)):
            jac[..., i] = (ri - r) / 1e-4
        jtj = np.einsum("nri,nrj->nij", jac, jac) + lam * np.eye(4)
        jtr = np.einsum("nri,nr->ni", jac, r)
        step = -np.linalg.solve(jtj, jtr[..., None])[..., 0]
        z_new = z + step
        r_new = resid(z_new)[0]
        cost_new = np.sum(r_new**2, axis=1)
        better = cost_new < cost
        z = np.where(better[:, None], z_new, z)
        r = np.where(better[:, None], r_new, r)
        cost = np.where(better, cost_new, cost)
    g = guess + STATE_SCALE * z
    return np.stack(measured_to_true(NUMPY, tuple(g.T), windows.t[:, 0], p, effects), axis=-1)


@dataclass(frozen=True)
class WindowErrors:
    """Open-loop errors of one model on a window set."""

    error: np.ndarray  # (N, M+1, 2) model - measured (x m, theta rad); NaN where masked
    t_rel: np.ndarray  # (N, M+1) time since window start, s
    states0: np.ndarray  # (N, 4)

    def rmse(self, horizon: float | None = None) -> tuple[float, float]:
        """RMSE of x (m) and theta (rad) over nodes within ``horizon`` s of the start."""
        e = self.error
        if horizon is not None:
            e = np.where((self.t_rel <= horizon + 1e-9)[..., None], e, np.nan)
        return tuple(float(np.sqrt(np.nanmean(e[..., c] ** 2))) for c in range(2))


def window_errors(windows: WindowSet, p: Mapping[str, float], effects: Sequence[Effect], *,
                  states0: np.ndarray | None = None, n_init: int | None = None,
                  gravity: float = GRAVITY, tilt: float = 0.0) -> WindowErrors:
    """Open-loop errors from estimated (or given) initial states (``n_init``, ``tilt``: see
    ``estimate_states``; at 300 ms frames a fixed 5 intervals would be the whole window)."""
    if states0 is None:
        states0 = estimate_states(windows, p, effects, n_init=n_init, gravity=gravity, tilt=tilt)
    pred = predict(windows, p, effects, states0, gravity=gravity)
    err = np.where(windows.mask[..., None], pred - windows.y, np.nan)
    return WindowErrors(err, windows.t - windows.t[:, :1], states0)
