"""The identified MJCF predicts as well as the fitted analytic model (issue 8, part 3).

Before the leapfrog actuator timing (``s2r_sysid.sim.mujoco_model.actuator_timing``) a
latency below one 2 ms step acted as a whole step, ``filterexact`` forces lagged one step,
and the first-order reading of MuJoCo's Euler step cost 2x in theta: the MuJoCo check was
2.5-16x the analytic RMSE on these logs. These tests fail at those figures.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.sim.rollout import rollout_analytic, rollout_batch

CAT = builtin_catalogue()
RIGID = CAT.nominal().with_effects(())
PERIOD = 0.02


def _inputs(seed=0, batch=6, n=25):
    rng = np.random.default_rng(seed)
    x0 = np.column_stack([rng.uniform(-0.05, 0.05, batch), rng.uniform(-0.2, 0.2, batch),
                          np.pi + rng.uniform(-0.3, 0.3, batch), rng.uniform(-1, 1, batch)])
    return x0, rng.uniform(-0.6, 0.6, (batch, n)), rng.uniform(-0.6, 0.6, (batch, 5))


@pytest.mark.parametrize("effect, param, tiny", [("latency", "latency", 1e-5), ("motor_lag", "motor_tau", 1e-5)])
def test_near_zero_effect_changes_nothing(effect, param, tiny):
    """A latency or motor lag far below the step moves the MJCF's trajectory by a tiny
    fraction of what a 2 ms timing error would (before: a whole step)."""
    x0, u, prior = _inputs()
    kw = dict(x0=x0, controls=u, control_period=PERIOD, u_prior=prior, track_half_length=5, leapfrog=True)
    off = rollout_batch(RIGID, effects="none", **kw)
    near = rollout_batch(RIGID.replace(**{param: tiny}), effects=[effect], **kw)
    step = rollout_batch(RIGID.replace(latency=0.002), effects=["latency"], **kw)  # one whole step late
    d_near = np.abs(near.states - off.states)[..., [0, 2]].max()
    d_step = np.abs(step.states - off.states)[..., [0, 2]].max()
    assert d_near < 0.02 * d_step, (d_near, d_step)


@pytest.mark.parametrize("values, effects, batch, tol_x, tol_th", [
    # a dead time under 1.5 steps is a first-order lag in the RK4 MJCF (at least 0.8 ms:
    # RK4's stability), so 0.6 ms is 0.16 / 0.23 mm / mrad off (the Euler MJCF: within 0.1)
    ({}, "none", 16, 1e-4, 3e-4), ({"latency": 0.0006}, ["latency"], 16, 2e-4, 3e-4),
    ({"latency": 0.051}, ["latency"], 16, 1e-4, 3e-4),
    ({"latency": 0.0505, "motor_tau": 0.001}, ["latency", "motor_lag"], 16, 1e-4, 3e-4),
    ({"motor_tau": 0.03}, ["motor_lag"], 16, 1e-4, 3e-4),
    ({"cart_viscous": 1.5}, ["cart_viscous"], 24, 1e-5, 3e-5),
    ({"cart_viscous": 1.5, "pivot_damping": 0.005}, ["cart_viscous", "pivot_damping"], 24, 1e-5, 3e-5),
    ({"cart_coulomb": 0.25}, ["cart_coulomb"], 24, 5e-5, 1e-4),
    ({"cart_coulomb": 1.0}, ["cart_coulomb"], 24, 1e-4, 2.5e-4),
])
def test_mjcf_tracks_the_analytic_model(values, effects, batch, tol_x, tol_th):
    """Same inputs, 0.5 s windows: the shipped MuJoCo model (2 ms RK4; figures below are of
    the former 2 ms Euler with the leapfrog reading) near the analytic model (RK4). Timing: within 0.1 mm / 0.3 mrad RMS (the first-order reading was
    0.3-1.4 mm / 1.6-7 mrad). Friction: half the damping on the joint (implicit) and half
    on its passive tendon (explicit) measured 0.004 mm / 0.011 mrad at 1.5 N s/m (all
    implicit: 0.067 / 0.134); the two-piece midpoint dry friction 0.034 / 0.068 at 0.25 N
    and 0.079 / 0.165 at 1 N (MuJoCo's default regularisation: several times more)."""
    x0, u, prior = _inputs(seed=1, batch=batch)
    p = RIGID.replace(values)
    kw = dict(x0=x0, controls=u, control_period=PERIOD, u_prior=prior, effects=effects)
    mj = rollout_batch(p, track_half_length=5, leapfrog=True, **kw)
    an = rollout_analytic(p, substep=5e-4, **kw)
    e = mj.states - an.states
    rx, rth = np.sqrt(np.mean(e[..., 0] ** 2)), np.sqrt(np.mean(e[..., 2] ** 2))
    assert rx < tol_x and rth < tol_th, (rx, rth)


def test_dry_friction_regularisation_matches_the_analytic_slope():
    """At rest-scale velocities the MJCF's friction-loss force is the analytic
    ``-cart_coulomb tanh(v / v_s)`` to within 6% of ``cart_coulomb`` (two clipped-linear
    pieces), lets almost none of the other forces through, and does not depend on the
    pole angle; MuJoCo's default let 90% of a 0.1 N push through as friction."""
    import mujoco

    from s2r_sysid.effects.builtin import COULOMB_VELOCITY_SCALE
    from s2r_sysid.sim import mujoco_model as mjm

    fc = 0.25
    # at a tiny step the midpoint correction vanishes: the bare force law
    m = mjm.build_model(RIGID.replace(cart_coulomb=fc), track_half_length=5, timestep=1e-5)
    d = mujoco.MjData(m)
    for theta in (0.0, 1.0, np.pi):
        for v in (0.002, 0.005, 0.01, 0.02, 0.04):
            for push in (0.0, 0.1):
                mujoco.mj_resetData(m, d)
                d.qpos[1], d.qvel[0], d.qfrc_applied[0] = theta, v, push
                mujoco.mj_forward(m, d)
                want = -fc * np.tanh(v / COULOMB_VELOCITY_SCALE)
                assert abs(d.qfrc_constraint[0] - want) < 0.06 * fc, (theta, v, push, d.qfrc_constraint[0], want)


@pytest.fixture(scope="module")
def dead_time_log(tmp_path_factory):
    from s2r_sysid.rig.run import RigConfig, simulate

    path = tmp_path_factory.mktemp("fidelity") / "dead51.mcap"
    simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=20, seed=1, effects="latency",
                       overrides={"latency": 0.051}))
    return path


@pytest.mark.parametrize("effects", ["latency", "latency,motor_lag"])
def test_mujoco_check_matches_the_analytic_fit(dead_time_log, effects):
    """A pure 51 ms dead time fitted with latency (and motor lag): the MuJoCo check's
    RMSE within 1.25x of the analytic model's in x and theta (measured 1.14x / 1.02x;
    before: x 3.9x and 16x, theta 3.0x and 7.3x)."""
    from s2r_sysid.identify.fit import fit_episodes, read_episodes
    from s2r_sysid.identify.mujoco_check import mujoco_check

    out = fit_episodes(read_episodes([str(dead_time_log)]), effects=effects, progress=io.StringIO(),
                       max_windows=60, analyse_fit=False)
    c = mujoco_check(out.problem.windows, out.values, out.result.effects, out.states, max_windows=24,
                     track_half_length=out.result.track_half_length)
    m, a = c.rmse_mujoco_vs_data, c.rmse_analytic_vs_data
    assert m.theta <= 1.25 * a.theta, (m, a)
    assert m.x <= 1.25 * a.x, (m, a)


def test_mujoco_check_maps_commands_before_averaging(tmp_path):
    """Deadband is a command-side effect: the check maps the logged commands before
    averaging them over each physics step, as the analytic model does. Averaging first
    and mapping the mean (what rollout_batch does with raw per-step means) measured
    2.9x / 2.6x the analytic RMSE on a 0.22 deadband; mapped first, 1.21x / 1.01x."""
    from s2r_sysid.identify.fit import fit_episodes, read_episodes
    from s2r_sysid.identify.mujoco_check import mujoco_check
    from s2r_sysid.rig.run import RigConfig, simulate

    path = tmp_path / "deadband.mcap"
    simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=20, seed=4, effects="deadband",
                       overrides={"deadband": 0.22}))
    out = fit_episodes(read_episodes([str(path)]), effects="deadband", progress=io.StringIO(), max_windows=60,
                       analyse_fit=False)
    c = mujoco_check(out.problem.windows, out.values, out.result.effects, out.states, max_windows=24,
                     track_half_length=out.result.track_half_length)
    m, a = c.rmse_mujoco_vs_data, c.rmse_analytic_vs_data
    assert m.x <= 1.25 * a.x and m.theta <= 1.25 * a.theta, (m, a)


def test_mujoco_check_keeps_the_stronger_direction_of_an_asymmetric_motor(tmp_path):
    """motor_asymmetry maps u = 1 to 1 + a: the check's mapped commands must reach the
    actuator unclipped (its ctrlrange is +-1.5), with the asymmetry's force range kept in
    the model. Clipped to the driver's +-1, a bench log with a = 0.13 measured 25x the
    analytic x RMSE (validate's MuJoCo check: 19.9x); now within 1.25x."""
    from s2r_sysid.identify.fit import fit_episodes, read_episodes
    from s2r_sysid.identify.mujoco_check import mujoco_check
    from s2r_sysid.rig.run import RigConfig, simulate

    path = tmp_path / "asym.mcap"
    simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=20, seed=4, effects="motor_asymmetry",
                       overrides={"motor_asymmetry": 0.13}))
    out = fit_episodes(read_episodes([str(path)]), effects="motor_asymmetry", progress=io.StringIO(),
                       max_windows=60, analyse_fit=False)
    c = mujoco_check(out.problem.windows, out.values, out.result.effects, out.states, max_windows=24,
                     track_half_length=out.result.track_half_length)
    m, a = c.rmse_mujoco_vs_data, c.rmse_analytic_vs_data
    assert m.x <= 1.25 * a.x and m.theta <= 1.25 * a.theta, (m, a)
