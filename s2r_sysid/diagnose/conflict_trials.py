"""Prior conflicts in ``diagnose``: the user's notes against the data, held out.

A prior conflict (``identify.conflicts``) says the data pull a measured parameter far
from its measurement. Where a catalogue effect would reconcile the two (a tip mass:
``pole_inertia``), the held-out data alone often cannot tell: a non-uniform pole moves
exactly like a uniform rod of another mass and length, so the forward selection finds no
gain and names nothing. The measurement is what decides, so ``diagnose`` takes it at
its word:

1. The final selected model is fitted on all training episodes; its conflicts are
   reported (``conflicts`` in ``s2r-diagnosis/1``, and in the summary's "where" lines).
2. For each conflict with an effect to try, that effect is added and the conflicting
   parameter held at its measured value, refitted on every fold and scored on the same
   held-out windows as every candidate (paired with the final model's errors).
3. The effect **explains** the conflict when, so held, it predicts the held-out windows
   no worse than the final model with the parameter free (held-out NRMSE at most
   ``1 + min_improvement`` times the final model's) and its own fit on all training
   episodes, with the parameter held, leaves no prior conflict at all. Then ``diagnose`` names it, with its
   parameters.

Each trial in the JSON::

    {"name", "prior", "prior_std", "posterior", "posterior_std", "z", "cause",
     "try_effect", "fix",                                   # identify.conflicts
     "trial": {"effects": [...], "fixed": {NAME: value},
               "heldout_error_final": float, "heldout_error_with": float,
               "p_value_worse": float,   # one-sided: the trial model is worse
               "params": {NAME: value}, "conflict_left": bool, "explains": bool} | null,
     "text": str}                                           # the summary's sentence
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from s2r_sysid.effects import Catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.conflicts import PriorConflict
from s2r_sysid.identify.options import FitOptions
from s2r_sysid.logio.episode import Episode


class ConflictTrial(NamedTuple):
    """One prior conflict of the final model and, where it names an effect, its trial."""

    conflict: PriorConflict
    effects: tuple[str, ...] = ()
    fixed: dict | None = None
    heldout_error_final: float = float("nan")
    heldout_error_with: float = float("nan")
    p_value_worse: float = float("nan")
    params: dict | None = None
    conflict_left: bool = True
    explains: bool = False

    def to_json(self) -> dict:
        trial = None
        if self.effects:
            trial = {"effects": list(self.effects), "fixed": dict(self.fixed or {}),
                     "heldout_error_final": self.heldout_error_final, "heldout_error_with": self.heldout_error_with,
                     "p_value_worse": self.p_value_worse, "params": dict(self.params or {}),
                     "conflict_left": self.conflict_left, "explains": self.explains}
        return {**self.conflict.to_json(), "trial": trial, "text": self.text()}

    def text(self) -> str:
        c = self.conflict
        head = (f"prior conflict: {c.name} fitted {c.posterior:.4g} against the measured {c.prior:.4g} +- "
                f"{c.prior_std:.2g} (z = {c.z:+.1f}); likely cause: {c.cause}")
        if not self.effects:
            return head
        ps = ", ".join(f"{k}={v:.4g}" for k, v in (self.params or {}).items())
        if self.explains:
            return (f"{head}. With {c.name} held at {c.prior:.4g}, {c.try_effect} explains it ({ps}; held-out "
                    f"NRMSE {self.heldout_error_with:.4f} against {self.heldout_error_final:.4f} with {c.name} "
                    "free)")
        why = ("it still conflicts" if self.conflict_left
               else f"it predicts the held-out windows worse ({self.heldout_error_with:.4f} against "
                    f"{self.heldout_error_final:.4f})")
        return f"{head}. {c.try_effect} with {c.name} held at {c.prior:.4g} does not explain it: {why}"


def conflict_trials(selection, episodes: Sequence[Episode], *, catalogue: Catalogue, fit_options: FitOptions,
                    criterion, progress=None) -> tuple[ConflictTrial, ...]:
    """The final model's prior conflicts and their held-out trials (see module doc).
    ``selection``: the ``diagnose.select.Selection``; ``fit_options``: the selection's."""
    from s2r_sysid.diagnose.select import _paired_p, _run_task, _Task, window_mean_nrmse
    from s2r_sysid.identify.casadi_fit import FunctionCache
    from s2r_sysid.identify.fit import fit_episodes

    from s2r_sysid.identify.windows import frame_statistics

    cat = catalogue
    final = selection.final
    fixed = dict(fit_options.fixed or {})
    period = frame_statistics(list(episodes))[0]
    # as forward_selection: windows of at least three frames
    opts = replace(fit_options, catalogue=cat, fixed=fixed, window_s=max(fit_options.window_s, 3 * period))
    # the fits below share their CasADi functions where their window structure is the
    # same (the trial's folds, and its fit on all episodes; the answer is the same)
    cache = FunctionCache(max_entries=2)
    try:
        whole = fit_episodes(list(episodes), options=replace(opts, effects=tuple(final.effects),
                                                             start=final.mean_values()), progress=None, cache=cache)
    except S2RError as exc:
        if progress is not None:
            progress.write(f"diagnose: prior conflicts not checked: the fit on all training episodes failed ({exc})\n")
        return ()
    out = []
    scale = selection.scale
    before = final.window_nrmse(scale)
    for c in whole.result.conflicts:
        if not c.try_effect or c.try_effect in final.effects or c.try_effect not in cat.names:
            out.append(ConflictTrial(c))
            continue
        if progress is not None:
            progress.write(f"diagnose: prior conflict on {c.name} (z = {c.z:+.1f}): trying {c.try_effect} with "
                           f"{c.name} held at {c.prior:.4g}\n")
        effects = tuple(n for n in cat.names if n in final.effects + (c.try_effect,))
        held = {**fixed, c.name: c.prior}
        topts = replace(opts, fixed=held)
        starts = [{**v, c.name: c.prior} for v in final.values]
        results = [_run_task(_Task(f, fold.train, fold.test, effects, starts[f], topts), cache=cache)
                   for f, fold in enumerate(selection.folds)]
        sq = np.concatenate([r.sq for r in results])
        cnt = np.concatenate([r.count for r in results])
        err = window_mean_nrmse(sq, cnt, scale)
        rms = np.sqrt(sq / np.maximum(cnt, 1))
        with_w = 0.5 * (rms[:, 0] / scale[0] + rms[:, 1] / scale[1])
        p_worse = _paired_p(with_w - before)
        try:
            again = fit_episodes(list(episodes), options=replace(topts, effects=effects,
                                                                 start={**whole.values, c.name: c.prior}),
                                 progress=None, cache=cache).result
        except S2RError:
            again = None
        left = again is None or bool(again.conflicts)
        names = [p.name for p in cat.effect(c.try_effect).parameters]
        vals = again.values if again is not None else {k: float(np.mean([r.values[k] for r in results]))
                                                       for k in names}
        params = {k: float(vals[k]) for k in names}
        explains = bool(np.isfinite(err) and err <= final.error * (1.0 + criterion.min_improvement) and not left)
        out.append(ConflictTrial(c, effects, held, final.error, err, p_worse, params, left, explains))
    return tuple(out)
