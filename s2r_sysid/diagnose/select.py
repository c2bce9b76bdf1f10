"""Which unmodelled effect causes the gap: greedy forward selection on held-out data.

1. Base model: the rigid body with masses, length and force fitted, no effects
   (``base="rigid"``), or the Gymnasium equations with the rig metadata's values
   (``base="gymnasium_rig"``, not fitted).
2. For every catalogue effect not yet selected, refit with it added (warm-started from
   the current model) and score on held-out windows.
3. Add the best effect if its improvement is significant; then drop any earlier effect
   that is no longer significant against the model without it (stepwise selection: a
   long motor lag first looks like latency); repeat.
4. When no single effect is significant, look one step further (``pairs=True``). Effects
   that act together can each look useless alone: on a slow rig with a dead time and dry
   friction, the dead time fitted without the friction comes out at a fifth of its value.
   When the where-analysis of the current model's held-out residual still shows structure
   (it is not at the sensor-noise level, ``where.analyse_where``), the pairs are drawn from
   every remaining effect: all pairs when at most ``PAIR_ALL`` remain, else the pairs of
   the ``PAIR_ALL`` with the largest partial gain (held-out improvement alone); without
   structure, from the effects that each lowered the error a little alone (at most
   ``PAIR_ALL`` of them, by gain). A selected pair is reported as needed
   (``Selection.pairs_needed``: each effect alone and the two together). A pair counts when it is significant
   at ``alpha`` divided by the number of pairs tried (Bonferroni), so the look-ahead adds
   no false positives on a clean rig; then the backward check runs as after step 3.
5. Alternatives: for each selected effect, every unselected effect that came within
   twice ``min_improvement`` of it when it was chosen is swapped in and refitted; if the paired
   test cannot tell the two models apart (two-sided ``p >= alpha``), the held-out data do
   not say which of the two the rig has, and ``Selection.alternatives`` says so (at 300 ms
   frames a 90 ms dead time and a 90 ms motor lag look alike open loop). The training fit
   then decides: the model with the lower robust (soft-L1) training objective, both
   measured with the finer of their two residual scales (the same number of parameters,
   so this is the likelihood comparison of AIC), is kept. The multiple-shooting fit sees every frame
   of the training logs with per-window states, so it separates the two where a few
   seconds of open-loop prediction from three noisy frames cannot.
6. Nested alternatives: an unselected effect that refines a selected one
   (``Effect.refines``: ``stribeck`` on ``cart_coulomb``) and, added to the final model,
   passed one of the two tests of significance but not both (a gain of at least
   ``min_improvement`` with ``p >= alpha``, or ``p < alpha`` with a smaller gain) is one the
   data neither show nor exclude: ``Selection.alternatives`` lists it under the effect it
   refines (``Alternative.nested``), and the simpler model is kept.

Held-out data: the ``heldout`` episodes if given, else k-fold by episode (long episodes
are cut into pieces first, and the episodes are dealt to the folds longest first, each to
the fold with the least data so far, so a log of two long swings and many short balance
attempts gives each fold a swing); each fold's model is fitted without that fold, and
every held-out window is scored once, by the model that never saw it.

The error is the held-out NRMSE at ``horizon`` s: for each window and channel the RMSE
over the window's nodes of the open-loop prediction (initial state estimated from the
window's first frames: ``identify.score``), divided by the standard deviation of the
measured channel, averaged over x and theta, and then over the windows. Every window
counts once: a few windows that diverge (an upright pole predicted open loop over many
of its time constants, a sensor spike at a window's start) cannot outweigh the rest, as
they do in an RMSE pooled over all nodes. The paired test uses the same per-window errors. An effect is **significant** when it lowers that error by at
least ``min_improvement`` (relative, default 5%) *and* a one-sided Wilcoxon signed-rank
test over the paired per-window errors gives ``p < alpha`` (default 0.01).
"""

from __future__ import annotations

import pickle
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from scipy.stats import wilcoxon

from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.options import FitOptions
from s2r_sysid.identify.problem import soft_l1
from s2r_sysid.identify.score import WindowErrors, window_errors
from s2r_sysid.identify.windows import ProblemSizeError, WindowSet, frame_statistics, make_windows
from s2r_sysid.logio.episode import Episode, split_episode
from s2r_sysid.processes import ProcessPool

BASES = ("rigid", "gymnasium_rig")
#: The pair look-ahead tries all pairs of at most this many candidates (the top ones by
#: partial gain when more remain).
PAIR_ALL = 4


@dataclass(frozen=True)
class SelectionCriterion:
    """When an added effect counts: relative improvement and paired-test level."""

    min_improvement: float = 0.05
    alpha: float = 0.01

    def to_json(self) -> dict:
        return {"min_improvement": self.min_improvement, "alpha": self.alpha,
                "test": "one-sided Wilcoxon signed-rank over paired held-out windows",
                "rule": f"improvement >= {self.min_improvement:.0%} of the held-out NRMSE and p < {self.alpha:g}"}


@dataclass(frozen=True)
class Fold:
    train: tuple[Episode, ...]
    test: WindowSet


@dataclass(frozen=True)
class Evaluation:
    """A model (effects) fitted on every fold and scored on the held-out windows."""

    effects: tuple[str, ...]
    values: tuple[dict, ...]  # per fold
    stds: tuple[dict, ...]  # per fold: name -> std or None
    sq: np.ndarray  # (W, 2) per held-out window: sum of squared errors x, theta
    count: np.ndarray  # (W, 2) nodes per window and channel
    error: float  # held-out NRMSE: the mean over windows of window_nrmse
    seconds: float = 0.0
    errors: tuple = field(default=(), repr=False, compare=False)  # per-fold WindowErrors
    #: per fold: the fit's training residuals, SI units ((N, M+1, 2); None when not fitted)
    train_residuals: tuple = field(default=(), repr=False, compare=False)
    #: per fold: the fit's own residual scale (x m, theta rad), None when not fitted
    sigma: tuple = ()

    def train_objective(self, sigma: Sequence) -> float:
        """Mean soft-L1 training objective per residual, summed over folds, with the
        residual scale ``sigma[fold]`` (x m, theta rad); inf when a fold was not fitted."""
        total = 0.0
        for r, s in zip(self.train_residuals, sigma):
            if r is None or s is None:
                return float("inf")
            z = r / np.asarray(s, float)
            total += float(np.sum(soft_l1(z, 3.0))) / max(1, z.size)
        return total if np.isfinite(total) and self.train_residuals else float("inf")

    def window_nrmse(self, scale: np.ndarray) -> np.ndarray:
        """(W,) per-window NRMSE averaged over the two channels."""
        rms = np.sqrt(self.sq / np.maximum(self.count, 1))
        return 0.5 * (rms[:, 0] / scale[0] + rms[:, 1] / scale[1])

    def mean_values(self) -> dict:
        keys = self.values[0].keys()
        return {k: float(np.mean([v[k] for v in self.values])) for k in keys}

    def spread(self) -> dict:
        """Per parameter: the larger of the fold-to-fold std and the mean fit std."""
        out = {}
        for k in self.values[0]:
            vals = [v[k] for v in self.values]
            stds = [s.get(k) for s in self.stds]
            fit_sd = float(np.mean([s for s in stds if s is not None])) if any(s is not None for s in stds) else None
            fold_sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
            out[k] = None if fit_sd is None and len(vals) < 2 else max(fold_sd, fit_sd or 0.0)
        return out


@dataclass(frozen=True)
class Step:
    """One round of the selection: an addition (``action="add"``: every candidate tried,
    the best kept if significant), a pair look-ahead (``"add_pair"``: candidates and
    ``chosen`` are ``"a+b"``), a swap (``"swap"``: ``chosen`` replaced an effect the
    held-out data could not tell from it, ``current`` is the model without that effect)
    or a removal (``"remove"``: ``chosen`` no longer earns
    its place once a later effect was added; ``candidates`` holds its test)."""

    current: tuple[str, ...]
    error_before: float
    candidates: dict  # effect (or "a+b") -> CandidateScore
    chosen: str | None
    significant: bool
    action: str = "add"
    #: for ``add_pair``: why and from what the pairs were drawn
    note: str = ""


@dataclass(frozen=True)
class Selection:
    base: Evaluation
    final: Evaluation
    steps: tuple[Step, ...]
    evaluations: dict  # effects tuple -> Evaluation (every model fitted)
    scale: np.ndarray  # (2,) channel standard deviations (m, rad)
    folds: tuple[Fold, ...]
    criterion: SelectionCriterion
    horizon: float
    heldout_given: bool
    #: selected effect -> {unselected effect the held-out data cannot tell from it ->
    #: Alternative (held-out error of the swapped model, two-sided paired p)}
    alternatives: dict = field(default_factory=dict)

    @property
    def selected(self) -> tuple[str, ...]:
        return self.final.effects

    @property
    def pairs_needed(self) -> tuple[dict, ...]:
        """Pairs selected by the look-ahead (no single effect was significant): for each,
        ``{"pair": (a, b), "alone": {a: CandidateScore, b: ...}, "together": CandidateScore,
        "level": Bonferroni level, "note": ...}``."""
        out = []
        for k, st in enumerate(self.steps):
            if st.action != "add_pair" or not st.significant:
                continue
            a, b = st.chosen.split("+")
            single = next((s for s in reversed(self.steps[:k]) if s.action == "add" and s.current == st.current),
                          None)
            alone = {e: single.candidates[e] for e in (a, b)} if single is not None else {}
            out.append({"pair": (a, b), "alone": alone, "together": st.candidates[st.chosen],
                        "level": self.criterion.alpha / max(1, len(st.candidates)), "note": st.note})
        return tuple(out)

    def pairs_needed_text(self) -> list[str]:
        """One line per needed pair (see ``pairs_needed``)."""
        lines = []
        for pn in self.pairs_needed:
            a, b = pn["pair"]
            alone = "; ".join(f"{e} alone {100 * v.improvement:+.1f}% (p={v.p_value:.2g})"
                              for e, v in pn["alone"].items())
            tog = pn["together"]
            lines.append(f"a pair was needed: {a} and {b} together lower the held-out error by "
                         f"{100 * tog.improvement:.1f}% (p={tog.p_value:.2g} < {pn['level']:.2g}, Bonferroni), while "
                         f"no single effect was significant ({alone})")
        return lines


# --- held-out splits ---------------------------------------------------------------


def _balanced_groups(pieces: Sequence[Episode], k: int) -> list[list[Episode]]:
    """``k`` groups of the pieces with durations as even as a greedy deal allows: longest
    first, each to the group with the least duration so far (ties: the lower group); each
    group keeps the pieces' order."""
    load = [0.0] * k
    member = [0] * len(pieces)
    for i in sorted(range(len(pieces)), key=lambda i: (-pieces[i].duration, i)):
        f = min(range(k), key=lambda g: (load[g], g))
        member[i] = f
        load[f] += pieces[i].duration
    return [[p for i, p in enumerate(pieces) if member[i] == f] for f in range(k)]


def make_folds(episodes: Sequence[Episode], heldout: Sequence[Episode], *, k: int, horizon: float,
               min_windows: int = 8) -> tuple[Fold, ...]:
    """Train/test splits; one fold when ``heldout`` is given, else ``k`` folds by episode.
    Every fold's test windows have the same shape (intervals and substeps from the pooled
    frame statistics), so the folds' errors can be pooled and analysed together."""
    period, p95 = frame_statistics(list(episodes) + list(heldout))
    shape = dict(n_intervals=max(3, int(round(horizon / period))),
                 n_sub=max(1, int(np.ceil(min(p95, 2.5 * period) / 0.01 - 1e-9))))
    if heldout:
        test = make_windows(list(heldout), window_s=horizon, **shape)
        _check_enough(test, min_windows, "the --heldout logs")
        return (Fold(tuple(episodes), test),)
    if k < 2:
        raise S2RError(f"--folds {k}: k-fold held-out scoring needs at least 2 folds")
    eps = sorted(episodes, key=lambda e: (e.source, e.index))
    pieces = list(eps)
    if len(pieces) < 2 * k:
        # too few episodes: cut the longest ones until every fold gets at least two pieces
        per = int(np.ceil(2 * k / max(1, len(eps))))
        pieces = [p for e in eps for p in split_episode(e, per)]
    groups = _balanced_groups(pieces, k)
    folds = []
    for f in range(k):
        test_eps = groups[f]
        train_eps = [p for g in range(k) if g != f for p in groups[g]]
        try:
            test = make_windows(test_eps, window_s=horizon, **shape)
        except ProblemSizeError:
            raise
        except S2RError:
            raise S2RError(f"held-out fold {f + 1}/{k} holds no window of {horizon:g} s: too little data "
                           "for k-fold diagnosis (give longer logs or --heldout)") from None
        _check_enough(test, min_windows, f"held-out fold {f + 1}/{k}")
        folds.append(Fold(tuple(train_eps), test))
    return tuple(folds)


def _check_enough(test: WindowSet, min_windows: int, what: str) -> None:
    if test.n < min_windows:
        raise S2RError(f"{what} holds only {test.n} windows of {test.n_intervals} frames; at least "
                       f"{min_windows} are needed for a meaningful held-out test")


# --- fitting and scoring ---------------------------------------------------------------


class CandidateScore(NamedTuple):
    """A candidate model scored against the current one on the held-out windows."""

    heldout_error_with: float  # held-out NRMSE with the candidate added
    improvement: float  # relative to the current model's error
    p_value: float  # one-sided paired Wilcoxon (two-sided for a swap's alternative)


class Alternative(NamedTuple):
    """An effect the held-out data cannot tell from a selected one."""

    heldout_error: float  # of the model with the two swapped (nested: with the refinement added)
    p_value: float  # two-sided paired test (nested: one-sided, the refinement's gain)
    #: True: the refinement of the selected effect (``Effect.refines``), added to it rather
    #: than swapped in (step 6 of the module doc)
    nested: bool = False


class _FoldScore(NamedTuple):
    """One fold's fit and score (``_run_task``)."""

    fold: int
    values: dict
    stds: dict
    sq: np.ndarray  # (W, 2) sum of squared errors per held-out window
    count: np.ndarray  # (W, 2) nodes per window and channel
    seconds: float
    errors: object  # WindowErrors
    train_residuals: np.ndarray | None
    sigma: tuple[float, float] | None
    #: why the fit failed (a candidate's fit that gave NaN, say): then every held-out
    #: window's error is infinite, so the candidate cannot be selected
    failure: str = ""


@dataclass(frozen=True)
class _Task:
    fold: int
    train: tuple[Episode, ...]
    test: WindowSet
    effects: tuple[str, ...]
    start: dict | None
    options: FitOptions  # of every fit; effects and start are the task's
    fit: bool = True


def selection_fit_options(*, solver: str = "casadi", window_s: float = 0.5, max_windows: int | None = 160,
                          fixed: Mapping[str, float] | None = None, seed: int = 0,
                          catalogue: Catalogue | None = None) -> FitOptions:
    """The selection's fit options: one thread per fit (the folds run in parallel),
    at most 60 iterations and ``max_windows`` windows per fit, no train metrics (every
    fit is scored on its fold's held-out windows; the train RMSE was 7-8% of a
    diagnosis' CPU and read by nothing)."""
    return FitOptions(solver=solver, window_s=window_s, max_windows=max_windows, fixed=dict(fixed or {}),
                      seed=seed, catalogue=catalogue, threads=1, max_iter=60, metrics=False)


def _train_residuals(outcome) -> tuple[np.ndarray, tuple[float, float]]:
    """The fit's training residuals in SI units (model - measured, x m and theta rad;
    (N, M+1, 2), 0 where masked) and its own residual scale (x m, theta rad)."""
    from s2r_sysid.identify import scipy_fit

    pr = outcome.problem
    r = outcome.residuals  # the fit's analysis computed them (the same numbers)
    if r is None:
        with np.errstate(all="ignore"):
            r = scipy_fit.residuals(pr, outcome.xi, pr.zeta_of(outcome.states, outcome.values))
    raw = r.reshape(pr.windows.n, -1, 2) * pr.sigma
    return raw, (float(pr.sigma[0]), float(pr.sigma[1]))


def _run_job(tasks: Sequence[_Task]) -> list:
    """``_run_task`` of one model's folds in turn, sharing one ``FunctionCache``: the folds
    have the same window structure, so the later ones skip building the CasADi functions."""
    from s2r_sysid.identify.casadi_fit import FunctionCache

    cache = FunctionCache(max_entries=2)
    return [_run_task(t, cache=cache) for t in tasks]


def _run_task(task: _Task, *, cache=None):
    """Fit on a fold's training episodes (or take ``start`` as is) and score on its test;
    ``cache``: a ``casadi_fit.FunctionCache`` shared with other fits (``_run_job``)."""
    import time

    from s2r_sysid.identify.fit import fit_episodes

    t0 = time.perf_counter()
    cat = task.options.catalogue or default_catalogue()
    if task.fit:
        options = replace(task.options, effects=tuple(task.effects), start=task.start, catalogue=cat)
        try:
            outcome = fit_episodes(list(task.train), options=options, progress=None, cache=cache)
        except S2RError as exc:
            if task.start is None:  # the base model: there is nothing to compare with
                raise
            # a candidate whose fit fails (e.g. NaN in a window at its optimum) is scored
            # as infinitely bad instead of ending the diagnosis
            shape = (task.test.n, 2)
            err = WindowErrors(np.full(task.test.y.shape, np.inf), task.test.t - task.test.t[:, :1],
                               np.zeros((task.test.n, 4)))
            return _FoldScore(task.fold, dict(task.start), {}, np.full(shape, np.inf), np.ones(shape),
                              time.perf_counter() - t0, err, None, None, str(exc))
        values = outcome.values
        stds = {p.name: p.std for p in outcome.result.params if not p.fixed}
        train_res, own_sigma = _train_residuals(outcome)
    else:
        values, stds = dict(task.start), {}
        train_res, own_sigma = None, None
    err = window_errors(task.test, values, cat.active(task.effects))
    e = err.error
    sq = np.nansum(e**2, axis=1)
    count = np.sum(np.isfinite(e), axis=1)
    return _FoldScore(task.fold, values, stds, sq, count, time.perf_counter() - t0, err, train_res, own_sigma)


def _pool(workers: int):
    if workers <= 1:
        return None
    return ProcessPool(workers, context="fork")


def _warm_start(cat: Catalogue, effects: Sequence[str], current: Mapping[str, float], new: str,
                train: Sequence[Episode]) -> dict:
    """Start values for adding effect ``new``: the current fit, plus a regression start
    (actuator effects) or the nominal value for the new effect's parameters."""
    from s2r_sysid.identify.initial import regress

    start = dict(current)
    names = [p.name for p in cat.effect(new).parameters]
    nominal = cat.nominal()
    for n in names:
        start[n] = nominal[n]
    if new in ("latency", "motor_lag", "deadband"):
        period = frame_statistics(train)[0]
        lat = cat.parameter("latency")
        est = regress(train, effects=list(effects), start={**nominal.to_dict(), **start},
                      fixed=tuple(k for k in start if k not in names),
                      latency_range=(lat.lower, min(lat.upper, max(0.3, 2.5 * period))))
        for n in names:
            if n in est.values:
                start[n] = est.values[n]
    return start


def forward_selection(episodes: Sequence[Episode], *, heldout: Sequence[Episode] = (), base: str = "rigid",
                      catalogue: Catalogue | None = None, candidates: Sequence[str] | None = None,
                      horizon: float = 0.5, window_s: float = 0.5, folds: int = 2,
                      criterion: SelectionCriterion | None = None, solver: str = "casadi",
                      workers: int = 2, max_windows: int | None = 160, fixed: Mapping[str, float] | None = None,
                      seed: int = 0, progress=sys.stderr, pairs: bool = True,
                      fit_options: FitOptions | None = None) -> Selection:
    """Run the selection (see module doc); every fit and score is recorded.

    ``fit_options``: the options of every fit (``effects`` and ``start`` are set per
    fit, ``window_s`` is at least 3 frame periods); when given, it replaces ``solver``,
    ``window_s``, ``max_windows``, ``fixed`` and ``seed`` (see ``selection_fit_options``).
    """
    if base not in BASES:
        raise S2RError(f"--base {base!r}: expected one of {', '.join(BASES)}")
    cat = catalogue or default_catalogue()
    crit = criterion or SelectionCriterion()
    # plain dicts, so episodes travel to worker processes
    episodes = [replace(e, rig=dict(e.rig), fields=dict(e.fields)) for e in episodes]
    heldout = [replace(e, rig=dict(e.rig), fields=dict(e.fields)) for e in heldout]
    cands = tuple(cat.resolve(list(candidates))) if candidates is not None else cat.all_names
    period = frame_statistics(list(episodes) + list(heldout))[0]
    horizon = max(horizon, 4 * period)
    opts = fit_options or selection_fit_options(solver=solver, window_s=window_s, max_windows=max_windows,
                                                fixed=fixed, seed=seed)
    opts = replace(opts, window_s=max(opts.window_s, 3 * period), catalogue=cat, fixed=dict(opts.fixed or {}))
    fold_list = make_folds(episodes, heldout, k=folds, horizon=horizon)
    all_test = [f.test for f in fold_list]
    for w in all_test:  # computed once, kept with the windows, sent with them to every scoring
        w.initial_guess()
    y = np.concatenate([np.where(w.mask[..., None], w.y, np.nan).reshape(-1, 2) for w in all_test])
    scale = np.nanstd(y, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    evaluations: dict = {}
    if workers > 1:
        try:
            pickle.dumps(cat)
        except (pickle.PicklingError, AttributeError, TypeError):
            # a plug-in effect with lambda hooks cannot travel to worker processes
            if progress is not None:
                progress.write("diagnose: the effect catalogue does not pickle (lambda hooks?): "
                               "fitting in this process only\n")
            workers = 1
    pool = _pool(workers)

    def say(msg):
        if progress is not None:
            progress.write(msg + "\n")
            progress.flush()

    def evaluate_many(jobs):
        """jobs: list of (effects, per-fold start dicts | None, fit flag) -> Evaluations."""
        # one job per model, its folds' fits sharing the CasADi functions (``_run_job``),
        # when there are enough models to keep every worker busy; else one job per fold
        per_model = pool is None or len(jobs) >= 2 * workers
        grouped, owner = [], []
        for j, (effects, starts, fit) in enumerate(jobs):
            tasks = [_Task(f, fold.train, fold.test, tuple(effects), None if starts is None else starts[f], opts, fit)
                     for f, fold in enumerate(fold_list)]
            for g in ([tasks] if per_model else [[t] for t in tasks]):
                grouped.append(tuple(g))
                owner.append(j)
        if pool is None:
            results = [(owner[i], r) for i, g in enumerate(grouped) for r in _run_job(g)]
        else:
            results = [(owner[i], r) for i, rs in pool.imap_unordered(_run_job, grouped) for r in rs]
        out = []
        for j, (effects, _, _) in enumerate(jobs):
            rs = sorted((r for jj, r in results if jj == j), key=lambda r: r.fold)
            sq = np.concatenate([r.sq for r in rs])
            cnt = np.concatenate([r.count for r in rs])
            err = window_mean_nrmse(sq, cnt, scale)
            for r in rs:
                if r.failure:
                    say(f"diagnose: the fit of {'+'.join(effects) or 'the base model'} on fold {r.fold + 1} "
                        f"failed ({r.failure}); it counts as no improvement")
            ev = Evaluation(tuple(effects), tuple(r.values for r in rs), tuple(r.stds for r in rs), sq, cnt, err,
                            float(sum(r.seconds for r in rs)), tuple(r.errors for r in rs),
                            tuple(r.train_residuals for r in rs), tuple(r.sigma for r in rs))
            evaluations[tuple(effects)] = ev
            out.append(ev)
        return out

    try:
        if base == "rigid":
            say("diagnose: fitting the base model (rigid body, no effects)")
            current = evaluate_many([((), None, True)])[0]
        else:
            from s2r_sysid.identify.model import gymnasium_rig_model

            spec = gymnasium_rig_model(list(episodes) + list(heldout))
            vals = {**cat.nominal().with_effects(()).to_dict(), **spec.values}
            current = evaluate_many([((), [vals] * len(fold_list), False)])[0]
        base_eval = current
        steps = []
        selected: tuple[str, ...] = ()
        visited = {selected}
        while True:
            remaining = [c for c in cands if c not in selected]
            if not remaining:
                break
            jobs = []
            for c in remaining:
                effects = tuple(n for n in cat.names if n in selected + (c,))
                starts = [_warm_start(cat, effects, current.values[f], c, fold_list[f].train)
                          for f in range(len(fold_list))]
                jobs.append((effects, starts, True))
            say(f"diagnose: step {len(steps) + 1}: trying {', '.join(remaining)} "
                f"({len(jobs) * len(fold_list)} fits)")
            evs = evaluate_many(jobs)
            before = current.window_nrmse(scale)
            table = {}
            for c, ev in zip(remaining, evs):
                imp = (current.error - ev.error) / current.error if current.error > 0 else 0.0
                diff = before - ev.window_nrmse(scale)
                p = _paired_p(diff)
                table[c] = CandidateScore(ev.error, imp, p)
            # the best significant candidate; the lowest error alone may fail the paired test
            # while a runner-up passes it
            passing = [c for c in remaining
                       if table[c].improvement >= crit.min_improvement and table[c].p_value < crit.alpha]
            best = min(passing or remaining, key=lambda c: table[c].heldout_error_with)
            err_b, imp_b, p_b = table[best]
            significant = bool(passing)
            steps.append(Step(selected, current.error, table, best, significant))
            say(f"diagnose: best {best}: held-out NRMSE {current.error:.4f} -> {err_b:.4f} "
                f"({100 * imp_b:.1f}%, p={p_b:.2g}) {'selected' if significant else 'not significant'}")
            added = (best,)
            # pairs (interacting effects): from every remaining effect while the residual
            # shows structure, else from those that each help a little alone
            pair_pool, note = [], ""
            if not significant and pairs and len(remaining) >= 2:
                structured = _shows_structure(current, fold_list, cat)
                by_gain = sorted(remaining, key=lambda c: -table[c].improvement)
                if structured:
                    pair_pool = by_gain[:PAIR_ALL]
                    note = ("the residual shows structure: " + ("all pairs" if len(remaining) <= PAIR_ALL else
                            f"pairs of the {PAIR_ALL} effects with the largest partial gain"))
                else:
                    pair_pool = [c for c in by_gain if table[c].improvement > 0][:PAIR_ALL]
                    note = "pairs of the effects that each lowered the error a little alone"
                pair_pool = [c for c in remaining if c in pair_pool]
            if len(pair_pool) >= 2:
                helpful = pair_pool
                combos = [(a, b) for i, a in enumerate(helpful) for b in helpful[i + 1:]]
                jobs = []
                for a, b in combos:
                    effects = tuple(n for n in cat.names if n in selected + (a, b))
                    with_a = tuple(n for n in cat.names if n in selected + (a,))
                    starts = [_warm_start(cat, effects, evaluations[with_a].values[f], b, fold_list[f].train)
                              for f in range(len(fold_list))]
                    jobs.append((effects, starts, True))
                say(f"diagnose: step {len(steps) + 1}: no single effect is significant; trying {len(combos)} "
                    f"pairs ({note}; {len(jobs) * len(fold_list)} fits)")
                evs = evaluate_many(jobs)
                ptable = {}
                for (a, b), ev in zip(combos, evs):
                    imp = (current.error - ev.error) / current.error if current.error > 0 else 0.0
                    ptable[f"{a}+{b}"] = CandidateScore(ev.error, imp, _paired_p(before - ev.window_nrmse(scale)))
                label = min(ptable, key=lambda k: ptable[k].heldout_error_with)
                err_b, imp_b, p_b = ptable[label]
                level = crit.alpha / len(combos)
                significant = imp_b >= crit.min_improvement and p_b < level
                steps.append(Step(selected, current.error, ptable, label, significant, "add_pair", note))
                say(f"diagnose: best pair {label}: held-out NRMSE {current.error:.4f} -> {err_b:.4f} "
                    f"({100 * imp_b:.1f}%, p={p_b:.2g}, level {level:.2g}) "
                    f"{'selected: a pair was needed (neither alone was significant)' if significant else 'not significant'}")
                added = tuple(label.split("+"))
            if not significant:
                say("diagnose: nothing more is significant: stop")
                break
            selected = tuple(n for n in cat.names if n in selected + added)
            current = evaluations[selected]
            visited.add(selected)
            # backward check: an effect chosen earlier may now be redundant (a long motor
            # lag first looks like latency); drop it while it is not significant
            while len(selected) > 1:
                removed = False
                for e in [n for n in selected if n not in added]:
                    reduced = tuple(n for n in selected if n != e)
                    if reduced not in evaluations:
                        off = {q.name: q.off_value for q in cat.effect(e).parameters}
                        starts = [{**current.values[f], **off} for f in range(len(fold_list))]
                        evaluate_many([(reduced, starts, True)])
                    ev_red = evaluations[reduced]
                    imp = (ev_red.error - current.error) / ev_red.error if ev_red.error > 0 else 0.0
                    p = _paired_p(ev_red.window_nrmse(scale) - current.window_nrmse(scale))
                    if (imp >= crit.min_improvement and p < crit.alpha) or reduced in visited:
                        continue
                    score = CandidateScore(float(ev_red.error), float(imp), float(p))  # to_json's _asdict
                    steps.append(Step(selected, current.error, {e: score}, e, True, "remove"))
                    say(f"diagnose: {e} no longer earns its place ({100 * imp:.1f}%, p={p:.2g}): removed")
                    selected, current = reduced, ev_red
                    visited.add(selected)
                    removed = True
                    break
                if not removed:
                    break
        selected, current, alternatives = _alternatives(selected, current, steps, evaluations, cat, fold_list,
                                                        scale, crit, evaluate_many, say)
        alternatives = _nested_alternatives(selected, steps, cat, crit, alternatives, say)
    except BaseException:  # Ctrl-C, SIGTERM or an error: do not wait for the running fits
        if pool is not None:
            pool.kill()
            pool = None
        raise
    finally:
        if pool is not None:
            pool.close()
    return Selection(base_eval, current, tuple(steps), evaluations, scale, fold_list, crit, horizon, bool(heldout),
                     alternatives)


def _alternatives(selected, current, steps, evaluations, cat, fold_list, scale, crit, evaluate_many, say):
    """Step 5 of the module doc: unselected effects the held-out data cannot tell from a
    selected one; the training objective keeps the better of two such models. Returns
    ``(selected, current, alternatives)``."""
    out: dict = {}
    for e in tuple(selected):
        if e not in selected:
            continue
        step = next((st for st in reversed(steps) if st.action == "add" and st.chosen == e), None)
        if step is None:
            continue
        err_e = step.candidates[e].heldout_error_with
        close = [f for f, v in step.candidates.items()
                 if f != e and f not in selected and "+" not in f
                 and v.heldout_error_with - err_e <= 2.0 * crit.min_improvement * step.error_before]
        for f in close:
            swapped = tuple(n for n in cat.names if n in selected and n != e or n == f)
            if swapped not in evaluations:
                off = {q.name: q.off_value for q in cat.effect(e).parameters}
                nominal = cat.nominal()
                starts = [{**current.values[k], **off, **{q.name: nominal[q.name] for q in cat.effect(f).parameters}}
                          for k in range(len(fold_list))]
                evaluate_many([(swapped, starts, True)])
            ev = evaluations[swapped]
            diff = ev.window_nrmse(scale) - current.window_nrmse(scale)
            p = min(1.0, 2.0 * min(_paired_p(diff), _paired_p(-diff)))
            if p < crit.alpha:
                continue
            # both at the finer of their two residual scales, fold by fold
            common = [None if a is None or b is None else np.minimum(a, b) for a, b in zip(current.sigma, ev.sigma)]
            j_cur, j_alt = current.train_objective(common), ev.train_objective(common)
            if j_alt < j_cur:
                say(f"diagnose: {e} and {f} are indistinguishable on held-out data (p={p:.2g}); the training "
                    f"fit prefers {f} (objective {j_alt:.4g} against {j_cur:.4g}): {f} replaces {e}")
                out.pop(e, None)
                out[f] = {e: Alternative(float(current.error), float(p))}
                without = tuple(n for n in selected if n != e)
                before = evaluations[without].error if without in evaluations else float("nan")
                imp = (before - ev.error) / before if np.isfinite(before) and before > 0 else float("nan")
                steps.append(Step(without, before, {f: CandidateScore(float(ev.error), float(imp), float(p))}, f,
                                   True, "swap"))
                selected, current = swapped, ev
                break
            out.setdefault(e, {})[f] = Alternative(float(ev.error), float(p))
    return selected, current, out


def _nested_alternatives(selected, steps, cat: Catalogue, crit: SelectionCriterion, alternatives: dict,
                         say) -> dict:
    """Step 6 of the module doc: refinements of a selected effect that the held-out data
    neither show nor exclude, from the last (failed) step's scores on the final model."""
    last = next((st for st in reversed(steps) if st.action == "add" and st.current == tuple(selected)), None)
    if last is None:
        return alternatives
    out = {k: dict(v) for k, v in alternatives.items()}
    for f, score in last.candidates.items():
        if "+" in f or f in selected:
            continue
        base = cat.effect(f).refines
        if base not in selected:
            continue
        big, sure = score.improvement >= crit.min_improvement, score.p_value < crit.alpha
        if score.improvement > 0 and big != sure:
            say(f"diagnose: {f} on {base} lowers the held-out error by {100 * score.improvement:.1f}% "
                f"(p={score.p_value:.2g}): significant in {'size' if big else 'the paired test'} only, so the data "
                f"cannot tell {base} with {f} from {base} alone; {base} alone is kept")
            out.setdefault(base, {})[f] = Alternative(float(score.heldout_error_with), float(score.p_value), True)
    return out


def _shows_structure(ev: Evaluation, fold_list, cat: Catalogue) -> bool:
    """Whether the where-analysis of ``ev``'s held-out residual finds more than sensor
    noise (either channel above ``where.NOISE_FACTOR`` noise sigmas once the initial
    state's part is removed)."""
    from s2r_sysid.diagnose.where import analyse_where

    if not ev.errors:
        return True
    windows = WindowSet.concat([f.test for f in fold_list])
    errs = WindowErrors(np.concatenate([e.error for e in ev.errors]), np.concatenate([e.t_rel for e in ev.errors]),
                        np.concatenate([e.states0 for e in ev.errors]))
    try:
        with np.errstate(all="ignore"):
            w = analyse_where(windows, errs, values=ev.values[0], effects=ev.effects, catalogue=cat)
    except S2RError:
        return True
    return not all(w.at_noise_level)


def window_mean_nrmse(sq: np.ndarray, count: np.ndarray, scale: np.ndarray) -> float:
    """The held-out NRMSE: per window the channels' RMSE over the scales, averaged over the
    two channels, then the mean over windows (``sq``, ``count``: (W, 2))."""
    rms = np.sqrt(sq / np.maximum(count, 1))
    per = 0.5 * (rms[:, 0] / scale[0] + rms[:, 1] / scale[1])
    per = per[np.all(count > 0, axis=1)]
    return float(np.mean(per)) if per.size else float("nan")


def _paired_p(diff: np.ndarray) -> float:
    """One-sided p that the paired differences (without - with) are centred above 0."""
    d = diff[np.isfinite(diff)]
    if d.size < 5 or np.all(d == 0):
        return 1.0
    try:
        return float(wilcoxon(d, alternative="greater").pvalue)
    except ValueError:
        return 1.0


def score_fixed(selection: Selection, values: Mapping[str, float], effects: Sequence[str], *,
                catalogue: Catalogue | None = None) -> float:
    """Held-out NRMSE of a fixed model (e.g. the true one) on a selection's folds, with the
    selection's channel scales: the error a perfect diagnosis could reach."""
    cat = catalogue or default_catalogue()
    active = cat.active(effects)
    vals = {**cat.nominal().with_effects(effects).to_dict(), **{k: float(v) for k, v in values.items()
                                                                   if k in cat.nominal()}}
    sq, cnt = [], []
    for fold in selection.folds:
        e = window_errors(fold.test, vals, active).error
        sq.append(np.nansum(e**2, axis=1))
        cnt.append(np.sum(np.isfinite(e), axis=1))
    return window_mean_nrmse(np.concatenate(sq), np.concatenate(cnt), selection.scale)
