"""Open-loop windows cut from episodes: the unit of fitting and of scoring.

A free-running inverted pendulum diverges over long horizons, so every fit and every
sim-vs-real score works on short windows of ``M`` measurement intervals (about 0.2-1 s):
each window starts from its own initial state and is simulated open loop under the logged
commands. Between two measurements the simulators take ``S`` RK4 substeps of equal
length (at most ``h_max`` s), so the measurement times themselves, jitter included, are
the nodes where model and data meet.

All arrays are numpy; shapes use ``N`` windows, ``M`` intervals, ``S`` substeps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from s2r_sysid.effects.base import Effect
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.episode import Episode, split_all_nonfinite
from s2r_sysid.sim import analytic
from s2r_sysid.sim.commands import CommandSignal
from s2r_sysid.sim.ops import NUMPY

#: Motor warm-up before each window: the motor force at a window's start follows from the
#: commands before it (exact first-order steps under their mean), not from a free
#: variable. Step lengths (s), earliest first: coarse far back, where the lag has
#: forgotten the details, 10 ms just before the window. 1.5 s in 26 steps.
WARMUP_STEPS = (0.2,) * 5 + (0.05,) * 6 + (0.02,) * 5 + (0.01,) * 10
WARMUP_S = float(sum(WARMUP_STEPS))

#: Longest time one window may span, s (twice the longest ``window_s``): windows of a few
#: frames spanning more come from absurd frame intervals (time in ms read as s), and need
#: thousands of RK4 substeps per interval. Refused before any array is allocated.
MAX_WINDOW_SPAN_S = 20.0
#: Most RK4 substeps (windows x intervals x substeps) one fit or comparison may take:
#: 2e6 is about 40 times a 300 s, 50 Hz fit (about 5e4) and needs a few GB in CasADi.
MAX_SUBSTEPS = 2_000_000


class ProblemSizeError(S2RError):
    """Windows of an absurd size (``MAX_WINDOW_SPAN_S``, ``MAX_SUBSTEPS``)."""


@dataclass(frozen=True)
class WindowSet:
    """``N`` windows of ``n_intervals`` measurement intervals each."""

    episodes: tuple[Episode, ...]
    episode: np.ndarray  # (N,) index into episodes
    start: np.ndarray  # (N,) index of the first node in the episode's measurements
    n_intervals: int  # M
    n_sub: int  # S
    t: np.ndarray  # (N, M+1) node times, s since episode start
    y: np.ndarray  # (N, M+1, 2) measured x m, theta rad (unwrapped per episode)
    mask: np.ndarray = field(repr=False)  # (N, M+1) True where a node has a finite measurement

    @property
    def n(self) -> int:
        return int(self.episode.size)

    @property
    def h(self) -> np.ndarray:
        """(N, M) RK4 substep length in each interval, s."""
        return np.diff(self.t, axis=1) / self.n_sub

    @property
    def substep_starts(self) -> np.ndarray:
        """(N, M, S) start time of every substep, s since episode start."""
        return self.t[:, :-1, None] + self.h[..., None] * np.arange(self.n_sub)

    @property
    def duration(self) -> float:
        """Total time covered by the windows, s."""
        return float(np.sum(self.t[:, -1] - self.t[:, 0]))

    def subset(self, idx) -> WindowSet:
        idx = np.asarray(idx)
        return WindowSet(self.episodes, self.episode[idx], self.start[idx], self.n_intervals,
                         self.n_sub, self.t[idx], self.y[idx], self.mask[idx])

    @staticmethod
    def concat(sets: Sequence[WindowSet]) -> WindowSet:
        """Windows of several sets (same ``n_intervals`` and ``n_sub``) as one set."""
        sets = list(sets)
        if not sets:
            raise S2RError("no window sets to join")
        m, s = sets[0].n_intervals, sets[0].n_sub
        for w in sets:
            if (w.n_intervals, w.n_sub) != (m, s):
                raise S2RError("window sets of different shapes cannot be joined")
        episodes, eps = [], []
        for w in sets:
            eps.append(w.episode + len(episodes))
            episodes.extend(w.episodes)
        return WindowSet(tuple(episodes), np.concatenate(eps), np.concatenate([w.start for w in sets]), m, s,
                         np.concatenate([w.t for w in sets]), np.concatenate([w.y for w in sets]),
                         np.concatenate([w.mask for w in sets]))

    def head(self, k: int) -> WindowSet:
        """The same windows cut to their first ``k`` intervals."""
        k = int(min(max(1, k), self.n_intervals))
        return WindowSet(self.episodes, self.episode, self.start, k, self.n_sub,
                         self.t[:, :k + 1], self.y[:, :k + 1], self.mask[:, :k + 1])

    def signals(self, p, effects: Sequence[Effect]) -> list[CommandSignal]:
        """Each episode's command signal after the active command maps (deadband...)."""
        out = []
        for ep in self.episodes:
            u = np.asarray(analytic.command_map(NUMPY, np.asarray(ep.u, float), p, effects), float)
            out.append(CommandSignal(ep.t_cmd, u))
        return out

    def mean_commands(self, p, effects: Sequence[Effect]) -> np.ndarray:
        """(N, M, S) mean effective command over every substep (delayed, mapped)."""
        delay = float(p["latency"]) if analytic.has_latency(effects) else 0.0
        a = self.substep_starts
        b = a + self.h[..., None]
        out = np.empty_like(a)
        for e, sig in enumerate(self.signals(p, effects)):
            sel = self.episode == e
            if np.any(sel):
                out[sel] = sig.mean_delayed(a[sel], b[sel], delay)
        return out

    def warmup_starts(self) -> np.ndarray:
        """(N, W) start times of the motor warm-up steps (``WARMUP_STEPS``) before each
        window, s."""
        offsets = WARMUP_S - np.concatenate([[0.0], np.cumsum(WARMUP_STEPS)[:-1]])
        return self.t[:, :1] - offsets

    def warmup_force(self, p, effects: Sequence[Effect]) -> np.ndarray | None:
        """(N,) motor force at each window start, N (``None`` without motor lag)."""
        if not analytic.has_motor_state(effects):
            return None
        delay = float(p["latency"]) if analytic.has_latency(effects) else 0.0
        a = self.warmup_starts()
        u = np.empty_like(a)
        for e, sig in enumerate(self.signals(p, effects)):
            sel = self.episode == e
            if np.any(sel):
                u[sel] = sig.mean_delayed(a[sel], a[sel] + np.asarray(WARMUP_STEPS), delay)
        return analytic.warmup_force(NUMPY, p, [u[:, w] for w in range(u.shape[1])], WARMUP_STEPS)

    def initial_guess(self, *, half_width: int = 3) -> np.ndarray:
        """(N, 4) initial states from a local quadratic fit of the measurements around each
        window start (x m, x_dot m/s, theta rad, theta_dot rad/s). The default's result is
        kept with the set (a copy is returned): ``diagnose`` scores every model on the same
        held-out windows (a few dozen ms per call for a fold)."""
        return self._default_guess.copy() if half_width == 3 else self._initial_guess(half_width)

    @cached_property
    def _default_guess(self) -> np.ndarray:
        return self._initial_guess(3)

    def _initial_guess(self, half_width: int) -> np.ndarray:
        out = np.zeros((self.n, 4))
        for e, ep in enumerate(self.episodes):
            sel = np.flatnonzero(self.episode == e)
            if sel.size == 0:
                continue
            tm = np.asarray(ep.t_meas, float)
            ys = (np.asarray(ep.x, float), ep.theta_unwrapped)
            for w in sel:
                k = int(self.start[w])
                lo, hi = max(0, k - half_width), min(tm.size, k + half_width + 1)
                tt = tm[lo:hi] - tm[k]
                for c, (col, dcol) in enumerate(((0, 1), (2, 3))):
                    v = ys[c][lo:hi]
                    ok = np.isfinite(v)
                    if ok.sum() >= 3:
                        coef = np.polyfit(tt[ok], v[ok], 2)
                        out[w, col], out[w, dcol] = coef[2], coef[1]
                    else:
                        out[w, col], out[w, dcol] = self.y[w, 0, c], 0.0
        return out


def frame_statistics(episodes: Sequence[Episode]) -> tuple[float, float]:
    """Pooled median and 95th percentile of the measurement intervals, s."""
    d = np.concatenate([np.diff(np.asarray(ep.t_meas, float)) for ep in episodes if ep.t_meas.size > 1]
                       or [np.array([])])
    d = d[d > 0]
    if d.size == 0:
        raise S2RError("the logs hold no two measurements in a row: nothing to fit")
    return float(np.median(d)), float(np.percentile(d, 95))


#: Longest interval a window may span, in median frame periods (``make_windows``): one
#: dropped frame is spanned, two are not.
GAP_FACTOR = 2.5
#: ``--max-gap``'s range
GAP_FACTOR_RANGE = (1.2, 10.0)


def make_windows(episodes: Sequence[Episode], *, window_s: float = 0.5, stride_s: float | None = None,
                 h_max: float = 0.01, gap_factor: float = GAP_FACTOR, n_intervals: int | None = None,
                 n_sub: int | None = None) -> WindowSet:
    """Cut episodes into windows of about ``window_s`` s (``n_intervals`` overrides).

    Windows never span a gap longer than ``gap_factor`` median frame periods, and start
    every ``stride_s`` s (default: back to back, so no sample is in two windows). Episodes
    with non-finite samples are split there first (``logio.episode.split_nonfinite``;
    ``read_log`` already does), so ``episodes`` of the result may be those pieces.
    Windows spanning more than ``MAX_WINDOW_SPAN_S`` are refused (``ProblemSizeError``).
    """
    if not episodes:
        raise S2RError("no episodes to cut into windows")
    episodes = split_all_nonfinite(episodes)  # a NaN command would spoil every later window
    period, p95 = frame_statistics(episodes)

    def check_span(m):
        if m * period > MAX_WINDOW_SPAN_S:
            raise ProblemSizeError(f"windows of {m} frames would span {m * period:.4g} s (median frame interval "
                                   f"{period:.4g} s), more than {MAX_WINDOW_SPAN_S:g} s: is the time in ms? "
                                   "(log import --scale time=0.001)")

    check_span(3)  # the shortest window
    if not (0.0 < window_s <= 10.0):
        raise S2RError(f"window_s = {window_s!r} s is outside (0, 10] s")
    m = int(n_intervals) if n_intervals is not None else max(3, int(round(window_s / period)))
    s = int(n_sub) if n_sub is not None else max(1, int(np.ceil(min(p95, gap_factor * period) / h_max - 1e-9)))
    check_span(m)
    stride = m if stride_s is None else max(1, int(round(stride_s / period)))
    eps, starts, ts, ys, masks = [], [], [], [], []
    for e, ep in enumerate(episodes):
        tm = np.asarray(ep.t_meas, float)
        if tm.size < m + 1:
            continue
        y = np.stack([np.asarray(ep.x, float), ep.theta_unwrapped], axis=-1)
        d = np.diff(tm)
        bad = (d <= 0) | (d > gap_factor * period)
        # cumulative count of bad intervals -> O(1) check per window
        cbad = np.concatenate([[0], np.cumsum(bad)])
        k = 0
        while k + m < tm.size:
            if cbad[k + m] - cbad[k] > 0:
                k += 1
                continue
            mask = np.all(np.isfinite(y[k:k + m + 1]), axis=-1)
            if mask[0] and mask.sum() >= max(3, (m + 1) // 2):
                eps.append(e)
                starts.append(k)
                ts.append(tm[k:k + m + 1])
                ys.append(np.where(np.isfinite(y[k:k + m + 1]), y[k:k + m + 1], 0.0))
                masks.append(mask)
            k += stride
    if not eps:
        dup = sum(int(np.count_nonzero(np.diff(np.asarray(ep.t_meas, float)) <= 0)) for ep in episodes)
        if dup:
            raise S2RError(
                f"no window of {m} frames (~{m * period:.2f} s) fits in the data: {dup} measurement frames have "
                "the same timestamp as the frame before (duplicate log_time); windows need increasing times")
        raise S2RError(
            f"no window of {m} frames (~{m * period:.2f} s) fits in the data: episodes are too short or gappy"
        )
    return WindowSet(tuple(episodes), np.array(eps), np.array(starts), m, s, np.array(ts),
                     np.array(ys), np.array(masks))


def check_size(windows: WindowSet, *, limit: int = MAX_SUBSTEPS, what: str = "the fit") -> int:
    """The number of RK4 substeps of ``windows``; a one-line error beyond ``limit``
    (before a problem is built on them)."""
    n = int(windows.n) * int(windows.n_intervals) * int(windows.n_sub)
    if n > limit:
        raise ProblemSizeError(f"{what} would take {windows.n} windows x {windows.n_intervals} intervals x "
                       f"{windows.n_sub} RK4 substeps = {n:.3g} substeps, more than the limit {limit:.3g} "
                       "(identify.windows.MAX_SUBSTEPS): give fewer or shorter logs")
    return n


def simulate(windows: WindowSet, p, effects: Sequence[Effect], states0: np.ndarray, *,
             gravity: float = analytic.GRAVITY, disturb=None) -> np.ndarray:
    """(N, M+1, 4) true states at the nodes, open loop from ``states0`` (N, 4);
    ``disturb``: process noise added after each interval (``analytic.integrate``)."""
    return simulate_batch(windows, [p], effects, np.asarray(states0)[None], gravity=gravity, disturb=disturb)[0]


def simulate_batch(windows: WindowSet, ps: Sequence, effects: Sequence[Effect], states0: np.ndarray, *,
                   gravity: float = analytic.GRAVITY, disturb=None) -> np.ndarray:
    """(B, N, M+1, 4): ``simulate`` for ``B`` parameter sets ``ps`` (one per batch, or one
    for all) and initial states ``states0`` (B, N, 4), integrated as one batch of ``B N``
    windows (the same arithmetic element by element; the commands are computed once per
    distinct parameter set). Finite-difference Jacobians use it: one pass instead of one
    per column."""
    states0 = np.asarray(states0, float)
    b, n = states0.shape[0], windows.n
    ps = list(ps) * b if len(ps) == 1 else list(ps)
    if len(ps) != b:
        raise ValueError(f"simulate_batch: {len(ps)} parameter sets for {b} batches of initial states")
    us, forces, seen = [], [], []
    for p in ps:
        k = next((i for i, q in enumerate(seen) if q is p or q == p), None)
        if k is None:
            seen.append(p)
            us.append(windows.mean_commands(p, effects))
            forces.append(windows.warmup_force(p, effects))
        else:
            us.append(us[k])
            forces.append(forces[k])
    u = np.concatenate(us) if b > 1 else us[0]
    force0 = None if forces[0] is None else (np.concatenate(forces) if b > 1 else forces[0])
    h = np.tile(windows.h, (b, 1)) if b > 1 else windows.h
    if len(seen) == 1:
        pb = ps[0]
    else:  # per-window parameter values (elementwise, like the states)
        pb = {k: np.repeat(np.array([float(q[k]) for q in ps]), n) for k in ps[0]}
    nodes = analytic.integrate(
        NUMPY, pb, effects, tuple(states0.reshape(b * n, 4).T), n_intervals=windows.n_intervals,
        n_sub=windows.n_sub, h=lambda i: h[:, i], u_sub=lambda i, j: u[:, i, j], force0=force0, gravity=gravity,
        disturb=disturb,
    )
    return np.stack([np.stack(s, axis=-1) for s in nodes], axis=1).reshape(b, n, windows.n_intervals + 1, 4)


def predict(windows: WindowSet, p, effects: Sequence[Effect], states0: np.ndarray, *,
            gravity: float = analytic.GRAVITY, disturb=None) -> np.ndarray:
    """(N, M+1, 2) what the sensors would report (x m, theta rad) at the nodes
    (``disturb``: see ``simulate``)."""
    states = simulate(windows, p, effects, states0, gravity=gravity, disturb=disturb)
    xm, thm = analytic.measure(NUMPY, states[..., 0], states[..., 2], windows.t, p, effects)
    return np.stack([xm, thm], axis=-1)


def predict_batch(windows: WindowSet, ps: Sequence, effects: Sequence[Effect], states0: np.ndarray, *,
                  gravity: float = analytic.GRAVITY) -> np.ndarray:
    """(B, N, M+1, 2): ``predict`` for ``B`` parameter sets and initial states at once
    (``simulate_batch``)."""
    states = simulate_batch(windows, ps, effects, states0, gravity=gravity)
    ps = list(ps) * states.shape[0] if len(ps) == 1 else list(ps)
    out = np.empty(states.shape[:-1] + (2,))
    for k, p in enumerate(ps):
        xm, thm = analytic.measure(NUMPY, states[k, ..., 0], states[k, ..., 2], windows.t, p, effects)
        out[k, ..., 0], out[k, ..., 1] = xm, thm
    return out
