"""Fit results: frozen dataclasses with a status enum, and the ``s2r-fit/1`` JSON format.

``identified.json`` (required keys; more may follow, never renamed)::

    {"format": "s2r-fit/1",
     "params": {NAME: {"value": float, "std": float|null, "identifiable": bool,
                       "fixed": bool, "at_bound": bool, ...}},
     "effects": [NAME, ...],
     "metrics": {"train_rmse": {"x": m, "theta": rad}, "heldout_rmse": {...} | null},
     "logs": [paths], "solver": str, "seconds": float}

Extensions: every parameter also carries ``unit``, ``lower``, ``upper``, ``source`` and
``note``; the document carries ``status``, ``iterations``, ``ratios`` (the combinations
the data determine even when the mass/force scale is unknown), ``notes``,
``window_s``, ``heldout_logs``, ``mujoco_check``, ``track_half_length`` and
``std_method`` (``white``: white residuals; ``cluster``: the cluster-robust sandwich over
blocks of windows, see ``identify.identifiability``) and ``noise: {"x": m, "theta": rad}``,
the fit's residual scale per channel (the sigma the residuals were weighted with: the
measurements' scatter about a local cubic, or, after a robust stage, the robust scale of
the least-squares residuals); the Kalman estimator takes its measurement noise from it.
Files without ``noise`` (older fits) read as ``noise = None``. A parameter fitted with a prior
(rig metadata or ``--prior``) carries ``prior: {mean, std, source}``; the document's
``conflicts`` lists those whose fitted value contradicts the prior (``identify.conflicts``).
"""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from s2r_sysid.effects.base import Catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.conflicts import PriorConflict
from s2r_sysid.identify.priors import Prior
from s2r_sysid.jsonio import finite, read_json
from s2r_sysid.params import RIGID_PARAMETERS, ParameterSet

FORMAT = "s2r-fit/1"


class FitStatus(enum.Enum):
    """How the solver ended, from its own status code (``solver_status``), never from
    its message text."""

    CONVERGED = "converged"
    ACCEPTABLE = "acceptable"  # solver stopped at its looser tolerance
    MAX_ITERATIONS = "max_iterations"
    FAILED = "failed"


#: IPOPT ``return_status`` names (CasADi's ``solver.stats()``); ``mujoco.minimize``'s
#: terminations are named in the same vocabulary (``mujoco_fit``), and
#: ``Objective_Stalled`` / ``Nothing_To_Fit`` are this package's own stops.
_RETURN_STATUS = {
    "Solve_Succeeded": FitStatus.CONVERGED,
    "Objective_Stalled": FitStatus.CONVERGED,
    "Nothing_To_Fit": FitStatus.CONVERGED,
    "Insufficient_Reduction": FitStatus.CONVERGED,
    "Solved_To_Acceptable_Level": FitStatus.ACCEPTABLE,
    "Feasible_Point_Found": FitStatus.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": FitStatus.MAX_ITERATIONS,
    "Maximum_CpuTime_Exceeded": FitStatus.MAX_ITERATIONS,
    "Maximum_WallTime_Exceeded": FitStatus.MAX_ITERATIONS,
}


def solver_status(return_status: str, *, success: bool = False) -> FitStatus:
    """``FitStatus`` of an IPOPT-style ``return_status`` (any other name: failed, unless
    the solver reports ``success``)."""
    st = _RETURN_STATUS.get(str(return_status), FitStatus.FAILED)
    return FitStatus.CONVERGED if st is FitStatus.FAILED and success else st


def scipy_status(status: int) -> FitStatus:
    """``FitStatus`` of ``scipy.optimize.least_squares``'s ``status``: 1-4 a
    tolerance was met, 0 the evaluation budget ran out, -1 improper input."""
    return FitStatus.CONVERGED if status > 0 else (FitStatus.MAX_ITERATIONS if status == 0 else FitStatus.FAILED)


@dataclass(frozen=True)
class ParamEstimate:
    """One parameter of a fit (SI units). ``std`` is ``None`` when not determined."""

    name: str
    unit: str
    value: float
    std: float | None
    identifiable: bool
    fixed: bool
    at_bound: bool
    lower: float
    upper: float
    source: str  # "fit", "fit with prior (...)", "fixed (--fix)", "effect off"
    note: str = ""
    #: The Gaussian prior the fit used (rig metadata or --prior), if any.
    prior: Prior | None = None

    def to_json(self) -> dict:
        return {"value": self.value, "std": self.std, "identifiable": self.identifiable,
                "fixed": self.fixed, "at_bound": self.at_bound, "unit": self.unit,
                "lower": self.lower, "upper": self.upper, "source": self.source, "note": self.note,
                "prior": self.prior.to_json() if self.prior is not None else None}


@dataclass(frozen=True)
class RatioEstimate:
    """A combination the data determine (e.g. force_max / total mass)."""

    name: str
    unit: str
    value: float
    std: float | None

    def to_json(self) -> dict:
        return {"value": self.value, "std": self.std, "unit": self.unit}


@dataclass(frozen=True)
class Rmse:
    """Root-mean-square open-loop error over windows: x m, theta rad."""

    x: float
    theta: float

    def to_json(self) -> dict:
        return {"x": self.x, "theta": self.theta}


@dataclass(frozen=True)
class MujocoCheck:
    """The MuJoCo-side confirmation of a fit (``identify.mujoco_check``): open-loop RMSE
    of the identified MJCF and of the analytic model over the checked windows."""

    windows: int
    timestep_s: float
    rmse_mujoco_vs_data: Rmse
    rmse_analytic_vs_data: Rmse
    rmse_mujoco_vs_analytic: Rmse

    def to_json(self) -> dict:
        return {"windows": self.windows, "timestep_s": self.timestep_s,
                "rmse_mujoco_vs_data": self.rmse_mujoco_vs_data.to_json(),
                "rmse_analytic_vs_data": self.rmse_analytic_vs_data.to_json(),
                "rmse_mujoco_vs_analytic": self.rmse_mujoco_vs_analytic.to_json()}

    @classmethod
    def from_json(cls, doc, *, source="mujoco_check") -> MujocoCheck:
        def rmse(key):
            m = doc.get(key)
            if not isinstance(m, dict) or not all(isinstance(m.get(c), (int, float)) or m.get(c) is None
                                                  for c in ("x", "theta")):
                raise S2RError(f"{source}: field 'mujoco_check.{key}' must be {{x, theta}}, got {m!r}")
            return Rmse(*(math.nan if m.get(c) is None else float(m[c]) for c in ("x", "theta")))

        if not isinstance(doc, dict):
            raise S2RError(f"{source}: field 'mujoco_check' must be an object, got {doc!r}")
        return cls(int(doc.get("windows", 0)), float(doc.get("timestep_s", math.nan)), rmse("rmse_mujoco_vs_data"),
                   rmse("rmse_analytic_vs_data"), rmse("rmse_mujoco_vs_analytic"))


@dataclass(frozen=True)
class FitResult:
    status: FitStatus
    params: tuple[ParamEstimate, ...]
    effects: tuple[str, ...]
    train_rmse: Rmse
    heldout_rmse: Rmse | None
    logs: tuple[str, ...]
    solver: str
    seconds: float
    iterations: int
    ratios: tuple[RatioEstimate, ...] = ()
    notes: tuple[str, ...] = ()
    heldout_logs: tuple[str, ...] = ()
    window_s: float = 0.5
    track_half_length: float | None = None
    mujoco_check: MujocoCheck | None = field(default=None, compare=False)
    #: how the standard deviations were computed (``identifiability.STD_METHODS``)
    std_method: str = "white"
    #: fitted parameters that contradict their priors (``identify.conflicts``)
    conflicts: tuple[PriorConflict, ...] = ()
    #: the residual scale per channel ``(x m, theta rad)``, or ``None`` (not recorded)
    noise: tuple[float, float] | None = None

    def param(self, name: str) -> ParamEstimate:
        for p in self.params:
            if p.name == name:
                return p
        raise S2RError(f"fit result has no parameter {name!r}")

    @property
    def values(self) -> dict[str, float]:
        return {p.name: p.value for p in self.params}

    def parameter_set(self, catalogue: Catalogue) -> ParameterSet:
        """The identified values as a ParameterSet (effects not fitted are off)."""
        known = {p.name for p in catalogue.parameters}
        return catalogue.params({k: v for k, v in self.values.items() if k in known}).with_effects(self.effects)

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "status": self.status.value,
            "params": {p.name: p.to_json() for p in self.params},
            "effects": list(self.effects),
            "metrics": {"train_rmse": self.train_rmse.to_json(),
                        "heldout_rmse": self.heldout_rmse.to_json() if self.heldout_rmse else None},
            "logs": list(self.logs),
            "heldout_logs": list(self.heldout_logs),
            "solver": self.solver,
            "seconds": self.seconds,
            "iterations": self.iterations,
            "ratios": {r.name: r.to_json() for r in self.ratios},
            "notes": list(self.notes),
            "window_s": self.window_s,
            "track_half_length": self.track_half_length,
            "mujoco_check": self.mujoco_check.to_json() if self.mujoco_check is not None else None,
            "std_method": self.std_method,
            "conflicts": [c.to_json() for c in self.conflicts],
            "noise": None if self.noise is None else {"x": float(self.noise[0]), "theta": float(self.noise[1])},
        }

    def write(self, path) -> Path:
        from s2r_sysid.outputs import write_text

        return write_text(path, json.dumps(finite(self.to_json()), indent=2) + "\n")


#: A train RMSE of theta beyond this (rad, a full turn) is absurd for any model.
THETA_RMSE_ABSURD = 2 * math.pi


def implausible_fit(params, train_rmse: Rmse, *, x_range: float, theta_range: float,
                    track_length: float | None = None) -> str | None:
    """Why a fit is a failure whatever the solver says, or ``None``. Either

    * the open-loop train RMSE is absurd on its own: not finite, x's larger than the
      track's length ``track_length`` (2 track_half_length_m; the cart cannot be further
      off than its track is long), or theta's larger than ``THETA_RMSE_ABSURD``; or
    * a free parameter ends at one of its bounds *and* the RMSE of x or theta is larger
      than that channel's own range in the training data (``x_range``, ``theta_range``:
      max - min; no better than any constant inside the range).

    Such fits explain data the model cannot describe, mostly because of wrong units or
    signs (``logio.checks``)."""
    at_bound = [p.name for p in params if p.at_bound and not p.fixed and p.source != "effect off"]
    absurd, beyond = [], []
    for name, rmse, spread, unit in (("x", train_rmse.x, x_range, "m"), ("theta", train_rmse.theta, theta_range, "rad")):
        limit = track_length if name == "x" else THETA_RMSE_ABSURD
        what = "the track's length" if name == "x" else "a full turn"
        if not math.isfinite(rmse):
            absurd.append(f"train RMSE of {name} is not finite")
        elif limit is not None and rmse > limit:
            absurd.append(f"train RMSE of {name} {rmse:.4g} {unit} is larger than {what} ({limit:.4g} {unit})")
        elif math.isfinite(spread) and rmse > spread:
            beyond.append(f"train RMSE of {name} {rmse:.4g} {unit} is larger than the data's own range "
                          f"{spread:.4g} {unit}")
    bounds = (f"{', '.join(at_bound)} at {'its bound' if len(at_bound) == 1 else 'their bounds'}"
              if at_bound else "")
    if absurd:
        return ", ".join(absurd + beyond) + (f" ({bounds})" if bounds else "")
    if beyond and at_bound:
        return f"{', '.join(beyond)}, with {bounds}"
    return None


def _read_prior(path, name: str, doc) -> Prior | None:
    if doc is None:
        return None
    if not isinstance(doc, dict) or not all(isinstance(doc.get(k), (int, float)) for k in ("mean", "std")):
        raise S2RError(f"{path}: field 'params.{name}.prior' must be {{mean, std, source}}, got {doc!r}")
    return Prior(float(doc["mean"]), float(doc["std"]), str(doc.get("source", "")))


def check_effects(effects, catalogue: Catalogue, *, source) -> None:
    """A one-line error naming ``source`` (the file), field ``effects`` and the first effect
    name that ``catalogue`` does not know (it would otherwise be dropped without a word: a
    model, controller or policy built without it)."""
    import difflib

    for name in effects:
        if name not in catalogue.names:
            near = difflib.get_close_matches(name, catalogue.names, n=1)
            hint = f"did you mean {near[0]!r}?" if near else f"known: {', '.join(catalogue.names)}"
            raise S2RError(f"{source}: field 'effects' names an unknown effect {name!r}; {hint}")


def read_fit(path, *, catalogue: Catalogue | None = None) -> FitResult:
    """Load an ``identified.json`` (s2r-fit/1), with one-line errors naming the field; an
    effect that ``catalogue`` (default: ``effects.default_catalogue()``, plug-ins included)
    does not know is one of them (``check_effects``)."""
    p = Path(path)
    doc = read_json(p, what="fit result")
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise S2RError(f"{p}: field 'format' is {got!r}, expected {FORMAT!r}")
    params = doc.get("params")
    if not isinstance(params, dict) or not params:
        raise S2RError(f"{p}: field 'params' must be a non-empty object")
    ests = []
    for name, v in params.items():
        if not isinstance(v, dict) or not isinstance(v.get("value"), (int, float)):
            raise S2RError(f"{p}: field 'params.{name}.value' must be a number, got {v!r}")
        ests.append(ParamEstimate(
            name, str(v.get("unit", "")), float(v["value"]),
            None if v.get("std") is None else float(v["std"]), bool(v.get("identifiable", True)),
            bool(v.get("fixed", False)), bool(v.get("at_bound", False)),
            float(v.get("lower", -math.inf)), float(v.get("upper", math.inf)),
            str(v.get("source", "fit")), str(v.get("note", "")), _read_prior(p, name, v.get("prior")),
        ))
    missing = [d.name for d in RIGID_PARAMETERS if d.name not in params]
    if missing:
        raise S2RError(f"{p}: field 'params.{missing[0]}' is missing: a fit result holds every rigid-body "
                       f"parameter ({', '.join(d.name for d in RIGID_PARAMETERS)}); a nominal value would be "
                       "used silently")
    if "effects" not in doc:
        raise S2RError(f"{p}: field 'effects' is missing: the list of the fitted effects ([] for none)")
    effects = doc.get("effects")
    if not isinstance(effects, list) or not all(isinstance(e, str) for e in effects):
        raise S2RError(f"{p}: field 'effects' must be a list of effect names, got {effects!r}")
    if catalogue is None:
        from s2r_sysid.effects import default_catalogue

        catalogue = default_catalogue()
    check_effects(effects, catalogue, source=p)
    metrics = doc.get("metrics") or {}

    def rmse(key):
        m = metrics.get(key)
        if not isinstance(m, dict):
            return None
        return Rmse(*(math.nan if m.get(c) is None else float(m[c]) for c in ("x", "theta")))

    status = doc.get("status", FitStatus.CONVERGED.value)
    try:
        st = FitStatus(status)
    except ValueError:
        raise S2RError(f"{p}: field 'status' is {status!r}, expected one of "
                       f"{', '.join(s.value for s in FitStatus)}") from None
    ratios = tuple(RatioEstimate(k, str(v.get("unit", "")), float(v["value"]),
                                 None if v.get("std") is None else float(v["std"]))
                   for k, v in (doc.get("ratios") or {}).items())
    return FitResult(st, tuple(ests), tuple(effects), rmse("train_rmse") or Rmse(math.nan, math.nan),
                     rmse("heldout_rmse"), tuple(doc.get("logs", [])), str(doc.get("solver", "")),
                     float(doc.get("seconds", 0.0)), int(doc.get("iterations", 0)), ratios,
                     tuple(doc.get("notes", [])), tuple(doc.get("heldout_logs", [])),
                     float(doc.get("window_s", 0.5)), doc.get("track_half_length"),
                     None if doc.get("mujoco_check") is None else MujocoCheck.from_json(doc["mujoco_check"], source=p),
                     str(doc.get("std_method", "white")), conflicts=_read_conflicts(p, doc.get("conflicts")),
                     noise=_read_noise(p, doc.get("noise")))


def _read_conflicts(path, doc) -> tuple[PriorConflict, ...]:
    if doc is None:
        return ()
    if not isinstance(doc, list):
        raise S2RError(f"{path}: field 'conflicts' must be a list, got {doc!r}")
    return tuple(PriorConflict.from_json(c, source=path) for c in doc)


def _read_noise(path, doc) -> tuple[float, float] | None:
    if doc is None:
        return None
    out = []
    for c in ("x", "theta"):
        v = doc.get(c) if isinstance(doc, dict) else None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise S2RError(f"{path}: field 'noise.{c}' must be a finite number >= 0 "
                           f"({'m' if c == 'x' else 'rad'}), got {v!r}")
        out.append(float(v))
    return out[0], out[1]
