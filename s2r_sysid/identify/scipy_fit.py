"""The second solver: ``scipy.optimize.least_squares`` on the numpy realisation.

Same unknowns, residuals and soft-L1 loss as the CasADi fit, but the model is the numpy
one (``s2r_sysid.identify.windows.predict``), vectorised over windows, and the Jacobian is
finite differences grouped by its sparsity (every window's residuals depend on the
parameters and on that window's own state only), so one Jacobian costs ``P + 4`` model
evaluations, simulated as one batch (``forward_steps``: scipy's own ``2-point`` steps;
one pass of the integrator instead of ``P + 4``). Latency needs no bracket: the mean
delayed command is continuous in it.
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from s2r_sysid.identify.casadi_fit import SolverOutput
from s2r_sysid.identify.problem import FitProblem
from s2r_sysid.identify.result import scipy_status
from s2r_sysid.identify.windows import predict, predict_batch


def residuals(problem: FitProblem, xi: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """(N, R) weighted residuals, in the layout of the CasADi window function."""
    values = problem.values(xi)
    states = problem.states(zeta, values)
    pred = predict(problem.windows, values, problem.active, states)
    r = (pred - problem.windows.y) / problem.sigma * problem.windows.mask[..., None]
    return r.reshape(problem.windows.n, -1)


def residuals_batch(problem: FitProblem, points) -> np.ndarray:
    """(B, N, R): ``residuals`` at several ``(xi, zeta)`` points, simulated as one batch
    (``windows.predict_batch``: the same arithmetic per window)."""
    values = [problem.values(xi) for xi, _ in points]
    states = np.stack([problem.states(zeta, v) for (_, zeta), v in zip(points, values)])
    pred = predict_batch(problem.windows, values, problem.active, states)
    r = (pred - problem.windows.y) / problem.sigma * problem.windows.mask[..., None]
    return r.reshape(len(points), problem.windows.n, -1)


def jacobian_blocks(problem: FitProblem, xi: np.ndarray, zeta: np.ndarray, *, step: float = 1e-6):
    """Residuals and central-difference Jacobian blocks (N, R, P), (N, R, 4)."""
    xi = np.asarray(xi, float)
    zeta = np.asarray(zeta, float)
    npar = len(xi)
    points = [(xi, zeta)]
    for j in range(npar):
        e = np.zeros(npar)
        e[j] = step
        points += [(xi + e, zeta), (xi - e, zeta)]
    for i in range(4):
        dz = np.zeros((1, 4))
        dz[0, i] = step
        points += [(xi, zeta + dz), (xi, zeta - dz)]
    rs = residuals_batch(problem, points)
    r0 = rs[0]
    jp = np.empty(r0.shape + (npar,))
    for j in range(npar):
        jp[..., j] = (rs[1 + 2 * j] - rs[2 + 2 * j]) / (2 * step)
    jz = np.empty(r0.shape + (4,))
    for i in range(4):
        k = 1 + 2 * npar + 2 * i
        jz[..., i] = (rs[k] - rs[k + 1]) / (2 * step)
    return r0, jp, jz


#: The relative finite-difference step of the solver's Jacobian (``least_squares(diff_step=)``).
DIFF_STEP = 1e-6


def forward_steps(x: np.ndarray, lower: np.ndarray, upper: np.ndarray, *, rel_step: float = DIFF_STEP) -> np.ndarray:
    """The forward-difference steps ``least_squares(jac="2-point", diff_step=rel_step)``
    takes at ``x`` within ``[lower, upper]`` (scipy's rule: ``rel_step |x|``, signed +
    at 0 and ``sqrt(eps) max(1, |x|)`` where that step is lost to rounding; a step that
    leaves the bounds is turned back, or cut to the room there is)."""
    x = np.asarray(x, float)
    sign = (x >= 0).astype(float) * 2 - 1
    h = rel_step * sign * np.abs(x)
    h = np.where((x + h) - x == 0, np.finfo(float).eps ** 0.5 * sign * np.maximum(1.0, np.abs(x)), h)
    lower_dist, upper_dist = x - lower, upper - x
    out = x + h
    violated = (out < lower) | (out > upper)
    fitting = np.abs(h) <= np.maximum(lower_dist, upper_dist)
    h[violated & fitting] *= -1
    forward = (upper_dist >= lower_dist) & ~fitting
    h[forward] = upper_dist[forward]
    backward = (upper_dist < lower_dist) & ~fitting
    h[backward] = -lower_dist[backward]
    return h


def solve(problem: FitProblem, *, xi0: np.ndarray | None = None, zeta0: np.ndarray | None = None,
          max_iter: int = 100, tol: float = 1e-8, threads: int = 2, progress=sys.stderr,
          label: str = "fit", warm: bool = False, cache: dict | None = None) -> SolverOutput:
    """Solve ``problem`` with scipy's trust-region reflective least squares."""
    w = problem.windows
    n, npar = w.n, problem.n_free
    rr = 2 * (w.n_intervals + 1)
    lo, hi = problem.xi_bounds()
    x0 = np.concatenate([np.zeros(npar) if xi0 is None else np.clip(xi0, lo, hi),
                         np.zeros(4 * n) if zeta0 is None else np.asarray(zeta0).reshape(-1)])
    prior_idx, _, _ = problem.prior_rows()

    last = {}  # the residuals at the last point ``fun`` saw (the Jacobian's base)

    def fun(x):
        r = residuals(problem, x[:npar], x[npar:].reshape(n, 4)).reshape(-1)
        f = np.concatenate([r, problem.prior_residuals(x[:npar])])
        last["x"], last["f"] = x.copy(), f
        return f

    # the Jacobian's structure: every residual of every window depends on the parameters,
    # a window's residuals on its own state; a prior row on its parameter
    n_rows = n * rr + prior_idx.size
    lower = np.concatenate([lo, np.full(4 * n, -np.inf)])
    upper = np.concatenate([hi, np.full(4 * n, np.inf)])
    # the nonzeros, parameter columns first (all window rows, then the prior rows of that
    # parameter), then the state columns (window k's rows, its 4 states)
    win_rows = np.arange(n * rr)
    p_rows = [np.concatenate([win_rows, n * rr + np.flatnonzero(prior_idx == j)]) for j in range(npar)]
    z_rows = np.repeat(win_rows, 4)
    z_cols = npar + 4 * np.repeat(np.arange(n), rr * 4) + np.tile(np.arange(4), n * rr)
    rows = np.concatenate(p_rows + [z_rows])
    cols = np.concatenate([np.full(r.size, j) for j, r in enumerate(p_rows)] + [z_cols])

    def jac(x):
        """Forward differences at scipy's steps (``forward_steps``), the ``P + 4``
        perturbed points (each parameter; each state component of every window at once)
        simulated as one batch."""
        h = forward_steps(x, lower, upper)
        xi, zeta = x[:npar], x[npar:].reshape(n, 4)
        points, dxs = [], []
        for j in range(npar):
            xp = xi.copy()
            xp[j] = xi[j] + h[j]
            points.append((xp, zeta))
            dxs.append(xp[j] - xi[j])
        hz = h[npar:].reshape(n, 4)
        for i in range(4):
            zp = zeta.copy()
            zp[:, i] = zeta[:, i] + hz[:, i]
            points.append((xi, zp))
            dxs.append(zp[:, i] - zeta[:, i])
        base = last.get("x")
        have_f0 = base is not None and np.array_equal(base, x)
        rs = residuals_batch(problem, points + ([] if have_f0 else [(xi, zeta)]))
        f0 = last["f"] if have_f0 else np.concatenate([rs[-1].reshape(-1), problem.prior_residuals(xi)])
        r0 = f0[:n * rr].reshape(n, rr)
        vals = []
        for j, (xp, _) in enumerate(points[:npar]):
            df_win = (rs[j] - r0).reshape(-1)
            df_prior = problem.prior_residuals(xp)[prior_idx == j] - f0[n * rr:][prior_idx == j]
            vals.append(np.concatenate([df_win, df_prior]) / dxs[j])
        dz = np.stack([(rs[npar + i] - r0) / dxs[npar + i][:, None] for i in range(4)], axis=-1)  # (N, R, 4)
        vals.append(dz.reshape(-1))
        return csr_matrix((np.concatenate(vals), (rows, cols)), shape=(n_rows, npar + 4 * n))

    loss = "linear" if problem.loss_scale is None else "soft_l1"
    fscale = 1.0 if problem.loss_scale is None else problem.loss_scale
    iteration = {"k": 0}

    def callback(intermediate_result):
        iteration["k"] += 1
        if progress is not None:
            cost = float(getattr(intermediate_result, "cost", np.nan))
            progress.write(f"\r  {label}: scipy iteration {iteration['k']:3d}  objective {2 * cost:.6g}   ")
            progress.flush()

    res = least_squares(fun, x0, jac=jac, bounds=(lower, upper),
        method="trf", loss=loss, f_scale=fscale, x_scale=1.0, max_nfev=max_iter * 3,
        xtol=tol, ftol=tol, gtol=tol, verbose=0, callback=callback)
    if progress is not None:
        progress.write(f"\r  {label}: scipy least_squares {res.nfev} evaluations, {res.njev} Jacobians\n")
        progress.flush()
    xi, zeta = res.x[:npar], res.x[npar:].reshape(n, 4)
    return SolverOutput(xi, zeta, int(res.njev or res.nfev), bool(res.status > 0), str(res.message),
                        float(2.0 * res.cost), scipy_status(int(res.status)))

