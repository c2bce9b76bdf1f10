"""``s2r-sysid fit``: identify a rig from its logs.

``fit_episodes`` is the library entry point (used by ``diagnose`` too); ``run_fit`` reads
logs, calls it and writes ``identified.json``, ``cartpole.identified.xml`` and the resolved
config into the output folder.

Stages: (1) starting values from the priors (rig metadata, ``--prior``; see ``priors``),
``--fix`` and linear regressions (``initial``); (2) a least-squares multiple-shooting fit; (3) the residual scale of each
channel is re-estimated and the fit repeated under the soft-L1 loss (robust to sensor
spikes). If the latency ends at the edge of its bracket, the bracket moves and the fit
repeats. Then uncertainties and identifiability from the Jacobian (``identifiability``).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.errors import S2RError, check_range
from s2r_sysid.identify import casadi_fit, mujoco_fit, scipy_fit
from s2r_sysid.identify.casadi_fit import FunctionCache
from s2r_sysid.identify.conflicts import prior_conflicts
from s2r_sysid.identify.identifiability import Identifiability, analyse, delta_std
from s2r_sysid.identify.initial import SCALE_ANCHORS, regress
from s2r_sysid.identify.options import FitOptions
from s2r_sysid.identify.priors import METADATA_KEYS, Prior, metadata_priors, read_rig_metadata, track_half_length
from s2r_sysid.identify.problem import FitProblem, build_problem, noise_sigma
from s2r_sysid.identify.result import FitResult, FitStatus, ParamEstimate, RatioEstimate, Rmse, implausible_fit
from s2r_sysid.identify.score import window_errors
from s2r_sysid.identify.windows import WindowSet, check_size, make_windows
from s2r_sysid.logio.episode import Episode

__all__ = ["METADATA_KEYS", "SOLVERS", "FitConfig", "FitOptions", "FitOutcome", "FunctionCache", "fit_episodes",
           "run_fit", "format_table", "read_episodes"]

SOLVERS = ("casadi", "scipy", "mujoco")
#: ``--x-weight``'s range
X_WEIGHT_RANGE = (0.01, 100.0)


@dataclass(frozen=True)
class FitOutcome:
    """A fit with everything needed to reuse it (diagnosis, plots)."""

    result: FitResult
    problem: FitProblem
    xi: np.ndarray
    states: np.ndarray  # (N, 4) true initial states of the training windows
    identifiability: Identifiability
    values: dict = field(default_factory=dict)
    #: (N, R) weighted residuals of ``problem`` at ``xi`` and ``states``, as
    #: ``scipy_fit.residuals`` gives them (the analysis' Jacobian computed them); None
    #: without the analysis
    residuals: np.ndarray | None = None


# --- input checks -------------------------------------------------------------------


def check_identifiable_data(episodes: Sequence[Episode]) -> None:
    """One-line explanations of what cannot be identified from these logs, and why."""
    if not episodes:
        raise S2RError("the logs hold no episode with measurements: nothing to identify")
    sources = sorted({ep.source for ep in episodes})
    where = sources[0] if len(sources) == 1 else f"{len(sources)} logs"
    n_cmd = sum(ep.u.size for ep in episodes)
    if n_cmd == 0:
        raise S2RError(f"{where}: no /cartpole/command messages: force, friction, motor lag and latency "
                       "cannot be identified without the commands that drove the cart")
    total = sum(ep.duration for ep in episodes)
    if total < 2.0:
        raise S2RError(f"{where}: only {total:.2f} s of measurements; at least 2 s are needed to identify anything")
    if all(np.all(np.asarray(ep.u) == 0) for ep in episodes if ep.u.size):
        raise S2RError(f"{where}: every logged command is 0: the motor never pushed the cart, so force, "
                       "masses, friction, motor lag and latency cannot be identified")
    xs = np.concatenate([np.asarray(ep.x, float) for ep in episodes])
    xs = xs[np.isfinite(xs)]
    span = float(xs.max() - xs.min()) if xs.size else 0.0
    if span < 3e-3:
        raise S2RError(f"{where}: the cart never moves (x spans {span * 1000:.1f} mm): force, masses and "
                       "cart friction cannot be identified from a cart at rest")


# --- the fit ------------------------------------------------------------------------


_OPTION_NAMES = frozenset(f.name for f in fields(FitOptions))


@dataclass(frozen=True)
class _Setup:
    """The resolved fit: effects, known values, priors and the free parameters."""

    cat: Catalogue
    eff: tuple[str, ...]
    user_fixed: dict
    priors: dict  # name -> Prior (rig metadata and --prior)
    base: dict  # nominal values with priors' means and fixed values
    free_all: tuple[str, ...]  # every unknown (the scale anchor included)
    free: tuple[str, ...]  # what the solver moves
    notes: list


def fit_episodes(episodes: Sequence[Episode], *, options: FitOptions | None = None,
                 heldout: Sequence[Episode] = (), progress=sys.stderr, cache: FunctionCache | None = None,
                 **option_values) -> FitOutcome:
    """Fit the analytic model to ``episodes`` (see module doc and ``FitOptions``).

    ``fit_episodes(eps, options=FitOptions(effects=...))``; the options may also be given
    as keywords (``fit_episodes(eps, effects=..., max_iter=...)``), which replace those of
    ``options``. ``cache``: a ``casadi_fit.FunctionCache`` shared by several fits, so
    fits of the same structure (effects, window length, ...) reuse the CasADi functions
    instead of building them again (``--solver casadi``; the answer is the same with or
    without it).
    """
    unknown = sorted(set(option_values) - _OPTION_NAMES)
    if unknown:
        raise TypeError(f"fit_episodes() got unexpected keyword argument(s) {', '.join(map(repr, unknown))}")
    opt = replace(options or FitOptions(), **option_values)
    if opt.solver not in SOLVERS:
        raise S2RError(f"--solver {opt.solver!r}: expected one of {', '.join(SOLVERS)}")
    check_range("--x-weight", opt.x_weight, low=X_WEIGHT_RANGE[0], high=X_WEIGHT_RANGE[1])
    t_start = time.perf_counter()
    setup = _resolve(episodes, opt)
    windows = _windows(episodes, opt, setup)
    start_vals = _start_values(episodes, opt, setup, windows)
    stages = _solve(setup, opt, windows, start_vals, progress, cache)
    # uncertainty and identifiability over every unknown (the scale anchor included), from
    # the numpy realisation's Jacobian at the optimum, whichever solver found it
    return _analyse(episodes, heldout, opt, setup, windows, stages, time.perf_counter() - t_start)


def _resolve(episodes: Sequence[Episode], opt: FitOptions) -> _Setup:
    """Effects, ``--fix`` and ``--prior`` checked against the catalogue; the rig
    metadata's priors; the free parameters and the scale anchor."""
    cat = opt.catalogue or default_catalogue()
    eff = tuple(cat.resolve(opt.effects) if isinstance(opt.effects, str) else cat.resolve(list(opt.effects)))
    check_identifiable_data(episodes)
    user_fixed = {}
    for name, v in dict(opt.fixed or {}).items():
        d = cat.parameter(name)  # unknown name -> one-line error
        if d.effect is not None and d.effect not in eff:
            raise S2RError(f"--fix {name}: it belongs to effect {d.effect}, which is not in --effects "
                           f"({', '.join(eff) or 'none'})")
        user_fixed[name] = d.check(v, source="--fix")
    user_priors: dict[str, Prior] = {}
    for name, pr in dict(opt.priors or {}).items():
        d = cat.parameter(name)
        pr = pr if isinstance(pr, Prior) else Prior(float(pr[0]), float(pr[1]), "--prior")
        if name in user_fixed:
            raise S2RError(f"--prior {name} and --fix {name} conflict: give one of them")
        if d.effect is not None and d.effect not in eff:
            raise S2RError(f"--prior {name}: it belongs to effect {d.effect}, which is not in --effects "
                           f"({', '.join(eff) or 'none'})")
        if not (math.isfinite(pr.std) and pr.std > 0):
            raise S2RError(f"--prior {name}: std {pr.std!r} must be a positive number")
        user_priors[name] = Prior(d.check(pr.mean, source="--prior"), float(pr.std), pr.source)
    notes: list[str] = []
    if opt.use_metadata:
        meta_priors, meta_notes = metadata_priors(episodes, override=opt.rig_metadata,
                                                  skip=set(user_fixed) | set(user_priors))
        notes.extend(meta_notes)
    else:
        meta_priors = {}
    all_priors = {**meta_priors, **user_priors}
    for name, pr in all_priors.items():
        cat.parameter(name).check(pr.mean, source=pr.source)
    anchor = None
    if not any(a in user_fixed or a in all_priors for a in SCALE_ANCHORS):
        anchor = "mass_pole"
        notes.append("no mass or force is known (rig metadata, --prior or --fix): with u normalised, the masses, "
                     "force_max and the friction coefficients are determined only as ratios (the fit "
                     "holds mass_pole at its starting value to pin the scale)")
    base = cat.nominal().with_effects(eff).to_dict()
    base.update({n: pr.mean for n, pr in all_priors.items()})
    base.update(user_fixed)
    free_all = tuple(d.name for d in cat.parameters
                     if d.name not in user_fixed and (d.effect is None or d.effect in eff))
    free = tuple(n for n in free_all if n != anchor)
    return _Setup(cat, eff, user_fixed, all_priors, base, free_all, free, notes)


def _windows(episodes: Sequence[Episode], opt: FitOptions, setup: _Setup) -> WindowSet:
    # RK4 substeps: 20 ms resolve the pendulum and the motor; the regularised dry friction
    # is stiff (slope cart_coulomb / 0.01 m/s), so with it (or the Stribeck excess, on the
    # same tanh) 10 ms
    h_max = 0.01 if "cart_coulomb" in setup.eff or "stribeck" in setup.eff else 0.02
    windows = make_windows(episodes, window_s=opt.window_s, h_max=h_max)
    if opt.max_windows is not None and windows.n > opt.max_windows:
        # an even, seeded subsample (same seed, same windows)
        rng = np.random.default_rng(opt.seed)
        windows = windows.subset(np.sort(rng.choice(windows.n, size=opt.max_windows, replace=False)))
    check_size(windows)  # an absurd problem is refused before it is built
    return windows


def _period(windows: WindowSet) -> float:
    return float(np.median(np.diff(windows.t, axis=1)))


def _start_values(episodes: Sequence[Episode], opt: FitOptions, setup: _Setup, windows: WindowSet) -> dict:
    """Stage 1: starting values from the regressions (or ``opt.start``), within bounds."""
    cat = setup.cat
    lat_def = cat.parameter("latency")
    if opt.start is None:
        # the regression takes its mass/force scale from a fixed value or a prior's mean
        anchors = tuple(setup.user_fixed) + tuple(n for n in setup.priors if n in SCALE_ANCHORS)
        init = regress(episodes, effects=setup.eff, start=setup.base, fixed=anchors,
                       latency_range=(lat_def.lower, min(lat_def.upper, max(0.3, 2.5 * _period(windows)))))
        start_vals = {**setup.base, **{k: v for k, v in init.values.items() if k in setup.free}}
        setup.notes.extend(init.notes)
    else:
        start_vals = {**setup.base, **{k: float(v) for k, v in opt.start.items() if k in setup.free}}
    return {k: float(np.clip(v, cat.parameter(k).lower, cat.parameter(k).upper)) for k, v in start_vals.items()}


@dataclass(frozen=True)
class _Solved:
    """The end of stages 2 and 3."""

    problem: FitProblem
    xi: np.ndarray
    zeta: np.ndarray
    values: dict
    sigma: np.ndarray
    bracket: tuple[float, float] | None
    iterations: int
    out: object  # the last SolverOutput


def _solve(setup: _Setup, opt: FitOptions, windows: WindowSet, start_vals: dict, progress,
           functions: FunctionCache | None = None) -> _Solved:
    """Stages 2 and 3: least squares, then (if the residuals have outliers) soft-L1; the
    latency bracket moves while the latency ends at its edge."""
    cat, eff, free = setup.cat, setup.eff, setup.free
    lat_def = cat.parameter("latency")
    period = _period(windows)
    guess = windows.initial_guess()

    def bracket_around(d0):
        if "latency" not in free:
            return None
        half = max(2.0 * period, 0.02)
        return (max(lat_def.lower, d0 - half), min(lat_def.upper, d0 + half))

    sigma = noise_sigma(windows)
    prior_ms = {n: (pr.mean, pr.std) for n, pr in setup.priors.items()}
    solve = {"casadi": casadi_fit.solve, "scipy": scipy_fit.solve, "mujoco": mujoco_fit.solve}[opt.solver]
    values = cat.params(start_vals).to_dict()
    bracket = bracket_around(values["latency"])
    stages = [None, 3.0] if opt.robust else [None]
    # what a solver keeps between the stages of this fit; CasADi's window functions may
    # come from (and stay in) the caller's cache
    if opt.solver == "casadi":
        cache = functions if functions is not None else casadi_fit.FunctionCache()
    else:
        cache = {}
    xi = zeta = None
    iterations = 0
    out = problem = None
    for stage, loss in enumerate(stages):
        for _attempt in range(4):
            problem = build_problem(cat, windows, effects=eff, start=cat.params(values), free=free, guess=guess,
                                    sigma=_weighted(sigma, opt), latency_bracket=bracket, loss_scale=loss,
                                    priors=prior_ms)
            xi0 = problem.xi_of(values)
            label = f"stage {stage + 1}/{len(stages)} ({'least squares' if loss is None else 'soft-L1'})"
            out = solve(problem, xi0=xi0, zeta0=zeta, max_iter=opt.max_iter, threads=opt.threads,
                        progress=progress, label=label, warm=zeta is not None, cache=cache)
            iterations += out.iterations
            xi, zeta = out.xi, out.zeta
            values = problem.values(xi)
            if bracket is None:
                break
            lo, hi = problem.lower["latency"], problem.upper["latency"]
            edge = 0.02 * (hi - lo)
            at_lo = values["latency"] - lo < edge and lo > lat_def.lower
            at_hi = hi - values["latency"] < edge and hi < lat_def.upper
            if not (at_lo or at_hi):
                break
            bracket = bracket_around(values["latency"])
        if loss is None and opt.robust:
            # the residuals of the model the solver fitted (the MJCF for --solver mujoco)
            resid_fn = mujoco_fit.residuals if opt.solver == "mujoco" else scipy_fit.residuals
            r = resid_fn(problem, xi, zeta).reshape(windows.n, -1, 2) * _weighted(sigma, opt)
            m = np.repeat(windows.mask[..., None], 2, axis=-1)
            sigma = np.array([max(1.4826 * np.median(np.abs(r[..., c][m[..., c]])), 1e-5) for c in range(2)])
            # the robust stage matters only when the residuals have outliers: Gaussian
            # residuals exceed 4 sigma at 6e-5 of the nodes; spikes make it far more
            z = np.abs(r) / sigma
            if float(np.mean(z[m] > 4.0)) < 0.005:
                setup.notes.append("no outliers in the least-squares residuals: the soft-L1 stage was skipped")
                break
    return _Solved(problem, xi, zeta, values, sigma, bracket, iterations, out)


def _analyse(episodes, heldout, opt: FitOptions, setup: _Setup, windows: WindowSet, solved: _Solved,
             seconds: float) -> FitOutcome:
    """Uncertainties, identifiability, ratios and metrics; the ``FitResult``."""
    cat, eff, notes = setup.cat, setup.eff, setup.notes
    problem, xi, values = solved.problem, solved.xi, solved.values
    status = solved.out.status
    states = problem.states(solved.zeta, values)
    logs = tuple(sorted({ep.source for ep in episodes}))
    half = track_half_length(episodes)
    if not opt.analyse_fit:
        ident = Identifiability({n: None for n in setup.free_all}, {n: True for n in setup.free_all}, np.zeros(0),
                                (), np.zeros((0, 0)), float("nan"), 0)
        result = FitResult(status, _estimates(cat, problem, values, ident, setup.user_fixed, setup.priors, eff),
                           eff, Rmse(math.nan, math.nan), None, logs, opt.solver, seconds, solved.iterations,
                           notes=tuple(notes), window_s=opt.window_s, track_half_length=half,
                           noise=_noise(solved.sigma))
        return FitOutcome(result, problem, xi, states, ident, values)
    prior_ms = {n: (pr.mean, pr.std) for n, pr in setup.priors.items()}
    full = build_problem(cat, windows, effects=eff, start=cat.params(values), free=setup.free_all,
                         guess=problem.guess, sigma=_weighted(solved.sigma, opt), latency_bracket=solved.bracket,
                         loss_scale=problem.loss_scale, priors=prior_ms)
    xi_full = full.xi_of(values)
    zeta_full = full.zeta_of(states, values)
    resid, jac_p, jac_s = scipy_fit.jacobian_blocks(full, xi_full, zeta_full)
    ident = analyse(full, resid, jac_p, jac_s, values, method=opt.std_method)
    problem, xi = full, xi_full
    active = cat.active(eff)
    # metrics use the scoring protocol of compare/diagnose (initial state estimated from
    # each window's first frames, then open loop), so train and held-out compare
    train_rmse = Rmse(*window_errors(windows, values, active).rmse()) if opt.metrics else Rmse(math.nan, math.nan)
    heldout_rmse = None
    if heldout and opt.metrics:
        hw = make_windows(heldout, window_s=opt.window_s, n_sub=windows.n_sub)
        heldout_rmse = Rmse(*window_errors(hw, values, active).rmse())
    params = _estimates(cat, problem, values, ident, setup.user_fixed, setup.priors, eff)
    if any(not p.identifiable and not p.fixed for p in params):
        names = [p.name for p in params if not p.identifiable and not p.fixed]
        notes.append("not identifiable from these logs: " + ", ".join(names))
    ratios = _ratios(problem, ident, xi, eff)
    if not solved.out.converged:
        notes.append(f"solver stopped without converging: {solved.out.message}")
    # a small, separate rule: an absurd error, or parameters at bounds with an error beyond the data's range
    y = np.where(windows.mask[..., None], windows.y, np.nan)
    implausible = None if not opt.metrics else implausible_fit(
        params, train_rmse, x_range=float(np.nanmax(y[..., 0]) - np.nanmin(y[..., 0])),
        theta_range=float(np.nanmax(y[..., 1]) - np.nanmin(y[..., 1])), track_length=2.0 * half if half else None)
    if implausible:
        status = FitStatus.FAILED
        notes.append(f"FAILED: {implausible}")
    conflicts = prior_conflicts(params, effects=eff)
    notes.extend(c.describe() for c in conflicts)
    result = FitResult(
        status=status, params=params, effects=eff, train_rmse=train_rmse, heldout_rmse=heldout_rmse,
        logs=logs, solver=opt.solver, seconds=seconds, iterations=solved.iterations, ratios=ratios,
        notes=tuple(notes), heldout_logs=tuple(sorted({ep.source for ep in heldout})), window_s=opt.window_s,
        track_half_length=half, std_method=ident.std_method, conflicts=conflicts, noise=_noise(solved.sigma),
    )
    return FitOutcome(result, problem, xi, states, ident, values, resid)


def _weighted(sigma, opt: FitOptions) -> np.ndarray:
    """The residual scales the solver divides by: the noise levels, x's divided by
    ``opt.x_weight`` (``--x-weight``: x's residuals count so many times theta's)."""
    return np.asarray(sigma, float) / np.array([float(opt.x_weight), 1.0])


def _noise(sigma) -> tuple[float, float]:
    """The residual scale per channel ``(x m, theta rad)`` recorded as ``noise``."""
    return float(sigma[0]), float(sigma[1])


def _estimates(cat, problem: FitProblem, values, ident: Identifiability, user_fixed, priors, eff):
    out = []
    for d in cat.parameters:
        v = float(values[d.name])
        if d.effect is not None and d.effect not in eff:
            out.append(ParamEstimate(d.name, d.unit, v, None, False, True, False, d.lower, d.upper, "effect off",
                                     f"effect {d.effect} not modelled"))
            continue
        if d.name in user_fixed:
            out.append(ParamEstimate(d.name, d.unit, v, None, True, True, False, d.lower, d.upper, "fixed (--fix)"))
            continue
        # the catalogue's bounds for a parameter the problem does not move (the scale
        # anchor, when the fit is not analysed)
        lo, hi = problem.lower.get(d.name, d.lower), problem.upper.get(d.name, d.upper)
        span = hi - lo
        tol = min(1e-3 * span, 1e-3 * max(d.scale, abs(v)))
        at_bound = bool(span > 0 and (v - lo <= tol or hi - v <= tol))
        ok = ident.identifiable.get(d.name, False)
        sd = ident.std.get(d.name)
        pr = priors.get(d.name)
        note = "" if ok else "not identifiable: see ratios and notes"
        src = "fit"
        if pr is not None:
            src = f"fit with prior ({pr.source})"
            if ok and sd is not None and sd > 0.8 * pr.std:
                note = (f"determined mostly by its prior {pr.mean:.4g} +- {pr.std:.2g}: the data say little "
                        "about it")
        out.append(ParamEstimate(d.name, d.unit, v, sd, ok, False, at_bound, d.lower, d.upper, src, note,
                                 prior=pr))
    return tuple(out)


RATIO_DEFS = (
    ("force_max/mass_total", "m/s^2", lambda v: v["force_max"] / (v["mass_cart"] + v["mass_pole"]), None),
    ("mass_pole/mass_total", "1", lambda v: v["mass_pole"] / (v["mass_cart"] + v["mass_pole"]), None),
    ("cart_viscous/mass_total", "1/s", lambda v: v["cart_viscous"] / (v["mass_cart"] + v["mass_pole"]),
     "cart_viscous"),
    ("cart_coulomb/mass_total", "m/s^2", lambda v: v["cart_coulomb"] / (v["mass_cart"] + v["mass_pole"]),
     "cart_coulomb"),
    ("pivot_damping/mass_pole", "m^2/s", lambda v: v["pivot_damping"] / v["mass_pole"], "pivot_damping"),
    # the static friction F_s itself (the fit's unknown is its excess over F_c, >= 0)
    ("static_friction", "N", lambda v: v["cart_coulomb"] + v["cart_static_excess"], "stribeck"),
)


def _ratios(problem: FitProblem, ident: Identifiability, xi, eff) -> tuple[RatioEstimate, ...]:
    out = []
    vals = problem.values(xi)
    for name, unit, fn, effect in RATIO_DEFS:
        if effect is not None and effect not in eff:
            continue
        out.append(RatioEstimate(name, unit, float(fn(vals)), delta_std(problem, ident, xi, fn)))
    return tuple(out)


# --- the command ----------------------------------------------------------------------


@dataclass(frozen=True)
class FitConfig:
    """Resolved options of ``s2r-sysid fit``."""

    logs: tuple[str, ...]
    effects: str = "all"
    fix: tuple[tuple[str, float], ...] = ()
    solver: str = "casadi"
    heldout: tuple[str, ...] = ()
    out: str | None = None
    seed: int = 0
    window_s: float = 0.5
    max_iter: int = 100
    threads: int = 2
    mujoco_check: bool = True
    #: ``--prior``: (name, mean, std), SI units
    priors: tuple[tuple[str, float, float], ...] = ()
    #: ``--rig-metadata``: a JSON file of rig keys that replaces the logs' records
    rig_metadata: str | None = None
    std_method: str = "cluster"
    #: ``--force``: go on when a log fails a data check (``logio.checks``)
    force: bool = False
    #: ``--x-weight``: x's residuals count so many times theta's (``FitOptions.x_weight``)
    x_weight: float = 1.0

    def __post_init__(self):  # documented ranges, checked before any work
        check_range("--window", self.window_s, low=0.2, high=1.0, unit="s")
        check_range("--x-weight", self.x_weight, low=X_WEIGHT_RANGE[0], high=X_WEIGHT_RANGE[1])
        check_range("--max-iter", self.max_iter, low=1, integer=True)
        both = sorted({n for n, _ in self.fix} & {n for n, *_ in self.priors})
        if both:
            raise S2RError(f"--prior {both[0]} and --fix {both[0]} conflict: give one of them")


def read_episodes(paths: Sequence[str], *, force: bool = False) -> list[Episode]:
    """The episodes of the logs, with the reader's warnings printed; the data checks
    (``logio.checks``: units, scales, theta's sign) refuse a log that fails one unless
    ``force`` (``--force``)."""
    from s2r_sysid.logio.checks import check_log, enforce
    from s2r_sysid.logio.reader import read_log

    episodes = []
    for p in paths:
        log = read_log(p)
        checked = enforce(check_log(log), force=force)
        for w in log.warnings:
            print(f"s2r-sysid: warning: {log.path}: {w}", file=sys.stderr)
        for w in checked:
            print(f"s2r-sysid: warning: {w}", file=sys.stderr)
        episodes.extend(log.episodes)
    return episodes


#: What ``run_fit`` writes into its ``--out`` folder.
FIT_FILES = ("identified.json", "cartpole.identified.xml", "fit.config.json")


def run_fit(config: FitConfig, *, progress=sys.stderr, stdout=None) -> FitResult:
    """Read the logs, fit, write ``identified.json`` + ``cartpole.identified.xml``."""
    stdout = stdout if stdout is not None else sys.stdout
    from s2r_sysid.jsonio import write_config
    from s2r_sysid.outputs import check_output_dir, default_run_dir
    from s2r_sysid.sim.mujoco_model import save_model

    out_dir = Path(config.out) if config.out else default_run_dir("fit")
    inputs = tuple(config.logs) + tuple(config.heldout) + ((config.rig_metadata,) if config.rig_metadata else ())
    check_output_dir(out_dir, option="--out", inputs=inputs, files=FIT_FILES)
    episodes = read_episodes(config.logs, force=config.force)
    heldout = read_episodes(config.heldout, force=config.force) if config.heldout else []
    rig_meta = read_rig_metadata(config.rig_metadata) if config.rig_metadata else None
    priors = {n: Prior(m, sd, "--prior") for n, m, sd in config.priors}
    options = FitOptions(effects=config.effects, fixed=dict(config.fix), solver=config.solver,
                         window_s=config.window_s, max_iter=config.max_iter, threads=config.threads,
                         seed=config.seed, priors=priors, rig_metadata=rig_meta, std_method=config.std_method,
                         x_weight=config.x_weight)
    outcome = fit_episodes(episodes, options=options, heldout=heldout, progress=progress)
    result = outcome.result
    cat = default_catalogue()
    if config.mujoco_check and result.status is not FitStatus.FAILED:
        from s2r_sysid.identify.mujoco_check import mujoco_check

        check = mujoco_check(outcome.problem.windows, outcome.values, result.effects, outcome.states,
                             catalogue=cat, track_half_length=result.track_half_length)
        result = replace(result, mujoco_check=check)
    out_dir.mkdir(parents=True, exist_ok=True)
    # the config and the model first: identified.json, the result, appears last
    write_config(out_dir / "fit.config.json", config, command="fit")
    save_model(out_dir / "cartpole.identified.xml", result.parameter_set(cat),
               track_half_length=result.track_half_length)
    result.write(out_dir / "identified.json")
    stdout.write(format_table(result) + "\n")
    stdout.write(f"wrote {out_dir / 'identified.json'} and {out_dir / 'cartpole.identified.xml'}\n")
    return result


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def format_table(result: FitResult) -> str:
    """The parameter table: value +- std, bounds, flags; then ratios, metrics, notes."""
    lines = [f"fit: {result.status.value}, solver {result.solver}, {result.iterations} iterations, "
             f"{result.seconds:.1f} s, effects: {', '.join(result.effects) or 'none'}",
             f"{'parameter':15s} {'value':>22s}  {'unit':9s} {'bounds':>19s}  flags"]
    for p in result.params:
        if p.source == "effect off":
            continue
        if not p.identifiable and not p.fixed:
            val = "not identifiable"
        elif p.std is not None:
            val = f"{_fmt(p.value)} +- {p.std:.2g}"
        else:
            val = _fmt(p.value)
        flags = []
        if p.fixed:
            flags.append(p.source)
        if p.prior is not None:
            flags.append(f"prior {_fmt(p.prior.mean)} +- {p.prior.std:.2g}")
        if p.at_bound:
            flags.append("AT BOUND")
        lines.append(f"{p.name:15s} {val:>22s}  {p.unit:9s} {'[' + _fmt(p.lower) + ', ' + _fmt(p.upper) + ']':>19s}"
                     f"  {' '.join(flags)}")
    lines.append("standard deviations: " + ("cluster-robust (sandwich over blocks of windows, never below the "
                                            "white-residual value)" if result.std_method == "cluster"
                                            else "white residuals"))
    if result.ratios:
        lines.append("identifiable combinations:")
        for r in result.ratios:
            sd = f" +- {r.std:.2g}" if r.std is not None else ""
            lines.append(f"  {r.name:25s} {_fmt(r.value)}{sd} {r.unit}")
    lines.append(f"train RMSE (open loop, {result.window_s:g} s windows): x {result.train_rmse.x * 1000:.2f} mm, "
                 f"theta {result.train_rmse.theta * 1000:.2f} mrad")
    if result.heldout_rmse is not None:
        lines.append(f"held-out RMSE: x {result.heldout_rmse.x * 1000:.2f} mm, "
                     f"theta {result.heldout_rmse.theta * 1000:.2f} mrad")
    if result.mujoco_check:
        c = result.mujoco_check
        m, a = c.rmse_mujoco_vs_data, c.rmse_analytic_vs_data
        lines.append(f"MuJoCo check ({c.windows} windows, cartpole.identified.xml via mujoco.rollout): "
                     f"x {m.x * 1000:.2f} mm, theta {m.theta * 1000:.2f} mrad vs the data "
                     f"(analytic model: {a.x * 1000:.2f} mm, {a.theta * 1000:.2f} mrad)")
    for n in result.notes:
        lines.append(f"note: {n}")
    return "\n".join(lines)
