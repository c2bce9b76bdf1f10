"""The Gymnasium baseline against Gymnasium's own CartPoleEnv, and its batch form."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from s2r_sysid.errors import S2RError
from s2r_sysid.params import ParameterSet
from s2r_sysid.sim.gym_baseline import (
    GYMNASIUM_GRAVITY,
    GYMNASIUM_PARAMS,
    GYMNASIUM_TAU,
    GymnasiumModel,
    action_to_command,
    gym_rollout,
    gym_step,
)

TOL = 1e-9


def test_constants_match_gymnasium():
    env = CartPoleEnv()
    assert GYMNASIUM_PARAMS["mass_cart"] == env.masscart
    assert GYMNASIUM_PARAMS["mass_pole"] == env.masspole
    assert GYMNASIUM_PARAMS["pole_length"] == 2 * env.length  # ours is the full rod
    assert GYMNASIUM_PARAMS["force_max"] == env.force_mag
    assert GYMNASIUM_TAU == env.tau and GYMNASIUM_GRAVITY == env.gravity
    assert env.kinematics_integrator == "euler"
    for d in GYMNASIUM_PARAMS.definitions:
        if d.effect is not None:
            assert GYMNASIUM_PARAMS[d.name] == d.off_value, d.name


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_episode_matches_gymnasium(seed):
    """Same seed, same random actions: our state equals Gymnasium's at every step."""
    env = CartPoleEnv()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    model = GymnasiumModel()
    ours = np.array(env.state, dtype=float)
    steps = 0
    for a in rng.integers(0, 2, 300):
        _, _, terminated, _, _ = env.step(int(a))
        ours = model.step(ours, action_to_command(a))
        assert np.max(np.abs(ours - env.state)) <= TOL
        steps += 1
        if terminated:
            break
    assert steps >= 8


def test_random_states_and_actions_match_gymnasium():
    """Single steps from states well away from upright (Gymnasium integrates any state)."""
    rng = np.random.default_rng(42)
    env = CartPoleEnv()
    env.reset(seed=0)
    states = rng.uniform([-2, -3, -np.pi, -6], [2, 3, np.pi, 6], size=(200, 4))
    actions = rng.integers(0, 2, 200)
    expected = []
    for s, a in zip(states, actions):
        env.state = s.copy()
        env.steps_beyond_terminated = None
        env.step(int(a))
        expected.append(np.array(env.state))
    got = GymnasiumModel().step(states, action_to_command(actions))
    assert np.max(np.abs(got - np.array(expected))) <= TOL


def test_batch_equals_per_env():
    rng = np.random.default_rng(7)
    sets = [GYMNASIUM_PARAMS.replace(mass_cart=float(rng.uniform(0.5, 2)), mass_pole=float(rng.uniform(0.05, 0.3)),
                                     pole_length=float(rng.uniform(0.5, 1.5)), force_max=float(rng.uniform(5, 15)))
            for _ in range(6)]
    x0 = rng.uniform(-0.1, 0.1, size=(6, 4))
    u = rng.uniform(-1, 1, size=(6, 40))
    batch = GymnasiumModel(sets).rollout(x0, u)
    for i, p in enumerate(sets):
        single = GymnasiumModel(p).rollout(x0[i], u[i])
        assert np.array_equal(batch[i], single[0])
    # step by step, structure-of-arrays, and the function forms agree
    s = x0.copy()
    soa = tuple(x0[:, i].copy() for i in range(4))
    for k in range(u.shape[1]):
        s = GymnasiumModel(sets).step(s, u[:, k])
        soa = GymnasiumModel(sets).step_components(*soa, u[:, k])
    assert np.array_equal(s, batch[:, -1])
    assert np.array_equal(np.stack(soa, axis=1), batch[:, -1])
    assert np.array_equal(gym_rollout(x0, u, params=sets), batch)
    assert np.array_equal(gym_step(x0, u[:, 0], params=sets), batch[:, 1])


def test_one_param_set_broadcasts_over_states():
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-0.05, 0.05, size=(5, 4))
    u = action_to_command(rng.integers(0, 2, (5, 30)))
    out = GymnasiumModel().rollout(x0, u)
    assert out.shape == (5, 31, 4)
    for i in range(5):
        assert np.array_equal(out[i], GymnasiumModel().rollout(x0[i], u[i])[0])


def test_rig_parameters_change_the_dynamics():
    rig = ParameterSet.nominal()
    x0 = np.array([0.0, 0.0, 0.05, 0.0])
    u = np.ones(20)
    a = GymnasiumModel().rollout(x0, u)
    b = GymnasiumModel(rig).rollout(x0, u)
    assert not np.allclose(a, b)
    # effect parameters are ignored: the baseline is frictionless and delay-free
    c = GymnasiumModel(rig.replace(cart_viscous=5.0, latency=0.1)).rollout(x0, u)
    assert np.array_equal(b, c)


def test_simulate_gives_a_rollout_result():
    x0 = np.array([0.0, 0.0, 0.02, 0.0])
    u = np.array([1.0, -1.0, 1.0, 1.0, -1.0])
    res = GymnasiumModel().simulate(x0, u)
    assert res.model == "gymnasium" and res.states.shape == (1, 6, 4)
    assert np.array_equal(res.states[0], GymnasiumModel().rollout(x0, u)[0])
    assert np.allclose(res.t, np.arange(6) * 0.02)
    slow = GymnasiumModel().simulate(x0, u, control_period=0.04)
    assert np.array_equal(slow.states[0], GymnasiumModel().rollout(x0, np.repeat(u, 2))[0, ::2])
    with pytest.raises(S2RError, match="whole number"):
        GymnasiumModel().simulate(x0, u, control_period=0.03)


def test_bad_inputs():
    with pytest.raises(S2RError, match="0 or 1"):
        action_to_command([0, 2])
    with pytest.raises(S2RError, match="shape"):
        GymnasiumModel().step(np.zeros(3), 1.0)
    with pytest.raises(S2RError, match="tau"):
        GymnasiumModel(tau=-0.01)
    with pytest.raises(S2RError, match="batch"):
        GymnasiumModel([GYMNASIUM_PARAMS] * 3).rollout(np.zeros((2, 4)), np.zeros((2, 5)))
    with pytest.raises(S2RError, match="mass_cart"):
        GymnasiumModel({"mass_cart": -1.0})
