"""The MuJoCo realisation: ``models/cartpole.xml`` with any ParameterSet written in.

``build_spec`` loads the MJCF into a ``mujoco.MjSpec`` and writes parameters into it
(``write_params``: each parameter through its MjSpec writer, ``mjcf_writer``; the built-in
parameters' writers are the ``_write_*`` functions here); ``build_model`` compiles it; ``save_model`` writes an MJCF file
(``cartpole.identified.xml``); ``load_params`` reads a model file back into a
ParameterSet (from its ``s2r_<name>`` custom numerics, which every written model has).

Effects are switched on and off through their parameters (an effect that is off has its
parameters at their off value); deadband, motor asymmetry, gyro bias and theta offset have
no MJCF field and are applied around the simulation (``s2r_sysid.sim.rollout``).
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import json
import math
import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import NamedTuple

import mujoco
import numpy as np

from s2r_sysid.effects import COULOMB_VELOCITY_SCALE, Catalogue, builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.params import CANONICAL_PARAMETERS, PARAMS_TEXT, Parameter, ParameterSet, SpecWriter

#: Geometry of models/cartpole.xml (m): cart half width; end-stop inner face beyond the
#: travel limit; the rangefinders sit on the cart faces.
CART_HALF_WIDTH = 0.05
STOP_CLEARANCE = 0.06
STOP_HALF_THICKNESS = 0.01
DEFAULT_TRACK_HALF_LENGTH = 0.3


def filter_group_delay(tau: float, timestep: float) -> float:
    """Low-frequency group delay (s) of the MJCF motor's discrete first-order filter.

    The actuator is ``dyntype="filterexact"`` with ``actearly``: over a step of ``h`` s
    its force is ``gain * act'`` with ``act' = c + (act - c) exp(-h / tau)`` (the
    activation at the *end* of the step). As a filter of the per-step ctrl sequence
    ``c_k`` its group delay at low frequency is ``h / (exp(h / tau) - 1)`` (0 for
    ``tau = 0``: no dynamics), which rises from 0 (``tau << h``) to ``tau - h/2``."""
    if tau <= 0.0:
        return 0.0
    x = timestep / tau
    return 0.0 if x > 700.0 else timestep / math.expm1(x)


def _filter_tau(group_delay: float, timestep: float) -> float:
    """Time constant (s) of the filter of ``filter_group_delay`` ``group_delay`` s (0: none)."""
    if group_delay <= 1e-9 * timestep:
        return 0.0
    return timestep / math.log1p(timestep / group_delay)


def actuator_timing(latency: float, motor_tau: float, timestep: float) -> tuple[float, float]:
    """``(delay s, filter tau s)`` of the MJCF motor realising dead time ``latency`` s and
    a first-order lag ``motor_tau`` s at physics step ``timestep`` = ``h`` s.

    Spec. MuJoCo's Euler (semi-implicit) integrator is leapfrog: ``qpos`` at step ``k``
    is ``x(t_k)`` to second order when ``qvel`` stands for ``v(t_k - h/2)`` and the force
    of step ``k`` is the continuous model's mean force over ``[t_k - h/2, t_k + h/2]``.
    For ctrl ``c_k`` held over ``[t_k, t_k + h)`` that mean lags ``c`` by
    ``latency + motor_tau + h/2`` (low-frequency group delay) whatever the effects; the
    first-order reading (mean over ``[t_k, t_k + h]``) misses the ``h/2`` and makes the
    bare model's theta error about 30x larger at ``h`` = 2 ms.

    Two native means realise that delay: the actuator ``delay`` (linear interpolation of
    the ctrl history: exact for a zero-order hold at 0 or from one step up; inside
    ``(0, h]`` MuJoCo uses the previous step's ctrl, a whole step) and an ``actearly``
    ``filterexact`` filter (group delay ``filter_group_delay``).

    * No motor lag: ``delay = latency`` (0, or at least ``h``; a fraction of a step
      becomes 0 or ``h``, whichever leaves a non-negative remainder nearest the target)
      and a filter taking the remaining ``h/2`` (``tau = h / ln 3`` for the remainder
      ``h/2``): the filter then stands for the half-step average.
    * Motor lag: the filter keeps ``tau = motor_tau`` (its impulse response then has the
      lag's shape, to ``O(h^2)``) and ``delay = latency + h/2 + motor_tau -
      filter_group_delay(motor_tau, h)`` (the latency plus less than one step); if that
      falls inside ``(0, h)``, ``delay`` is 0 or ``h`` and the filter takes the rest.

    A remainder of 0 means no dynamics (``tau`` 0). ``read_field`` inverts the map
    exactly except where a fraction of a step was moved between delay and filter."""
    h = float(timestep)
    lat, tau = max(0.0, float(latency)), max(0.0, float(motor_tau))
    total = lat + tau + 0.5 * h
    if tau > 0.0:
        want = total - filter_group_delay(tau, h)
        if want >= h:
            return want, tau
    else:
        want = lat
        if want == 0.0 or want >= h:
            return want, _filter_tau(0.5 * h, h)
    delay = h if (want >= 0.5 * h and total >= h) else 0.0
    return delay, _filter_tau(total - delay, h)


def continuous_integrator(integrator) -> bool:
    """Whether MuJoCo's ``integrator`` (an ``mjtIntegrator`` or its int) integrates the
    model as a continuous ODE (``RK4``: every force, the centripetal one included, at the
    stage's own state), so the MJCF's effects are written as their continuous laws;
    otherwise (``Euler``, ``implicit``, ``implicitfast``) they are written for the
    leapfrog reading of the semi-implicit step (``actuator_timing``)."""
    return int(integrator) == int(mujoco.mjtIntegrator.mjINT_RK4)


def actuator_timing_continuous(latency: float, motor_tau: float, timestep: float) -> tuple[float, float]:
    """``(delay s, filter tau s)`` of the MJCF motor for a ``continuous_integrator`` (RK4)
    at physics step ``timestep`` = ``h`` s: dead time ``latency`` s, first-order lag
    ``motor_tau`` s.

    Spec. The motor is a continuous ``filter`` (no ``actearly``): RK4 integrates
    ``dact/dt = (ctrl - act) / tau`` with the rest of the state. The native ``delay``
    reads the ctrl history (one ctrl per step, the command's mean over the step) by linear
    interpolation at each RK4 stage: a ramp between two steps' ctrls centred half a step
    after the first, so ``delay = latency + h/2`` puts the ramp's centre on the true
    command edge. That is exact from ``delay = 2 h`` (``latency >= 1.5 h``); below, the
    last stages of a step read past the newest sample of the history (clamped to it), and
    the shorter the delay the more of the step does. So a motor lag under ``h/2`` becomes
    a dead time of the same group delay, and a latency under ``1.5 h`` is: with a motor
    lag, added to its time constant (the same group delay); without, dropped below
    ``0.2 h``, a first-order lag of the same group delay up to ``0.875 h`` (at least
    ``0.4 h``: RK4 is stable to ``h / tau`` 2.78), else ``delay = latency + h/2`` partly clamped (on
    fast 0.8-amplitude command steps these cost up to 0.4 mm against the exact dead time;
    from ``1.5 h`` about 1 um). ``timing_from_actuator(..., continuous=True)`` inverts it
    exactly where the latency is a ``delay``."""
    h = float(timestep)
    lat, tau = max(0.0, float(latency)), max(0.0, float(motor_tau))
    if 0.0 < tau < 0.5 * h:
        lat, tau = lat + tau, 0.0
    if lat >= 1.5 * h or (tau == 0.0 and lat >= 0.875 * h):
        return lat + 0.5 * h, tau
    if tau > 0.0:
        return 0.0, tau + lat
    return 0.0, (max(lat, 0.4 * h) if lat >= 0.2 * h else 0.0)


def history_samples(delay: float, timestep: float) -> int:
    """The ctrl-history length (``nsample``) an actuator ``delay`` s needs at ``timestep``
    s (0: no delay): the samples the interpolation reads at every RK4 stage, and a spare."""
    return int(math.ceil(delay / timestep - 1e-9)) + 3 if delay > 0 else 0


def timing_from_actuator(delay: float, filter_tau: float, timestep: float, *,
                         continuous: bool = False) -> tuple[float, float]:
    """``(latency s, motor_tau s)`` that ``actuator_timing`` maps to ``(delay, filter_tau)``
    (exact unless a fraction of a step was moved between the two); ``continuous``: the
    map of ``actuator_timing_continuous``."""
    h = float(timestep)
    if continuous:
        return (max(0.0, float(delay) - 0.5 * h) if delay > 0 else 0.0), max(0.0, float(filter_tau))
    g = filter_group_delay(filter_tau, h)
    if filter_tau > 0.0 and abs(g - 0.5 * h) <= 1e-9 * h and (delay == 0.0 or delay >= h):
        return float(delay), 0.0  # the half-step filter alone: no motor lag
    if filter_tau <= 0.0:
        return max(0.0, delay - 0.5 * h), 0.0
    lat = delay - 0.5 * h - (filter_tau - g)
    return (lat if lat > 1e-12 * h else 0.0), float(filter_tau)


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
    (``actuator_timing``), half a step late; tendon damping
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


def _write_dry_friction(spec, params):
    """Dry friction: ``frictionloss`` on the slider and on its passive tendon, regularised
    like the analytic ``-F tanh(v / v_s)``, at the static level ``F = cart_coulomb +
    cart_static_excess`` (``stribeck``; the excess 0 if absent), and the Stribeck dip
    (``_write_stribeck``). ``cart_coulomb``, ``cart_static_excess`` and
    ``stribeck_velocity`` share them; each of their writers writes all.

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
    ``qvel`` is ``v(t_k - h/2)`` (the leapfrog reading, ``actuator_timing``);
    stable at any slope. MuJoCo's default (``solref`` 0.02 s, ``d`` 0.9) made the stiction
    range about 50 N s/m whatever the force and let 10% of the other forces through: 3x
    the analytic model's x error on dry-friction logs.

    With a ``continuous_integrator`` (RK4) the force is evaluated at every stage's own
    velocity, so the piece is the plain clipped-linear law: ``d`` at MuJoCo's floor
    (1e-4) and ``B = l``, ``f = -c_i v`` below the clip."""
    value = float(params.get("cart_coulomb", 0.0)) + float(params.get("cart_static_excess", 0.0))
    inv_mass = slider_inverse_mass(params)
    h = float(spec.option.timestep)
    continuous = continuous_integrator(spec.option.integrator)
    elements = (_element(spec.joint, "slider", "joint"), _passive_tendon(spec, "slider"))
    for el, (share, factor) in zip(elements, COULOMB_PIECES):
        el.frictionloss = share * float(value)
        lam = max(share * factor * float(value) / COULOMB_VELOCITY_SCALE * inv_mass, 1e-9)
        if continuous:  # RK4: the clipped-linear law itself at every stage (d at its floor)
            el.solref_friction = [-1.0, -lam]
            el.solimp_friction = [1e-4, 1e-4, 0.001, 0.5, 2.0]
            continue
        k = 0.5 * lam * h
        d = min(max(k / (1.0 + k), 1e-4), 0.9999)  # MuJoCo's impedance range
        el.solref_friction = [-1.0, -lam / (1.0 + k)]
        el.solimp_friction = [d, d, 0.001, 0.5, 2.0]


def _write_cart_coulomb(spec, value, params):
    """Dry friction ``cart_coulomb`` N: see ``_write_dry_friction``."""
    _write_dry_friction(spec, params)


#: The Stribeck dip in MuJoCo: ``1 - exp(-(v/v_st)^2)`` as ``clip(STRIBECK_SLOPE v / v_st,
#: +-1)``, its least-squares fit over ``|v| <= 4 v_st`` by one clipped-linear piece through 0
#: (RMS 0.036 of the excess; two pieces: 0.033, not worth a second actuator).
STRIBECK_SLOPE = 0.59535298

#: Name of the bias-only actuator that realises the Stribeck dip (added after ``motor``).
STRIBECK_ACTUATOR = "stribeck"


def _write_stribeck(spec, value, params):
    """The Stribeck dip: the static excess ``E = cart_static_excess`` N falls off as
    ``exp(-(v/v_st)^2)`` (``v_st = stribeck_velocity``).

    Spec. ``_write_dry_friction`` puts the slider's frictionloss at the static level
    ``cart_coulomb + E``; the friction's fall to ``cart_coulomb`` with speed is anti-
    dissipative, which no friction element is, so it is a bias-only actuator
    ``STRIBECK_ACTUATOR`` on the slider: its ctrl clamped to +-1e-12 (it does nothing), ``biastype="affine"``
    with ``biasprm[2] = E STRIBECK_SLOPE / v_st`` and ``forcerange`` +-E, i.e. ``+E
    clip(STRIBECK_SLOPE v / v_st, +-1)`` along the motion, the piecewise-linear fit of ``E (1 -
    exp(-(v/v_st)^2)) sign(v)``. Analytic ``-(F_c + E exp(-(v/v_st)^2)) tanh(v / v_s)`` is
    ``-(F_c + E) tanh(v/v_s) + E (1 - exp(-(v/v_st)^2)) tanh(v/v_s)``, and the last tanh is
    1 wherever ``1 - exp`` is not tiny (``v_st >> v_s``). The bias is explicit (the step's
    start velocity, like the back-EMF bias). The actuator is added only when ``E > 0``
    (an off effect leaves the model as it was) and after ``motor`` (whose ctrl stays
    ``ctrl[0]``); the rollouts give it ctrl 0."""
    import mujoco

    _write_dry_friction(spec, params)
    excess = float(params.get("cart_static_excess", 0.0))
    act = spec.actuator(STRIBECK_ACTUATOR)
    if excess <= 0.0:
        if act is not None:
            spec.delete(act)
        return
    if act is None:
        act = spec.add_actuator()
        act.name = STRIBECK_ACTUATOR
        act.target = "slider"
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    # a gain of 0 would do, but MuJoCo 4.1's compiler then zeroes biasprm[2]: gain 1 on a
    # ctrl clamped to +-1e-12, so a stray ctrl does nothing
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.gainprm = [1.0] + [0.0] * (len(act.gainprm) - 1)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = [-1e-12, 1e-12]
    bias = [0.0] * len(act.biasprm)
    bias[2] = excess * STRIBECK_SLOPE / float(params["stribeck_velocity"])
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    act.biasprm = bias
    act.dyntype = mujoco.mjtDyn.mjDYN_NONE
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-excess, excess]


def _write_pivot_damping(spec, value, params):
    _write_split_damping(spec, "hinge", value)


def _write_actuator_timing(spec, params):
    """The motor's dead time and lag, written together (``latency`` and ``motor_tau``
    share the actuator; either writer writes both, so their order does not matter):
    ``delay``/``nsample`` and an ``actearly`` ``filterexact`` filter from
    ``actuator_timing`` at the spec's timestep, or with a ``continuous_integrator`` (RK4)
    a ``filter`` from ``actuator_timing_continuous`` (set the timestep and the integrator
    first). Either parameter missing from ``params`` counts as 0."""
    import mujoco

    act = _element(spec.actuator, "motor", "actuator")
    dt = float(spec.option.timestep)
    continuous = continuous_integrator(spec.option.integrator)
    timing = actuator_timing_continuous if continuous else actuator_timing
    delay, tau = timing(float(params.get("latency", 0.0)), float(params.get("motor_tau", 0.0)), dt)
    act.delay = delay
    act.nsample = history_samples(delay, dt)
    act.interp = 1  # linear interpolation of the ctrl history
    dyn = list(act.dynprm)
    if tau > 0:
        act.dyntype = mujoco.mjtDyn.mjDYN_FILTER if continuous else mujoco.mjtDyn.mjDYN_FILTEREXACT
        dyn[0] = tau
    else:
        act.dyntype = mujoco.mjtDyn.mjDYN_NONE
        dyn[0] = 1.0
    act.dynprm = dyn
    act.actearly = not continuous


def _write_motor_tau(spec, value, params):
    """First-order motor lag (s): see ``_write_actuator_timing``."""
    _write_actuator_timing(spec, params)


def _write_latency(spec, value, params):
    """Command dead time (s), the actuator's native delay: see ``_write_actuator_timing``."""
    _write_actuator_timing(spec, params)


#: The built-in parameters' writers (``params.CANONICAL_PARAMETERS``), by name. A parameter
#: defined elsewhere (a user effect's) brings its own as ``Parameter.mjcf``.
BUILTIN_WRITERS: Mapping[str, SpecWriter] = MappingProxyType({
    "mass_cart": _write_cart_mass, "mass_pole": _write_pole, "pole_length": _write_pole,
    "force_max": _write_force_max, "cart_viscous": _write_cart_viscous, "cart_coulomb": _write_cart_coulomb,
    "pivot_damping": _write_pivot_damping, "latency": _write_latency, "motor_tau": _write_motor_tau,
    "pole_com_ratio": _write_pole, "pole_gyration_ratio": _write_pole, "motor_asymmetry": _write_motor_param,
    "back_emf": _write_motor_param, "cart_static_excess": _write_stribeck, "stribeck_velocity": _write_stribeck,
})


def mjcf_writer(definition: Parameter) -> SpecWriter | None:
    """How ``definition`` enters the MJCF: its own ``mjcf`` writer, else the built-in one
    of a canonical parameter, else ``None`` (applied by the simulator, e.g. a command or
    sensor transform)."""
    if definition.mjcf is not None:
        return definition.mjcf
    return BUILTIN_WRITERS.get(definition.name) if definition in CANONICAL_PARAMETERS else None


def write_params(spec, params: ParameterSet) -> None:
    """Write every value of ``params`` into ``spec`` (a ``mujoco.MjSpec`` of
    models/cartpole.xml): through each parameter's writer (``mjcf_writer``), as custom
    numerics ``s2r_<name>``, and as a full-precision JSON text element ``s2r_params`` (MJCF
    numbers keep 6 digits)."""
    for d in params.definitions:
        writer = mjcf_writer(d)
        if writer is not None:
            writer(spec, params[d.name], params)
        _set_numeric(spec, d.name, params[d.name])
    text = spec.text(PARAMS_TEXT)
    if text is None:
        text = spec.add_text()
        text.name = PARAMS_TEXT
    text.data = json.dumps({k: float(v) for k, v in params.items()})


def default_model_path() -> Path:
    """The shipped model: the package data ``s2r_sysid/data/cartpole.xml`` (found with
    ``importlib.resources``, so an installed wheel has it; ``models/cartpole.xml`` of a
    checkout is the user-facing copy, held identical by a test); override with
    ``S2R_MODEL``."""
    env = os.environ.get("S2R_MODEL")
    if env:
        return Path(env)
    return _packaged_model()


@functools.cache
def _packaged_model() -> Path:
    """A file-system path of the packaged MJCF (extracted once, for the life of the
    process, if the package is imported from a zip)."""
    res = resources.files("s2r_sysid") / "data" / "cartpole.xml"
    if isinstance(res, Path):
        return res
    stack = contextlib.ExitStack()
    atexit.register(stack.close)
    return Path(stack.enter_context(resources.as_file(res)))


def _one_line(exc: Exception) -> str:
    """MuJoCo's multi-line error message (parse error, line number, element) on one line."""
    parts = [" ".join(line.split()) for line in str(exc).splitlines() if line.strip()]
    out = ""
    for part in parts:
        out += part if not out else (" " if out.endswith(":") else "; ") + part
    return out or type(exc).__name__


def load_spec(path: str | os.PathLike | None = None) -> mujoco.MjSpec:
    """Parse an MJCF file, with a one-line error naming it if it is malformed."""
    p = Path(path) if path is not None else default_model_path()
    from s2r_sysid.outputs import check_input_file

    check_input_file(p, what="MJCF model")
    if p.suffix.lower() != ".xml":
        raise S2RError(f"{p}: not an MJCF model (expected a .xml file)")
    try:
        spec = mujoco.MjSpec.from_file(str(p))
    except Exception as exc:  # mujoco raises ValueError with a multi-line message
        raise S2RError(f"{p}: malformed MJCF: {_one_line(exc)}") from None
    for kind, getter, name in (("body", spec.body, "cart"), ("body", spec.body, "pole"),
                               ("joint", spec.joint, "slider"), ("joint", spec.joint, "hinge"),
                               ("actuator", spec.actuator, "motor")):
        if getter(name) is None:
            raise S2RError(f"{p}: MJCF model has no {kind} named {name!r} (see models/cartpole.xml)")
    return spec


def set_track_half_length(spec: mujoco.MjSpec, half_length: float) -> None:
    """Travel limit of the cart centre (m each way); moves the end stops and the rail."""
    if not (0.02 <= half_length <= 10.0):
        raise S2RError(f"track_half_length = {half_length:g} m is outside [0.02, 10] m")
    spec.joint("slider").range = [-half_length, half_length]
    face = half_length + STOP_CLEARANCE
    for name, sign in (("stop_neg", -1.0), ("stop_pos", 1.0)):
        g = spec.geom(name)
        if g is not None:
            g.pos = [sign * (face + STOP_HALF_THICKNESS), 0.0, 0.0]
    rail = spec.geom("rail")
    if rail is not None:
        size = list(rail.size)
        size[0] = face + 2 * STOP_HALF_THICKNESS
        rail.size = size
    num = spec.numeric("s2r_track_half_length")
    if num is None:
        num = spec.add_numeric()
        num.name = "s2r_track_half_length"
        num.size = 1
    num.data = [float(half_length)]


#: ``build_spec(integrator=...)`` names: MJCF's ``integrator`` values.
INTEGRATORS: Mapping[str, int] = MappingProxyType({
    "Euler": int(mujoco.mjtIntegrator.mjINT_EULER), "RK4": int(mujoco.mjtIntegrator.mjINT_RK4),
    "implicit": int(mujoco.mjtIntegrator.mjINT_IMPLICIT),
    "implicitfast": int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)})


def build_spec(params: ParameterSet | None = None, *, path=None,
               track_half_length: float | None = None, timestep: float | None = None,
               integrator: str | None = None) -> mujoco.MjSpec:
    """MjSpec of the model with ``params`` written in (nominal if ``None``); ``timestep``
    s and ``integrator`` (a name of ``INTEGRATORS``) override the file's, before the
    parameters are written (their realisation depends on both)."""
    spec = load_spec(path)
    if timestep is not None:
        if not (1e-5 <= timestep <= 0.05):
            raise S2RError(f"timestep = {timestep:g} s is outside [1e-05, 0.05] s")
        spec.option.timestep = timestep
    if integrator is not None:
        if integrator not in INTEGRATORS:
            raise S2RError(f"integrator = {integrator!r} is not one of {', '.join(INTEGRATORS)}")
        spec.option.integrator = INTEGRATORS[integrator]
    if params is None:
        params = builtin_catalogue().nominal()
    write_params(spec, params)
    if track_half_length is not None:
        set_track_half_length(spec, track_half_length)
    return spec


def build_model(params: ParameterSet | None = None, *, path=None,
                track_half_length: float | None = None, timestep: float | None = None,
                integrator: str | None = None) -> mujoco.MjModel:
    """Compiled ``MjModel`` with ``params`` written in (see ``build_spec``)."""
    spec = build_spec(params, path=path, track_half_length=track_half_length, timestep=timestep,
                      integrator=integrator)
    try:
        return spec.compile()
    except Exception as exc:
        raise S2RError(f"model does not compile: {str(exc).strip().splitlines()[0]}") from None


def save_model(path: str | os.PathLike, params: ParameterSet, *, track_half_length: float | None = None,
               source=None) -> Path:
    """Write the MJCF with ``params`` (e.g. ``cartpole.identified.xml``)."""
    spec = build_spec(params, path=source, track_half_length=track_half_length)
    spec.compile()
    from s2r_sysid.outputs import write_text

    return write_text(path, spec.to_xml())


def read_numeric(model: mujoco.MjModel, name: str) -> float | None:
    try:
        num = model.numeric(f"s2r_{name}")
    except KeyError:
        return None
    return float(num.data[0])


def load_params(path: str | os.PathLike | None = None, *,
                catalogue: Catalogue | None = None) -> ParameterSet:
    """ParameterSet stored in an MJCF file (its ``s2r_<name>`` numerics; parameters a
    file lacks are read from the model fields they are written to, else nominal)."""
    cat = catalogue or builtin_catalogue()
    p = Path(path) if path is not None else default_model_path()
    spec = load_spec(p)
    model = _compile(spec, p)
    exact = {}
    text = spec.text(PARAMS_TEXT)
    if text is not None:
        try:
            exact = {k: float(v) for k, v in json.loads(text.data).items()}
        except (ValueError, TypeError, AttributeError):
            raise S2RError(f"{p}: custom text {PARAMS_TEXT!r} is not a JSON object of numbers") from None
    values = {}
    for d in cat.parameters:
        v = exact.get(d.name)
        if v is None:
            v = read_numeric(model, d.name)
        if v is None:
            v = read_field(model, d.name)
        if v is not None:
            values[d.name] = v
    return cat.params(values, source=str(p))


def read_track_half_length(model: mujoco.MjModel) -> float:
    v = read_numeric(model, "track_half_length")
    if v is not None:
        return v
    return float(model.jnt_range[model.joint("slider").id][1])


def read_field(model: mujoco.MjModel, name: str) -> float | None:
    """A parameter read from the compiled model's own fields (round-trip check)."""
    cart, pole = model.body("cart").id, model.body("pole").id
    adr = joint_addresses(model)
    slider, hinge = adr.x_dot, adr.theta_dot
    act = model.actuator("motor").id
    if name == "mass_cart":
        return float(model.body_mass[cart])
    if name == "mass_pole":
        return float(model.body_mass[pole])
    tip = _site_z(model, "pole_tip")
    if name == "pole_length":
        return float(2.0 * model.body_ipos[pole][2]) if tip is None else tip
    if name == "pole_com_ratio" and tip is not None:
        return float(2.0 * model.body_ipos[pole][2] / tip)
    if name == "pole_gyration_ratio" and tip is not None:
        return float(model.body_inertia[pole][1] / (model.body_mass[pole] * tip**2 / 12.0))
    if name == "force_max":
        return float(model.actuator_gainprm[act, 0])
    emf = float(model.actuator_biasprm[act, 2]) if model.actuator_biastype[act] == mujoco.mjtBias.mjBIAS_AFFINE else 0.0
    if name == "back_emf":
        return emf / float(model.actuator_gainprm[act, 0])
    if name == "cart_viscous":  # less the back-EMF's share of the slider damping (_write_motor)
        return float(model.dof_damping[slider]) + _tendon_field(model, "slider", model.tendon_damping) - emf
    excess = _stribeck_excess(model)
    if name == "cart_coulomb":  # less the Stribeck excess (_write_dry_friction)
        return float(model.dof_frictionloss[slider]) + _tendon_field(model, "slider", model.tendon_frictionloss) \
            - excess
    if name == "cart_static_excess":
        return excess
    if name == "stribeck_velocity" and excess > 0.0:
        return excess * STRIBECK_SLOPE / float(model.actuator_biasprm[model.actuator(STRIBECK_ACTUATOR).id, 2])
    if name == "pivot_damping":
        return float(model.dof_damping[hinge]) + _tendon_field(model, "hinge", model.tendon_damping)
    if name in ("latency", "motor_tau"):
        delay = float(model.actuator_delay[act])
        tau = 0.0 if model.actuator_dyntype[act] == mujoco.mjtDyn.mjDYN_NONE else float(model.actuator_dynprm[act, 0])
        if model.actuator_actearly[act]:  # written by actuator_timing
            delay, tau = timing_from_actuator(delay, tau, float(model.opt.timestep))
        elif continuous_integrator(model.opt.integrator):  # actuator_timing_continuous
            delay, tau = timing_from_actuator(delay, tau, float(model.opt.timestep), continuous=True)
        return delay if name == "latency" else tau
    return None


def _stribeck_excess(model: mujoco.MjModel) -> float:
    """``cart_static_excess`` of a compiled model: the ``stribeck`` actuator's force limit
    (0 without it)."""
    try:
        aid = model.actuator(STRIBECK_ACTUATOR).id
    except KeyError:
        return 0.0
    return float(model.actuator_forcerange[aid, 1])


def _site_z(model: mujoco.MjModel, name: str) -> float | None:
    try:
        return float(model.site(name).pos[2])
    except KeyError:
        return None


def _tendon_field(model: mujoco.MjModel, joint: str, field) -> float:
    """``field`` (e.g. ``model.tendon_damping``) of ``joint``'s passive tendon (0 if none)."""
    try:
        tid = model.tendon(DAMPER_TENDONS[joint]).id
    except KeyError:
        return 0.0
    return float(np.ravel(field[tid])[0])


def _compile(spec, path) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as exc:
        raise S2RError(f"{path}: model does not compile: {_one_line(exc)}") from None


def pole_inertia_about_pivot(model: mujoco.MjModel) -> float:
    """J = I_com + m (L/2)^2 of the compiled pole (kg m^2), for consistency checks."""
    pole = model.body("pole").id
    m = model.body_mass[pole]
    return float(model.body_inertia[pole][1] + m * model.body_ipos[pole][2] ** 2)


def sensor_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """``{sensor name: slice into sensordata}``."""
    out = {}
    for i in range(model.nsensor):
        s = model.sensor(i)
        adr, dim = int(model.sensor_adr[i]), int(model.sensor_dim[i])
        out[s.name] = slice(adr, adr + dim)
    return out


class JointAddress(NamedTuple):
    """Where the cart-pole state lives in ``qpos``/``qvel``: the joints ``slider`` (x) and
    ``hinge`` (theta) addressed by name, never by index (the one helper for it)."""

    x: int  # qpos address of the slider
    x_dot: int  # dof (qvel) address of the slider
    theta: int  # qpos address of the hinge
    theta_dot: int  # dof (qvel) address of the hinge

    def get(self, data: mujoco.MjData) -> tuple[float, float, float, float]:
        """``(x, x_dot, theta, theta_dot)`` of ``data``."""
        q, v = data.qpos, data.qvel
        return float(q[self.x]), float(v[self.x_dot]), float(q[self.theta]), float(v[self.theta_dot])

    def set(self, data: mujoco.MjData, x: float, x_dot: float, theta: float, theta_dot: float) -> None:
        data.qpos[self.x], data.qvel[self.x_dot] = x, x_dot
        data.qpos[self.theta], data.qvel[self.theta_dot] = theta, theta_dot


def joint_addresses(model: mujoco.MjModel) -> JointAddress:
    """The ``JointAddress`` of a compiled cart-pole model (joints ``slider``, ``hinge``)."""
    sl, hi = model.joint("slider"), model.joint("hinge")
    return JointAddress(int(sl.qposadr[0]), int(sl.dofadr[0]), int(hi.qposadr[0]), int(hi.dofadr[0]))


def nominal_state(model: mujoco.MjModel, *, x: float = 0.0, theta: float = 0.0,
                  x_dot: float = 0.0, theta_dot: float = 0.0) -> np.ndarray:
    """A full-physics state vector for ``mujoco.rollout`` from cart-pole coordinates."""
    data = mujoco.MjData(model)
    joint_addresses(model).set(data, x, x_dot, theta, theta_dot)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state
