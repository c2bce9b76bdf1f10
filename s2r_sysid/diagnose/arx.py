"""A black-box ARX anchor: what the data alone can predict (``compare --model arx``,
the ARX row of ``diagnose``).

MATLAB's System Identification Toolbox users compare a physical model with an ARX model
fitted to the same data; this is that model for the cart-pole.

**The model.** Discrete time on the frame index ``k`` (measurement times ``t_k``, assumed
near-uniform: ``fit_arx`` refuses frame periods that differ between training and scored
logs). Outputs ``y_k = (x_k, theta_k)`` (m, rad; theta unwrapped, 0 upright). With
``dy_k = y_k - y_(k-1)`` and ``u_k`` the mean logged command over ``[t_k, t_(k+1)]`` (the
zero-order hold of ``Episode.commands``; 0 before the first command, as in the physical
models' motor warm-up), the predictor of the next increment is linear in its regressors::

    dy_(k+1) = sum_(i<na) A_i dy_(k-i) + sum_(j<nb) B_j u_(k-j)
               + sum_(j<nb) C_j cos(theta_k) u_(k-j)
               + d1 sin(theta_k) + d2 cos(theta_k) + d3 sin(theta_k) dtheta_k^2 + c

one row of coefficients for x and one for theta: ``2 (2 na + 2 nb + 4)`` in all. The
increments make it invariant to where the cart stands and to whole turns of the pole (a
plain ARX in ``theta`` is not); ``sin theta`` (gravity), ``cos theta * u`` (the cart's push
on the pole) and ``sin theta * dtheta^2`` (the centripetal term) are the physically
motivated nonlinear regressors.

**The fit.** Ridge least squares in closed form (numpy): regressors scaled to unit
standard deviation, the constant not penalised, penalty ``lam * rows``; ``lam = 0`` is
plain least squares. One-step-ahead residuals on every training frame.

**Orders and regularisation** ``(na, nb, lam)`` are chosen on the training logs alone:
``folds``-fold cross-validation by episode (a seeded permutation), each candidate fitted
without the fold and simulated open loop on the fold's windows, exactly as it is scored
(below); the criterion is the mean over windows of the per-window RMSE of x and theta
over the predicted nodes, each divided by the channel's spread (its RMS deviation from
the window mean over the training windows), averaged over the two channels (per-window
values capped at ``CAP``, so one diverged window cannot decide). Ties go to the smaller
model. The chosen candidate is refitted on all training logs. The scored logs are never
passed to ``fit_arx``.

**Scoring** (``ArxModel.window_errors``), on the same windows as the physical models: the
ARX sees the measured x and theta of the window's first ``n_init`` intervals (nodes
``0..n_init``, the stretch the physical models fit their initial state to; a masked node
there takes the last measured value), and the logged commands (those before the window
too, for its input lags, as the physical models' motor warm-up does). From node
``n_init`` on it runs open loop: its own predictions are fed back, nothing measured
enters. At nodes ``0..n_init`` its error is 0 (it is given them), where the physical
models carry their state-fit residuals: this favours the ARX slightly at the shortest
horizons.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from s2r_sysid.errors import S2RError, check_range
from s2r_sysid.identify.score import WindowErrors
from s2r_sysid.identify.windows import WindowSet, frame_statistics, make_windows
from s2r_sysid.logio.episode import Episode, split_all_nonfinite, split_episode
from s2r_sysid.sim.commands import zoh_mean

#: The model name in ``compare`` and ``diagnose``.
ARX_NAME = "arx"
#: Per-window criterion cap (NRMSE units) in the order selection.
CAP = 10.0
#: Predictions beyond this (m or rad) count as diverged and are held there.
DIVERGED = 1e3
#: Largest relative difference of the training and scored frame periods.
PERIOD_TOLERANCE = 0.1


@dataclass(frozen=True)
class ArxOptions:
    """Candidate orders and ridge penalties, and the cross-validation of the choice.
    ``na`` values above the scoring ``n_init`` are dropped (the ARX must start from the
    measured initial stretch alone)."""

    na_grid: tuple[int, ...] = (1, 2, 3, 4, 5)
    nb_grid: tuple[int, ...] = (1, 2, 3, 5, 8, 12, 16, 20, 25, 30)
    lambdas: tuple[float, ...] = (0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)
    folds: int = 5
    seed: int = 0
    #: windows of the cross-validation every so many s
    stride_s: float = 0.5

    def __post_init__(self):
        for name, grid in (("na_grid", self.na_grid), ("nb_grid", self.nb_grid)):
            if not grid:
                raise S2RError(f"ARX {name}: give at least one order")
            for v in grid:
                check_range(f"ARX {name}", v, low=1, high=50, integer=True)
        if not self.lambdas:
            raise S2RError("ARX lambdas: give at least one penalty")
        for v in self.lambdas:
            check_range("ARX lambdas", v, low=0.0, high=1e6)
        check_range("ARX folds", self.folds, low=2, high=50, integer=True)
        check_range("ARX stride_s", self.stride_s, low=0.0, high=10.0, low_open=True, unit="s")
        object.__setattr__(self, "na_grid", tuple(sorted({int(v) for v in self.na_grid})))
        object.__setattr__(self, "nb_grid", tuple(sorted({int(v) for v in self.nb_grid})))
        object.__setattr__(self, "lambdas", tuple(sorted({float(v) for v in self.lambdas})))


def _columns(na: int, nb: int) -> list[str]:
    return ([f"dx[k-{i}]" for i in range(na)] + [f"dtheta[k-{i}]" for i in range(na)]
            + [f"u[k-{j}]" for j in range(nb)] + [f"cos(theta[k]) u[k-{j}]" for j in range(nb)]
            + ["sin(theta[k])", "cos(theta[k])", "sin(theta[k]) dtheta[k]^2", "1"])


def _used(na: int, nb: int, na_max: int, nb_max: int) -> np.ndarray:
    """Boolean mask of a candidate's columns in the full (na_max, nb_max) layout."""
    m = np.zeros(2 * na_max + 2 * nb_max + 4, bool)
    m[:na] = True
    m[na_max:na_max + na] = True
    m[2 * na_max:2 * na_max + nb] = True
    m[2 * na_max + nb_max:2 * na_max + nb_max + nb] = True
    m[-4:] = True
    return m


def _regressors(dy: np.ndarray, theta: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(..., P) full regressor rows from ``dy`` (..., na, 2) (lag 0 first), ``theta`` (...)
    at k and ``u`` (..., nb) (lag 0 first)."""
    s, c = np.sin(theta), np.cos(theta)
    dth0 = dy[..., 0, 1]
    return np.concatenate([dy[..., 0], dy[..., 1], u, c[..., None] * u,
                           np.stack([s, c, s * dth0**2, np.ones_like(s)], axis=-1)], axis=-1)


def _interval_commands(ep: Episode, lead: int, period: float) -> np.ndarray:
    """(lead + n - 1,) mean command over each measurement interval of the episode,
    preceded by ``lead`` intervals of one ``period`` before its first frame."""
    tm = np.asarray(ep.t_meas, float)
    grid = np.concatenate([tm[0] + period * np.arange(-lead, 0), tm])
    if ep.u.size == 0:
        return np.zeros(grid.size - 1)
    return np.asarray(zoh_mean(np.asarray(ep.t_cmd, float), np.asarray(ep.u, float), grid[:-1], grid[1:]), float)


def _episode_rows(ep: Episode, na: int, nb: int, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Training rows of one episode: (R, P) regressors and (R, 2) next increments."""
    y = np.stack([np.asarray(ep.x, float), ep.theta_unwrapped], axis=-1)
    n = y.shape[0]
    if n < na + 2:
        return np.zeros((0, 2 * na + 2 * nb + 4)), np.zeros((0, 2))
    dy = np.diff(y, axis=0)  # dy[k-1] = y[k] - y[k-1]
    lead = nb
    uu = _interval_commands(ep, lead, period)  # uu[lead + k] = u_k
    ks = np.arange(na, n - 1)
    dyl = np.stack([dy[ks - 1 - i] for i in range(na)], axis=-2)  # (R, na, 2)
    ul = np.stack([uu[lead + ks - j] for j in range(nb)], axis=-1)  # (R, nb)
    phi = _regressors(dyl, y[ks, 1], ul)
    tgt = dy[ks]  # y[k+1] - y[k]
    ok = np.all(np.isfinite(phi), axis=1) & np.all(np.isfinite(tgt), axis=1)
    return phi[ok], tgt[ok]


@dataclass(frozen=True)
class ArxModel:
    """A fitted ARX predictor (see module doc). ``coef``: (P, 2) in the full layout of
    ``columns`` (x, theta increments)."""

    na: int
    nb: int
    lam: float
    coef: np.ndarray = field(repr=False, compare=False)
    period_s: float
    train_logs: tuple[str, ...]
    train_rows: int
    cv_score: float
    cv_folds: int
    candidates: int
    seconds: float = 0.0

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(_columns(self.na, self.nb))

    @property
    def n_coefficients(self) -> int:
        return int(self.coef.size)

    @property
    def name(self) -> str:
        return ARX_NAME

    @property
    def note(self) -> str:
        return (f"black-box ARX on increments: na={self.na}, nb={self.nb}, ridge lambda={self.lam:g}, "
                f"{self.n_coefficients} coefficients, least squares on {len(self.train_logs)} training log(s), "
                f"orders and lambda by {self.cv_folds}-fold CV on them")

    def predict(self, windows: WindowSet, *, n_init: int) -> np.ndarray:
        """(N, M+1, 2) open-loop predictions: nodes ``0..n_init`` measured, then fed back."""
        return _simulate(windows, self.coef[None], self.na, self.nb, n_init=n_init)[0]

    def window_errors(self, windows: WindowSet, *, n_init: int) -> WindowErrors:
        """Errors on the windows (as ``identify.score.window_errors``; ``states0`` is NaN:
        the ARX has no physical state)."""
        _check_period(self.period_s, windows)
        pred = self.predict(windows, n_init=n_init)
        err = np.where(windows.mask[..., None], pred - windows.y, np.nan)
        return WindowErrors(err, windows.t - windows.t[:, :1], np.full((windows.n, 4), np.nan))

    def to_json(self) -> dict:
        return {"kind": "ridge ARX on increments with sin(theta), cos(theta) u and sin(theta) dtheta^2 regressors",
                "na": self.na, "nb": self.nb, "lambda": self.lam, "coefficients": self.n_coefficients,
                "columns": list(self.columns),
                "coef": {"x": [float(v) for v in self.coef[:, 0]], "theta": [float(v) for v in self.coef[:, 1]]},
                "period_s": self.period_s, "train_logs": list(self.train_logs), "train_rows": self.train_rows,
                "cv_score": self.cv_score, "cv_folds": self.cv_folds, "candidates": self.candidates,
                "seconds": self.seconds}


def _check_period(period: float, windows: WindowSet) -> None:
    p = float(np.median(np.diff(windows.t, axis=1)))
    if abs(p - period) > PERIOD_TOLERANCE * period:
        raise S2RError(f"--train: the ARX was fitted at frames of {period * 1000:.1f} ms, the scored logs have "
                       f"{p * 1000:.1f} ms: a discrete-time ARX needs the same frame rate")


def _window_commands(windows: WindowSet, lead: int, period: float) -> np.ndarray:
    """(N, lead + M) interval commands: ``lead`` intervals before each window, then its own."""
    m = windows.n_intervals
    out = np.zeros((windows.n, lead + m))
    for e, ep in enumerate(windows.episodes):
        sel = np.flatnonzero(windows.episode == e)
        if sel.size == 0:
            continue
        uu = _interval_commands(ep, lead, period)  # uu[lead + k] = u_k of the episode
        for w in sel:
            s = int(windows.start[w])
            out[w] = uu[s:s + lead + m]
    return out


def _simulate(windows: WindowSet, coefs: np.ndarray, na: int, nb: int, *, n_init: int) -> np.ndarray:
    """(C, N, M+1, 2) open-loop predictions of ``C`` coefficient sets (C, P, 2) in the
    full (na, nb) layout, all at once."""
    m = windows.n_intervals
    n0 = int(min(max(n_init, na), m))
    if na > n0:
        raise S2RError(f"ARX order na={na} needs {na} measured intervals; the initial stretch has {n0}")
    period = float(np.median(np.diff(windows.t, axis=1)))
    uw = _window_commands(windows, nb, period)  # uw[:, nb + k] = u_k
    y0 = windows.y.copy()
    mask = windows.mask
    for k in range(1, n0 + 1):  # masked nodes of the initial stretch: the last measured value
        y0[:, k] = np.where(mask[:, k, None], y0[:, k], y0[:, k - 1])
    c = coefs.shape[0]
    ax, at = coefs[:, :na], coefs[:, na:2 * na]  # (C, na, 2)
    bu, cu = coefs[:, 2 * na:2 * na + nb], coefs[:, 2 * na + nb:2 * na + 2 * nb]  # (C, nb, 2)
    d = coefs[:, -4:]  # sin, cos, sin dtheta^2, 1
    lags = np.stack([uw[:, nb - j:nb - j + m] for j in range(nb)], axis=-1)  # (N, M, nb): u_(k-j)
    flat = lags.reshape(1, -1, nb)
    ub = np.matmul(flat, bu).reshape(c, windows.n, m, 2)  # the input terms, linear: all steps at once
    uc = np.matmul(flat, cu).reshape(c, windows.n, m, 2)
    y = np.empty((c, windows.n, m + 1, 2))
    y[:, :, :n0 + 1] = y0[None, :, :n0 + 1]
    dy = np.zeros_like(y)
    dy[:, :, 1:n0 + 1] = np.diff(y[:, :, :n0 + 1], axis=2)
    with np.errstate(all="ignore"):
        for k in range(n0, m):
            th = y[:, :, k, 1]
            sn, cs = np.sin(th)[..., None], np.cos(th)[..., None]
            inc = ub[:, :, k] + cs * uc[:, :, k] + sn * d[:, None, 0] + cs * d[:, None, 1] + d[:, None, 3]
            inc = inc + sn * dy[:, :, k, 1, None] ** 2 * d[:, None, 2]
            for i in range(na):
                inc = inc + dy[:, :, k - i, 0, None] * ax[:, None, i] + dy[:, :, k - i, 1, None] * at[:, None, i]
            nxt = np.clip(np.nan_to_num(y[:, :, k] + inc, nan=DIVERGED, posinf=DIVERGED, neginf=-DIVERGED),
                          -DIVERGED, DIVERGED)
            y[:, :, k + 1] = nxt
            dy[:, :, k + 1] = nxt - y[:, :, k]
    return y


def _ridge(gram: np.ndarray, rhs: np.ndarray, scale: np.ndarray, lam: float, rows: int) -> np.ndarray:
    """Ridge solution (P, 2) of scaled normal equations; the last column (constant) is
    not penalised."""
    return _ridge_many(gram, rhs, scale, [lam], rows)[0]


def _ridge_many(gram: np.ndarray, rhs: np.ndarray, scale: np.ndarray, lams: Sequence[float],
                rows: int) -> np.ndarray:
    """``_ridge`` for several penalties of one design at once: (L, P, 2), one stacked
    LAPACK solve (a singular system is solved by least squares, penalty by penalty)."""
    g = gram / np.outer(scale, scale)
    b = rhs / scale[:, None]
    n = scale.size
    pen = np.asarray(lams, float)[:, None] * rows * np.ones(n)
    pen[:, -1] = 0.0
    a = g[None] + pen[:, :, None] * np.eye(n)[None]
    reg = 1e-12 * np.trace(g) / n * np.eye(n)

    def one(ai):
        try:
            return np.linalg.solve(ai + reg, b)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(ai, b, rcond=None)[0]

    try:
        th = np.linalg.solve(a + reg, np.broadcast_to(b, (len(lams),) + b.shape))
    except np.linalg.LinAlgError:
        th = np.stack([one(ai) for ai in a])
    return th / scale[None, :, None]


def _split(episodes: Sequence[Episode], k: int, seed: int) -> tuple[list[Episode], list[np.ndarray]]:
    """The cross-validation pieces (episodes sorted; cut into pieces when there are fewer
    than ``2 k``) and each fold's piece indices (a seeded permutation)."""
    eps = sorted(episodes, key=lambda e: (e.source, e.index, float(e.t_meas[0]) if e.t_meas.size else 0.0))
    if len(eps) < 2 * k:
        per = int(np.ceil(2 * k / max(1, len(eps))))
        eps = [p for e in eps for p in split_episode(e, per) if p.t_meas.size >= 3]
    order = np.random.default_rng(seed).permutation(len(eps))
    return eps, [np.sort(order[f::k]) for f in range(k)]


def fit_arx(episodes: Sequence[Episode], *, n_init: int, horizons: Sequence[float],
            options: ArxOptions | None = None, period: float | None = None) -> ArxModel:
    """Fit the ARX on the training ``episodes`` alone, with orders and penalty chosen by
    cross-validation on them (module doc). ``n_init``: the scoring's measured initial
    intervals (``na <= n_init``); ``horizons``: the scoring horizons, s (the longest is the
    window length); ``period``: the scored logs' frame period, s (checked)."""
    t0 = time.perf_counter()
    opt = options or ArxOptions()
    eps = [e for e in split_all_nonfinite(list(episodes)) if e.t_meas.size >= 3]
    if not eps:
        raise S2RError("--train: the training logs hold no measurements to fit the ARX on")
    if not any(e.u.size for e in eps):
        raise S2RError("--train: the training logs hold no /cartpole/command messages: the ARX needs the inputs")
    per, _ = frame_statistics(eps)
    if period is not None and abs(per - period) > PERIOD_TOLERANCE * period:
        raise S2RError(f"--train: the training logs have frames of {per * 1000:.1f} ms, the scored logs "
                       f"{period * 1000:.1f} ms: a discrete-time ARX needs the same frame rate")
    nas = tuple(v for v in opt.na_grid if v <= max(1, n_init)) or (1,)
    na_max, nb_max = max(nas), max(opt.nb_grid)
    cands = [(na, nb, lam) for na in nas for nb in opt.nb_grid for lam in opt.lambdas]
    masks = np.array([_used(na, nb, na_max, nb_max) for na, nb, _ in cands])
    pieces, groups = _split(eps, opt.folds, opt.seed)
    # rows per piece in the full layout, reused by every fold and candidate
    rows = [_episode_rows(e, na_max, nb_max, per) for e in pieces]
    grams = [(r.T @ r, r.T @ t, r.shape[0]) for r, t in rows]
    if not rows:
        raise S2RError("--train: the training logs are too short to fit the ARX on")
    all_phi = np.concatenate([r for r, _ in rows])
    if all_phi.shape[0] < 4 * all_phi.shape[1]:
        raise S2RError(f"--train: {all_phi.shape[0]} training frames are too few for the ARX "
                       f"({all_phi.shape[1]} regressors per channel)")
    scale = all_phi.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    scale[-1] = 1.0
    hs = sorted({float(h) for h in horizons})
    if not hs or hs[0] <= 0:
        raise S2RError("ARX: no positive horizon to choose the orders at")
    window_s = hs[-1]
    m = max(3, int(round(window_s / per)))
    crit_sum = np.zeros(len(cands))
    n_win = 0
    n_folds = 0
    spreads = []
    fold_windows = []
    for g in groups:
        try:
            w = make_windows([pieces[i] for i in g], window_s=window_s, stride_s=opt.stride_s, n_intervals=m, n_sub=1)
        except S2RError:
            continue
        fold_windows.append((g, w))
        sel = w.mask
        ybar = (w.y * sel[..., None]).sum(1, keepdims=True) / np.maximum(sel.sum(1), 1)[:, None, None]
        spreads.append(np.where(sel[..., None], w.y - ybar, 0.0).reshape(-1, 2)[sel.reshape(-1)])
    if not fold_windows:
        raise S2RError(f"--train: no cross-validation fold of the training logs holds a window of {window_s:g} s "
                       "to choose the ARX orders on: give longer training logs")
    spread = np.sqrt(np.mean(np.concatenate(spreads) ** 2, axis=0))
    spread = np.where(spread > 1e-12, spread, 1.0)
    for g, w in fold_windows:
        train = [i for i in range(len(pieces)) if i not in set(g.tolist())]  # never the fold's own pieces
        gram = sum(grams[i][0] for i in train)
        rhs = sum(grams[i][1] for i in train)
        nrow = sum(grams[i][2] for i in train)
        if not isinstance(gram, np.ndarray) or nrow < 2 * gram.shape[0]:
            continue
        coefs = np.zeros((len(cands), gram.shape[0], 2))
        by_order: dict = {}  # (na, nb) -> candidate indices: one design, several penalties
        for c, (na, nb, _) in enumerate(cands):
            by_order.setdefault((na, nb), []).append(c)
        for idx in by_order.values():
            u = masks[idx[0]]
            sol = _ridge_many(gram[np.ix_(u, u)], rhs[u], scale[u], [cands[c][2] for c in idx], nrow)
            for c, th in zip(idx, sol):
                coefs[c][u] = th
        pred = _simulate(w, coefs, na_max, nb_max, n_init=max(n_init, na_max))
        e2 = np.where(w.mask[None, ..., None], pred - w.y[None], 0.0) ** 2
        t_rel = w.t - w.t[:, :1]
        for h in hs:
            nodes = w.mask & (t_rel <= h + 0.5 * per)
            nodes[:, :max(n_init, na_max) + 1] = False
            if not nodes.any():
                continue
            sel = nodes[None, ..., None]
            cnt = np.maximum(nodes.sum(axis=1), 1)[None, :, None]
            rms = np.sqrt(np.where(sel, e2, 0.0).sum(axis=2) / cnt) / spread  # (C, N, 2)
            crit_sum += np.minimum(rms.mean(axis=2), CAP).sum(axis=1) / len(hs)
        n_win += w.n
        n_folds += 1
    if n_folds == 0:
        raise S2RError("--train: the training logs are too short to cross-validate the ARX orders")
    crit = crit_sum / n_win
    size = masks.sum(axis=1)
    lams = np.array([c[2] for c in cands])
    best = int(np.lexsort((-lams, size, np.round(crit, 9)))[0])  # lowest criterion, then smaller, then stiffer
    na, nb, lam = cands[best]
    # refit the chosen candidate on every training frame, in its own layout
    rows_b = [_episode_rows(e, na, nb, per) for e in eps]
    phi = np.concatenate([r for r, _ in rows_b])
    tgt = np.concatenate([t for _, t in rows_b])
    sc = phi.std(axis=0)
    sc = np.where(sc > 1e-12, sc, 1.0)
    sc[-1] = 1.0
    coef = _ridge(phi.T @ phi, phi.T @ tgt, sc, lam, phi.shape[0])
    return ArxModel(na=na, nb=nb, lam=lam, coef=coef, period_s=per,
                    train_logs=tuple(sorted({e.source for e in eps})), train_rows=int(phi.shape[0]),
                    cv_score=float(crit[best]), cv_folds=n_folds, candidates=len(cands),
                    seconds=time.perf_counter() - t0)
