"""The built-in effect catalogue: the seven required effects and six extended ones.

==================  ========  ====================================================
effect              kind      term (analytic model; MuJoCo realisation)
==================  ========  ====================================================
``cart_viscous``    dynamics  ``-cart_viscous * x_dot`` on the cart (slide damping,
                              half on the joint, half on its passive tendon)
``cart_coulomb``    dynamics  ``-cart_coulomb * tanh(x_dot / v_s)``, v_s = 0.01 m/s
                              (``frictionloss`` on the slider and its passive
                              tendon: two clipped-linear pieces fitting the tanh)
``pivot_damping``   dynamics  ``-pivot_damping * theta_dot`` (hinge damping)
``motor_lag``       actuator  ``dF/dt = (force_max u_eff - F) / motor_tau``
                              (actuator ``dyntype=filterexact``)
``latency``         actuator  motor sees ``u(t - latency)`` (actuator ``delay``)
``deadband``        actuator  ``u_eff = sign(u) max(|u| - db, 0) / (1 - db)``
                              (applied to ctrl before MuJoCo)
``gyro_bias``       sensor    ``theta_meas = theta + gyro_bias * t`` (sensor model)
``pole_inertia``    dynamics  centre of mass ``l = pole_com_ratio L/2``, inertia
                              ``pole_gyration_ratio m L^2/12`` about it (the pole's
                              ``inertial``: ``ipos``, ``diaginertia``)
``theta_offset``    sensor    ``theta_meas = theta + theta_offset`` (same transform
                              around ``mujoco.rollout``)
``motor_asymmetry`` actuator  ``u_eff -> u_eff (1 + a sign(u_eff))`` (applied to ctrl;
                              ``ctrlrange`` +-1.5 leaves room for it)
``back_emf``        actuator  delivered force clipped to ``force_max [-(1 - a) - k v,
                              (1 + a) - k v]`` (``biastype="affine"`` + ``forcerange``
                              + as much explicit slider-tendon damping: exact
                              below the limit; on it the envelope's velocity is
                              half a step old)
``angle_nonlin-     sensor    ``theta_meas = theta + angle_bow sin(theta)`` (same
earity``                      transform around ``mujoco.rollout``)
``stribeck``        dynamics  ``-cart_static_excess exp(-(x_dot/v_st)^2) tanh(x_dot
                              / v_s)`` on top of ``cart_coulomb``: static friction
                              ``F_s = cart_coulomb + cart_static_excess`` falling
                              to ``cart_coulomb`` over ``v_st =
                              stribeck_velocity`` (the slider's frictionloss at
                              ``F_s``, less an anti-dissipative clipped-linear
                              actuator bias ``stribeck``; opt-in)
==================  ========  ====================================================

``pole_inertia`` is the one effect in the rigid-body equations themselves
(``s2r_sysid.sim.analytic.pole_geometry``). On (x, theta) data it is *not identifiable*
apart from ``mass_pole``/``pole_length``: the equations see the pole only through
``m l`` and ``J_pivot``, and the uniform rod of length ``L' = 3 J_pivot / (2 m l)`` and
mass ``m' = 2 m l / L'`` (cart mass ``M + m - m'``) has the same two numbers; it matters
when the length and mass are fixed to measured values (``--fix``/priors).

The analytic dry friction is regularised with a tanh of velocity scale
``COULOMB_VELOCITY_SCALE`` so the CasADi fit has derivatives; it holds the cart nearly
still below the breakaway force (creep ``v_s * atanh(F / cart_coulomb)``).
"""

from __future__ import annotations

from importlib import metadata

from s2r_sysid.effects.base import Catalogue, Effect, EffectKind
from s2r_sysid.errors import S2RError
from s2r_sysid.params import EFFECT_PARAMETERS

#: Velocity scale of the regularised dry friction in the analytic model, m/s.
COULOMB_VELOCITY_SCALE = 0.01

ENTRY_POINT_GROUP = "s2r_sysid.effects"


def _param(name):
    return next(p for p in EFFECT_PARAMETERS if p.name == name)


def deadband_map(ops, u, db):
    """``u_eff``: 0 inside the deadband, rescaled so |u| = 1 still gives 1 outside."""
    return ops.sign(u) * ops.fmax(ops.fabs(u) - db, 0.0) / (1.0 - db)


# The hooks are module-level functions (not lambdas) so that a catalogue pickles and can
# travel to worker processes. state = (x, x_dot, theta, theta_dot).

def _viscous_force(ops, s, p):
    return -p["cart_viscous"] * s[1]


def _coulomb_force(ops, s, p):
    return -p["cart_coulomb"] * ops.tanh(s[1] / COULOMB_VELOCITY_SCALE)


def _stribeck_force(ops, s, p):
    """The static friction's excess over the Coulomb level, ``cart_static_excess``, at
    rest, falling off as ``exp(-(x_dot / stribeck_velocity)^2)`` (Stribeck's Gaussian
    law), regularised at 0 like ``cart_coulomb`` (its tanh): added to ``cart_coulomb``'s
    term, the friction is ``-(F_c + (F_s - F_c) exp(-(v/v_st)^2)) tanh(v/v_s)``."""
    v = s[1]
    r = v / p["stribeck_velocity"]
    return -p["cart_static_excess"] * ops.exp(-r * r) * ops.tanh(v / COULOMB_VELOCITY_SCALE)


def _pivot_torque(ops, s, p):
    return -p["pivot_damping"] * s[3]


def _deadband_command(ops, u, p):
    return deadband_map(ops, u, p["deadband"])


def _gyro_measure(ops, x, theta, t, p):
    return x, theta + p["gyro_bias"] * t


def _theta_offset_measure(ops, x, theta, t, p):
    return x, theta + p["theta_offset"]


def _angle_bow_measure(ops, x, theta, t, p):
    """An angle sensor calibrated upright and hanging, bowed between: ``angle_bow < 0``
    reads a mid-swing pole short of its true angle."""
    return x, theta + p["angle_bow"] * ops.sin(theta)


def _asymmetry_command(ops, u, p):
    """Force gain ``force_max (1 + motor_asymmetry)`` for u > 0, ``(1 - motor_asymmetry)``
    for u < 0 (continuous at 0)."""
    return u * (1.0 + p["motor_asymmetry"] * ops.sign(u))


def back_emf_limits(ops, v, p, asymmetry=0.0):
    """``(lower, upper)`` force N the drive can deliver at cart speed ``v`` m/s: the
    stall force of each direction, ``force_max (1 +- asymmetry)``, less the back-EMF
    ``force_max back_emf v``; zero at the no-load speed ``(1 +- asymmetry) / back_emf``."""
    fmax = p["force_max"]
    emf = fmax * p["back_emf"] * v
    return -fmax * (1.0 - asymmetry) - emf, fmax * (1.0 + asymmetry) - emf


def _back_emf_force(ops, force, s, p):
    # the asymmetry's stall forces bound the envelope when motor_asymmetry is active: its
    # parameter is then in p (the fit and the simulators pass every parameter, off ones
    # at their off value 0)
    a = p["motor_asymmetry"] if "motor_asymmetry" in p else 0.0
    lower, upper = back_emf_limits(ops, s[1], p, a)
    return ops.fmin(ops.fmax(force, lower), upper)


BUILTIN_EFFECTS: tuple[Effect, ...] = (
    Effect(
        "cart_viscous", EffectKind.DYNAMICS, "viscous friction on the cart",
        (_param("cart_viscous"),),
        cart_force=_viscous_force,
        typical={"cart_viscous": (0.8, 3.0)},
    ),
    Effect(
        "cart_coulomb", EffectKind.DYNAMICS, "dry (Coulomb) friction on the cart",
        (_param("cart_coulomb"),),
        cart_force=_coulomb_force,
        typical={"cart_coulomb": (0.3, 1.0)},
    ),
    Effect(
        "pivot_damping", EffectKind.DYNAMICS, "viscous friction at the pole pivot",
        (_param("pivot_damping"),),
        pivot_torque=_pivot_torque,
        typical={"pivot_damping": (0.002, 0.008)},
    ),
    Effect(
        "latency", EffectKind.ACTUATOR, "dead time from logged command to motor",
        (_param("latency"),), structural=True,
        typical={"latency": (0.02, 0.08)},
    ),
    Effect(
        "deadband", EffectKind.ACTUATOR, "motor-driver deadband on small commands",
        (_param("deadband"),),
        command=_deadband_command,
        typical={"deadband": (0.08, 0.25)},
    ),
    Effect(
        "motor_lag", EffectKind.ACTUATOR, "first-order lag of motor force behind the command",
        (_param("motor_tau"),), structural=True,
        typical={"motor_tau": (0.03, 0.1)},
    ),
    Effect(
        "gyro_bias", EffectKind.SENSOR, "drift of an integrated-gyro angle",
        (_param("gyro_bias"),),
        measure=_gyro_measure,
        typical={"gyro_bias": (0.01, 0.04)},
    ),
    Effect(
        "pole_inertia", EffectKind.DYNAMICS,
        "non-uniform pole: centre-of-mass distance and inertia about it free",
        (_param("pole_com_ratio"), _param("pole_gyration_ratio")),
        typical={"pole_com_ratio": (1.2, 1.5), "pole_gyration_ratio": (1.5, 2.5)},
        # opt-in: with pole_length and mass_pole free it is a uniform rod of another length
        # and mass (not identifiable); name it when the pole length is fixed or known
        in_all=False,
    ),
    Effect(
        "theta_offset", EffectKind.SENSOR, "constant zero offset of the angle sensor",
        (_param("theta_offset"),),
        measure=_theta_offset_measure,
        typical={"theta_offset": (0.02, 0.06)},
        # opt-in: it trades off against gyro_bias, and on the INI data it stood in for a
        # missing torque and made held-out prediction worse (docs/results-ini.md)
        in_all=False,
    ),
    Effect(
        "motor_asymmetry", EffectKind.ACTUATOR, "different force gain for each direction",
        (_param("motor_asymmetry"),),
        command=_asymmetry_command,
        typical={"motor_asymmetry": (0.08, 0.2)},
    ),
    Effect(
        "back_emf", EffectKind.ACTUATOR, "motor force falls off with cart speed up to a no-load speed",
        (_param("back_emf"),),
        motor_force=_back_emf_force,
        typical={"back_emf": (1.0, 2.5)},
    ),
    Effect(
        "angle_nonlinearity", EffectKind.SENSOR,
        "angle sensor exact upright and hanging, bowed between (potentiometer taper)",
        (_param("angle_bow"),),
        measure=_angle_bow_measure,
        typical={"angle_bow": (-0.15, -0.06)},
    ),
    Effect(
        "stribeck", EffectKind.DYNAMICS,
        "static friction above the Coulomb level, falling off with speed (Stribeck dip)",
        (_param("cart_static_excess"), _param("stribeck_velocity")),
        cart_force=_stribeck_force,
        typical={"cart_static_excess": (0.3, 0.6), "stribeck_velocity": (0.04, 0.1)},
        refines="cart_coulomb",
        # opt-in: it extends cart_coulomb (its excess and velocity mean nothing without the
        # Coulomb level they sit on) and costs a two-parameter candidate in every
        # diagnosis; name it with all: --effects all,stribeck
        in_all=False,
    ),
)

#: The seven effects of the original catalogue (the bench fits exactly these).
REQUIRED_EFFECTS: tuple[str, ...] = tuple(e.name for e in BUILTIN_EFFECTS[:7])
#: The effects added for real rigs (issue 14; ``stribeck``: issue 25); ``pole_inertia``,
#: ``theta_offset`` and ``stribeck`` are opt-in (not in ``all``).
EXTENDED_EFFECTS: tuple[str, ...] = tuple(e.name for e in BUILTIN_EFFECTS[7:])


def builtin_catalogue() -> Catalogue:
    """The built-in effects (``REQUIRED_EFFECTS`` then ``EXTENDED_EFFECTS``), without
    plug-ins."""
    return Catalogue(BUILTIN_EFFECTS)


def default_catalogue(*, plugins: bool = True) -> Catalogue:
    """The built-in catalogue plus effects registered under entry points
    ``s2r_sysid.effects`` (each entry point loads an ``Effect`` or a zero-argument
    callable returning one)."""
    cat = builtin_catalogue()
    if not plugins:
        return cat
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
            effect = obj() if callable(obj) and not isinstance(obj, Effect) else obj
        except Exception as exc:  # a broken plug-in must say which one
            raise S2RError(f"effect plug-in {ep.name!r} ({ep.value}) failed to load: {exc}") from None
        if not isinstance(effect, Effect):
            raise S2RError(f"effect plug-in {ep.name!r} ({ep.value}) is not an s2r_sysid Effect")
        cat = cat.with_effect(effect)
    return cat
