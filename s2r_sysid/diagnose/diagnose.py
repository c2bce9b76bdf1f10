"""``s2r-sysid diagnose``: where the sim-to-real gap lies, which unmodelled effect causes
it, and how far it shrinks once that effect is added.

``diagnose_episodes`` is the library function; ``run_diagnose`` reads logs, runs it and
writes the ``s2r-diagnosis/1`` JSON and a Markdown + HTML report with plots.

``s2r-diagnosis/1`` (required keys; extensions follow, never renamed)::

    {"format": "s2r-diagnosis/1",
     "heldout_error": {"baseline": float, "final": float},
     "effects": [{"name": str, "selected": bool, "params": {NAME: float},
                  "heldout_error_without": float, "heldout_error_with": float}, ...],
     "where": {...}}

``effects`` is ranked most important first: the selected effects in the order they were
added, then the others by the held-out improvement they gave when last tried. Errors are
the held-out NRMSE averaged over x and theta at ``horizon_s`` (see
``diagnose.select``). Extensions: ``remaining`` (the "where" breakdown of the final
model: what stays unexplained), ``steps``, ``criterion``, ``selected``, ``base``,
``horizon_s``, ``metric``, ``folds``, ``logs``, ``heldout_logs``, ``seconds``; per effect
``params_std``, ``improvement``, ``p_value``, ``step``; per step ``note`` (an ``add_pair``
step: why pairs were tried and from which effects); ``pairs_needed``: each pair the
look-ahead selected when no single effect was significant, with a sentence saying so;
``conflicts``: the final model's prior conflicts and their held-out trials
(``diagnose.conflict_trials``); ``explained_by_conflict``: the effects that explain one;
``arx``: the black-box reference,
what the data alone can predict (``diagnose.arx``: a ridge ARX fitted on each fold's
training logs, orders by cross-validation inside them, scored on that fold's held-out
windows open loop from their measured first frames)::

    "arx": {"heldout_error": float,            # the same held-out NRMSE as heldout_error
            "horizons_s": [float, ...],         # horizons up to horizon_s
            "rmse_x": [...], "rmse_theta": [...],            # ARX, m and rad, per horizon
            "final": {"rmse_x": [...], "rmse_theta": [...]}, # the final model, same windows
            "base": {"rmse_x": [...], "rmse_theta": [...]},
            "models": [ArxModel.to_json(), ...], "note": str}   # one model per fold

or ``{"error": str}`` when the training logs are too short for it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.errors import S2RError, check_range
from s2r_sysid.identify.options import FitOptions
from s2r_sysid.identify.priors import track_half_length
from s2r_sysid.identify.score import WindowErrors
from s2r_sysid.identify.windows import WindowSet
from s2r_sysid.logio.episode import Episode

FORMAT = "s2r-diagnosis/1"
METRIC = ("held-out NRMSE: per held-out window and channel, the RMSE of the open-loop prediction over the "
          "window's nodes (initial state estimated from its first frames) divided by the standard deviation "
          "of the measured channel; the mean over x and theta, then over the windows")


@dataclass(frozen=True)
class EffectRank:
    name: str
    selected: bool
    step: int | None  # 1-based step at which it was selected, else the last step tried
    params: dict
    params_std: dict
    heldout_error_without: float
    heldout_error_with: float
    improvement: float
    p_value: float

    def to_json(self) -> dict:
        return {"name": self.name, "selected": self.selected, "params": self.params,
                "heldout_error_without": self.heldout_error_without, "heldout_error_with": self.heldout_error_with,
                "params_std": self.params_std, "improvement": self.improvement, "p_value": self.p_value,
                "step": self.step}


@dataclass(frozen=True)
class Diagnosis:
    selection: object  # diagnose.select.Selection
    ranking: tuple[EffectRank, ...]
    where: object  # diagnose.where.WhereResult of the base model
    remaining: object  # WhereResult of the final model
    base: str
    logs: tuple[str, ...]
    heldout_logs: tuple[str, ...]
    seconds: float
    #: the black-box ARX reference (see the module doc's ``arx`` key), or None
    arx: dict | None = None
    #: the final model's prior conflicts and their trials (``diagnose.conflict_trials``)
    conflicts: tuple = ()

    @property
    def explained_by_conflict(self) -> tuple[str, ...]:
        """Effects that explain a prior conflict (held-out, the measured value held)."""
        return tuple(t.conflict.try_effect for t in self.conflicts if t.explains)

    @property
    def selected(self) -> tuple[str, ...]:
        return self.selection.selected

    @property
    def baseline_error(self) -> float:
        return self.selection.base.error

    @property
    def final_error(self) -> float:
        return self.selection.final.error

    def to_json(self) -> dict:
        sel = self.selection
        steps = []
        for k, st in enumerate(sel.steps):
            steps.append({"step": k + 1, "action": st.action, "model": list(st.current),
                          "error_before": st.error_before, "best": st.chosen, "significant": st.significant,
                          "candidates": {c: v._asdict() for c, v in st.candidates.items()},
                          **({"note": st.note} if st.note else {})})
        shrink = (self.baseline_error - self.final_error) / self.baseline_error if self.baseline_error > 0 else 0.0
        return {
            "format": FORMAT,
            "heldout_error": {"baseline": self.baseline_error, "final": self.final_error, "shrink": shrink},
            "effects": [r.to_json() for r in self.ranking],
            "where": self.where.to_json(),
            "remaining": self.remaining.to_json(),
            "selected": list(self.selected),
            "steps": steps,
            "criterion": sel.criterion.to_json(),
            "base": self.base,
            "horizon_s": sel.horizon,
            "metric": METRIC,
            "folds": len(sel.folds) if not sel.heldout_given else 0,
            "heldout": "given" if sel.heldout_given else f"{len(sel.folds)}-fold by episode",
            "logs": list(self.logs),
            "heldout_logs": list(self.heldout_logs),
            "seconds": self.seconds,
            "final_params": self.selection.final.mean_values(),
            "alternatives": {e: {f: a._asdict() for f, a in alts.items()} for e, alts in sel.alternatives.items()},
            "conflicts": [t.to_json() for t in self.conflicts],
            "explained_by_conflict": list(self.explained_by_conflict),
            **({"arx": self.arx} if self.arx is not None else {}),
            "pairs_needed": [{"pair": list(pn["pair"]), "text": text}
                             for pn, text in zip(sel.pairs_needed, sel.pairs_needed_text())],
        }


def _ranking(sel, cat: Catalogue) -> tuple[EffectRank, ...]:
    """Selected effects in the order they were (last) added, then the others by the
    improvement they gave when last tried as an addition."""
    final = set(sel.selected)
    added: dict[str, tuple[int, str]] = {}  # effect -> (step, candidate key: the effect or "a+b")
    for k, st in enumerate(sel.steps):
        if st.action in ("add", "swap") and st.significant and st.chosen in final:
            added[st.chosen] = (k, st.chosen)
        elif st.action == "add_pair" and st.significant:
            for c in st.chosen.split("+"):
                if c in final:
                    added[c] = (k, st.chosen)
    ranks = []
    for c, (k, key) in sorted(added.items(), key=lambda kv: kv[1][0]):
        st = sel.steps[k]
        ev = sel.evaluations[tuple(n for n in cat.names if n in st.current + tuple(key.split("+")))]
        ranks.append(_rank(cat, c, True, k + 1, ev, st.error_before, st.candidates[key]))
    rest = []
    for c in cat.names:
        if c in added:
            continue
        tried = [(k, st) for k, st in enumerate(sel.steps) if st.action == "add" and c in st.candidates]
        if not tried:
            continue
        k, st = tried[-1]
        ev = sel.evaluations[tuple(n for n in cat.names if n in st.current + (c,))]
        rest.append(_rank(cat, c, False, k + 1, ev, st.error_before, st.candidates[c]))
    rest.sort(key=lambda r: -r.improvement)
    return tuple(ranks + rest)


def _rank(cat, name, selected, step, ev, without, score) -> EffectRank:
    names = [q.name for q in cat.effect(name).parameters]
    mean, spread = ev.mean_values(), ev.spread()
    return EffectRank(name, selected, step, {n: mean[n] for n in names}, {n: spread.get(n) for n in names},
                      float(without), float(score.heldout_error_with), float(score.improvement), float(score.p_value))


def _joined(ev, folds) -> tuple[WindowSet, WindowErrors]:
    windows = WindowSet.concat([f.test for f in folds])
    errs = ev.errors
    joined = WindowErrors(np.concatenate([e.error for e in errs]), np.concatenate([e.t_rel for e in errs]),
                          np.concatenate([e.states0 for e in errs]))
    return windows, joined


ARX_NOTE = ("what the data alone can predict: a black-box ridge ARX of x and theta fitted on each fold's training "
            "logs (orders and lambda by cross-validation inside them), simulated open loop from the measured "
            "first frames of the same held-out windows")


def arx_reference(sel, *, horizons: Sequence[float] | None = None) -> dict:
    """The ``arx`` key: the ARX (fitted per fold on its training episodes only) against
    the base and final models on the selection's held-out windows."""
    from s2r_sysid.diagnose.arx import fit_arx
    from s2r_sysid.diagnose.compare import DEFAULT_HORIZONS, score_errors
    from s2r_sysid.diagnose.select import window_mean_nrmse
    from s2r_sysid.identify.score import windows_init_intervals

    if horizons is None:
        horizons = [h for h in DEFAULT_HORIZONS if h < sel.horizon - 1e-9] + [sel.horizon]
    hs = tuple(sorted({float(h) for h in horizons}))
    try:
        models, errs = [], []
        for fold in sel.folds:
            n_i = windows_init_intervals(fold.test)
            period = float(np.median(np.diff(fold.test.t, axis=1)))
            m = fit_arx(fold.train, n_init=n_i, horizons=hs, period=period)
            models.append(m)
            errs.append(m.window_errors(fold.test, n_init=n_i))
    except S2RError as exc:
        return {"error": str(exc), "note": ARX_NOTE}
    windows, joined = _joined_errors(sel.folds, errs)
    period = float(np.median(np.diff(windows.t, axis=1)))

    def rm(e):
        sc = score_errors(windows, e, hs, period=period)
        return {"rmse_x": [float(v) for v in sc["rmse"][:, 0]], "rmse_theta": [float(v) for v in sc["rmse"][:, 1]],
                "rmse_theta_circle": [float(v) for v in sc["rmse_theta_circle"]]}

    e = joined.error
    sq, cnt = np.nansum(e**2, axis=1), np.sum(np.isfinite(e), axis=1)
    return {"heldout_error": window_mean_nrmse(sq, cnt, sel.scale), "horizons_s": list(hs), **rm(joined),
            "final": rm(_joined(sel.final, sel.folds)[1]), "base": rm(_joined(sel.base, sel.folds)[1]),
            "models": [m.to_json() for m in models], "note": ARX_NOTE}


def _joined_errors(folds, errs) -> tuple[WindowSet, WindowErrors]:
    windows = WindowSet.concat([f.test for f in folds])
    return windows, WindowErrors(np.concatenate([e.error for e in errs]), np.concatenate([e.t_rel for e in errs]),
                                 np.concatenate([e.states0 for e in errs]))


def diagnose_episodes(episodes: Sequence[Episode], *, heldout: Sequence[Episode] = (), base: str = "rigid",
                      catalogue: Catalogue | None = None, candidates: Sequence[str] | None = None,
                      horizon: float = 0.5, folds: int = 2, min_improvement: float = 0.05, alpha: float = 0.01,
                      solver: str = "casadi", workers: int = 2, max_windows: int | None = 160, seed: int = 0,
                      progress=sys.stderr, fit_options: FitOptions | None = None) -> Diagnosis:
    """Forward selection (``diagnose.select``) plus the where-breakdowns of the base and
    the final model on the held-out windows. ``fit_options``: the options of every fit
    (replaces ``solver``, ``max_windows`` and ``seed``; see ``forward_selection``)."""
    from s2r_sysid.diagnose.compare import check_same_rig
    from s2r_sysid.diagnose.select import SelectionCriterion, forward_selection, selection_fit_options
    from s2r_sysid.diagnose.where import analyse_where

    t0 = time.perf_counter()
    cat = catalogue or default_catalogue()
    if not episodes:
        raise S2RError("no episodes with measurements to diagnose")
    check_same_rig(list(episodes) + list(heldout))
    from s2r_sysid.identify.priors import metadata_coverage

    coverage = metadata_coverage(list(episodes) + list(heldout))
    if coverage and progress is not None:
        print(f"s2r-sysid: warning: {coverage}", file=progress)
    fit_options = fit_options or selection_fit_options(solver=solver, max_windows=max_windows, seed=seed)
    criterion = SelectionCriterion(min_improvement, alpha)
    sel = forward_selection(episodes, heldout=heldout, base=base, catalogue=cat, candidates=candidates,
                            horizon=horizon, folds=folds, criterion=criterion,
                            workers=workers, progress=progress, fit_options=fit_options)
    from s2r_sysid.diagnose.conflict_trials import conflict_trials

    conflicts = conflict_trials(sel, episodes, catalogue=cat, fit_options=fit_options, criterion=criterion,
                                progress=progress)
    thl = track_half_length(list(episodes) + list(heldout))
    wb, eb = _joined(sel.base, sel.folds)
    where = analyse_where(wb, eb, values=sel.base.values[0], effects=sel.base.effects, label="base", catalogue=cat,
                          track_half_length=thl)
    wf, ef = _joined(sel.final, sel.folds)
    remaining = analyse_where(wf, ef, values=sel.final.values[0], effects=sel.final.effects, label="final",
                              catalogue=cat, track_half_length=thl)
    arx = arx_reference(sel)
    return Diagnosis(sel, _ranking(sel, cat), where, remaining, base,
                     tuple(sorted({e.source for e in episodes})), tuple(sorted({e.source for e in heldout})),
                     time.perf_counter() - t0, arx=arx, conflicts=conflicts)


# --- the command ------------------------------------------------------------------------


@dataclass(frozen=True)
class DiagnoseConfig:
    """Resolved options of ``s2r-sysid diagnose``."""

    logs: tuple[str, ...]
    heldout: tuple[str, ...] = ()
    base: str = "rigid"
    json: str | None = None
    report: str | None = None
    effects: str = "all"
    horizon: float = 0.5
    folds: int = 2
    min_improvement: float = 0.05
    alpha: float = 0.01
    solver: str = "casadi"
    workers: int = 2
    seed: int = 0
    #: ``--force``: go on when a log fails a data check (``logio.checks``)
    force: bool = False

    def __post_init__(self):  # documented ranges, checked before any work
        check_range("--horizon", self.horizon, low=0.0, high=10.0, low_open=True, unit="s")
        check_range("--folds", self.folds, low=2, integer=True)
        check_range("--min-improvement", self.min_improvement, low=0.0, high=1.0, high_open=True)
        check_range("--alpha", self.alpha, low=0.0, high=1.0, low_open=True, high_open=True)
        check_range("--workers", self.workers, low=1, integer=True)


def summary_text(d: Diagnosis) -> str:
    sel = d.selection
    lines = [f"diagnose: base {d.base}, held-out "
             f"{'logs given' if sel.heldout_given else f'{len(sel.folds)}-fold by episode'}, "
             f"horizon {sel.horizon:g} s, {d.seconds:.0f} s",
             f"held-out NRMSE: baseline {d.baseline_error:.4f} -> final {d.final_error:.4f} "
             f"({100 * (1 - d.final_error / d.baseline_error) if d.baseline_error > 0 else 0:.1f}% smaller)",
             f"selected effects: {', '.join(d.selected) or 'none'}"]
    for e, alts in d.selection.alternatives.items():
        swaps = {f: a for f, a in alts.items() if not a.nested}
        if swaps:
            alt = ", ".join(f"{f} (held-out {a.heldout_error:.4f}, p={a.p_value:.2g})" for f, a in swaps.items())
            lines.append(f"  {e} is not distinguishable from {alt} on held-out data; the training fit prefers {e}")
        for f, a in alts.items():
            if a.nested:
                lines.append(f"  {e} is not distinguishable from {e} with {f} on held-out data (held-out "
                             f"{a.heldout_error:.4f}, p={a.p_value:.2g}: one test of two passed); {e} alone is kept")
    if d.explained_by_conflict:
        lines.append(f"named by a prior conflict: {', '.join(d.explained_by_conflict)}")
    lines.append("where the gap lies (base model):")
    lines += [f"  - {t.text()}" for t in d.conflicts]
    lines += [f"  - {f.text}" for f in d.where.findings[:6]]
    lines.append(f"{'effect':15s} {'selected':>8s} {'without':>9s} {'with':>9s} {'gain':>7s} {'p':>8s}  params")
    for r in d.ranking:
        ps = ", ".join(f"{k}={v:.4g}" for k, v in r.params.items())
        lines.append(f"{r.name:15s} {'yes' if r.selected else 'no':>8s} {r.heldout_error_without:9.4f} "
                     f"{r.heldout_error_with:9.4f} {100 * r.improvement:6.1f}% {r.p_value:8.2g}  {ps}")
    lines.append("what remains unexplained (final model):")
    lines += [f"  - {f.text}" for f in d.remaining.findings[:4]]
    lines += arx_lines(d.arx)
    return "\n".join(lines)


def arx_lines(arx: dict | None) -> list[str]:
    """The summary's lines on the black-box ARX reference."""
    if not arx:
        return []
    if "error" in arx:
        return [f"black-box ARX reference: not fitted: {arx['error']}"]
    m = arx["models"][0]
    out = [f"against a black-box ARX (what the data alone can predict; na={m['na']}, nb={m['nb']}, "
           f"lambda={m['lambda']:g}, {m['coefficients']} coefficients): held-out NRMSE {arx['heldout_error']:.4f}",
           f"  {'horizon s':>9s} {'ARX x mm':>9s} {'final x mm':>10s} {'ARX th mrad':>11s} {'final th mrad':>13s}"]
    for i, h in enumerate(arx["horizons_s"]):
        out.append(f"  {h:9g} {1000 * arx['rmse_x'][i]:9.2f} {1000 * arx['final']['rmse_x'][i]:10.2f} "
                   f"{1000 * arx['rmse_theta'][i]:11.1f} {1000 * arx['final']['rmse_theta'][i]:13.1f}")
    return out


def write_diagnosis_report(d: Diagnosis, out_dir) -> tuple[Path, Path]:
    """The Markdown + HTML report: the figures, then ``report.diagnosis_report`` on the
    diagnosis' own ``s2r-diagnosis/1`` doc (the tested builders are the shipped path)."""
    from s2r_sysid.diagnose import plots, report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = d.to_json()
    steps = report.diagnosis_steps(doc)
    figures = {"where": plots.where_figures(d.where, out, prefix="where_base"),
               "shrink": [plots.shrink_chart(steps, out / "shrink.png")],
               "remaining": plots.where_figures(d.remaining, out, prefix="where_final")}
    return report.diagnosis_report(out, doc, remaining=d.remaining, steps=steps, figures=figures)


def read_episodes_checked(paths: Sequence[str], *, force: bool = False) -> list[Episode]:
    from s2r_sysid.identify.fit import read_episodes

    return read_episodes(paths, force=force)


def run_diagnose(config: DiagnoseConfig, *, progress=sys.stderr, stdout=None) -> Diagnosis:
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import check_distinct_outputs, check_output_dir, check_output_file, sidecar

    stdout = stdout if stdout is not None else sys.stdout
    inputs = tuple(config.logs) + tuple(config.heldout)
    report_files = ("report.md", "report.html", "diagnose.config.json")
    check_distinct_outputs(
        files=([("--json", config.json), ("--json", sidecar(config.json))] if config.json else [])
        + ([("--report", Path(config.report) / f) for f in report_files] if config.report else []),
        folders=[("--report", config.report)])
    if config.json:
        check_output_file(config.json, option="--json", inputs=inputs)
        check_output_file(sidecar(config.json), option="--json", inputs=inputs)
    if config.report:
        check_output_dir(config.report, option="--report", inputs=inputs, files=report_files)
    cat = default_catalogue()
    episodes = read_episodes_checked(config.logs, force=config.force)
    heldout = read_episodes_checked(config.heldout, force=config.force) if config.heldout else []
    d = diagnose_episodes(episodes, heldout=heldout, base=config.base, catalogue=cat,
                          candidates=cat.resolve(config.effects), horizon=config.horizon, folds=config.folds,
                          min_improvement=config.min_improvement, alpha=config.alpha, solver=config.solver,
                          workers=config.workers, seed=config.seed, progress=progress)
    stdout.write(summary_text(d) + "\n")
    if config.json:
        write_json(config.json, d.to_json())
        write_config(sidecar(config.json), config, command="diagnose")
        stdout.write(f"wrote {config.json}\n")
    if config.report:
        md, html = write_diagnosis_report(d, config.report)
        write_config(Path(config.report) / "diagnose.config.json", config, command="diagnose")
        stdout.write(f"wrote {md} and {html}\n")
    return d
