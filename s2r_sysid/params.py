"""One typed parameter set for fitting, randomisation, comparison and saving.

A ``Parameter`` is a definition: canonical name, SI unit, nominal value, bounds, the effect
that owns it (``None`` for the rigid body), the value that switches that effect off, and
how it is written into the MJCF through ``mujoco.MjSpec``. The analytic model reads the
same names (``s2r_sysid.sim.analytic``). A ``ParameterSet`` is an immutable mapping from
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
==================  =========  ======================================================

Each effect at its off value is exactly the model without it (``pole_inertia`` at ratios
1, 1 is the uniform rod bit for bit).

Conventions: x = 0 at track centre, positive where u > 0 pushes the cart; theta = 0
upright, positive when the pole's tip leans toward +x, +-pi hanging.
"""

from __future__ import annotations

import json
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
    #: How the value enters the MJCF through ``mujoco.MjSpec`` (``None``: not in MJCF,
    #: applied by the simulator, e.g. a command or sensor transform).
    mjcf: SpecWriter | None = field(default=None, repr=False, compare=False)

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
            raise S2RError(
                f"{where}parameter {self.name} = {v:g} is outside its bounds "
                f"[{self.lower:g}, {self.upper:g}] {self.unit}"
            )
        return v


# --- MjSpec writers ---------------------------------------------------------------


def _set_numeric(spec, name: str, value: float) -> None:
    """Store ``value`` as custom numeric ``s2r_<name>`` (added if missing)."""
    key = f"s2r_{name}"
    num = spec.numeric(key)
    if num is None:
        num = spec.add_numeric()
        num.name = key
        num.size = 1
    num.data = [float(value)]


def _element(getter, name: str, kind: str):
    el = getter(name)
    if el is None:
        raise S2RError(f"MJCF model has no {kind} named {name!r}, needed to write parameters")
    return el


def _write_cart_mass(spec, value, params):
    _element(spec.body, "cart", "body").mass = value


def _pole_ratios(params) -> tuple[float, float]:
    """``(pole_com_ratio, pole_gyration_ratio)`` of ``params`` (1, 1 if absent: the
    uniform rod)."""
    return float(params.get("pole_com_ratio", 1.0)), float(params.get("pole_gyration_ratio", 1.0))


def _write_pole(spec, value, params):
    """Pole body's ``inertial``: mass m; centre of mass at ``pole_com_ratio L/2``; inertia
    ``pole_gyration_ratio m L^2/12`` about it (kg m^2); both ratios 1 (or absent): the
    uniform rod of length L. The rod geom and the tip site keep the full length L."""
    m, length = params["mass_pole"], params["pole_length"]
    ratio_com, ratio_gyr = _pole_ratios(params)
    body = _element(spec.body, "pole", "body")
    body.mass = m
    body.ipos = [0.0, 0.0, length / 2 if ratio_com == 1.0 else ratio_com * length / 2]
    i_com = m * length**2 / 12.0
    if ratio_gyr != 1.0:
        i_com = max(1e-9, ratio_gyr * i_com)
    body.inertia = [i_com, i_com, max(1e-9, 1e-3 * m * length**2 / 12.0)]
    rod = spec.geom("pole_rod")
    if rod is not None:
        rod.fromto = [0, 0, 0, 0, 0, length]
    tip = spec.site("pole_tip")
    if tip is not None:
        tip.pos = [0, 0, length]


def _write_force_max(spec, value, params):
    _write_motor(spec, params)


def _write_motor(spec, params):
    """The motor's gain, its back-EMF envelope and the slider's viscous damping, written
    together (``force_max``, ``cart_viscous``, ``motor_asymmetry`` and ``back_emf`` share
    them; each of their writers writes all, so the order does not matter; a parameter
    missing from ``params`` counts as off).

    Spec. Gain ``force_max`` on the activation (the lagged, mapped command). With
    ``back_emf`` ``k`` > 0 the delivered force is ``clip(F, -force_max (1 - a + k v),
    force_max (1 + a - k v))``: MuJoCo clips the actuator's whole force ``gain act +
    bias`` to ``forcerange``, so ``biastype="affine"`` with ``biasprm[2] = force_max k``
    (``+force_max k v``), ``forcerange = [-force_max (1 - a), force_max (1 + a)]`` and
    ``force_max k`` more slider damping (``-force_max k v``) give that envelope. The extra
    damping is all on the slider's passive tendon, which MuJoCo applies explicitly like the
    bias (both at the step's start velocity ``v(t_k - h/2)``), so below the envelope the two
    cancel exactly at every step; only on the envelope does its velocity lag the analytic
    model's by half a step. (Split like ``cart_viscous``, the two parted by that half step
    at every step, and a bench log with back_emf 1.8 s/m was 7x worse in MuJoCo than in
    the analytic model.) Without back-EMF the file's bias and force limit are left as they
    are (the shipped model has neither)."""
    import mujoco

    fmax = float(params["force_max"])
    k = float(params.get("back_emf", 0.0))
    a = float(params.get("motor_asymmetry", 0.0))
    act = _element(spec.actuator, "motor", "actuator")
    gain = list(act.gainprm)
    gain[0] = fmax
    act.gainprm = gain
    if k > 0.0:
        bias = [0.0] * len(act.biasprm)
        bias[2] = fmax * k
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.biasprm = bias
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-fmax * (1.0 - a), fmax * (1.0 + a)]
    if spec.joint("slider") is not None and ("cart_viscous" in params or k > 0.0):
        _write_split_damping(spec, "slider", float(params.get("cart_viscous", 0.0)))
        if k > 0.0:
            tendon = _passive_tendon(spec, "slider")
            tendon.damping = [float(tendon.damping[0]) + fmax * k, 0.0, 0.0]


def _write_motor_param(spec, value, params):
    """``motor_asymmetry``/``back_emf``: see ``_write_motor``."""
    _write_motor(spec, params)


def _set_damping(joint, value):
    """Linear joint damping (MuJoCo 4 stores a damping polynomial; higher terms 0)."""
    joint.damping = [float(value), 0.0, 0.0]


#: Fixed tendons carrying the explicit half of each joint's viscous damping (see
#: ``_write_split_damping``): joint name -> tendon name.
DAMPER_TENDONS: Mapping[str, str] = MappingProxyType({"slider": "slider_passive", "hinge": "hinge_passive"})


def _write_split_damping(spec, joint_name: str, value: float) -> None:
    """Viscous damping ``value`` on ``joint_name``, half implicit and half explicit.

    Spec. MuJoCo's Euler step treats joint ``damping`` implicitly: the force uses the
    velocity at the step's end, ``v(t_k + h/2)`` in the leapfrog reading
    (``s2r_sysid.sim.mujoco_model.actuator_timing``), half a step late; tendon damping
    is explicit (start velocity ``v(t_k - h/2)``), half a step early. Half of ``value``
    on the joint and half on a fixed tendon of coefficient 1 on it (created if the
    model lacks it) give the trapezoidal ``value * v(t_k)`` to second order; all
    implicit, the 2 ms MJCF's x error on viscous logs was 1.3x the analytic model's."""
    joint = _element(spec.joint, joint_name, "joint")
    _set_damping(joint, 0.5 * value)
    _passive_tendon(spec, joint_name).damping = [0.5 * float(value), 0.0, 0.0]


def _passive_tendon(spec, joint_name: str):
    """The fixed tendon ``DAMPER_TENDONS[joint_name]`` (coefficient 1 on the joint),
    added to ``spec`` if it lacks it (models written before it existed)."""
    name = DAMPER_TENDONS[joint_name]
    tendon = spec.tendon(name)
    if tendon is None:
        tendon = spec.add_tendon()
        tendon.name = name
        tendon.wrap_joint(joint_name, 1.0)
    return tendon


def _write_cart_viscous(spec, value, params):
    """Viscous cart friction, with the back-EMF's share of the slider damping: see
    ``_write_motor``."""
    _write_motor(spec, params)


#: Dry friction in MuJoCo: ``(share of cart_coulomb, slope factor)`` of each clipped-linear
#: friction-loss piece (slider joint, then its passive tendon); ``sum share_i *
#: clip(factor_i * v / v_s, +-1)`` is the least-squares fit of ``tanh(v / v_s)`` over
#: ``|v| <= 5 v_s`` by two pieces (RMS 0.015 of the force; one piece: 0.044).
COULOMB_PIECES = ((0.53249486, 1.22271872), (0.46750514, 0.50559578))


def slider_inverse_mass(params) -> float:
    """``(M^-1)_xx`` (1/kg) of the cart-pole at the upright reference pose: MuJoCo's
    ``dof_invweight0`` of the slider for the pole of ``_write_pole``."""
    m, length = params["mass_pole"], params["pole_length"]
    ratio_com, ratio_gyr = _pole_ratios(params)
    if ratio_com == 1.0 and ratio_gyr == 1.0:
        pivot = m * length**2 / 3.0
        return pivot / ((params["mass_cart"] + m) * pivot - (m * length / 2.0) ** 2)
    com = ratio_com * length / 2.0
    pivot = m * com**2 + ratio_gyr * m * length**2 / 12.0
    return pivot / ((params["mass_cart"] + m) * pivot - (m * com) ** 2)


def _write_cart_coulomb(spec, value, params):
    """Dry friction ``cart_coulomb`` N: ``frictionloss`` on the slider and on its passive
    tendon, regularised like the analytic ``-cart_coulomb tanh(v / v_s)``.

    Spec. MuJoCo solves a friction-loss force as ``f = -(d a0 + B v) / (d A + (1 - d)
    A0)`` clipped to ``+-frictionloss`` (``a0``: the acceleration without it, other
    constraints included; ``A``, ``A0``: the slider's inverse mass now and at the
    reference pose, ``slider_inverse_mass``; ``d``: the impedance ``solimp[0:2]``;
    ``solref = (-1, -B)``, the direct form; the position term is 0 for friction loss).
    Piece ``i`` of ``COULOMB_PIECES`` takes ``share_i * cart_coulomb`` and the linear slope
    ``c_i = share_i * factor_i * cart_coulomb / v_s`` N s/m (``v_s =
    COULOMB_VELOCITY_SCALE``): with ``l = c_i A0``, ``k = l h / 2`` (``h`` the spec's
    timestep), ``d = k / (1 + k)`` and ``B = l / (1 + k)`` its unclipped force is the
    implicit midpoint ``-c_i v(t_k)`` with ``v(t_k) = v + h/2 (a0 + A f)``, where MuJoCo's
    ``qvel`` is ``v(t_k - h/2)`` (the leapfrog reading, ``mujoco_model.actuator_timing``);
    stable at any slope. MuJoCo's default (``solref`` 0.02 s, ``d`` 0.9) made the stiction
    range about 50 N s/m whatever the force and let 10% of the other forces through: 3x
    the analytic model's x error on dry-friction logs."""
    from s2r_sysid.effects.builtin import COULOMB_VELOCITY_SCALE

    inv_mass = slider_inverse_mass(params)
    h = float(spec.option.timestep)
    elements = (_element(spec.joint, "slider", "joint"), _passive_tendon(spec, "slider"))
    for el, (share, factor) in zip(elements, COULOMB_PIECES):
        el.frictionloss = share * float(value)
        lam = max(share * factor * float(value) / COULOMB_VELOCITY_SCALE * inv_mass, 1e-9)
        k = 0.5 * lam * h
        d = min(max(k / (1.0 + k), 1e-4), 0.9999)  # MuJoCo's impedance range
        el.solref_friction = [-1.0, -lam / (1.0 + k)]
        el.solimp_friction = [d, d, 0.001, 0.5, 2.0]


def _write_pivot_damping(spec, value, params):
    _write_split_damping(spec, "hinge", value)


def _write_actuator_timing(spec, params):
    """The motor's dead time and lag, written together (``latency`` and ``motor_tau``
    share the actuator; either writer writes both, so their order does not matter):
    ``delay``/``nsample`` and an ``actearly`` ``filterexact`` filter from
    ``s2r_sysid.sim.mujoco_model.actuator_timing`` at the spec's timestep (set the
    timestep first). Either parameter missing from ``params`` counts as 0."""
    import mujoco

    from s2r_sysid.sim.mujoco_model import actuator_timing

    act = _element(spec.actuator, "motor", "actuator")
    dt = float(spec.option.timestep)
    delay, tau = actuator_timing(float(params.get("latency", 0.0)), float(params.get("motor_tau", 0.0)), dt)
    act.delay = delay
    act.nsample = int(math.ceil(delay / dt - 1e-9)) + 2 if delay > 0 else 0
    dyn = list(act.dynprm)
    if tau > 0:
        act.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
        dyn[0] = tau
    else:
        act.dyntype = mujoco.mjtDyn.mjDYN_NONE
        dyn[0] = 1.0
    act.dynprm = dyn
    act.actearly = True


def _write_motor_tau(spec, value, params):
    """First-order motor lag (s): see ``_write_actuator_timing``."""
    _write_actuator_timing(spec, params)


def _write_latency(spec, value, params):
    """Command dead time (s), the actuator's native delay: see ``_write_actuator_timing``."""
    _write_actuator_timing(spec, params)


RIGID_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("mass_cart", "kg", 0.5, 0.01, 20.0, "cart mass", scale=0.5, mjcf=_write_cart_mass),
    Parameter("mass_pole", "kg", 0.1, 0.005, 5.0, "pole mass", scale=0.1, mjcf=_write_pole),
    Parameter(
        "pole_length", "m", 0.5, 0.05, 3.0,
        "full length of the uniform pole (com at L/2, inertia m L^2/12)",
        scale=0.5, mjcf=_write_pole,
    ),
    Parameter("force_max", "N", 5.0, 0.05, 500.0, "motor force at |u_eff| = 1", scale=5.0,
              mjcf=_write_force_max),
)

EFFECT_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("cart_viscous", "N s/m", 0.5, 0.0, 200.0, "viscous cart friction", effect="cart_viscous", off_value=0.0,
              scale=1.0, mjcf=_write_cart_viscous),
    Parameter("cart_coulomb", "N", 0.2, 0.0, 50.0, "dry cart friction", effect="cart_coulomb", off_value=0.0,
              scale=0.5, mjcf=_write_cart_coulomb),
    Parameter("pivot_damping", "N m s/rad", 0.001, 0.0, 1.0, "viscous pivot friction",
              effect="pivot_damping", off_value=0.0, scale=0.005, mjcf=_write_pivot_damping),
    Parameter("latency", "s", 0.02, 0.0, 1.0, "dead time from logged command to motor",
              effect="latency", off_value=0.0, scale=0.05, mjcf=_write_latency),
    Parameter("deadband", "1", 0.05, 0.0, 0.5, "motor-driver deadband on |u|", effect="deadband", off_value=0.0,
              scale=0.05),
    Parameter("motor_tau", "s", 0.03, 0.0, 0.5, "first-order motor time constant",
              effect="motor_lag", off_value=0.0, scale=0.05, mjcf=_write_motor_tau),
    Parameter("gyro_bias", "rad/s", 0.0, -0.5, 0.5, "integrated-gyro angle drift rate",
              effect="gyro_bias", off_value=0.0, scale=0.01),
    Parameter("pole_com_ratio", "1", 1.0, 0.1, 2.0,
              "pole centre-of-mass distance from the pivot over the uniform rod's L/2",
              effect="pole_inertia", off_value=1.0, scale=0.2, mjcf=_write_pole),
    Parameter("pole_gyration_ratio", "1", 1.0, 0.0, 12.0,
              "pole inertia about its centre of mass over the uniform rod's m L^2/12",
              effect="pole_inertia", off_value=1.0, scale=0.5, mjcf=_write_pole),
    Parameter("theta_offset", "rad", 0.0, -0.3, 0.3, "constant zero offset of the angle sensor",
              effect="theta_offset", off_value=0.0, scale=0.01),
    Parameter("motor_asymmetry", "1", 0.0, -0.5, 0.5,
              "relative force-gain difference of the two directions: gain force_max (1 + a sign u)",
              effect="motor_asymmetry", off_value=0.0, scale=0.05, mjcf=_write_motor_param),
    Parameter("back_emf", "s/m", 0.0, 0.0, 20.0,
              "1/v_max: motor force falls by force_max back_emf per m/s of cart speed, at the drive's limit",
              effect="back_emf", off_value=0.0, scale=0.5, mjcf=_write_motor_param),
    Parameter("angle_bow", "1", 0.0, -0.5, 0.5,
              "bow of the angle sensor: theta_measured = theta + angle_bow sin(theta), exact upright and hanging",
              effect="angle_nonlinearity", off_value=0.0, scale=0.05),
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

    def write_spec(self, spec) -> None:
        """Write every value into ``spec`` (a ``mujoco.MjSpec`` of models/cartpole.xml):
        through each parameter's writer, as custom numerics ``s2r_<name>``, and as a
        full-precision JSON text element ``s2r_params`` (MJCF numbers keep 6 digits)."""
        for d in self.definitions:
            if d.mjcf is not None:
                d.mjcf(spec, self._values[d.name], self)
            _set_numeric(spec, d.name, self._values[d.name])
        text = spec.text(PARAMS_TEXT)
        if text is None:
            text = spec.add_text()
            text.name = PARAMS_TEXT
        text.data = json.dumps({k: float(v) for k, v in self._values.items()})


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
