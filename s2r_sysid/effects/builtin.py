"""The built-in effect catalogue: the seven required effects.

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
==================  ========  ====================================================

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


def _pivot_torque(ops, s, p):
    return -p["pivot_damping"] * s[3]


def _deadband_command(ops, u, p):
    return deadband_map(ops, u, p["deadband"])


def _gyro_measure(ops, x, theta, t, p):
    return x, theta + p["gyro_bias"] * t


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
)

REQUIRED_EFFECTS: tuple[str, ...] = tuple(e.name for e in BUILTIN_EFFECTS)


def builtin_catalogue() -> Catalogue:
    """The seven required effects, without plug-ins."""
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
