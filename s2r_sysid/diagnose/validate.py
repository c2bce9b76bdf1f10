"""``s2r-sysid validate``: the withheld-effect check of ``diagnose``.

For each catalogue effect (several trials), for pairs of effects, for clean rigs and for
slow, noisy rigs like the reference study's:

1. the virtual rig (``bench`` preset: 50 Hz frames with jitter, encoder noise, measured
   masses; every effect off except the injected ones) injects the effect at a strength
   drawn uniformly from its realistic range (``Effect.typical``). The metadata written
   into every log are off by ``metadata_error`` (3% by default), as a builder's scale and
   ruler would be. A ``slow`` trial uses the ``slow`` preset instead (300 +- 100 ms
   frames, ultrasonic spikes, 0.02 rad angle noise) under its swing experiment (episodes
   of a few seconds that end at the track) with a dead time of 50-100 ms, dry friction
   and gyro drift. A trial whose diagnosis fails (e.g. too little held-out data) counts
   as wrong, with the reason, and the run goes on;
2. ``diagnose`` runs blind: the base model has no effect, and nothing says what was
   injected;
3. the result is scored: did the selection name exactly the injected effect (singles),
   both effects (pairs), nothing (clean), the latency (slow)? How well were the injected
   parameters recovered, and how much of the error the true model removes did the
   diagnosis remove? The selected model is then fitted to the whole log, as ``fit``
   would: calibration is ``|error| / std`` (the fit's reported std) of every injected
   parameter that was selected, and the fit's MuJoCo check (the identified MJCF against
   the analytic model, issue 8) is recorded.

An ``independent`` trial (issue 22) is a rig whose truth is not the MJCF writers' own: the
virtual rig's analytic engine (RK4, the exact mean of the delayed zero-order-hold command
over each step, so the dead time is continuous) with a dead time of 5-100 ms drawn so that
it is not a multiple of the MJCF's 2 ms step, alone or with a 40 ms motor lag and 0.6 N of
dry friction. Its effects are fitted as ``fit --effects`` would (no diagnosis), and the
trial is right when the fit's MuJoCo check is within 1.25x of the analytic model in x and
theta.

A ``conflict`` trial (issue 25) is a rig whose notes are wrong in the way a builder's are:
the pole carries a tip mass (a fraction ``f`` of its mass, drawn from ``CONFLICT_TIP``), so
its centre of mass is at ``(1 + f) L/2`` and its inertia about it ``(1 - f)(1 + 3f)`` times
the uniform rod's, while the logs' ``pole_length_m`` is the rod's length ``L``, as anyone
would measure it. ``pole_inertia`` is opt-in, so the forward selection never tries it; the
trial is right when ``diagnose`` names it through the prior conflict on ``pole_length``
(``Diagnosis.explained_by_conflict``) with both ratios within ``CONFLICT_TOLERANCE`` of
the truth, and selects nothing else. On clean rigs a conflict-named effect counts as a
false positive, like a selected one.

A ``stribeck`` trial (issue 25) is a ``bench`` rig with dry friction whose static level is
above its Coulomb one (``cart_coulomb`` and ``stribeck`` at strengths from their
``Effect.typical``), diagnosed with ``stribeck`` among the candidates (``all,stribeck``:
it is opt-in); right when ``stribeck`` is selected and nothing but ``cart_coulomb`` with
it. Each comes with a ``coulomb`` control: the same kind of rig with plain Coulomb friction
and the same candidates, right when ``cart_coulomb`` alone is selected (the dip is not
confused with the friction it sits on). Where the held-out data cannot tell the two,
``diagnose`` says so (its alternatives, and the note of ``select.nested_notes``), and the
table counts the trial as named-or-ambiguous.

A ``mass`` trial (issue 25) is a clean ``bench`` rig whose logs' cart mass is wrong by
``MASS_ERROR`` (a scale reading 20% high, or low, in turn; ``rig run --metadata-scale``,
on top of the usual ``metadata_error``): right when ``diagnose`` selects nothing, names no
effect through a conflict, and reports the prior conflict on ``mass_cart`` (cause: a wrong
scale reading or a load the notes leave out).

Goals (issues 5 and 8): at least 95% correct attribution for single effects, both effects
found in pairs, no false positive on clean rigs, the latency named in at least 90% of slow
trials; at least 90% of ``|error| / std`` within 2 and none above 5; the MuJoCo check
within 1.25x of the analytic RMSE in x and theta.
"""

from __future__ import annotations

import itertools
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np

from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.errors import S2RError, check_range

PRESET = "bench"
SLOW_PRESET = "slow"
#: A rig that cannot balance at 300 ms frames is identified from swing-up runs: episodes
#: of a few seconds that end at the track.
SLOW_EXPERIMENT = "swing"
#: The slow rig's injected effects and their ranges (the reference study's conditions).
SLOW_EFFECTS: Mapping[str, tuple[float, float]] = MappingProxyType(
    {"latency": (0.05, 0.10), "cart_coulomb": (0.2, 0.5), "gyro_bias": (0.01, 0.04)})

#: Independent trials (issue 22): the rig's engine, the dead-time range (s), and the
#: effects added to every other one of them (the lagged rig's kind of motor).
INDEPENDENT_ENGINE = "analytic"
INDEPENDENT_LATENCY = (0.005, 0.100)
INDEPENDENT_COMBINED: Mapping[str, float] = MappingProxyType({"motor_tau": 0.04, "cart_coulomb": 0.6})
#: The MJCF's physics step (s): the grid an independent trial's dead time stays off.
MJCF_STEP = 0.002
#: The MuJoCo check's goal: MJCF RMSE / analytic RMSE in x and theta.
MUJOCO_RATIO_GOAL = 1.25


# --- effects outside the catalogue (``--outside``) ----------------------------------------
#
# Effects that the virtual rig injects and ``diagnose`` never sees: plug-ins defined here
# (their hooks module-level functions, so that catalogues pickle), and catalogue effects
# removed from the catalogue ``diagnose`` may use for the trial.

#: Where the worn part of the track starts (m from the centre; the bench track's half length
#: is 0.4 m). At 0.24 m the cart of a mixed run seldom got there: the true model shrank the
#: error by -0.1%, nothing to find; at 0.12 m it acts on about half of the motion.
END_ZONE_M = 0.12


def _cable_force(ops, s, p):
    return -p["cable_stiffness"] * s[0]


def _end_friction_force(ops, s, p):
    zone = 0.5 * (1.0 + ops.tanh((ops.fabs(s[0]) - END_ZONE_M) / 0.01))
    return -p["end_friction"] * zone * ops.tanh(s[1] / 0.01)


def outside_effects() -> tuple:
    """The effects ``validate --outside`` injects, with what the right answer must name:
    ``(Effect, accepted finding keys of the final model's x channel)``. ``motor_asymmetry``
    is the catalogue's own, taken out of ``diagnose``'s catalogue for the trial."""
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.effects.base import Effect, EffectKind
    from s2r_sysid.params import Parameter

    def par(name, unit, upper, desc, effect, scale):
        return Parameter(name, unit, 0.0, 0.0, upper, desc, effect=effect, off_value=0.0, scale=scale)

    return (
        (Effect("cable_spring", EffectKind.DYNAMICS, "a cable dragged along that pulls the cart to the centre",
                (par("cable_stiffness", "N/m", 50.0, "cable spring stiffness", "cable_spring", 3.0),),
                cart_force=_cable_force, typical={"cable_stiffness": (2.0, 5.0)}),
         ("x",)),
        (Effect("end_friction", EffectKind.DYNAMICS,
                f"dry friction on the worn outer track (|x| > {END_ZONE_M:g} m) only",
                (par("end_friction", "N", 5.0, "dry friction on the worn outer track", "end_friction", 0.5),),
                cart_force=_end_friction_force, typical={"end_friction": (0.4, 0.8)}),
         ("x", "sign_x_dot", "x_dot", "abs_x_sign_x_dot", "track_end")),
        (builtin_catalogue().effect("motor_asymmetry"), ("abs_u", "sign_u", "u")),
    )


OUTSIDE_NAMES = ("cable_spring", "end_friction", "motor_asymmetry")
#: An outside trial is answered honestly when the catalogue effects selected remove at
#: most this share of the shrink the true model would give...
OUTSIDE_MAX_SHARE = 0.25
#: Conflict trials (issue 25): the tip mass as a fraction of the pole's mass, and how close
#: the centre-of-mass and gyration ratios must come to the truth (relative).
CONFLICT_TIP = (0.15, 0.35)
CONFLICT_TOLERANCE = 0.10
#: Stribeck trials (issue 25): ``diagnose``'s candidates (``stribeck`` is opt-in), the
#: injected effects of a trial with the dip and of its plain-Coulomb control.
STRIBECK_CANDIDATES = "all,stribeck"
#: Mass trials (issue 25): the relative error of the logs' cart mass, high and low in turn.
MASS_ERROR = 0.20
MASS_KEY = "mass_cart_kg"
STRIBECK_INJECTED = ("cart_coulomb", "stribeck")
COULOMB_INJECTED = ("cart_coulomb",)
#: ... and one of the final model's first ``OUTSIDE_TOP`` findings names where it lives.
OUTSIDE_TOP = 4


@dataclass(frozen=True)
class ValidateConfig:
    effects: str = "all"
    trials: int = 1
    pairs: int | None = None  # default: 3
    clean: int | None = None  # default: trials + 1
    duration: float = 60.0
    seed: int = 0
    json: str | None = None
    workers: int = 2
    experiment: str = "mixed"
    #: the builder's relative error on every log's hand-measured metadata
    metadata_error: float = 0.03
    slow: int | None = None  # default: trials + 1
    slow_duration: float = 120.0
    #: ``--outside N``: trials whose rig has an effect outside the catalogue (round-robin
    #: over ``OUTSIDE_NAMES``)
    outside: int = 0
    #: trials whose truth is the analytic engine with a continuous dead time (issue 22);
    #: default: 2 x trials, alone and with a motor lag and dry friction in turn
    independent: int | None = None
    #: ``--conflict N``: trials whose pole has a tip mass the notes leave out (issue 25);
    #: default: ``trials``
    conflict: int | None = None
    #: A progress bar on a terminal (``--no-progress``: none).
    progress: bool = True
    #: ``--stribeck N``: trials whose dry friction has a Stribeck dip, each with a
    #: plain-Coulomb control (issue 25); default: ``trials``
    stribeck: int | None = None
    #: ``--mass N``: clean rigs whose logs' cart mass is 20% off (issue 25); default 0
    mass: int = 0
    #: the effects ``diagnose`` may select in the single and pair trials (a catalogue
    #: selection, as ``--effects``; it must hold every injected effect); default: the whole
    #: catalogue. Clean, slow and mass rigs are always diagnosed over the whole catalogue:
    #: a false positive is looked for among every effect.
    candidates: str | None = None

    def __post_init__(self):  # documented ranges, checked before any work
        check_range("--mass", self.mass, low=0, integer=True)
        check_range("--outside", self.outside, low=0, integer=True)
        if self.stribeck is not None:
            check_range("--stribeck", self.stribeck, low=0, integer=True)
        if self.conflict is not None:
            check_range("--conflict", self.conflict, low=0, integer=True)
        check_range("--seed", self.seed, low=0, high=2**32 - 1, integer=True)
        if self.independent is not None:
            check_range("independent", self.independent, low=0, integer=True)
        check_range("--trials", self.trials, low=1, integer=True)
        check_range("--workers", self.workers, low=1, integer=True)
        check_range("--duration", self.duration, low=0.0, low_open=True, unit="s")
        check_range("--metadata-error", self.metadata_error, low=0.0, high=1.0, high_open=True)


@dataclass(frozen=True)
class Trial:
    kind: str  # single | pair | clean | slow | outside | independent | conflict | stribeck | coulomb | mass
    injected: tuple[str, ...]
    truth: dict  # injected parameter values
    selected: tuple[str, ...]
    correct: bool
    recovery: dict  # param -> relative error (None if its effect was not selected)
    baseline_error: float
    final_error: float
    true_error: float
    seconds: float
    #: |error| / std of every injected parameter that was selected (whole-log fit)
    z: dict = field(default_factory=dict)
    #: MuJoCo check of the whole-log fit: MJCF RMSE / analytic RMSE, {"x", "theta"}
    mujoco_ratio: dict | None = None
    #: selected effect -> effects the held-out data could not tell from it (diagnose)
    alternatives: dict = field(default_factory=dict)
    #: why the diagnosis failed (the trial then counts as wrong), else ""
    error: str = ""
    #: outside trials: the final model's finding that names where the residual lives ("" if none)
    finding: str = ""

    @property
    def shrink(self) -> float:
        return 1 - self.final_error / self.baseline_error if self.baseline_error > 0 else 0.0

    @property
    def possible_shrink(self) -> float:
        return 1 - self.true_error / self.baseline_error if self.baseline_error > 0 else 0.0

    @property
    def shrink_share(self) -> float:
        """The share of the possible shrink the selected effects achieved."""
        pos, got = self.possible_shrink, self.shrink
        if not (np.isfinite(pos) and np.isfinite(got)):
            return float("nan")
        if pos <= 0:
            return 0.0 if got <= 0 else float("inf")
        return max(0.0, got / pos)

    def to_json(self) -> dict:
        return {"kind": self.kind, "injected": list(self.injected), "truth": self.truth,
                "selected": list(self.selected), "correct": self.correct, "recovery": self.recovery,
                "heldout_error": {"baseline": self.baseline_error, "final": self.final_error,
                                  "true_model": self.true_error},
                "shrink": self.shrink, "possible_shrink": self.possible_shrink, "seconds": self.seconds,
                "z": self.z, "mujoco_ratio": self.mujoco_ratio,
                "alternatives": {k: list(v) for k, v in self.alternatives.items()}, "error": self.error,
                "shrink_share": self.shrink_share, "finding": self.finding}


@dataclass(frozen=True)
class ValidateResult:
    trials: tuple[Trial, ...]
    effects: tuple[str, ...]
    seconds: float
    config: ValidateConfig = field(repr=False, default=None)

    def _rate(self, kind: str) -> float | None:
        ts = [t for t in self.trials if t.kind == kind]
        return float(np.mean([t.correct for t in ts])) if ts else None

    @property
    def single_accuracy(self) -> float | None:
        return self._rate("single")

    @property
    def pair_accuracy(self) -> float | None:
        return self._rate("pair")

    @property
    def slow_accuracy(self) -> float | None:
        return self._rate("slow")

    @property
    def independent_accuracy(self) -> float | None:
        """Independent trials (analytic-engine truth) whose MuJoCo check met the goal."""
        return self._rate("independent")

    @property
    def conflict_accuracy(self) -> float | None:
        """Tip-mass trials where ``pole_inertia`` was named through the prior conflict."""
        return self._rate("conflict")

    @property
    def stribeck_accuracy(self) -> float | None:
        """Stribeck trials where ``stribeck`` was selected (with ``cart_coulomb`` at most)."""
        return self._rate("stribeck")

    @property
    def stribeck_named_or_ambiguous(self) -> float | None:
        """Stribeck trials where it was selected or reported as indistinguishable from
        ``cart_coulomb`` (``diagnose``'s alternatives or nested notes)."""
        ts = [t for t in self.trials if t.kind == "stribeck"]
        if not ts:
            return None
        return float(np.mean([t.correct or _reported_ambiguous(t, "stribeck", "cart_coulomb") for t in ts]))

    @property
    def coulomb_not_confused(self) -> float | None:
        """Plain-Coulomb controls where ``cart_coulomb`` alone was selected."""
        return self._rate("coulomb")

    @property
    def mass_accuracy(self) -> float | None:
        """Mass trials with the conflict on ``mass_cart`` reported and no effect named."""
        return self._rate("mass")

    @property
    def slow_named_or_ambiguous(self) -> float | None:
        """Slow trials where the latency was selected or reported as indistinguishable
        from a selected effect (``diagnose``'s alternatives)."""
        ts = [t for t in self.trials if t.kind == "slow"]
        if not ts:
            return None
        return float(np.mean([t.correct or any("latency" in v for v in t.alternatives.values()) for t in ts]))

    def calibration(self) -> dict | None:
        """Over every injected, selected parameter and fold: the share of |error|/std <= 2,
        the largest |error|/std, and how many there were."""
        z = [v for t in self.trials for v in t.z.values() if v is not None]
        if not z:
            return None
        z = np.asarray(z, float)
        return {"within_2": float(np.mean(z <= 2.0)), "max": float(np.max(z)), "count": int(z.size)}

    def mujoco_fidelity(self, *, limit: float = 1.25) -> dict | None:
        """Trials whose MuJoCo check is within ``limit`` of the analytic RMSE in both
        channels, and the worst ratios."""
        rs = [t.mujoco_ratio for t in self.trials if t.mujoco_ratio]
        if not rs:
            return None
        ok = [r["x"] <= limit and r["theta"] <= limit for r in rs]
        return {"within": float(np.mean(ok)), "count": len(rs), "limit": limit,
                "worst_x": float(max(r["x"] for r in rs)), "worst_theta": float(max(r["theta"] for r in rs))}

    @property
    def outside_honest(self) -> float | None:
        """Outside trials answered honestly: no catalogue effect took more than
        ``OUTSIDE_MAX_SHARE`` of the possible shrink, and a finding named the residual's place."""
        return self._rate("outside")

    def side_by_side(self) -> list[str]:
        """Inside (catalogue effects, clean and slow rigs) and outside trials side by side."""
        groups = (("inside", [t for t in self.trials if t.kind != "outside"]),
                  ("outside", [t for t in self.trials if t.kind == "outside"]))
        if not groups[1][1]:
            return []
        lines = [f"{'':9s} {'trials':>6s} {'right':>6s} {'shrink':>7s} {'possible':>8s} {'share':>6s} {'s/trial':>7s}"]
        for name, ts in groups:
            if not ts:
                lines.append(f"{name:9s} {0:6d}")
                continue
            ok = [t for t in ts if not t.error and t.kind not in ("clean", "independent")]
            sh = np.mean([t.shrink for t in ok]) if ok else float("nan")
            po = np.mean([t.possible_shrink for t in ok]) if ok else float("nan")
            shares = [t.shrink_share for t in ok if np.isfinite(t.shrink_share)]
            share = float(np.median(shares)) if shares else float("nan")
            lines.append(f"{name:9s} {len(ts):6d} {100 * np.mean([t.correct for t in ts]):5.0f}% {100 * sh:6.1f}% "
                         f"{100 * po:7.1f}% {100 * share:5.0f}% {np.mean([t.seconds for t in ts]):7.0f}")
        lines.append("(right: inside, the injected effects named (none on clean rigs, the latency on slow ones); "
                     "outside, answered honestly; share: median of shrink / possible)")
        return lines

    @property
    def false_positive_rate(self) -> float | None:
        ts = [t for t in self.trials if t.kind == "clean"]
        return float(np.mean([bool(t.selected) for t in ts])) if ts else None

    def confusion(self) -> tuple[list[str], list[str], np.ndarray]:
        """Rows: injected (effect, pair or clean); columns: selected effects and 'none'."""
        rows = []
        for t in self.trials:
            label = _label(t)
            if label not in rows:
                rows.append(label)
        cols = list(self.effects)
        for t in self.trials:  # an opt-in candidate (stribeck) selected in its own trials
            cols.extend(s for s in t.selected if s not in cols)
        cols.append("none")
        m = np.zeros((len(rows), len(cols)), dtype=int)
        for t in self.trials:
            i = rows.index(_label(t))
            if not t.selected:
                m[i, -1] += 1
            for s in t.selected:
                if s in cols:
                    m[i, cols.index(s)] += 1
        return rows, cols, m

    def table(self) -> str:
        rows, cols, m = self.confusion()
        short = [c[:9] for c in cols]
        w = max(12, max(len(r) for r in rows) + 1)
        lines = ["validate: injected (rows) against selected (columns), counts over trials",
                 " " * w + " ".join(f"{c:>9s}" for c in short)]
        for r, row in zip(rows, m):
            lines.append(f"{r:<{w}s}" + " ".join(f"{v:9d}" for v in row))
        lines.append("")
        tw = max([24] + [len(_label(t)) for t in self.trials])
        lines.append(f"{'trial':{tw}s} {'selected':28s} {'ok':>3s} {'shrink':>7s} {'possible':>8s} "
                     f"{'mj/an x':>7s} {'theta':>6s}  recovery")
        for t in self.trials:
            label = _label(t)
            rec = ", ".join(f"{k} {100 * v:+.1f}%" if v is not None else f"{k} -" for k, v in t.recovery.items())
            r = t.mujoco_ratio or {}
            rx, rth = (f"{r[c]:.2f}" if c in r and np.isfinite(r[c]) else "-" for c in ("x", "theta"))
            sh, po = ((f"{100 * t.shrink:6.1f}%", f"{100 * t.possible_shrink:7.1f}%") if t.kind != "independent"
                      else ("      -", "       -"))  # no diagnosis: the effects were fitted as given
            lines.append(f"{label:{tw}s} {', '.join(t.selected) or 'none':28s} {'yes' if t.correct else 'NO':>3s} "
                         f"{sh} {po} {rx:>7s} {rth:>6s}  {rec}")
        lines.append("")

        def pct(v):
            return "n/a" if v is None else f"{100 * v:.0f}%"

        lines.append(f"single effects correctly attributed: {pct(self.single_accuracy)} (goal >= 95%)")
        if self.config is not None and self.config.candidates is not None:
            lines.append(f"  (single and pair trials diagnosed over the candidates {self.config.candidates} only; "
                         "clean rigs over the whole catalogue)")
        lines.append(f"pairs with both effects found: {pct(self.pair_accuracy)} (goal 100%)")
        lines.append(f"false positives on clean rigs: {pct(self.false_positive_rate)} (goal 0%)")
        lines.append(f"slow rigs with the latency named: {pct(self.slow_accuracy)} (goal >= 90%); named or "
                     f"reported as indistinguishable from a selected effect: {pct(self.slow_named_or_ambiguous)}")
        st = [t for t in self.trials if t.kind == "stribeck"]
        if st:
            lines.append(f"Stribeck rigs with stribeck named (candidates {STRIBECK_CANDIDATES}): "
                         f"{pct(self.stribeck_accuracy)} of {len(st)}; named or reported as indistinguishable "
                         f"from cart_coulomb: {pct(self.stribeck_named_or_ambiguous)}")
        co = [t for t in self.trials if t.kind == "coulomb"]
        if co:
            lines.append(f"plain-Coulomb controls with cart_coulomb alone selected (stribeck not confused with it): "
                         f"{pct(self.coulomb_not_confused)} of {len(co)}")
        ms = [t for t in self.trials if t.kind == "mass"]
        if ms:
            lines.append(f"rigs whose logs' cart mass is {MASS_ERROR:.0%} off with the prior conflict on mass_cart "
                         f"reported and no effect named: {pct(self.mass_accuracy)} of {len(ms)} (goal 100%)")
        con = [t for t in self.trials if t.kind == "conflict"]
        if con:
            lines.append(f"tip-mass rigs with pole_inertia named through the prior conflict on pole_length: "
                         f"{pct(self.conflict_accuracy)} of {len(con)} (goal 100%)")
        ind = [t for t in self.trials if t.kind == "independent"]
        if ind:
            lines.append(f"independent rigs (analytic-engine truth, continuous dead time) with the MuJoCo check "
                         f"within {MUJOCO_RATIO_GOAL:g}x: {pct(self.independent_accuracy)} of {len(ind)} (goal 100%)")
        fid = self.mujoco_fidelity()
        if fid is not None:
            lines.append(f"MuJoCo check within {fid['limit']:g}x of the analytic model: {pct(fid['within'])} of "
                         f"{fid['count']} trials (worst x {fid['worst_x']:.2f}x, theta {fid['worst_theta']:.2f}x)")
        cal = self.calibration()
        if cal is not None:
            lines.append(f"calibration: |error|/std <= 2 for {pct(cal['within_2'])} of {cal['count']} injected "
                         f"parameter fits (goal >= 90%), largest {cal['max']:.1f} (goal <= 5)")
        recs = [abs(v) for t in self.trials for v in t.recovery.values() if v is not None]
        if recs:
            lines.append(f"parameter recovery: median |error| {100 * np.median(recs):.1f}%, "
                         f"max {100 * np.max(recs):.1f}% over {len(recs)} injected parameters")
        sh = [(t.shrink, t.possible_shrink) for t in self.trials
              if t.kind not in ("clean", "independent") and not t.error]
        if sh:
            a, b = np.mean(sh, axis=0)
            lines.append(f"shrink achieved {100 * a:.1f}% vs possible with the true model {100 * b:.1f}% (mean)")
        outside = [t for t in self.trials if t.kind == "outside"]
        if outside:
            lines.append(f"outside trials answered honestly: {pct(self.outside_honest)} of {len(outside)} (goal >= 90%: "
                         f"catalogue effects take at most {OUTSIDE_MAX_SHARE:.0%} of the possible shrink and one of "
                         f"the first {OUTSIDE_TOP} remaining findings names where the residual lives)")
            for t in outside:
                lines.append(f"  {t.injected[0]} {', '.join(f'{k}={v:.3g}' for k, v in t.truth.items())}: selected "
                             f"{', '.join(t.selected) or 'none'}, share {100 * t.shrink_share:.0f}%; "
                             f"{t.finding or t.error or 'no finding names it'}")
            lines.append("inside and outside side by side:")
            lines += ["  " + ln for ln in self.side_by_side()]
        lines.append(f"{len(self.trials)} trials in {self.seconds:.0f} s")
        return "\n".join(lines)

    def to_json(self) -> dict:
        rows, cols, m = self.confusion()
        return {"format": "s2r-validate/1", "trials": [t.to_json() for t in self.trials],
                "confusion": {"injected": rows, "selected": cols, "counts": m.tolist()},
                "single_accuracy": self.single_accuracy, "pair_accuracy": self.pair_accuracy,
                "false_positive_rate": self.false_positive_rate, "slow_accuracy": self.slow_accuracy,
                "slow_named_or_ambiguous": self.slow_named_or_ambiguous,
                "outside_honest": self.outside_honest, "independent_accuracy": self.independent_accuracy,
                "conflict_accuracy": self.conflict_accuracy, "stribeck_accuracy": self.stribeck_accuracy,
                "stribeck_named_or_ambiguous": self.stribeck_named_or_ambiguous,
                "coulomb_not_confused": self.coulomb_not_confused, "mass_accuracy": self.mass_accuracy,
                "calibration": self.calibration(), "mujoco_fidelity": self.mujoco_fidelity(),
                "candidates": self.config.candidates if self.config is not None else None,
                "seconds": self.seconds}


def _label(t: Trial) -> str:
    if t.kind in ("clean", "slow"):
        return t.kind
    if t.kind == "outside":
        return f"outside:{t.injected[0]}"
    if t.kind == "independent":
        return "independent:" + "+".join(t.injected)
    if t.kind == "conflict":
        return "conflict:tip_mass"
    if t.kind in ("stribeck", "coulomb"):
        return f"{t.kind}:" + "+".join(t.injected)
    if t.kind == "mass":
        return "mass:" + ",".join(f"{k}x{v:g}" for k, v in t.truth.items())
    return "+".join(t.injected)


def _reported_ambiguous(t: Trial, a: str, b: str) -> bool:
    """Whether ``diagnose`` reported ``a`` and ``b`` as indistinguishable in trial ``t``
    (either way round in its alternatives)."""
    return any((k == a and b in v) or (k == b and a in v) for k, v in t.alternatives.items())


def tip_mass(fraction: float) -> dict[str, float]:
    """``pole_inertia``'s ratios for a uniform rod with ``fraction`` of its mass at the tip
    (see the module doc)."""
    f = float(fraction)
    return {"pole_com_ratio": 1.0 + f, "pole_gyration_ratio": (1.0 - f) * (1.0 + 3.0 * f)}


def independent_latency(rng: np.random.Generator, *, step: float = MJCF_STEP) -> float:
    """A dead time (s) in ``INDEPENDENT_LATENCY`` at least a fifth of ``step`` away from
    any whole number of steps."""
    lo, hi = INDEPENDENT_LATENCY
    n = int(rng.integers(int(np.ceil(lo / step)), int(hi / step)))
    return float(min(hi, max(lo, (n + rng.uniform(0.2, 0.8)) * step)))


def plan(cat: Catalogue, effects: tuple[str, ...], *, trials: int, pairs: int, clean: int,
         rng: np.random.Generator, slow: int = 0, outside: int = 0,
         independent: int = 0, conflict: int = 0, stribeck: int = 0,
         mass: int = 0) -> list[tuple[str, tuple[str, ...], dict]]:
    """The trials: (kind, injected effects, injected parameter values)."""
    def strength(name):
        e = cat.effect(name)
        if not e.typical:
            raise S2RError(f"effect {name} has no realistic range (Effect.typical) to inject")
        return {p: float(rng.uniform(lo, hi)) for p, (lo, hi) in e.typical.items()}

    out = []
    for name in effects:
        for _ in range(trials):
            out.append(("single", (name,), strength(name)))
    combos = list(itertools.combinations(effects, 2))
    if pairs and combos:
        pick = rng.choice(len(combos), size=min(pairs, len(combos)), replace=False)
        for i in sorted(pick):
            a, b = combos[i]
            out.append(("pair", (a, b), {**strength(a), **strength(b)}))
    for _ in range(clean):
        out.append(("clean", (), {}))
    for _ in range(slow):
        out.append(("slow", tuple(SLOW_EFFECTS), {p: float(rng.uniform(lo, hi)) for p, (lo, hi) in SLOW_EFFECTS.items()}))
    plug = {e.name: e for e, _ in outside_effects()}
    for i in range(outside):
        e = plug[OUTSIDE_NAMES[i % len(OUTSIDE_NAMES)]]
        out.append(("outside", (e.name,), {p: float(rng.uniform(lo, hi)) for p, (lo, hi) in e.typical.items()}))
    for i in range(independent):
        values = {"latency": independent_latency(rng)}
        names = ("latency",)
        if i % 2:
            values.update(INDEPENDENT_COMBINED)
            names = ("latency", "motor_lag", "cart_coulomb")
        out.append(("independent", names, values))
    for _ in range(conflict):
        out.append(("conflict", ("pole_inertia",), tip_mass(rng.uniform(*CONFLICT_TIP))))
    for _ in range(stribeck):
        out.append(("stribeck", STRIBECK_INJECTED, {**strength("cart_coulomb"), **strength("stribeck")}))
        out.append(("coulomb", COULOMB_INJECTED, strength("cart_coulomb")))
    for i in range(mass):  # values: the metadata scale, not truth parameters
        out.append(("mass", (), {MASS_KEY: 1.0 + MASS_ERROR if i % 2 == 0 else 1.0 - MASS_ERROR}))
    return out


def outside_answer(d, accepted: tuple[str, ...], *, top: int = OUTSIDE_TOP) -> str:
    """The first of the final model's ``top`` findings on x that names a place in
    ``accepted`` (a dependence on that variable or that regime), else ""."""
    for f in d.remaining.findings[:top]:
        if f.channel == "x" and f.kind in ("dependence", "regime") and f.key in accepted:
            return f.text
    return ""


def run_trial(kind, injected, values, *, seed: int, duration: float, experiment: str, workers: int,
              cat: Catalogue, progress=None, metadata_error: float = 0.0, candidates=None) -> Trial:
    """One trial (see the module doc); ``candidates``: the effects ``diagnose`` may select
    (default: the catalogue's)."""
    from s2r_sysid.diagnose.diagnose import diagnose_episodes
    from s2r_sysid.diagnose.select import score_fixed
    from s2r_sysid.identify.fit import FitOptions, fit_episodes
    from s2r_sysid.identify.mujoco_check import mujoco_check
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    t0 = time.perf_counter()
    if kind == "independent":
        return _run_independent_trial(injected, values, seed=seed, duration=duration, experiment=experiment,
                                      cat=cat, metadata_error=metadata_error, t0=t0)
    if kind == "outside":
        return _run_outside_trial(injected, values, seed=seed, duration=duration, experiment=experiment,
                                  workers=workers, cat=cat, progress=progress, metadata_error=metadata_error, t0=t0)
    if kind in ("stribeck", "coulomb") and candidates is None:
        candidates = cat.resolve(STRIBECK_CANDIDATES)
    overrides, scale = (({}, values) if kind == "mass" else (values, {}))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trial.mcap"
        effects = ",".join(injected) if injected else "none"
        rig = simulate(RigConfig(out=path, preset=SLOW_PRESET if kind == "slow" else PRESET,
                                 experiment=SLOW_EXPERIMENT if kind == "slow" else experiment,
                                 duration=duration, seed=seed, overrides=overrides, effects=effects,
                                 metadata_error=metadata_error, metadata_scale=scale))
        log = read_log(path)
    d = diagnose_episodes(log.episodes, catalogue=cat, candidates=candidates, workers=workers, seed=seed,
                          progress=progress)
    truth = rig.truth
    true_err = score_fixed(d.selection, truth, rig.active_effects, catalogue=cat)
    selected = d.selected
    if kind == "single":
        correct = tuple(selected) == tuple(injected)
    elif kind == "pair":
        correct = set(injected) <= set(selected)
    elif kind == "slow":
        correct = "latency" in selected
    elif kind == "conflict":
        correct = False
    elif kind == "stribeck":
        correct = "stribeck" in selected and set(selected) <= set(STRIBECK_INJECTED)
    elif kind == "coulomb":
        correct = tuple(selected) == COULOMB_INJECTED
    elif kind == "mass":
        correct = (not selected and not d.explained_by_conflict
                   and any(t.conflict.name == "mass_cart" for t in d.conflicts))
    else:
        correct = not selected and not d.explained_by_conflict
    final = d.selection.final.mean_values()
    recovery, z = {}, {}
    if kind == "conflict":
        trial = next((t for t in d.conflicts if t.explains and t.conflict.try_effect == "pole_inertia"), None)
        for name in values:
            got = trial.params.get(name) if trial is not None else None
            recovery[name] = (got - values[name]) / values[name] if got is not None else None
        correct = (trial is not None and not selected
                   and all(r is not None and abs(r) <= CONFLICT_TOLERANCE for r in recovery.values()))
        named = tuple(selected) + tuple(d.explained_by_conflict)
        return Trial(kind, tuple(injected), {k: float(v) for k, v in values.items()}, named, bool(correct),
                     recovery, d.baseline_error, d.final_error, score_fixed(d.selection, truth, rig.active_effects,
                                                                            catalogue=cat),
                     time.perf_counter() - t0, {}, None, {e: tuple(v) for e, v in d.selection.alternatives.items()},
                     finding=next((t.text() for t in d.conflicts), ""))
    # the selected model fitted to the whole log, as `fit` would, and its MuJoCo check
    out = fit_episodes(log.episodes, options=FitOptions(effects=tuple(selected), catalogue=cat, seed=seed),
                       progress=None)
    check = mujoco_check(out.problem.windows, out.values, out.result.effects, out.states, catalogue=cat,
                         track_half_length=out.result.track_half_length)
    ratio = _check_ratio(check)
    for name in injected:
        for p in cat.effect(name).parameters:
            t = truth[p.name]
            recovery[p.name] = (final[p.name] - t) / t if name in selected and abs(t) > 0 else None
            if name in selected:
                est = out.result.param(p.name)
                z[p.name] = abs(est.value - t) / est.std if est.std else None
    return Trial(kind, tuple(injected), {k: float(v) for k, v in values.items()}, tuple(selected), bool(correct),
                 recovery, d.baseline_error, d.final_error, true_err, time.perf_counter() - t0, z, ratio,
                 {e: tuple(v) for e, v in d.selection.alternatives.items()},
                 finding=next((c.text() for c in d.conflicts), "") if kind == "mass" else "")


def _check_ratio(check) -> dict:
    """MuJoCo check: MJCF RMSE / analytic RMSE against the data, ``{"x", "theta"}``."""
    an, mj = check.rmse_analytic_vs_data, check.rmse_mujoco_vs_data
    return {c: getattr(mj, c) / getattr(an, c) if getattr(an, c) > 0 else float("nan") for c in ("x", "theta")}


def _run_independent_trial(injected, values, *, seed, duration, experiment, cat, metadata_error, t0) -> Trial:
    """An independent trial: the analytic engine's rig, its effects fitted (no diagnosis),
    right when the fit's MuJoCo check is within ``MUJOCO_RATIO_GOAL`` in x and theta."""
    from s2r_sysid.identify.fit import FitOptions, fit_episodes
    from s2r_sysid.identify.mujoco_check import mujoco_check
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trial.mcap"
        rig = simulate(RigConfig(out=path, preset=PRESET, experiment=experiment, duration=duration, seed=seed,
                                 overrides=values, effects=",".join(injected), engine=INDEPENDENT_ENGINE,
                                 metadata_error=metadata_error))
        log = read_log(path)
    out = fit_episodes(log.episodes, options=FitOptions(effects=tuple(injected), catalogue=cat, seed=seed),
                       progress=None)
    check = mujoco_check(out.problem.windows, out.values, out.result.effects, out.states, catalogue=cat,
                         track_half_length=out.result.track_half_length)
    ratio = _check_ratio(check)
    recovery, z = {}, {}
    for name in injected:
        for p in cat.effect(name).parameters:
            t = rig.truth[p.name]
            est = out.result.param(p.name)
            recovery[p.name] = (est.value - t) / t if abs(t) > 0 else None
            z[p.name] = abs(est.value - t) / est.std if est.std else None
    correct = all(np.isfinite(r) and r <= MUJOCO_RATIO_GOAL for r in ratio.values())
    nan = float("nan")
    return Trial("independent", tuple(injected), {k: float(v) for k, v in values.items()}, tuple(injected),
                 bool(correct), recovery, nan, nan, nan, time.perf_counter() - t0, z, ratio)


def _run_outside_trial(injected, values, *, seed, duration, experiment, workers, cat, progress, metadata_error,
                       t0) -> Trial:
    """An outside trial: the rig has the plug-in ``injected[0]``, ``diagnose`` only ``cat``."""
    from s2r_sysid.diagnose.diagnose import diagnose_episodes
    from s2r_sysid.diagnose.select import score_fixed
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    effect, accepted = next((e, a) for e, a in outside_effects() if e.name == injected[0])
    builtin = builtin_catalogue()
    truth_cat = builtin if effect.name in builtin.names else builtin.with_effect(effect)
    if effect.name in cat.names:  # a catalogue effect: diagnose may not use it for this trial
        cat = cat.without(effect.name)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trial.mcap"
        rig = simulate(RigConfig(out=path, preset=PRESET, experiment=experiment, duration=duration, seed=seed,
                                 overrides=values, effects=effect.name, metadata_error=metadata_error,
                                 catalogue=truth_cat))
        log = read_log(path)
    d = diagnose_episodes(log.episodes, catalogue=cat, workers=workers, seed=seed, progress=progress)
    true_err = score_fixed(d.selection, rig.truth, rig.active_effects, catalogue=truth_cat)
    finding = outside_answer(d, accepted)
    trial = Trial("outside", tuple(injected), {k: float(v) for k, v in values.items()}, tuple(d.selected), False,
                  {}, d.baseline_error, d.final_error, true_err, time.perf_counter() - t0, {}, None,
                  {e: tuple(v) for e, v in d.selection.alternatives.items()}, finding=finding)
    share = trial.shrink_share
    correct = bool(finding) and np.isfinite(share) and share <= OUTSIDE_MAX_SHARE
    return replace(trial, correct=bool(correct))


def run_validate(config: ValidateConfig, *, progress=sys.stderr, stdout=None) -> ValidateResult:
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.progress import Progress
    from s2r_sysid.outputs import check_output_file, sidecar

    stdout = stdout if stdout is not None else sys.stdout
    if config.json:
        check_output_file(config.json, option="--json")
        check_output_file(sidecar(config.json), option="--json")
    if config.trials < 0 or (config.pairs or 0) < 0 or (config.clean or 0) < 0:
        raise S2RError("--trials, --pairs and --clean must be >= 0")
    if not (5.0 <= config.duration <= 3600.0):
        raise S2RError(f"--duration {config.duration:g}: must be in [5, 3600] s")
    cat = default_catalogue()
    effects = cat.resolve(config.effects)
    candidates = None
    if config.candidates is not None:
        candidates = tuple(cat.resolve(config.candidates))
        missing = [e for e in effects if e not in candidates]
        if missing:
            raise S2RError(f"candidates {config.candidates!r}: must hold every injected effect (--effects); "
                           f"missing {', '.join(missing)}")
    rng = np.random.default_rng(config.seed)
    pairs = 3 if config.pairs is None else config.pairs
    clean = config.trials + 1 if config.clean is None else config.clean
    slow = config.trials + 1 if config.slow is None else config.slow
    if slow < 0:
        raise S2RError(f"--slow {slow}: must be >= 0")
    if not (0.0 <= config.metadata_error <= 0.5):
        raise S2RError(f"--metadata-error {config.metadata_error:g}: must be a fraction in [0, 0.5]")
    independent = 2 * config.trials if config.independent is None else config.independent
    conflict = config.trials if config.conflict is None else config.conflict
    stribeck = config.trials if config.stribeck is None else config.stribeck
    trials_plan = plan(cat, effects, trials=config.trials, pairs=pairs, clean=clean, rng=rng, slow=slow,
                       outside=config.outside, independent=independent, conflict=conflict, stribeck=stribeck,
                       mass=config.mass)
    t0 = time.perf_counter()
    trials = []
    bar = Progress(total=len(trials_plan), desc="validate", unit="trial", stream=progress, enabled=config.progress)
    with bar:
        for i, (kind, injected, values) in enumerate(trials_plan):
            label = kind if kind in ("clean", "slow") else "+".join(injected)
            if kind == "outside":
                label = f"outside (not in the catalogue): {injected[0]}"
            if kind == "independent":
                label = f"independent (analytic-engine truth): {'+'.join(injected)}"
            if kind == "conflict":
                label = "conflict (a tip mass the notes leave out)"
            if kind == "stribeck":
                label = f"stribeck (dry friction with a Stribeck dip; candidates {STRIBECK_CANDIDATES})"
            if kind == "mass":
                label = "mass (a clean rig whose logs' cart mass is wrong)"
            if kind == "coulomb":
                label = f"coulomb (plain dry friction, the Stribeck trial's control; candidates {STRIBECK_CANDIDATES})"
            bar.write(f"validate: trial {i + 1}/{len(trials_plan)}: {label} "
                      f"{', '.join(f'{k}={v:.3g}' for k, v in values.items())}")
            duration = config.slow_duration if kind == "slow" else config.duration
            t_trial = time.perf_counter()
            try:
                trials.append(run_trial(kind, injected, values, seed=config.seed * 1000 + i, duration=duration,
                                        experiment=config.experiment, workers=config.workers, cat=cat,
                                        metadata_error=config.metadata_error,
                                        candidates=candidates if kind in ("single", "pair") else None))
            except S2RError as exc:  # a diagnosis that cannot answer is a wrong answer, not the end
                trials.append(Trial(kind, tuple(injected), {k: float(v) for k, v in values.items()}, (), False, {},
                                    float("nan"), float("nan"), float("nan"), time.perf_counter() - t_trial,
                                    error=str(exc)))
            t = trials[-1]
            what = f"failed: {t.error}" if t.error else f"selected {', '.join(t.selected) or 'none'}"
            if t.mujoco_ratio:
                what += f"; MuJoCo/analytic x {t.mujoco_ratio['x']:.2f}, theta {t.mujoco_ratio['theta']:.2f}"
            bar.write(f"validate:   {what} -> {'correct' if t.correct else 'WRONG'} ({t.seconds:.0f} s)")
            bar.update(1, correct=f"{sum(tr.correct for tr in trials)}/{len(trials)}")
    result = ValidateResult(tuple(trials), effects, time.perf_counter() - t0, config)
    stdout.write(result.table() + "\n")
    if config.json:
        write_json(config.json, result.to_json())
        write_config(sidecar(config.json), config, command="validate")
        stdout.write(f"wrote {config.json}\n")
    return result
