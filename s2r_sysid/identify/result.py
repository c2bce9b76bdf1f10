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
blocks of windows, see ``identify.identifiability``). A parameter fitted with a prior
(rig metadata or ``--prior``) carries ``prior: {mean, std, source}``.
"""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from s2r_sysid.effects.base import Catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.priors import Prior
from s2r_sysid.jsonio import finite, read_json
from s2r_sysid.params import ParameterSet

FORMAT = "s2r-fit/1"


class FitStatus(enum.Enum):
    CONVERGED = "converged"
    ACCEPTABLE = "acceptable"  # solver stopped at its looser tolerance
    MAX_ITERATIONS = "max_iterations"
    FAILED = "failed"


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
    mujoco_check: dict | None = field(default=None, compare=False)
    #: how the standard deviations were computed (``identifiability.STD_METHODS``)
    std_method: str = "white"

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
            "mujoco_check": self.mujoco_check,
            "std_method": self.std_method,
        }

    def write(self, path) -> Path:
        from s2r_sysid.outputs import write_text

        return write_text(path, json.dumps(finite(self.to_json()), indent=2) + "\n")


def _read_prior(path, name: str, doc) -> Prior | None:
    if doc is None:
        return None
    if not isinstance(doc, dict) or not all(isinstance(doc.get(k), (int, float)) for k in ("mean", "std")):
        raise S2RError(f"{path}: field 'params.{name}.prior' must be {{mean, std, source}}, got {doc!r}")
    return Prior(float(doc["mean"]), float(doc["std"]), str(doc.get("source", "")))


def read_fit(path) -> FitResult:
    """Load an ``identified.json`` (s2r-fit/1), with one-line errors naming the field."""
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
    effects = doc.get("effects", [])
    if not isinstance(effects, list) or not all(isinstance(e, str) for e in effects):
        raise S2RError(f"{p}: field 'effects' must be a list of effect names, got {effects!r}")
    metrics = doc.get("metrics") or {}

    def rmse(key):
        m = metrics.get(key)
        if not isinstance(m, dict):
            return None
        return Rmse(float(m.get("x") or math.nan), float(m.get("theta") or math.nan))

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
                     float(doc.get("window_s", 0.5)), doc.get("track_half_length"), doc.get("mujoco_check"),
                     str(doc.get("std_method", "white")))
