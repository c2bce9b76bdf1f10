"""``s2r_sysid/CartPoleMuJoCo-v0``: Gymnasium API, seeding, knobs, termination."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import s2r_sysid
from s2r_sysid.errors import S2RError
from s2r_sysid.sim.env import ENV_ID, MAX_EPISODE_STEPS, THETA_THRESHOLD, CartPoleMuJoCoEnv, register_envs
from s2r_sysid.sim.rollout import rollout_batch


def make(**kwargs):
    return gym.make(ENV_ID, **kwargs)


def test_registered_on_import_and_idempotent():
    assert s2r_sysid.ENV_ID == ENV_ID and ENV_ID in gym.envs.registry
    spec = gym.envs.registry[ENV_ID]
    register_envs()
    register_envs()
    assert gym.envs.registry[ENV_ID] is spec
    assert spec.max_episode_steps == MAX_EPISODE_STEPS == 500


@pytest.mark.parametrize("kwargs", [
    {},
    {"action_type": "continuous"},
    {"latency_steps": 2, "latency_s": 0.04, "sensor_noise": [0.002, 0.01, 0.003, 0.02],
     "params": {"cart_viscous": 1.5, "cart_coulomb": 0.3, "gyro_bias": 0.02}},
])
def test_check_env_without_warnings(kwargs):
    env = make(**kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not [str(w.message) for w in caught]
    env.close()


def _run(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        out.append(obs)
        if terminated or truncated:
            break
    return np.array(out)


def test_seeded_reset_is_reproducible():
    kw = dict(sensor_noise=0.01, latency_steps=1)
    actions = [1, 0, 1, 1, 0, 0, 1, 0] * 3
    a = _run(make(**kw), actions, seed=5)
    b = _run(make(**kw), actions, seed=5)
    c = _run(make(**kw), actions, seed=6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:3], c[:3])
    env = make(**kw)
    first, _ = env.reset(seed=9)
    env.step(1)
    again, _ = env.reset(seed=9)
    assert np.array_equal(first, again)


def test_spaces_and_observation():
    env = make(track_half_length=0.5)
    assert env.action_space == gym.spaces.Discrete(2)
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float32
    assert env.observation_space.high[0] == pytest.approx(1.0)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and np.all(np.abs(obs) <= 0.05)
    assert np.allclose(obs, info["state"], atol=1e-7)  # no noise: the true state
    cont = make(action_type="continuous")
    assert cont.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_bang_bang_actions_push_the_cart():
    env = make().unwrapped
    env.reset(seed=0)
    x0 = env.state[0]
    for _ in range(5):
        env.step(1)
    assert env.state[0] > x0 + 0.01
    env.reset(seed=0)
    for _ in range(5):
        env.step(0)
    assert env.state[0] < x0 - 0.01


def test_continuous_actions_match_a_rollout():
    """The env and ``rollout_batch`` are the same simulation."""
    params = {"cart_viscous": 1.0, "cart_coulomb": 0.3, "motor_tau": 0.04, "deadband": 0.1}
    env = make(action_type="continuous", params=params, latency_s=0.02).unwrapped
    _, info = env.reset(seed=1)
    u = np.random.default_rng(0).uniform(-1, 1, 8)
    states = [info["state"]]
    for a in u:
        _, _, terminated, _, info = env.step(np.array([a], dtype=np.float32))
        states.append(info["state"])
        if terminated:
            break
    n = len(states) - 1
    res = rollout_batch(env.params, x0=states[0], controls=u[:n].astype(np.float32), control_period=0.02,
                        effects=env.effects)
    assert np.abs(res.states[0] - np.array(states)).max() < 1e-9
    clipped = make(action_type="continuous").unwrapped
    clipped.reset(seed=2)
    clipped.step(np.array([5.0], dtype=np.float32))
    ref = make(action_type="continuous").unwrapped
    ref.reset(seed=2)
    ref.step(np.array([1.0], dtype=np.float32))
    assert np.array_equal(clipped.state, ref.state)


def test_observation_latency_in_steps():
    actions = [1, 1, 0, 1, 0, 0, 1, 1]
    now = _run(make(), actions, seed=3)
    late = _run(make(latency_steps=2), actions, seed=3)
    assert np.array_equal(late[2:], now[:-2])
    assert np.array_equal(late[1], now[0]) and np.array_equal(late[0], now[0])


def test_actuator_latency_in_seconds():
    env = make(latency_s=0.04).unwrapped
    # the RK4 model's delay is latency + h/2: the interpolated ctrl history's one-step ramp
    # is centred on the delayed edge (mujoco_model.actuator_timing_continuous)
    h = float(env.model.opt.timestep)
    assert env.model.actuator_delay[0] == pytest.approx(0.04 + 0.5 * h) and env.params["latency"] == 0.04
    assert "latency" in env.effects
    zero = make(action_type="continuous").unwrapped
    env.reset(seed=0)
    zero.reset(seed=0)
    # for 0.04 s (2 control periods) the motor sees the command history (0), but for the
    # ramp's first half (its last RK4 stage of the second period)
    dv = []
    for k in range(3):
        env.step(1)
        zero.step(np.array([0.0], dtype=np.float32))
        dv.append(env.state[1] - zero.state[1])
        if k < 1:
            assert np.allclose(env.state, zero.state, rtol=0, atol=1e-12)
    assert 0 < dv[1] < 0.1 * dv[2] and dv[2] > 0.01, dv


def test_sensor_noise_per_channel():
    env = make(sensor_noise=[0.0, 0.0, 0.01, 0.0]).unwrapped
    obs, info = env.reset(seed=0)
    diffs = []
    for _ in range(30):
        obs, _, terminated, _, info = env.step(env.action_space.sample())
        diffs.append(obs - info["state"])
        if terminated:
            obs, info = env.reset()
    d = np.array(diffs)
    assert np.all(np.abs(d[:, [0, 1, 3]]) < 1e-6)
    assert 0.003 < d[:, 2].std() < 0.03


def test_termination_at_angle_and_track_limit():
    env = make().unwrapped
    env.reset(seed=0)
    env.data.qpos[1] = THETA_THRESHOLD + 0.01
    _, reward, terminated, truncated, _ = env.step(1)
    assert terminated and not truncated and reward == 1.0
    env.reset(seed=0)
    env.data.qpos[0] = env.track_half_length - 0.002
    env.data.qvel[0] = 0.5
    terminated = False
    for _ in range(10):
        _, _, terminated, _, info = env.step(1)
        if terminated:
            break
    assert terminated and abs(info["state"][2]) < THETA_THRESHOLD
    assert abs(info["state"][0]) >= env.track_half_length - 1e-3
    with pytest.warns(UserWarning, match="terminated"):
        _, reward, _, _, _ = env.step(1)
    assert reward == 0.0


def test_falls_without_control_and_truncates_with_it():
    env = make()
    env.reset(seed=0)
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(1)
        steps += 1
        if terminated or truncated:
            break
    assert terminated and steps < 100
    # a PD balance controller on the (noise-free) observation reaches the time limit
    env = make(action_type="continuous", max_episode_steps=60, track_half_length=1.0)
    obs, _ = env.reset(seed=1)
    for k in range(60):
        x, xd, th, thd = obs
        u = np.clip(8.0 * th + 1.2 * thd + 0.6 * x + 0.8 * xd, -1, 1)
        obs, _, terminated, truncated, _ = env.step(np.array([u], dtype=np.float32))
        if terminated or truncated:
            break
    assert truncated and not terminated and k == 59


def test_identified_values_and_effects():
    env = make(params={"mass_cart": 0.8, "cart_viscous": 2.0}, effects="cart_viscous").unwrapped
    assert env.params["mass_cart"] == 0.8 and env.params["cart_viscous"] == 2.0
    assert env.params["cart_coulomb"] == 0.0 and env.effects == ("cart_viscous",)
    from s2r_sysid.sim.mujoco_model import read_field

    # half on the slider joint (implicit), half on its passive tendon (explicit)
    assert env.model.dof_damping[0] == 1.0 and read_field(env.model, "cart_viscous") == 2.0
    off = make(params={"cart_viscous": 2.0}, effects="none").unwrapped
    assert off.params["cart_viscous"] == 0.0


@pytest.mark.parametrize("kwargs, match", [
    ({"control_period": 0.003}, "control_period"),
    ({"action_type": "analog"}, "action_type"),
    ({"sensor_noise": [0.1, 0.2]}, "sensor_noise"),
    ({"latency_steps": -1}, "latency_steps"),
    ({"latency_s": 5.0}, r"latency = 5 .*\[0, 1\]"),
    ({"params": {"mass_kart": 1.0}}, "mass_kart"),
    ({"effects": "backlash"}, "backlash"),
    ({"track_half_length": 100.0}, "track_half_length"),
    ({"render_mode": "vr"}, "render_mode"),
    ({"render_mode": "rgb_array", "render_width": 5000}, "5000x480"),
])
def test_bad_knobs_give_one_line_errors(kwargs, match):
    with pytest.raises(S2RError, match=match) as exc:
        CartPoleMuJoCoEnv(**kwargs)
    assert "\n" not in str(exc.value)


def test_bad_action():
    env = make().unwrapped
    env.reset(seed=0)
    with pytest.raises(S2RError, match="Discrete"):
        env.step(3)


def test_docstring_follows_gymnasium_layout():
    doc = CartPoleMuJoCoEnv.__doc__
    sections = ["## Description", "## Action Space", "## Observation Space", "## Rewards", "## Starting State",
                "## Episode End", "## Arguments", "## Version History"]
    positions = [doc.index(s) for s in sections]
    assert positions == sorted(positions)
    for unit in ("| m ", "| m/s ", "| rad ", "| rad/s "):
        assert unit in doc
    # the Arguments table names exactly the constructor's options, with their defaults
    import inspect
    import re

    table = doc[doc.index("## Arguments"):doc.index("## Version History")]
    rows = {m.group(1): m.group(2).strip() for m in re.finditer(r"^\s*\| `(\w+)`\s*\|[^|]*\|([^|]*)\|", table, re.M)}
    params = inspect.signature(CartPoleMuJoCoEnv.__init__).parameters
    options = {n: p.default for n, p in params.items() if n not in ("self", "render_mode")}
    assert set(rows) == set(options)
    for name, default in options.items():
        stated = rows[name]
        if isinstance(default, str):
            assert stated.startswith(f'"{default}"'), (name, stated)
        elif default is None or isinstance(default, (int, float)) and not isinstance(default, bool):
            if name == "theta_threshold":
                assert stated == f"{math.degrees(default):g} deg", stated
            else:
                assert stated.split()[0] == repr(default), (name, stated)
        elif default == ():
            assert stated == "()", stated
    # the numbers in the text are the code's
    env = CartPoleMuJoCoEnv()
    assert "(-12 deg, 12 deg)" in doc and math.isclose(math.degrees(THETA_THRESHOLD), 12.0)
    assert f"{MAX_EPISODE_STEPS} steps" in doc and gym.envs.registry[ENV_ID].max_episode_steps == MAX_EPISODE_STEPS
    from s2r_sysid.sim.env import TRACK_TOLERANCE

    assert f"track_half_length - {TRACK_TOLERANCE * 1000:g} mm" in doc
    high = env.observation_space.high
    assert high[0] == np.float32(2 * env.track_half_length) and "2 * track_half_length" in doc
    assert all(f"| {text} " in doc for text in ("10", "pi", "50"))
    np.testing.assert_allclose(high[1:], [10, math.pi, 50], rtol=1e-6)
    assert env.observation_space.dtype == np.float32 and "A ``float32`` array of shape ``(4,)``" in doc
    assert env.action_space == gym.spaces.Discrete(2) and "``Discrete(2)``" in doc
    assert CartPoleMuJoCoEnv(action_type="continuous").action_space == gym.spaces.Box(-1, 1, (1,), np.float32)
    assert "``Box(-1, 1, (1,), float32)``" in doc


def test_the_training_env_has_the_stribeck_dip():
    """The env is built from the MJCF writers: with ``stribeck`` on, its model carries the
    dip actuator (ctrl 0) and the cart moves as rollout_batch says, not as plain Coulomb."""
    from s2r_sysid.effects import builtin_catalogue

    cat = builtin_catalogue()
    u = 0.15 * np.sin(np.arange(15) / 3.0)
    xs = []
    for excess in (0.0, 0.5):
        p = cat.nominal().replace(cart_coulomb=0.3, cart_static_excess=excess, stribeck_velocity=0.05)
        env = CartPoleMuJoCoEnv(params=p, effects="cart_coulomb,stribeck", action_type="continuous")
        assert env.model.nu == (2 if excess else 1)
        env.reset(seed=0)
        start = env.data.qpos.copy(), env.data.qvel.copy()
        x = [float(env.step(np.array([v]))[0][0]) for v in u]
        xs.append(np.array(x))
        ref = rollout_batch(p, x0=[start[0][0], start[1][0], start[0][1], start[1][1]], controls=u,
                            control_period=env.control_period, effects="cart_coulomb,stribeck", nthread=0)
        assert np.allclose(x, ref.states[0, 1:, 0], atol=1e-6)
    assert np.abs(xs[1] - xs[0]).max() > 1e-3
