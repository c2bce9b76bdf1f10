"""Batched MuJoCo rollouts (``mujoco.rollout``) with the catalogue effects applied."""

from __future__ import annotations

import math

import numpy as np
import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.effects.base import Effect, EffectKind
from s2r_sysid.effects.sensors import GaussianNoise, Quantise, SensorChain
from s2r_sysid.errors import S2RError
from s2r_sysid.params import Parameter
from s2r_sysid.sim import mujoco_model as mjm
from s2r_sysid.sim import rollout as rollout_mod
from s2r_sysid.sim.rollout import ModelBatch, RolloutResult, compile_models, rollout_analytic, rollout_batch

CAT = builtin_catalogue()
NOMINAL = CAT.nominal()
RIGID = NOMINAL.with_effects(())
PERIOD = 0.02
HANG = np.array([0.0, 0.0, math.pi - 0.2, 0.0])


def _u(n: int, seed: int = 0, batch: int | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n,) if batch is None else (batch, n))


def test_result_shapes_and_nodes():
    x0 = np.array([[0.0, 0.0, 0.05, 0.0], [0.1, 0.0, math.pi - 0.1, 0.2], [0.0, 0.3, -0.02, 0.0]])
    res = rollout_batch(NOMINAL, x0=x0, controls=_u(30, batch=3), control_period=PERIOD, nthread=2)
    assert isinstance(res, RolloutResult) and res.model == "mujoco"
    assert res.states.shape == (3, 31, 4) and res.batch_size == 3 and res.n_steps == 30
    assert np.allclose(res.t, np.arange(31) * PERIOD)
    assert np.array_equal(res.states[:, 0], x0)
    assert res.commands.shape == (3, 30) and res.sensordata.shape[:2] == (3, 31)
    assert {"x", "theta", "x_dot", "theta_dot", "gyro", "range_neg", "range_pos", "motor_force"} <= set(res.measured)
    # sensor readings at node k are those of the state at node k (no sensor effects on)
    for ch, k in (("x", 0), ("x_dot", 1), ("theta", 2), ("theta_dot", 3)):
        assert np.allclose(res.measured[ch], res.states[:, :, k], atol=1e-12)
    assert np.allclose(res.measured["gyro"], res.states[:, :, 3], atol=1e-9)
    assert res.effects == CAT.all_names  # "all": the opt-in effects only when named


def test_chunked_equals_one_call(monkeypatch):
    x0, u = np.tile(HANG, (4, 1)), _u(40, seed=1, batch=4)
    whole = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD)
    monkeypatch.setattr(rollout_mod, "CHUNK_BYTES", 1)  # one control period per call
    chunked = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD)
    # the dry-friction solver's warm start is not part of mjSTATE_FULLPHYSICS, so a chunk
    # boundary changes the result within the solver tolerance only (most visibly the
    # accelerometer, which reads the constraint-solved acceleration: ~1e-5 m/s^2)
    assert np.allclose(whole.states, chunked.states, atol=1e-8)
    for ch, v in whole.measured.items():
        assert np.allclose(v, chunked.measured[ch], atol=1e-3 if ch.startswith("accel") else 1e-8), ch


def test_threads_do_not_change_results():
    x0, u = np.tile(HANG, (6, 1)), _u(20, seed=2, batch=6)
    a = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD, nthread=0)
    b = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD, nthread=2)
    assert np.array_equal(a.states, b.states)


def test_latency_is_dead_time_from_rest():
    p = RIGID.replace(latency=0.04).with_effects(("latency",))
    res = rollout_batch(p, x0=HANG, controls=np.ones(10), control_period=PERIOD)
    force = res.measured["motor_force"][0]
    # 0.04 s = 2 periods of nothing; then the RK4 model's interpolated ctrl history (delay
    # = latency + h/2, see mujoco_model.actuator_timing_continuous) is half way up its
    # one-step ramp exactly at the delayed edge, and all the way one step later
    assert np.all(force[:2] == 0) and math.isclose(force[2], 0.5 * p["force_max"], rel_tol=1e-9)
    assert np.allclose(force[3:], p["force_max"], rtol=1e-12)


@pytest.mark.parametrize("effects", ["latency,motor_lag", "all"])
def test_window_starting_mid_log(effects):
    """A rollout from node T with the commands before it as ``u_prior`` continues the full
    one: the latency history and the motor force start right."""
    p = NOMINAL.replace(latency=0.047, motor_tau=0.06)
    x0 = np.array([HANG, [0.0, 0.0, 0.05, 0.0]])
    u = _u(60, seed=3, batch=2)
    # the full run starts at rest after u = 0, so the prior commands begin with that 0
    prior = np.concatenate([np.zeros((2, 1)), u[:, :30]], axis=1)
    full = rollout_batch(p, x0=x0, controls=u, control_period=PERIOD, effects=effects, track_half_length=5)
    half = rollout_batch(p, x0=full.states[:, 30], controls=u[:, 30:], u_prior=prior, control_period=PERIOD,
                         effects=effects, track_half_length=5)
    assert np.abs(full.states[:, 30:] - half.states).max() < 1e-8
    assert np.abs(full.measured["motor_force"][:, 30:] - half.measured["motor_force"]).max() < 1e-8
    fa = rollout_analytic(p, x0=x0, controls=u, control_period=PERIOD, effects=effects)
    ha = rollout_analytic(p, x0=fa.states[:, 30], controls=u[:, 30:], u_prior=prior, control_period=PERIOD,
                          effects=effects)
    assert np.abs(fa.states[:, 30:] - ha.states).max() < 1e-8
    # without the prior commands the start is different
    cold = rollout_batch(p, x0=full.states[:, 30], controls=u[:, 30:], control_period=PERIOD, effects=effects,
                         track_half_length=5)
    assert np.abs(full.states[:, 30:] - cold.states).max() > 1e-4


def test_force0_sets_the_motor_state():
    p = RIGID.replace(motor_tau=0.1).with_effects(("motor_lag",))
    res = rollout_batch(p, x0=HANG, controls=np.zeros(5), control_period=PERIOD, force0=2.0)
    f = res.measured["motor_force"][0]
    # act = force0 / force_max at t = 0; the RK4 model's continuous filter reports the
    # activation at the node itself (no actearly), an exponential decay to RK4's accuracy
    assert f[0] == 2.0
    assert np.allclose(f, 2.0 * np.exp(-res.t / 0.1), rtol=1e-8, atol=0)


def test_mixed_batch_equals_single_rollouts():
    """Different latencies (common history length) and motor_tau = 0 next to > 0
    (different model sizes: separate groups) give what each set gives alone."""
    sets = [NOMINAL, NOMINAL.replace(latency=0.0), NOMINAL.replace(latency=0.09, motor_tau=0.0),
            NOMINAL.replace(mass_cart=1.2, cart_coulomb=0.0), RIGID]
    x0 = np.tile(HANG, (5, 1))
    u = _u(25, seed=4, batch=5)
    batch = rollout_batch(sets, x0=x0, controls=u, control_period=PERIOD)
    for i, p in enumerate(sets):
        one = rollout_batch(p, x0=x0[i], controls=u[i], control_period=PERIOD)
        assert np.abs(batch.states[i] - one.states[0]).max() < 1e-10, i
        assert np.abs(batch.measured["motor_force"][i] - one.measured["motor_force"][0]).max() < 1e-9, i


def test_model_batch_reuse():
    mb = compile_models([NOMINAL, NOMINAL, NOMINAL.replace(latency=0.03)])
    assert isinstance(mb, ModelBatch) and len(mb) == 3
    delay = mjm.actuator_timing_continuous(0.03, NOMINAL["motor_tau"], mb.timestep)[0]  # latency + h/2
    assert math.isclose(delay, 0.03 + 0.5 * mb.timestep)
    assert mb.models[0] is mb.models[1] and mb.nsample == math.ceil(delay / mb.timestep) + 3
    x0, u = np.tile(HANG, (3, 1)), _u(10, seed=5, batch=3)
    a = rollout_batch(mb, x0=x0, controls=u, control_period=PERIOD)
    b = rollout_batch([NOMINAL, NOMINAL, NOMINAL.replace(latency=0.03)], x0=x0, controls=u, control_period=PERIOD)
    assert np.array_equal(a.states, b.states)
    with pytest.raises(S2RError, match="ModelBatch"):
        rollout_batch(mb, x0=x0, controls=u, control_period=PERIOD, timestep=0.001)


def test_without_sensordata_same_states():
    x0, u = np.tile(HANG, (2, 1)), _u(15, seed=6, batch=2)
    full = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD)
    lean = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD, sensordata=False)
    assert np.array_equal(full.states, lean.states)
    assert set(lean.measured) == {"x", "x_dot", "theta", "theta_dot"} and lean.sensordata is None


def test_deadband_maps_commands_before_mujoco():
    p = RIGID.replace(deadband=0.2).with_effects(("deadband",))
    res = rollout_batch(p, x0=[0.0, 0.0, math.pi, 0.0], controls=np.full(10, 0.15), control_period=PERIOD)
    assert np.all(res.commands == 0) and np.abs(res.states[0, -1]).max() < 1e-9 + math.pi
    assert abs(res.states[0, -1, 0]) < 1e-12
    res = rollout_batch(p, x0=HANG, controls=np.array([0.6, -1.0, 2.0]), control_period=PERIOD)
    assert np.allclose(res.commands[0], [0.5, -1.0, 1.0])  # rescaled, then clipped to ctrlrange


def test_user_command_effect_runs_in_mujoco():
    gain = Parameter("motor_gain", "1", 1.0, 0.1, 2.0, "command gain", effect="motor_gain", off_value=1.0)
    eff = Effect("motor_gain", EffectKind.ACTUATOR, "gain on the command", (gain,),
                 command=lambda ops, u, p: u * p["motor_gain"])
    cat = CAT.with_effect(eff)
    u = 0.4 * _u(20, seed=7)
    boosted = rollout_batch(cat.params({"motor_gain": 1.5}), x0=HANG, controls=u,
                            control_period=PERIOD, effects="motor_gain", catalogue=cat)
    scaled = rollout_batch(RIGID.replace(force_max=RIGID["force_max"] * 1.5), x0=HANG, controls=u,
                           control_period=PERIOD, effects="none")
    assert np.abs(boosted.states - scaled.states).max() < 1e-9


def test_sensor_side_effects_and_models():
    p = RIGID.replace(gyro_bias=0.03)
    res = rollout_batch(p, x0=HANG, controls=np.zeros(50), control_period=PERIOD, effects="gyro_bias")
    assert np.allclose(res.measured["theta"][0], res.states[0, :, 2] + 0.03 * res.t, atol=1e-12)
    assert np.allclose(res.measured["x"][0], res.states[0, :, 0])
    noisy = [GaussianNoise("x", 0.01), Quantise("range_pos", 0.001)]
    a = rollout_batch(RIGID, x0=np.tile(HANG, (2, 1)), controls=np.zeros(20), control_period=PERIOD,
                      sensors=noisy, seed=11)
    b = rollout_batch(RIGID, x0=np.tile(HANG, (2, 1)), controls=np.zeros(20), control_period=PERIOD,
                      sensors=SensorChain(tuple(noisy)), seed=11)
    c = rollout_batch(RIGID, x0=np.tile(HANG, (2, 1)), controls=np.zeros(20), control_period=PERIOD,
                      sensors=noisy, seed=12)
    assert np.array_equal(a.measured["x"], b.measured["x"])
    assert not np.array_equal(a.measured["x"], c.measured["x"])
    assert not np.array_equal(a.measured["x"][0], a.measured["x"][1])  # each element its own draw
    assert 0.005 < np.std(a.measured["x"] - a.states[:, :, 0]) < 0.02
    mm = a.measured["range_pos"] * 1000
    assert np.allclose(mm, np.round(mm))


def test_user_measure_hook_is_applied():
    off = Parameter("x_offset", "m", 0.0, -1.0, 1.0, "encoder offset", effect="x_offset", off_value=0.0)
    eff = Effect("x_offset", EffectKind.SENSOR, "encoder offset", (off,),
                 measure=lambda ops, x, theta, t, p: (x + p["x_offset"], theta))
    cat = CAT.with_effect(eff)
    p = cat.params({"x_offset": 0.25})
    for fn in (rollout_batch, rollout_analytic):
        res = fn(p, x0=HANG, controls=np.zeros(5), control_period=PERIOD, effects="x_offset", catalogue=cat)
        assert np.allclose(res.measured["x"], res.states[:, :, 0] + 0.25)


def test_analytic_has_the_same_interface():
    x0, u = np.tile(HANG, (3, 1)), 0.5 * _u(50, seed=8, batch=3)
    mj = rollout_batch(NOMINAL, x0=x0, controls=u, control_period=PERIOD, track_half_length=5)
    an = rollout_analytic(NOMINAL, x0=x0, controls=u, control_period=PERIOD)
    assert an.model == "analytic" and an.states.shape == mj.states.shape
    assert np.array_equal(an.commands, mj.commands)
    assert np.abs(an.states[:, :, 0] - mj.states[:, :, 0]).max() < 0.01


@pytest.mark.parametrize("kwargs, match", [
    (dict(control_period=0.003), "whole number of physics steps"),
    (dict(control_period=-1.0), "control_period"),
    (dict(x0=np.zeros((2, 4)), controls=np.zeros((3, 5))), "batch sizes"),
    (dict(x0=np.zeros(3)), "columns"),
    (dict(controls=[0.0, np.nan]), "NaN"),
    (dict(nthread=-1), "nthread"),
    (dict(params=[]), "empty"),
    (dict(params={"mass_cart": 100.0}), "mass_cart"),
])
def test_bad_inputs_give_one_line_errors(kwargs, match):
    args = dict(params=NOMINAL, x0=HANG, controls=np.zeros(5), control_period=PERIOD)
    args.update(kwargs)
    params = args.pop("params")
    with pytest.raises(S2RError, match=match) as exc:
        rollout_batch(params, **args)
    assert "\n" not in str(exc.value)


def test_skipping_collision_detection_is_physics_neutral():
    import mujoco

    from s2r_sysid.sim import mujoco_model as mjm

    mb = compile_models(NOMINAL)
    assert mb.models[0].opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    plain = mjm.build_model(NOMINAL.replace(latency=NOMINAL["latency"]))
    assert not rollout_mod.can_collide(plain)
    u = _u(10, seed=9)
    res = rollout_batch(mb, x0=HANG, controls=u, control_period=PERIOD)
    d = mujoco.MjData(plain)
    d.qpos[:], d.qvel[:] = [HANG[0], HANG[2]], [HANG[1], HANG[3]]
    for k in range(10):
        d.ctrl[0] = res.commands[0, k]
        mujoco.mj_step(plain, d, nstep=10)
    assert np.abs(res.states[0, -1] - [d.qpos[0], d.qvel[0], d.qpos[1], d.qvel[1]]).max() < 1e-12


def test_leapfrog_reading_starts_at_x0_and_tracks_the_analytic_model(tmp_path):
    """``leapfrog=True`` on an Euler model: node 0 is ``x0`` and the bare model agrees with
    the analytic one to second order in the positions (the default first-order reading is
    about 30x further off in theta here). The shipped RK4 model has no reading to choose:
    ``leapfrog`` changes nothing, and it is closer still."""
    text = mjm.default_model_path().read_text()
    euler = tmp_path / "euler.xml"
    euler.write_text(text.replace('integrator="RK4"', 'integrator="Euler"'))
    x0, u = np.array([0.0, 0.3, np.pi - 0.4, 1.0]), 0.5 * np.sin(np.arange(25) * 0.7)
    an = rollout_analytic(RIGID, x0=x0, controls=u, control_period=PERIOD, effects="none", substep=5e-4)
    kw = dict(x0=x0, controls=u, control_period=PERIOD, effects="none")
    rk4 = rollout_batch(RIGID, **kw)
    assert np.array_equal(rollout_batch(RIGID, leapfrog=True, **kw).states, rk4.states)
    lf = rollout_batch(RIGID, leapfrog=True, model_path=euler, **kw)
    raw = rollout_batch(RIGID, model_path=euler, **kw)
    e_rk4 = np.abs(rk4.states[0] - an.states[0]).max(axis=0)
    assert np.array_equal(lf.states[0, 0], x0)
    assert np.array_equal(lf.measured["theta_dot"], lf.states[:, :, 3])
    e_lf = np.abs(lf.states[0] - an.states[0]).max(axis=0)
    e_raw = np.abs(raw.states[0] - an.states[0]).max(axis=0)
    assert e_lf[2] * 10 < e_raw[2] and e_lf[0] < e_raw[0], (e_lf, e_raw)
    assert np.all(e_rk4 * 10 < e_lf), (e_rk4, e_lf)
