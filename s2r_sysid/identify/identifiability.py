"""Uncertainty and identifiability from the Jacobian at the optimum.

The window initial states are nuisance parameters: the information about the physical
parameters is the Schur complement ``S = H_pp - sum_w H_pw H_ww^-1 H_wp`` of the
Gauss-Newton matrix ``H = J^T W J`` (``W``: soft-L1 weights), in the scaled
coordinates ``xi``. Then

* ``cov = s^2 S^+`` with ``s^2`` the weighted residual variance
  ``sum w r^2 / (n - p)``: the standard deviations "scaled by the residual variance";
* eigenvectors of ``S`` with eigenvalue below ``null_tol`` times the largest are
  directions the data cannot see (with ``u`` normalised: scaling the masses, the force
  and the friction coefficients together). A parameter that loads on one, or whose
  standard deviation exceeds ``max_rel_std`` of its magnitude (or of its typical scale,
  whichever is larger), is reported ``identifiable: false`` with no standard deviation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from s2r_sysid.identify.problem import FitProblem, robust_weights


@dataclass(frozen=True)
class Identifiability:
    std: dict  # name -> std (SI) or None
    identifiable: dict  # name -> bool
    singular_values: np.ndarray  # of the scaled information matrix (sqrt of eigenvalues)
    null_directions: tuple  # each: {name: loading}
    covariance: np.ndarray  # (P, P) in xi coordinates (pseudo-inverse)
    residual_variance: float
    dof: int


def information(problem: FitProblem, residuals: np.ndarray, jac_params: np.ndarray,
                jac_states: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Schur-complement information matrix in ``xi``, residual variance, dof."""
    w = robust_weights(residuals, problem.loss_scale)
    sw = np.sqrt(w)
    jp = jac_params * sw[..., None]
    jz = jac_states * sw[..., None]
    npar = jp.shape[2]
    hpp = np.einsum("nrp,nrq->pq", jp, jp)
    hps = np.einsum("nrp,nrz->npz", jp, jz)
    hss = np.einsum("nrz,nry->nzy", jz, jz) + 1e-12 * np.eye(4)
    sol = np.linalg.solve(hss, np.transpose(hps, (0, 2, 1)))  # (N, 4, P)
    schur = hpp - np.einsum("npz,nzq->pq", hps, sol)
    mask = np.repeat(problem.windows.mask, 2, axis=1).reshape(residuals.shape)
    n_obs = int(mask.sum())
    dof = max(1, n_obs - npar - 4 * residuals.shape[0])
    s2 = float(np.sum(w * residuals**2) / dof)
    return 0.5 * (schur + schur.T), s2, dof


def analyse(problem: FitProblem, residuals, jac_params, jac_states, values: Mapping[str, float], *,
            null_tol: float = 1e-8, max_rel_std: float = 0.5) -> Identifiability:
    names = problem.free
    if not names:
        return Identifiability({}, {}, np.zeros(0), (), np.zeros((0, 0)), float("nan"), 0)
    info, s2, dof = information(problem, residuals, jac_params, jac_states)
    lam, vec = np.linalg.eigh(info)
    lam_max = max(float(lam.max()), 1e-300)
    null = lam < null_tol * lam_max
    inv = np.zeros_like(info)
    for i in np.flatnonzero(~null):
        inv += np.outer(vec[:, i], vec[:, i]) / lam[i]
    cov = s2 * inv
    loading = (vec[:, null] ** 2).sum(axis=1) if null.any() else np.zeros(len(names))
    std, ident = {}, {}
    for j, n in enumerate(names):
        d = problem.catalogue.parameter(n)
        sd = float(np.sqrt(max(cov[j, j], 0.0))) * problem.scales[n]
        magnitude = max(abs(values[n]), d.scale)
        ok = loading[j] < 1e-3 and np.isfinite(sd) and sd <= max_rel_std * magnitude
        ident[n] = bool(ok)
        std[n] = sd if ok else None
    nulls = tuple({names[j]: float(vec[j, i]) for j in range(len(names)) if abs(vec[j, i]) > 0.05}
                  for i in np.flatnonzero(null))
    return Identifiability(std, ident, np.sqrt(np.clip(lam, 0, None))[::-1], nulls, cov, s2, dof)


def delta_std(problem: FitProblem, ident: Identifiability, xi: np.ndarray,
              fn: Callable[[Mapping[str, float]], float]) -> float | None:
    """Standard deviation of a function of the parameters (delta method, central
    differences in ``xi``); valid for combinations invariant along null directions."""
    if ident.covariance.size == 0:
        return None
    g = np.zeros(len(xi))
    for j in range(len(xi)):
        e = np.zeros(len(xi))
        e[j] = 1e-4
        g[j] = (fn(problem.values(xi + e)) - fn(problem.values(xi - e))) / 2e-4
    var = float(g @ ident.covariance @ g)
    return float(np.sqrt(var)) if var >= 0 and np.isfinite(var) else None
