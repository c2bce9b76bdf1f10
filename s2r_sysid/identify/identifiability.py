"""Uncertainty and identifiability from the Jacobian at the optimum.

The window initial states are nuisance parameters: the information about the physical
parameters is the Schur complement ``S = H_pp - sum_w H_pw H_ww^-1 H_wp`` of the
Gauss-Newton matrix ``H = J^T W J`` (``W``: soft-L1 weights), in the scaled
coordinates ``xi``. Then

* ``cov = (S / s^2 + A)^+`` with ``s^2`` the weighted residual variance
  ``sum w r^2 / (n - p)`` and ``A`` the Gaussian priors' information: the standard
  deviations "scaled by the residual variance" (``std_method: white``); by default the
  cluster-robust sandwich over blocks of windows widens them where the residuals are
  correlated or the model is slightly wrong (``std_method: cluster``, see ``analyse``);
* eigenvectors of ``S`` with eigenvalue below ``null_tol`` times the largest are
  directions the data cannot see (with ``u`` normalised: scaling the masses, the force
  and the friction coefficients together). A parameter that loads on one, or whose
  standard deviation exceeds ``max_rel_std`` of its magnitude (or of its typical scale,
  whichever is larger), is reported ``identifiable: false`` with no standard deviation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.identify.problem import FitProblem, robust_weights


#: How the standard deviations are computed (``std_method`` in ``s2r-fit/1``).
STD_METHODS = ("white", "cluster")
#: Windows are grouped into blocks of consecutive windows of one episode spanning at least
#: this long (s) for the cluster-robust estimate: residuals of neighbouring windows share
#: the same unmodelled dynamics, so they are not independent evidence.
BLOCK_S = 2.0


@dataclass(frozen=True)
class Identifiability:
    std: dict  # name -> std (SI) or None
    identifiable: dict  # name -> bool
    singular_values: np.ndarray  # of the scaled information matrix (sqrt of eigenvalues)
    null_directions: tuple  # each: {name: loading}
    covariance: np.ndarray  # (P, P) in xi coordinates (pseudo-inverse)
    residual_variance: float
    dof: int
    #: ``white``: white residuals, ``s^2 S^-1``; ``cluster``: the cluster-robust sandwich
    #: over blocks of windows, never below the white value (see ``analyse``).
    std_method: str = "white"
    #: ratio of the reported to the white-residual std, per parameter (>= 1 for cluster)
    inflation: dict = field(default_factory=dict)
    blocks: int = 0


def information(problem: FitProblem, residuals: np.ndarray, jac_params: np.ndarray,
                jac_states: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Schur-complement information matrix in ``xi``, residual variance, dof."""
    info, s2, dof, _ = _information_and_scores(problem, residuals, jac_params, jac_states)
    return info, s2, dof


def _information_and_scores(problem: FitProblem, residuals, jac_params, jac_states):
    """The Schur complement, the residual variance, dof, and each window's profiled score
    ``(J_p - J_z H_zz^-1 H_zp)^T W r`` (N, P): its contribution to the parameters'
    estimating equation once its own initial state has been optimised."""
    w = robust_weights(residuals, problem.loss_scale)
    sw = np.sqrt(w)
    jp = jac_params * sw[..., None]
    jz = jac_states * sw[..., None]
    hpp = np.einsum("nrp,nrq->pq", jp, jp)
    hps = np.einsum("nrp,nrz->npz", jp, jz)
    hss = np.einsum("nrz,nry->nzy", jz, jz) + 1e-12 * np.eye(4)
    sol = np.linalg.solve(hss, np.transpose(hps, (0, 2, 1)))  # (N, 4, P)
    schur = hpp - np.einsum("npz,nzq->pq", hps, sol)
    mask = np.repeat(problem.windows.mask, 2, axis=1).reshape(residuals.shape)
    n_obs = int(mask.sum())
    npar = jp.shape[2]
    dof = max(1, n_obs - npar - 4 * residuals.shape[0])
    s2 = float(np.sum(w * residuals**2) / dof)
    jproj = jp - np.einsum("nrz,nzp->nrp", jz, sol)
    scores = np.einsum("nrp,nr->np", jproj, sw * residuals)
    return 0.5 * (schur + schur.T), s2, dof, scores


def window_blocks(problem: FitProblem, *, block_s: float = BLOCK_S) -> np.ndarray:
    """(N,) block label of every window: consecutive windows of one episode, each block
    spanning at least ``block_s`` s (an episode's short tail joins its last block)."""
    w = problem.windows
    labels = np.zeros(w.n, dtype=int)
    nxt = 0
    for e in np.unique(w.episode):
        sel = np.flatnonzero(w.episode == e)
        sel = sel[np.argsort(w.t[sel, 0])]
        t0 = w.t[sel[0], 0]
        first = nxt
        for k in sel:
            if w.t[k, 0] - t0 >= block_s:
                nxt += 1
                t0 = w.t[k, 0]
            labels[k] = nxt
        # a tail shorter than half a block is merged into the block before it
        tail = labels[sel] == nxt
        if nxt > first and (w.t[sel[tail], -1].max() - w.t[sel[tail], 0].min()) < 0.5 * block_s:
            labels[sel[tail]] = nxt - 1
            nxt -= 1
        nxt += 1
    return labels


def analyse(problem: FitProblem, residuals, jac_params, jac_states, values: Mapping[str, float], *,
            null_tol: float = 1e-8, max_rel_std: float = 0.5, method: str = "cluster",
            block_s: float = BLOCK_S) -> Identifiability:
    """Standard deviations and identifiability at the optimum.

    The information is the data's Schur complement ``S`` plus the Gaussian priors' ``A``
    (``problem.prior_information``). With ``method="white"`` the covariance is
    ``(S / s^2 + A)^-1`` (white residuals of variance ``s^2``). With ``"cluster"`` it is
    the sandwich ``H^-1 (V + A) H^-1``, ``H = S + A``, where ``V`` is the scatter of the
    profiled scores summed over blocks of windows (``window_blocks``, with the small-sample
    factor ``G / (G - 1)``): residuals correlated within a block, or a model slightly wrong
    in a way that differs between blocks, widen it. The reported std is never below the
    white-residual one. Fewer than 8 blocks fall back to ``white``.
    """
    if method not in STD_METHODS:
        raise S2RError(f"std method {method!r}: expected one of {', '.join(STD_METHODS)}")
    names = problem.free
    if not names:
        return Identifiability({}, {}, np.zeros(0), (), np.zeros((0, 0)), float("nan"), 0, method)
    check_finite(problem, residuals, jac_params, jac_states, values)
    data, s2, dof, scores = _information_and_scores(problem, residuals, jac_params, jac_states)
    prior = problem.prior_information()
    info = data / s2 + prior
    lam, vec = np.linalg.eigh(info)
    lam_max = max(float(lam.max()), 1e-300)
    # a direction is null when the data see (almost) nothing along it and no prior does:
    # a 5% prior on the masses is many orders below what the data say about the ratios,
    # yet it is exactly what pins the scale
    prior_along = np.einsum("pi,pq,qi->i", vec, prior, vec)
    null = (lam < null_tol * lam_max) & (prior_along <= 1e-12 * max(float(np.max(np.diag(prior), initial=0.0)), 1e-300))
    inv = np.zeros_like(info)
    for i in np.flatnonzero(~null):
        inv += np.outer(vec[:, i], vec[:, i]) / lam[i]
    white = inv
    cov = white
    labels = window_blocks(problem, block_s=block_s)
    n_blocks = int(labels.max()) + 1 if labels.size else 0
    used = "white"
    if method == "cluster" and n_blocks >= 8:
        g = np.zeros((n_blocks, len(names)))
        np.add.at(g, labels, scores)
        g -= g.mean(axis=0)
        v = n_blocks / (n_blocks - 1) * (g.T @ g)
        h = data + prior
        hinv = np.zeros_like(h)
        lam_h, vec_h = np.linalg.eigh(0.5 * (h + h.T))
        keep = lam_h >= null_tol * max(float(lam_h.max()), 1e-300)
        for i in np.flatnonzero(keep):
            hinv += np.outer(vec_h[:, i], vec_h[:, i]) / lam_h[i]
        sand = hinv @ (v + prior) @ hinv
        # never below the white value: scale each parameter's row/column up where needed
        ratio = np.sqrt(np.clip(np.diag(sand), 0, None) / np.clip(np.diag(white), 1e-300, None))
        f = np.where(np.isfinite(ratio), np.maximum(ratio, 1.0), 1.0)
        cov = white * np.outer(f, f)
        used = "cluster"
    loading = (vec[:, null] ** 2).sum(axis=1) if null.any() else np.zeros(len(names))
    std, ident, infl = {}, {}, {}
    for j, n in enumerate(names):
        d = problem.catalogue.parameter(n)
        sd = float(np.sqrt(max(cov[j, j], 0.0))) * problem.scales[n]
        magnitude = max(abs(values[n]), d.scale)
        ok = loading[j] < 1e-3 and np.isfinite(sd) and sd <= max_rel_std * magnitude
        ident[n] = bool(ok)
        std[n] = sd if ok else None
        infl[n] = float(np.sqrt(cov[j, j] / white[j, j])) if white[j, j] > 0 else 1.0
    nulls = tuple({names[j]: float(vec[j, i]) for j in range(len(names)) if abs(vec[j, i]) > 0.05}
                  for i in np.flatnonzero(null))
    return Identifiability(std, ident, np.sqrt(np.clip(lam * s2, 0, None))[::-1], nulls, cov, s2, dof, used,
                           infl, n_blocks)


def check_finite(problem: FitProblem, residuals, jac_params, jac_states, values: Mapping[str, float]) -> None:
    """One line naming the parameter values and the window where the model gave NaN or
    overflow (instead of a traceback from ``numpy.linalg``)."""
    bad = ~(np.isfinite(residuals).all(axis=1) & np.isfinite(jac_params).all(axis=(1, 2))
            & np.isfinite(jac_states).all(axis=(1, 2)))
    if not bad.any():
        return
    k = int(np.flatnonzero(bad)[0])
    w = problem.windows
    ep = w.episodes[w.episode[k]]
    shown = ", ".join(f"{n}={values[n]:.4g}" for n in problem.free)
    raise S2RError(f"{ep.source}: the model gives NaN or overflow in window {k} (t = {w.t[k, 0]:.2f}-"
                   f"{w.t[k, -1]:.2f} s of episode {ep.index}) "
                   f"at {shown}; {int(bad.sum())} of {w.n} windows are affected: check the effects' "
                   "parameters and the logs' units")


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
