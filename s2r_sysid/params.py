"""One typed parameter set for fitting, randomisation, comparison and saving.

A ``Parameter`` is a definition: canonical name, SI unit, nominal value, bounds, the effect
that owns it (``None`` for the rigid body), the value that switches that effect off. How
each is written into the MJCF through ``mujoco.MjSpec`` lives in the MuJoCo realisation
(``s2r_sysid.sim.mujoco_model``; a user effect's parameter brings its writer as
``mjcf``). The analytic model reads the same names (``s2r_sysid.sim.analytic``). A ``ParameterSet`` is an immutable mapping from
name to value, validated against those definitions.

Canonical names (contract; later issues, logs and ``s2r-fit/1`` use exactly these):

==================  =========  ======================================================
name                unit       meaning
==================  =========  ======================================================
``mass_cart``       kg         cart mass
``mass_pole``       kg         pole mass
``pole_length``     m          full length of a uniform rod pivoted at one end
                               (centre of mass at L/2, inertia m L^2/12 about it)
``force_max``       N          motor force at ``|u_eff| = 1``
``cart_viscous``    N s/m      cart friction force ``-cart_viscous * x_dot``
``cart_coulomb``    N          dry friction ``-cart_coulomb * sign(x_dot)``
``pivot_damping``   N m s/rad  pivot torque ``-pivot_damping * theta_dot``
``latency``         s          dead time from a logged command to the motor
``deadband``        1          ``u_eff = 0`` if ``|u| <= deadband``, else
                               ``sign(u) (|u| - deadband) / (1 - deadband)``
``motor_tau``       s          ``dF/dt = (force_max u_eff - F) / motor_tau``
``gyro_bias``       rad/s      ``theta_measured = theta + gyro_bias (t - episode start)``
``pole_com_ratio``  1          centre-of-mass distance from the pivot over the uniform
                               rod's ``L/2`` (effect ``pole_inertia``; off: 1)
``pole_gyration_    1          inertia about the centre of mass over the uniform rod's
ratio``                        ``mass_pole L^2/12`` (effect ``pole_inertia``; off: 1)
``theta_offset``    rad        ``theta_measured = theta + theta_offset`` (constant zero
                               offset of the angle sensor; off: 0)
``motor_asymmetry`` 1          force gain ``force_max (1 + motor_asymmetry sign(u))``:
                               ``u_eff -> u_eff (1 + motor_asymmetry sign(u_eff))``
``back_emf``        s/m        ``1 / v_max``, the no-load speed: the delivered force is
                               clipped to ``[-force_max (1 - a + back_emf x_dot),
                               force_max (1 + a - back_emf x_dot)]`` (``a`` =
                               ``motor_asymmetry`` if active, else 0; off: 0)
``angle_bow``       1          ``theta_measured = theta + angle_bow sin(theta)``: an angle
                               sensor exact upright and hanging, bowed between (a
                               potentiometer's taper or loaded divider; effect
                               ``angle_nonlinearity``; |angle_bow| < 1 keeps it
                               monotonic; off: 0)
``cart_static_     N          static friction above the Coulomb level: ``F_s =
excess``                       cart_coulomb + cart_static_excess`` (effect
                               ``stribeck``; >= 0, so ``F_s >= F_c``; off: 0)
``stribeck_        m/s        Stribeck velocity ``v_s``: the excess falls off as
velocity``                     ``exp(-(x_dot / v_s)^2)`` (effect ``stribeck``)
==================  =========  ======================================================

Each effect at its off value is exactly the model without it (``pole_inertia`` at ratios
1, 1 is the uniform rod bit for bit).

Conventions: x = 0 at track centre, positive where u > 0 pushes the cart; theta = 0
upright, positive when the pole's tip leans toward +x, +-pi hanging.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from s2r_sysid.errors import S2RError

#: Name of the MJCF custom text element holding every value at full precision (JSON).
PARAMS_TEXT = "s2r_params"

#: Writes one parameter into a spec: ``writer(spec, value, params)``. ``params`` is the
#: whole set, for writers that need another value (the pole inertia needs mass and length).
SpecWriter = Callable[[Any, float, "ParameterSet"], None]


@dataclass(frozen=True)
class Parameter:
    """Definition of one physical or effect parameter (SI units)."""

    name: str
    unit: str
    nominal: float
    lower: float
    upper: float
    description: str
    #: Owning effect in the catalogue, or ``None`` for the always-on rigid body.
    effect: str | None = None
    #: Value that makes the owning effect vanish (used when the effect is switched off);
    #: ``None`` for rigid-body parameters, which are always on.
    off_value: float | None = None
    #: Typical magnitude, used to scale the unknown to order 1 when fitting.
    scale: float = 1.0
    #: How the value enters the MJCF through ``mujoco.MjSpec``, for a parameter defined
    #: outside the package (a user effect's); the built-in parameters' writers live in
    #: ``s2r_sysid.sim.mujoco_model`` (``mjcf_writer``). ``None`` and no built-in writer: not
    #: in MJCF, applied by the simulator, e.g. a command or sensor transform.
    mjcf: SpecWriter | None = field(default=None, repr=False, compare=False)
    #: What the lower bound means, appended to the error for a value below it (e.g. that
    #: a static-friction excess below 0 puts ``F_s`` under ``F_c``).
    below_note: str = field(default="", compare=False)

    def __post_init__(self):
        if not self.name.isidentifier():
            raise S2RError(f"parameter name {self.name!r} must be a Python identifier")
        if not (self.lower <= self.nominal <= self.upper):
            raise S2RError(
                f"parameter {self.name}: nominal {self.nominal:g} outside its bounds "
                f"[{self.lower:g}, {self.upper:g}] {self.unit}"
            )
        if self.effect is not None and self.off_value is None:
            raise S2RError(f"parameter {self.name}: an effect parameter needs an off value")
        if self.off_value is not None and not (self.lower <= self.off_value <= self.upper):
            raise S2RError(
                f"parameter {self.name}: off value {self.off_value:g} outside its bounds "
                f"[{self.lower:g}, {self.upper:g}] {self.unit}"
            )

    def check(self, value: float, *, source: str = "") -> float:
        """Return ``value`` as float, or raise a one-line error naming it and the range."""
        where = f"{source}: " if source else ""
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise S2RError(f"{where}parameter {self.name} = {value!r} is not a number") from None
        if not math.isfinite(v) or not (self.lower <= v <= self.upper):
            note = f": {self.below_note}" if self.below_note and v < self.lower else ""
            raise S2RError(
                f"{where}parameter {self.name} = {v:g} is outside its bounds "
                f"[{self.lower:g}, {self.upper:g}] {self.unit}{note}"
            )
        return v


RIGID_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("mass_cart", "kg", 0.5, 0.01, 20.0, "cart mass", scale=0.5),
    Parameter("mass_pole", "kg", 0.1, 0.005, 5.0, "pole mass", scale=0.1),
    Parameter(
        "pole_length", "m", 0.5, 0.05, 3.0,
        "full length of the uniform pole (com at L/2, inertia m L^2/12)",
        scale=0.5,
    ),
    Parameter("force_max", "N", 5.0, 0.05, 500.0, "motor force at |u_eff| = 1", scale=5.0),
)

EFFECT_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("cart_viscous", "N s/m", 0.5, 0.0, 200.0, "viscous cart friction", effect="cart_viscous", off_value=0.0,
              scale=1.0),
    Parameter("cart_coulomb", "N", 0.2, 0.0, 50.0, "dry cart friction", effect="cart_coulomb", off_value=0.0,
              scale=0.5),
    Parameter("pivot_damping", "N m s/rad", 0.001, 0.0, 1.0, "viscous pivot friction",
              effect="pivot_damping", off_value=0.0, scale=0.005),
    Parameter("latency", "s", 0.02, 0.0, 1.0, "dead time from logged command to motor",
              effect="latency", off_value=0.0, scale=0.05),
    Parameter("deadband", "1", 0.05, 0.0, 0.5, "motor-driver deadband on |u|", effect="deadband", off_value=0.0,
              scale=0.05),
    Parameter("motor_tau", "s", 0.03, 0.0, 0.5, "first-order motor time constant",
              effect="motor_lag", off_value=0.0, scale=0.05),
    Parameter("gyro_bias", "rad/s", 0.0, -0.5, 0.5, "integrated-gyro angle drift rate",
              effect="gyro_bias", off_value=0.0, scale=0.01),
    Parameter("pole_com_ratio", "1", 1.0, 0.1, 2.0,
              "pole centre-of-mass distance from the pivot over the uniform rod's L/2",
              effect="pole_inertia", off_value=1.0, scale=0.2),
    Parameter("pole_gyration_ratio", "1", 1.0, 0.0, 12.0,
              "pole inertia about its centre of mass over the uniform rod's m L^2/12",
              effect="pole_inertia", off_value=1.0, scale=0.5),
    Parameter("theta_offset", "rad", 0.0, -0.3, 0.3, "constant zero offset of the angle sensor",
              effect="theta_offset", off_value=0.0, scale=0.01),
    Parameter("motor_asymmetry", "1", 0.0, -0.5, 0.5,
              "relative force-gain difference of the two directions: gain force_max (1 + a sign u)",
              effect="motor_asymmetry", off_value=0.0, scale=0.05),
    Parameter("back_emf", "s/m", 0.0, 0.0, 20.0,
              "1/v_max: motor force falls by force_max back_emf per m/s of cart speed, at the drive's limit",
              effect="back_emf", off_value=0.0, scale=0.5),
    Parameter("angle_bow", "1", 0.0, -0.5, 0.5,
              "bow of the angle sensor: theta_measured = theta + angle_bow sin(theta), exact upright and hanging",
              effect="angle_nonlinearity", off_value=0.0, scale=0.05),
    Parameter("cart_static_excess", "N", 0.0, 0.0, 50.0,
              "static friction above the Coulomb level: F_s = cart_coulomb + cart_static_excess",
              effect="stribeck", off_value=0.0, scale=0.2,
              below_note="static friction F_s = cart_coulomb + cart_static_excess cannot be below the "
                         "Coulomb level cart_coulomb: give the excess F_s - F_c >= 0"),
    Parameter("stribeck_velocity", "m/s", 0.05, 0.005, 1.0,
              "Stribeck velocity: the static excess falls off as exp(-(x_dot / stribeck_velocity)^2)",
              effect="stribeck", off_value=0.05, scale=0.05),
)

#: The canonical parameters, in their contract order.
CANONICAL_PARAMETERS: tuple[Parameter, ...] = RIGID_PARAMETERS + EFFECT_PARAMETERS
CANONICAL_NAMES: tuple[str, ...] = tuple(p.name for p in CANONICAL_PARAMETERS)


@dataclass(frozen=True, init=False)
class ParameterSet(Mapping):
    """An immutable, validated mapping ``name -> value`` (SI units).

    Build one with ``ParameterSet.nominal()``, ``ParameterSet.from_mapping(...)`` or
    ``params.replace(name=value, ...)``. Every value is checked against its bounds.
    """

    definitions: tuple[Parameter, ...]
    _values: Mapping[str, float]

    def __init__(self, definitions: Iterable[Parameter], values: Mapping[str, float] | None = None,
                 *, source: str = ""):
        defs = tuple(definitions)
        names = [d.name for d in defs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise S2RError(f"parameter defined twice: {', '.join(sorted(dup))}")
        given = dict(values or {})
        by_name = {d.name: d for d in defs}
        unknown = sorted(set(given) - set(by_name))
        if unknown:
            where = f"{source}: " if source else ""
            raise S2RError(f"{where}unknown parameter {unknown[0]!r}; known: {', '.join(names)}")
        vals = {d.name: d.check(given.get(d.name, d.nominal), source=source) for d in defs}
        object.__setattr__(self, "definitions", defs)
        object.__setattr__(self, "_values", MappingProxyType(vals))

    # Mapping protocol
    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise S2RError(
                f"unknown parameter {name!r}; known: {', '.join(self._values)}"
            ) from None

    def __contains__(self, name) -> bool:
        return name in self._values

    def get(self, name, default=None):
        return self._values.get(name, default)

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v:.6g}" for k, v in self._values.items())
        return f"ParameterSet({inner})"

    def __hash__(self) -> int:
        return hash(tuple(self._values.items()))

    def __eq__(self, other) -> bool:
        if isinstance(other, ParameterSet):
            return dict(self._values) == dict(other._values)
        return NotImplemented

    @classmethod
    def nominal(cls, definitions: Iterable[Parameter] = CANONICAL_PARAMETERS) -> ParameterSet:
        """Every parameter at its nominal value."""
        return cls(definitions)

    @classmethod
    def from_mapping(cls, values: Mapping[str, float], *,
                     definitions: Iterable[Parameter] = CANONICAL_PARAMETERS,
                     source: str = "") -> ParameterSet:
        """Values given by name; missing ones take their nominal value."""
        return cls(definitions, values, source=source)

    def definition(self, name: str) -> Parameter:
        for d in self.definitions:
            if d.name == name:
                return d
        raise S2RError(f"unknown parameter {name!r}; known: {', '.join(self._values)}")

    def replace(self, values: Mapping[str, float] | None = None, /, *, source: str = "",
                **kwargs: float) -> ParameterSet:
        """A copy with some values changed (validated)."""
        new = dict(self._values)
        given = dict(values or {})
        given.update(kwargs)
        for k in given:
            self.definition(k)  # raises on unknown
        new.update(given)
        return ParameterSet(self.definitions, new, source=source)

    def with_effects(self, active: Iterable[str]) -> ParameterSet:
        """A copy where parameters of effects not in ``active`` take their off value."""
        on = set(active)
        return self.replace({d.name: d.off_value for d in self.definitions
                             if d.effect is not None and d.effect not in on})

    def to_dict(self) -> dict[str, float]:
        return dict(self._values)

    def __reduce__(self):
        """Pickle as definitions + plain values (worker processes, deep copies)."""
        return (ParameterSet, (self.definitions, dict(self._values)))


def parse_pairs(items: Iterable[str] | None, *, what: str) -> dict[str, str]:
    """``KEY=VALUE`` strings (comma-separated allowed) as a dict of strings."""
    out: dict[str, str] = {}
    for item in items or ():
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            if "=" not in part:
                raise S2RError(f"{what} {part!r}: expected KEY=VALUE")
            k, v = part.split("=", 1)
            k = k.strip()
            if not k:
                raise S2RError(f"{what} {part!r}: empty key")
            if k in out:
                raise S2RError(f"{what} {k} given twice ({k}={out[k]}, then {k}={v.strip()}): give it once")
            out[k] = v.strip()
    return out


def parse_floats(text: str, *, what: str, unit: str = "numbers", example: str = "0.1,0.5") -> tuple[float, ...]:
    """Comma-separated numbers (at least one), with a one-line error naming ``what``."""
    try:
        out = tuple(float(v) for v in str(text).split(",") if v.strip())
    except ValueError:
        raise S2RError(f"{what} {text!r}: expected comma-separated {unit}, e.g. {example}") from None
    if not out:
        raise S2RError(f"{what} {text!r}: give at least one value")
    return out


def parse_assignments(items: Iterable[str], *, what: str = "--set") -> dict[str, float]:
    """Parse ``NAME=VALUE`` strings (comma-separated allowed) into a dict of floats."""
    out: dict[str, float] = {}
    for k, v in parse_pairs(items, what=what).items():
        try:
            out[k] = float(v)
        except ValueError:
            raise S2RError(f"{what} {k}={v!r}: value is not a number") from None
    return out
