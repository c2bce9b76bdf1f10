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
``params_std``, ``improvement``, ``p_value``, ``step``.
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
                          "candidates": {c: v._asdict() for c, v in st.candidates.items()}})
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
    sel = forward_selection(episodes, heldout=heldout, base=base, catalogue=cat, candidates=candidates,
                            horizon=horizon, folds=folds, criterion=SelectionCriterion(min_improvement, alpha),
                            workers=workers, progress=progress,
                            fit_options=fit_options or selection_fit_options(solver=solver, max_windows=max_windows,
                                                                             seed=seed))
    thl = track_half_length(list(episodes) + list(heldout))
    wb, eb = _joined(sel.base, sel.folds)
    where = analyse_where(wb, eb, values=sel.base.values[0], effects=sel.base.effects, label="base", catalogue=cat,
                          track_half_length=thl)
    wf, ef = _joined(sel.final, sel.folds)
    remaining = analyse_where(wf, ef, values=sel.final.values[0], effects=sel.final.effects, label="final",
                              catalogue=cat, track_half_length=thl)
    return Diagnosis(sel, _ranking(sel, cat), where, remaining, base,
                     tuple(sorted({e.source for e in episodes})), tuple(sorted({e.source for e in heldout})),
                     time.perf_counter() - t0)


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
        alt = ", ".join(f"{f} (held-out {a.heldout_error:.4f}, p={a.p_value:.2g})" for f, a in alts.items())
        lines.append(f"  {e} is not distinguishable from {alt} on held-out data; the training fit prefers {e}")
    lines.append("where the gap lies (base model):")
    lines += [f"  - {f.text}" for f in d.where.findings[:6]]
    lines.append(f"{'effect':15s} {'selected':>8s} {'without':>9s} {'with':>9s} {'gain':>7s} {'p':>8s}  params")
    for r in d.ranking:
        ps = ", ".join(f"{k}={v:.4g}" for k, v in r.params.items())
        lines.append(f"{r.name:15s} {'yes' if r.selected else 'no':>8s} {r.heldout_error_without:9.4f} "
                     f"{r.heldout_error_with:9.4f} {100 * r.improvement:6.1f}% {r.p_value:8.2g}  {ps}")
    lines.append("what remains unexplained (final model):")
    lines += [f"  - {f.text}" for f in d.remaining.findings[:4]]
    return "\n".join(lines)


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
    from s2r_sysid.outputs import check_output_dir, check_output_file, sidecar

    stdout = stdout if stdout is not None else sys.stdout
    inputs = tuple(config.logs) + tuple(config.heldout)
    if config.json:
        check_output_file(config.json, option="--json", inputs=inputs)
        check_output_file(sidecar(config.json), option="--json", inputs=inputs)
    if config.report:
        check_output_dir(config.report, option="--report", inputs=inputs,
                         files=("report.md", "report.html", "diagnose.config.json"))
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
