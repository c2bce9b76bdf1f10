"""Prior conflicts: where the data contradict what the user measured.

Rig metadata and ``--prior`` are measurements, so the fit treats them as Gaussian priors
(``identify.priors``). When the data pull a parameter far from its prior, the
contradiction is itself a finding: the rig is not what the notes say, or the model is
missing the effect that would reconcile the two. A **conflict** is a fitted parameter
whose posterior lies more than ``CONFLICT_SIGMAS`` prior standard deviations from the
prior mean::

    z = (posterior - prior.mean) / prior.std,   |z| > CONFLICT_SIGMAS

Each conflict carries a likely cause from ``CAUSES`` and, where an opt-in catalogue
effect would explain it, that effect and the parameter to hold at its measured value
while the effect is tried (``diagnose`` does this, held out like any candidate):

==============  ===================================================  ==================
parameter       likely cause                                         try
==============  ===================================================  ==================
pole_length     a non-uniform pole (tip mass, sensor or motor on     ``pole_inertia``
                the pole): its centre of mass and inertia are not    with
                those of a uniform rod of the measured length        ``pole_length``
                                                                     fixed
mass_cart       a wrong scale reading, or a load the notes leave     -
                out (motor, belt clamp, cable)
mass_pole       a wrong scale reading, or an extra load on the pole  -
force_max       a supply-voltage or driver-gain change since the     -
                force was measured
==============  ===================================================  ==================

``identified.json`` (``s2r-fit/1``) carries them as ``conflicts``: a list of
``{name, prior, prior_std, posterior, posterior_std, z, cause, try_effect, fix}``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from types import MappingProxyType
from typing import NamedTuple

from s2r_sysid.errors import S2RError

#: A posterior further than this many prior standard deviations from the prior mean is a conflict.
CONFLICT_SIGMAS = 4.0


class Cause(NamedTuple):
    """The likely cause of a conflict on one parameter, and the opt-in effect that would
    explain it (``None``: no catalogue effect does)."""

    text: str
    try_effect: str | None = None


CAUSES: Mapping[str, Cause] = MappingProxyType({
    "pole_length": Cause("a non-uniform pole (a tip mass, or a sensor or motor on the pole): its centre of mass "
                         "and inertia are not those of a uniform rod of the measured length", "pole_inertia"),
    "mass_cart": Cause("a wrong scale reading, or a load the notes leave out (the motor, a belt clamp, a cable)"),
    "mass_pole": Cause("a wrong scale reading, or an extra load on the pole"),
    "force_max": Cause("a change of supply voltage or driver gain since the force was measured"),
})


class PriorConflict(NamedTuple):
    """A parameter whose fitted value contradicts its prior (SI units)."""

    name: str
    prior: float
    prior_std: float
    posterior: float
    posterior_std: float | None
    z: float
    cause: str
    try_effect: str | None

    @property
    def fix(self) -> str | None:
        """The ``--fix`` that holds the measured value while ``try_effect`` is tried."""
        return f"{self.name}={self.prior:.6g}" if self.try_effect else None

    def describe(self) -> str:
        sd = f" +- {self.posterior_std:.2g}" if self.posterior_std is not None else ""
        text = (f"prior conflict: {self.name} fitted {self.posterior:.4g}{sd} against its prior "
                f"{self.prior:.4g} +- {self.prior_std:.2g} (z = {self.z:+.1f}); likely cause: {self.cause}")
        if self.try_effect:
            text += f"; try --effects all,{self.try_effect} --fix {self.fix}"
        return text

    def to_json(self) -> dict:
        return {"name": self.name, "prior": self.prior, "prior_std": self.prior_std, "posterior": self.posterior,
                "posterior_std": self.posterior_std, "z": self.z, "cause": self.cause,
                "try_effect": self.try_effect, "fix": self.fix}

    @classmethod
    def from_json(cls, doc, *, source="conflicts") -> PriorConflict:
        keys = ("name", "prior", "prior_std", "posterior", "z")
        if not isinstance(doc, dict) or not all(k in doc for k in keys):
            raise S2RError(f"{source}: field 'conflicts' entries must hold {', '.join(keys)}, got {doc!r}")
        try:
            return cls(str(doc["name"]), float(doc["prior"]), float(doc["prior_std"]), float(doc["posterior"]),
                       None if doc.get("posterior_std") is None else float(doc["posterior_std"]), float(doc["z"]),
                       str(doc.get("cause", "")), doc.get("try_effect"))
        except (TypeError, ValueError):
            raise S2RError(f"{source}: field 'conflicts' entry {doc!r} has a value that is not a number") from None


def prior_conflicts(params: Iterable, *, effects: Iterable[str] = (),
                    sigmas: float = CONFLICT_SIGMAS) -> tuple[PriorConflict, ...]:
    """The conflicts among fitted parameters (``ParamEstimate``s): each one fitted with a
    prior, identifiable, not fixed, whose value is more than ``sigmas`` prior standard
    deviations from the prior mean. Largest ``|z|`` first. An effect already among the
    fitted ``effects`` is not suggested again."""
    effects = set(effects)
    if not (isinstance(sigmas, (int, float)) and math.isfinite(sigmas) and sigmas > 0):
        raise ValueError(f"sigmas must be a positive number, got {sigmas!r}")
    out = []
    for p in params:
        pr = getattr(p, "prior", None)
        if pr is None or p.fixed or not p.identifiable or not pr.std > 0:
            continue
        z = (p.value - pr.mean) / pr.std
        if abs(z) > sigmas:
            cause = CAUSES.get(p.name, Cause("the measurement or the model is wrong for this parameter"))
            effect = cause.try_effect if cause.try_effect not in effects else None
            out.append(PriorConflict(p.name, pr.mean, pr.std, p.value, p.std, z, cause.text, effect))
    return tuple(sorted(out, key=lambda c: -abs(c.z)))
