"""The second solver: ``scipy.optimize.least_squares`` on the numpy realisation.

Same unknowns, residuals and soft-L1 loss as the CasADi fit, but the model is the numpy
one (``s2r_sysid.identify.windows.predict``), vectorised over windows, and the Jacobian is
finite differences grouped by its sparsity (every window's residuals depend on the
parameters and on that window's own state only), so one Jacobian costs ``P + 4`` model
evaluations. Latency needs no bracket: the mean delayed command is continuous in it.
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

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

    def fun(x):
        r = residuals(problem, x[:npar], x[npar:].reshape(n, 4)).reshape(-1)
        return np.concatenate([r, problem.prior_residuals(x[:npar])])

    sparsity = lil_matrix((n * rr + prior_idx.size, npar + 4 * n), dtype=int)
    sparsity[:n * rr, :npar] = 1
    for k in range(n):
        sparsity[k * rr:(k + 1) * rr, npar + 4 * k:npar + 4 * k + 4] = 1
    for row, j in enumerate(prior_idx):
        sparsity[n * rr + row, j] = 1

    loss = "linear" if problem.loss_scale is None else "soft_l1"
    fscale = 1.0 if problem.loss_scale is None else problem.loss_scale
    iteration = {"k": 0}

    def callback(intermediate_result):
        iteration["k"] += 1
        if progress is not None:
            cost = float(getattr(intermediate_result, "cost", np.nan))
            progress.write(f"\r  {label}: scipy iteration {iteration['k']:3d}  objective {2 * cost:.6g}   ")
            progress.flush()

    res = least_squares(fun, x0, jac="2-point", jac_sparsity=sparsity, bounds=(
        np.concatenate([lo, np.full(4 * n, -np.inf)]), np.concatenate([hi, np.full(4 * n, np.inf)])),
        method="trf", loss=loss, f_scale=fscale, x_scale=1.0, max_nfev=max_iter * 3,
        xtol=tol, ftol=tol, gtol=tol, diff_step=1e-6, verbose=0, callback=callback)
    if progress is not None:
        progress.write(f"\r  {label}: scipy least_squares {res.nfev} evaluations, {res.njev} Jacobians\n")
        progress.flush()
    xi, zeta = res.x[:npar], res.x[npar:].reshape(n, 4)
    return SolverOutput(xi, zeta, int(res.njev or res.nfev), bool(res.status > 0), str(res.message),
                        float(2.0 * res.cost), scipy_status(int(res.status)))

