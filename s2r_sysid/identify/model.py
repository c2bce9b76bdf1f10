"""The model zoo of ``compare``: the models a builder would try, as plain parameter sets.

Every model is simulated with the analytic realisation (``s2r_sysid.identify.windows``
``predict``, scored through ``s2r_sysid.identify.score``), which the foundation's tests
prove consistent with the MJCF. A ``ModelSpec`` holds every canonical parameter (effects
it lacks are at their off value), the active effects and the gravity.

==================  =========================================================================
name                what
==================  =========================================================================
``gymnasium``       CartPole-v1 constants: cart 1.0 kg, pole 0.1 kg, pole 1.0 m (full length,
                    gymnasium's ``length`` 0.5 is half of it), 10 N at ``|u| = 1``, no
                    friction, g = 9.8 m/s^2: what the reference study trained on
``gymnasium_rig``   the same equations with the rig metadata's masses, length and force
                    (``mass_cart_kg``, ``mass_pole_kg``, ``pole_length_m``, ``force_max_n``),
                    g = 9.81; a missing key falls back to the CartPole-v1 constant
``nominal``         ``models/cartpole.xml`` as shipped (every catalogue effect whose value
                    differs from its off value is on)
``identified``      an ``identified.json`` (``s2r-fit/1``) or a ``FitResult``
==================  =========================================================================

Gymnasium integrates with explicit Euler at 0.02 s and a bang-bang force; here every model
takes the project's RK4 substeps under the logged (continuous) command, ``F = force_max u``.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

from s2r_sysid.effects import Catalogue, Effect, default_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.priors import METADATA_KEYS, combined_metadata_values
from s2r_sysid.logio.episode import Episode
from s2r_sysid.params import ParameterSet
from s2r_sysid.sim.analytic import GRAVITY
from s2r_sysid.sim.gym_baseline import GYMNASIUM_GRAVITY, GYMNASIUM_PARAMS

#: CartPole-v1 (gymnasium ``CartPoleEnv``) constants in canonical names and SI units: the
#: masses, length and force of ``sim.gym_baseline.GYMNASIUM_PARAMS`` (the one definition).
GYMNASIUM_VALUES: Mapping[str, float] = MappingProxyType(
    {n: float(GYMNASIUM_PARAMS[n]) for n in ("mass_cart", "mass_pole", "pole_length", "force_max")})
#: Rig metadata keys of ``gymnasium_rig``: contract key -> canonical parameter (the fit's table).
RIG_KEYS: Mapping[str, str] = MappingProxyType(dict(METADATA_KEYS))
#: The standard model names, in the order compare reports them.
MODEL_NAMES = ("gymnasium", "gymnasium_rig", "nominal", "identified")


@dataclass(frozen=True)
class ModelSpec:
    """One model to score: every canonical parameter value (SI units; effects it lacks at
    their off value), the active effect names, gravity (m/s^2) and a one-line note."""

    name: str
    values: Mapping[str, float]
    effects: tuple[str, ...] = ()
    gravity: float = GRAVITY
    note: str = ""
    catalogue: Catalogue = field(default_factory=default_catalogue, repr=False, compare=False)

    def __post_init__(self):
        if not self.name or not all(c.isalnum() or c in "_-." for c in self.name):
            raise S2RError(f"model name {self.name!r}: use letters, digits, '_', '-' or '.'")
        eff = self.catalogue.resolve(list(self.effects), what=f"model {self.name}")
        pset = self.catalogue.params(dict(self.values), source=f"model {self.name}").with_effects(eff)
        g = float(self.gravity)
        if not math.isfinite(g) or not (0.0 < g < 100.0):
            raise S2RError(f"model {self.name}: gravity = {self.gravity!r} m/s^2 is outside (0, 100)")
        object.__setattr__(self, "values", MappingProxyType(pset.to_dict()))
        object.__setattr__(self, "effects", eff)
        object.__setattr__(self, "gravity", g)

    @property
    def active(self) -> tuple[Effect, ...]:
        """The active effects as catalogue ``Effect`` objects (for the simulators)."""
        return self.catalogue.active(self.effects)

    def parameter_set(self) -> ParameterSet:
        return self.catalogue.params(dict(self.values))

    def to_json(self) -> dict:
        return {"name": self.name, "params": dict(self.values), "effects": list(self.effects),
                "gravity": self.gravity, "note": self.note}


def gymnasium_model(*, catalogue: Catalogue | None = None) -> ModelSpec:
    """CartPole-v1 constants, no effects, g = 9.8 m/s^2 (what the reference study trained on)."""
    return ModelSpec("gymnasium", dict(GYMNASIUM_VALUES), (), GYMNASIUM_GRAVITY,
                     "CartPole-v1 constants: cart 1 kg, pole 0.1 kg x 1 m, 10 N, g 9.8, no friction",
                     catalogue or default_catalogue())


def rig_metadata_values(episodes: Sequence[Episode]) -> tuple[dict[str, float], dict[str, str]]:
    """``gymnasium_rig`` keys found in the episodes' rig metadata: canonical values and the
    log each came from. Two logs that disagree raise a one-line error."""
    return combined_metadata_values(episodes)


def gymnasium_rig_model(episodes: Sequence[Episode], *, catalogue: Catalogue | None = None) -> ModelSpec:
    """The CartPole-v1 equations (no effects, g = 9.81) with the rig metadata's masses,
    length and force; missing keys take the CartPole-v1 constants (``note`` says which)."""
    meta, _ = rig_metadata_values(episodes)
    values = {**GYMNASIUM_VALUES, **meta}
    inv = {v: k for k, v in RIG_KEYS.items()}
    used = [inv[n] for n in GYMNASIUM_VALUES if n in meta]
    missing = [inv[n] for n in GYMNASIUM_VALUES if n not in meta]
    if not missing:
        note = "CartPole-v1 equations with the rig metadata's masses, length and force, g 9.81"
    elif not used:
        note = ("CartPole-v1 equations, g 9.81; the rig metadata has none of "
                f"{', '.join(missing)}: all CartPole-v1 constants")
    else:
        note = (f"CartPole-v1 equations, g 9.81, rig metadata {', '.join(used)}; "
                f"missing {', '.join(missing)}: CartPole-v1 constants")
    return ModelSpec("gymnasium_rig", values, (), GRAVITY, note, catalogue or default_catalogue())


def nominal_model(path: str | os.PathLike | None = None, *, catalogue: Catalogue | None = None) -> ModelSpec:
    """``models/cartpole.xml`` as shipped (or the MJCF at ``path``): every catalogue effect
    whose parameters differ from their off value is on; g = 9.81."""
    from s2r_sysid.sim.mujoco_model import default_model_path, load_params

    cat = catalogue or default_catalogue()
    pset = load_params(path, catalogue=cat)
    effects = tuple(e.name for e in cat.effects
                    if any(not math.isclose(pset[p.name], p.off_value, abs_tol=1e-15) for p in e.parameters))
    src = path if path is not None else default_model_path()
    name = os.path.basename(str(src))
    return ModelSpec("nominal", pset.to_dict(), effects, GRAVITY,
                     f"{name} as shipped, effects: {', '.join(effects) or 'none'}", cat)


def identified_model(fit, *, catalogue: Catalogue | None = None, name: str = "identified") -> ModelSpec:
    """An identified model from an ``identified.json`` path (``s2r-fit/1``) or a ``FitResult``."""
    from s2r_sysid.identify.result import FitResult, FitStatus, check_effects, read_fit

    cat = catalogue or default_catalogue()
    if isinstance(fit, FitResult):
        result, src = fit, "fit result"
        check_effects(result.effects, cat, source=src)
    else:
        result, src = read_fit(fit, catalogue=cat), os.path.basename(str(fit))
    for e in result.effects:
        lost = [n for n in cat.effect(e).parameter_names if n not in result.values]
        if lost:
            raise S2RError(f"{src}: field 'params.{lost[0]}' is missing, but effect {e} is in 'effects'")
    if result.status in (FitStatus.FAILED, FitStatus.MAX_ITERATIONS):
        print(f"s2r-sysid: warning: {src}: status {result.status.value!r}: the fit did not converge; "
              f"model {name!r} is scored anyway, but its parameters may be far from the rig's", file=sys.stderr)
    pset = result.parameter_set(cat)
    return ModelSpec(name, pset.to_dict(), tuple(result.effects), GRAVITY,
                     f"{src} ({result.status.value}), effects: {', '.join(result.effects) or 'none'}", cat)


def standard_models(episodes: Sequence[Episode], *, params=None,
                    catalogue: Catalogue | None = None) -> tuple[ModelSpec, ...]:
    """``gymnasium``, ``gymnasium_rig``, ``nominal`` and, given ``params`` (a path or a
    ``FitResult``), ``identified``."""
    cat = catalogue or default_catalogue()
    out = [gymnasium_model(catalogue=cat), gymnasium_rig_model(episodes, catalogue=cat),
           nominal_model(catalogue=cat)]
    if params is not None:
        out.append(identified_model(params, catalogue=cat))
    return tuple(out)
