"""The frontier study's reference controller (LQR + steady-state Kalman filter on the true
model with its dead time), on the MuJoCo environment at several frame periods."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from s2r_sysid.identify.model import nominal_model
from s2r_sysid.errors import S2RError
from s2r_sysid.sim.env import CartPoleMuJoCoEnv
from s2r_sysid.control import ReferenceController

EFFECTS = ("cart_viscous", "pivot_damping", "latency")
SEEDS = range(5)


@pytest.fixture(scope="module")
def values():
    return dict(nominal_model().values)


def survived(values, period, latency, noise_theta, *, design_latency=None, noise_x=1e-3, duration=10.0):
    """Episodes of ``duration`` s (seeds 0..4) that end without termination."""
    env = CartPoleMuJoCoEnv(control_period=period, params=values, effects=EFFECTS, action_type="continuous",
                            latency_s=latency, sensor_noise=(noise_x, 0, noise_theta, 0),
                            track_half_length=0.6, theta_threshold=math.radians(12))
    ctl = ReferenceController(params=values, effects=EFFECTS, control_period=period,
                              latency=latency if design_latency is None else design_latency,
                              noise_x=noise_x, noise_theta=noise_theta)
    assert ctl.control_period == period
    n = int(round(duration / period))
    count = 0
    for seed in SEEDS:
        obs, info = env.reset(seed=seed)
        ctl.reset()
        terminated = False
        for _ in range(n):
            u = ctl.act(info["time"], float(obs[0]), float(obs[2]))
            assert -1.0 <= u <= 1.0
            obs, _, terminated, _, info = env.step(np.array([u]))
            if terminated:
                break
        count += not terminated
    return count


def test_fast_frames_no_latency_always_balance(values):
    assert survived(values, 0.02, 0.0, 0.002) == 5


def test_one_frame_latency_needs_the_delay_in_the_model(values):
    # measured (seeds 0..9): 10/10 with the delay modelled, 0/10 when designed for none
    assert survived(values, 0.1, 0.1, 0.002) >= 4
    assert survived(values, 0.1, 0.1, 0.002, design_latency=0.0) <= 1


def test_slow_frames_with_latency_and_noise_fall(values):
    # the frontier: 0.5 s frames, one frame of dead time, 20 mrad noise
    assert survived(values, 0.5, 0.5, 0.02) <= 1


@pytest.mark.parametrize("kw, name", [({"control_period": 0}, "control_period"),
                                      ({"control_period": float("inf")}, "control_period"),
                                      ({"latency": -1}, "latency"),
                                      ({"latency": 6.0}, "latency"),
                                      ({"noise_theta": float("nan")}, "noise_theta"),
                                      ({"noise_x": -1e-3}, "noise_x")])
def test_bad_arguments_name_the_argument(values, kw, name):
    args = dict(params=values, effects=EFFECTS, control_period=0.02)
    args.update(kw)
    with pytest.raises(S2RError, match=name) as err:
        ReferenceController(**args)
    assert "\n" not in str(err.value)


def _exact_step(a, b, s0, u_old, u_new, period, frac):
    """s(T) of ds/dt = A s + B u, u = u_old on [0, frac), u_new on [frac, T)."""
    def rhs(u):
        return lambda t, s: a @ s + b[:, 0] * u
    mid = solve_ivp(rhs(u_old), (0.0, frac), s0, rtol=1e-11, atol=1e-13).y[:, -1] if frac > 0 else s0
    return solve_ivp(rhs(u_new), (frac, period), mid, rtol=1e-11, atol=1e-13).y[:, -1]


@pytest.mark.parametrize("effects", [EFFECTS, EFFECTS + ("motor_lag",)])
def test_fractional_delay_model_is_the_exact_discretisation(values, effects):
    from s2r_sysid.effects import default_catalogue
    from s2r_sysid.control import continuous_model

    period = 0.1
    a, b = continuous_model(values, default_catalogue().active(effects))
    n = a.shape[0]
    s0 = np.array([0.05, -0.2, 0.03, 0.4, 0.3][:n])
    u_prev, u_now = 0.7, -0.4
    # L = T/2: d = 0, f = T/2, the buffer holds u_{k-1}, which acts first
    ctl = ReferenceController(params=values, effects=effects, control_period=period, latency=0.5 * period)
    assert (ctl.delay_frames, ctl.delay_fraction) == (0, pytest.approx(0.05))
    z1 = ctl.a_aug @ np.r_[s0, u_prev] + ctl.b_aug[:, 0] * u_now
    np.testing.assert_allclose(z1[:n], _exact_step(a, b, s0, u_prev, u_now, period, 0.05), rtol=1e-7, atol=1e-9)
    assert z1[n] == u_now  # the buffer shifts the command in
    # the limits: no delay (u_now acts at once), one whole frame (u_prev acts all frame)
    c0 = ReferenceController(params=values, effects=effects, control_period=period, latency=0.0)
    assert c0.a_aug.shape == (n, n)
    np.testing.assert_allclose(c0.a_aug @ s0 + c0.b_aug[:, 0] * u_now,
                               _exact_step(a, b, s0, u_now, u_now, period, 0.0), rtol=1e-7, atol=1e-9)
    c1 = ReferenceController(params=values, effects=effects, control_period=period, latency=period)
    assert (c1.delay_frames, c1.delay_fraction) == (1, 0.0)
    z1 = c1.a_aug @ np.r_[s0, u_prev] + c1.b_aug[:, 0] * u_now
    np.testing.assert_allclose(z1[:n], _exact_step(a, b, s0, u_prev, u_prev, period, 0.0), rtol=1e-7, atol=1e-9)
    # continuity: a dead time just short of a frame is the whole-frame model
    c9 = ReferenceController(params=values, effects=effects, control_period=period, latency=period * (1 - 1e-7))
    np.testing.assert_allclose(c9.gamma1, c1.gamma0, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(c9.gamma0, 0.0, atol=1e-5)


def test_reset_forgets_the_episode(values):
    ctl = ReferenceController(params=values, effects=EFFECTS, control_period=0.1, latency=0.1)
    first = [ctl.act(0.1 * k, 0.01 * k, 0.02) for k in range(5)]
    ctl.reset()
    assert [ctl.act(0.1 * k, 0.01 * k, 0.02) for k in range(5)] == first


def test_the_linearisation_keeps_the_pole_geometry_and_leaves_out_dry_friction():
    """``control.linearise`` (the LQR, the Kalman filter and the virtual rig's balancing
    gain): a tip-mass pole (``pole_inertia``) is another plant at upright rest; dry friction,
    the Stribeck excess included, has no linearisation there and is left out (its tanh, 10 mm/s
    wide, would be read as a huge viscous term)."""
    from s2r_sysid.control import linearise
    from s2r_sysid.effects import builtin_catalogue

    cat = builtin_catalogue()
    tip = dict(cat.params({"pole_com_ratio": 1.4, "pole_gyration_ratio": 0.2}).with_effects(["pole_inertia"]))
    a_tip, b_tip = linearise(tip, cat.active(["pole_inertia"]))
    a_rod, b_rod = linearise(tip, ())
    assert abs(a_tip[3, 2] / a_rod[3, 2] - 1) > 0.005 and abs(b_tip[3, 0] / b_rod[3, 0] - 1) > 0.005
    dry = dict(cat.params({"cart_static_excess": 0.3}).with_effects(["cart_coulomb", "stribeck"]))
    a_dry, _ = linearise(dry, cat.active(["cart_coulomb", "stribeck"]))
    a_none, _ = linearise(dry, ())
    assert np.array_equal(a_dry, a_none)
