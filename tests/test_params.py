"""Parameter round-trip through MjSpec, bad names and values, user-registered effects."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.effects.base import Effect, EffectKind
from s2r_sysid.errors import S2RError
from s2r_sysid.params import CANONICAL_NAMES, CANONICAL_PARAMETERS, Parameter, ParameterSet
from s2r_sysid.sim import analytic
from s2r_sysid.sim import mujoco_model as mjm
from s2r_sysid.sim.ops import NUMPY
from s2r_sysid.sim.rollout import rollout_analytic, rollout_batch

#: Parameters with a model field that ``read_field`` reads back.
FIELD_PARAMS = ("mass_cart", "mass_pole", "pole_length", "force_max", "cart_viscous", "cart_coulomb",
                "pivot_damping", "latency", "motor_tau", "pole_com_ratio", "pole_gyration_ratio", "back_emf",
                "cart_static_excess", "stribeck_velocity")


def _random_set(rng: np.random.Generator) -> ParameterSet:
    values = {}
    for d in CANONICAL_PARAMETERS:
        hi = min(d.upper, 10 * max(d.nominal, d.scale))  # keep the model well conditioned
        values[d.name] = float(rng.uniform(d.lower, hi))
    values["latency"] = float(rng.uniform(0.0, 0.1))
    return ParameterSet.from_mapping(values)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_through_mjspec(tmp_path, seed):
    p = _random_set(np.random.default_rng(seed))
    m = mjm.build_model(p)
    for name in FIELD_PARAMS:
        assert math.isclose(mjm.read_field(m, name), p[name], rel_tol=1e-12, abs_tol=1e-15), name
    # the pole's inertia about the pivot: m l^2 + I_com, l = pole_com_ratio L/2,
    # I_com = pole_gyration_ratio m L^2/12 (the uniform rod's m L^2/3 at ratios 1)
    mp, length = p["mass_pole"], p["pole_length"]
    j_pivot = mp * (p["pole_com_ratio"] * length / 2) ** 2 + p["pole_gyration_ratio"] * mp * length**2 / 12
    assert math.isclose(mjm.pole_inertia_about_pivot(m), j_pivot, rel_tol=1e-9)
    act = m.actuator("motor").id
    assert m.actuator_history[act, 0] >= math.ceil(p["latency"] / m.opt.timestep)
    # through a file: MjSpec.to_xml writes 6 significant digits (relative error <= 5e-6)
    path = mjm.save_model(tmp_path / "cartpole.identified.xml", p)
    back = mjm.load_params(path)
    assert set(back) == set(CANONICAL_NAMES)
    for name in CANONICAL_NAMES:
        assert math.isclose(back[name], p[name], rel_tol=1e-5, abs_tol=1e-12), name
    m2 = mjm.build_model(back)
    for name in FIELD_PARAMS:
        assert math.isclose(mjm.read_field(m2, name), p[name], rel_tol=1e-5, abs_tol=1e-12), name


def test_effects_off_write_off_values():
    p = builtin_catalogue().nominal().with_effects(())
    m = mjm.build_model(p)
    act = m.actuator("motor").id
    assert mjm.read_field(m, "cart_viscous") == 0 and mjm.read_field(m, "cart_coulomb") == 0
    assert mjm.read_field(m, "pivot_damping") == 0 and mjm.read_field(m, "latency") == 0
    # no motor lag and no dead time: no delay history; the one filter state left is the
    # half-step stand-in of the leapfrog reading (sim.mujoco_model.actuator_timing)
    assert mjm.read_field(m, "motor_tau") == 0 and m.nhistory == 0 and m.na <= 1
    assert int(m.actuator_dyntype[act]) in (int(mujoco.mjtDyn.mjDYN_NONE), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))


def test_unknown_parameter_names_it():
    with pytest.raises(S2RError) as exc:
        ParameterSet.from_mapping({"mass_kart": 1.0})
    msg = str(exc.value)
    assert "'mass_kart'" in msg and "mass_cart" in msg and "\n" not in msg
    with pytest.raises(S2RError, match="'pole_mass'"):
        ParameterSet.nominal().replace(pole_mass=0.2)
    with pytest.raises(S2RError, match="'nonsense'"):
        ParameterSet.nominal()["nonsense"]


@pytest.mark.parametrize("name, value", [("mass_cart", -1.0), ("latency", 2.0), ("deadband", 0.9),
                                         ("gyro_bias", float("nan")), ("force_max", 1e6)])
def test_out_of_bounds_names_value_and_range(name, value):
    d = next(p for p in CANONICAL_PARAMETERS if p.name == name)
    with pytest.raises(S2RError) as exc:
        ParameterSet.from_mapping({name: value})
    msg = str(exc.value)
    assert name in msg and f"[{d.lower:g}, {d.upper:g}]" in msg and d.unit in msg and "\n" not in msg


def test_static_friction_below_coulomb_is_one_line():
    """F_s < F_c is a negative ``cart_static_excess``: --fix (``identify.fit._resolve``
    checks it with ``Parameter.check``), --prior and the rig's --set say so in one line,
    naming the value and what the bound means."""
    from s2r_sysid.identify.priors import parse_priors
    from s2r_sysid.rig.presets import get_preset, resolve_truth

    cat = builtin_catalogue()
    excess = cat.parameter("cart_static_excess")
    for call, where in ((lambda: excess.check(-0.2, source="--fix"), "--fix"),
                        (lambda: parse_priors(["cart_static_excess=-0.2+-0.05"], catalogue=cat), "--prior"),
                        (lambda: resolve_truth(get_preset("bench"), overrides={"cart_static_excess": -0.2},
                                               effects="all,stribeck", catalogue=cat), "--set")):
        with pytest.raises(S2RError) as exc:
            call()
        msg = str(exc.value)
        assert where in msg and "cart_static_excess = -0.2" in msg and "F_s" in msg and "\n" not in msg
    # above the bound: the plain bounds message
    with pytest.raises(S2RError) as exc:
        cat.params({"cart_static_excess": 60.0})
    assert "F_s" not in str(exc.value) and "[0, 50] N" in str(exc.value)


def test_unknown_effect_names_it():
    cat = builtin_catalogue()
    with pytest.raises(S2RError) as exc:
        cat.resolve("cart_viscous,backlash")
    msg = str(exc.value)
    assert "'backlash'" in msg and "cart_coulomb" in msg and "\n" not in msg
    with pytest.raises(S2RError, match="'backlash'"):
        rollout_batch(cat.nominal(), x0=[0, 0, 0, 0], controls=[0.0], control_period=0.02, effects="backlash")
    with pytest.raises(S2RError, match="'backlash'"):
        rollout_analytic(cat.nominal(), x0=[0, 0, 0, 0], controls=[0.0], control_period=0.02,
                         effects=["backlash"])


def test_cli_bad_value_is_one_line(capsys):
    from s2r_sysid.cli import main

    rc = main(["demo", "--amplitude", "3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--amplitude" in err and "[0, 1]" in err


# --- a user-registered effect ---------------------------------------------------------

DRAG = Parameter("cart_drag", "N s^2/m^2", 0.0, 0.0, 10.0, "quadratic air drag on the cart",
                 effect="cart_drag", off_value=0.0, scale=1.0)
CART_DRAG = Effect("cart_drag", EffectKind.DYNAMICS, "quadratic drag on the cart", (DRAG,),
                   cart_force=lambda ops, s, p: -p["cart_drag"] * s[1] * ops.fabs(s[1]))


def test_user_effect_in_analytic_model():
    cat = builtin_catalogue().with_effect(CART_DRAG)
    assert "cart_drag" in cat.names and "cart_drag" not in builtin_catalogue().names
    p = cat.params({"cart_drag": 2.0}).with_effects(("cart_drag",))
    state = (0.0, 1.5, 0.3, -0.2)
    # the term enters the equations as a cart force: same as adding it to the motor force
    with_drag = analytic.accelerations(NUMPY, state, 1.0, p, cat.active(["cart_drag"]))
    as_force = analytic.accelerations(NUMPY, state, 1.0 - 2.0 * 1.5 * 1.5, p, ())
    assert np.allclose(with_drag, as_force, rtol=1e-14, atol=0)
    # and slows the cart in a rollout, only when switched on
    x0 = [0.0, 1.0, math.pi, 0.0]
    on = rollout_analytic(p, x0=x0, controls=np.zeros(25), control_period=0.02, effects="all", catalogue=cat)
    off = rollout_analytic(p, x0=x0, controls=np.zeros(25), control_period=0.02, effects="none", catalogue=cat)
    assert on.states[0, -1, 1] < off.states[0, -1, 1] - 0.2
    # a ParameterSet without the user parameter has the effect off
    plain = rollout_analytic(ParameterSet.nominal().with_effects(()), x0=x0, controls=np.zeros(25),
                             control_period=0.02, effects="all", catalogue=cat)
    assert np.allclose(plain.states, off.states)


def test_user_dynamics_effect_without_mjcf_is_refused_by_mujoco():
    cat = builtin_catalogue().with_effect(CART_DRAG)
    with pytest.raises(S2RError, match="cart_drag.*MJCF writer"):
        rollout_batch(cat.params({"cart_drag": 1.0}), x0=[0, 0, 0, 0], controls=[0.0], control_period=0.02,
                      catalogue=cat)


def test_import_params_does_not_import_gymnasium():
    """``import s2r_sysid.params`` (and so ``import s2r_sysid``) stays light: Gymnasium is
    loaded only when asked for, and the environment is still registered as soon as it is."""
    import subprocess
    import sys

    code = ("import sys, s2r_sysid.params\n"
            "assert not [m for m in sys.modules if m.split('.')[0] == 'gymnasium'], 'gymnasium imported'\n"
            "import gymnasium as gym\n"
            "assert 's2r_sysid/CartPoleMuJoCo-v0' in gym.envs.registry, 'not registered'\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_python_dash_m_runs_the_cli():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "s2r_sysid", "log", "info", "/nonexistent/x.mcap"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.strip() == "s2r-sysid: error: /nonexistent/x.mcap: log file not found"
    proc = subprocess.run([sys.executable, "-m", "s2r_sysid", "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: s2r-sysid")
