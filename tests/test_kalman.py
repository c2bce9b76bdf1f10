"""The Kalman estimator (issue 23, section 1): the filter, its sidecar and its options."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are
from scipy.special import roots_legendre

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig, kalman_design
from s2r_sysid.errors import S2RError

BENCH = {"mass_cart": 0.8, "mass_pole": 0.12, "pole_length": 0.5, "force_max": 6.0, "cart_viscous": 1.5,
         "cart_coulomb": 0.25, "motor_tau": 0.03, "latency": 0.02, "gyro_bias": 0.02}
BENCH_EFFECTS = ("cart_viscous", "cart_coulomb", "motor_lag", "latency")


def _kalman(effects=BENCH_EFFECTS, **kw):
    kw.setdefault("noise", (1e-3, 0.02))
    return EstimatorConfig(params=BENCH, effects=effects, method="kalman", **kw)


# --- the filter --------------------------------------------------------------------------------

@pytest.mark.parametrize("effects", [("cart_viscous",), ("cart_viscous", "motor_lag", "latency"),
                                     ("cart_viscous", "gyro_bias")])
def test_steady_state_covariance_is_the_riccati_equations(effects):
    """At a constant frame interval the filter's covariance converges to the one of the
    discrete algebraic Riccati equation of the ZOH model (process noise integrated here
    independently, by quadrature)."""
    cfg = _kalman(effects, predictor="none", history=0)
    k = kalman_design(cfg)
    dt = 0.02
    phi = expm(k.a * dt)
    nodes, weights = roots_legendre(16)  # Gauss-Legendre: exact to rounding for this smooth integrand
    qd = sum(w * dt / 2 * expm(k.a * s) @ k.q @ expm(k.a * s).T for s, w in zip(dt / 2 * (nodes + 1), weights))
    p_prior = solve_discrete_are(phi.T, k.c.T, qd, k.r)
    p_post = p_prior - p_prior @ k.c.T @ np.linalg.solve(k.c @ p_prior @ k.c.T + k.r, k.c @ p_prior)
    est = Estimator(cfg)
    rng = np.random.default_rng(1)
    for i in range(400):
        est.observe(dt * (i + 1), 0.001 * rng.standard_normal(), 0.02 * rng.standard_normal())
        if i == 0 and "gyro_bias" in effects:
            # the drift rate's variance converges as 1/t, not geometrically: check the
            # Riccati solution is the filter's fixed point instead
            est.covariance = p_post.copy()
        est.record(float(rng.uniform(-1, 1)))
    np.testing.assert_allclose(est.covariance, p_post, rtol=1e-6, atol=1e-14)


def test_steady_state_covariance_differs_when_the_noise_does():
    """The comparison above can fail: another measurement noise gives another covariance."""
    a, b = Estimator(_kalman(predictor="none")), Estimator(_kalman(predictor="none", noise=(1e-3, 0.002)))
    for e in (a, b):
        for i in range(100):
            e.observe(0.02 * (i + 1), 0.0, 0.0)
            e.record(0.0)
    assert a.covariance[3, 3] > 4 * b.covariance[3, 3]


def _closed_loop(effects, *, noise=(1e-3, 0.02), period=0.02, frames=250, seed=0, true_params=None,
                 jitter=0.0):
    """Velocity errors of both estimators on one noisy episode balanced by the LQR reference."""
    from s2r_sysid.sim.env import CartPoleMuJoCoEnv
    from s2r_sysid.control import ReferenceController

    ests = {m: Estimator(EstimatorConfig(params=BENCH, effects=effects, method=m, predictor="none",
                                         **({"noise": noise} if m == "kalman" else {})))
            for m in ("difference", "kalman")}
    env = CartPoleMuJoCoEnv(control_period=period, params=true_params or BENCH, effects=effects,
                            action_type="continuous", sensor_noise=(noise[0], 0.0, noise[1], 0.0),
                            frame_jitter=jitter)
    # designed on BENCH, knowing the true drift rate (the controller removes it from theta)
    ctrl = ReferenceController(params={**BENCH, "gyro_bias": (true_params or BENCH).get("gyro_bias", 0.0)},
                               effects=effects, control_period=period, noise_x=noise[0], noise_theta=noise[1])
    obs, info = env.reset(seed=seed)
    err = {m: [] for m in ests}
    for i in range(frames):
        t = info["time"]
        for m, e in ests.items():
            o = e.observe(t, float(obs[0]), float(obs[2]))
            if i >= 25:  # past the first half second
                err[m].append(np.asarray(o[:4], float) - np.asarray(info["state"][:4], float))
        u = ctrl.act(t, float(obs[0]), float(obs[2]))
        for e in ests.values():
            e.record(u)
        obs, _, term, _, info = env.step(np.array([u], dtype=np.float32))
        assert not term, "the reference fell: the episode says nothing about the estimators"
    return {m: np.sqrt(np.mean(np.square(v), axis=0)) for m, v in err.items()}, ests


def test_filtered_velocity_is_far_better_than_the_difference_at_20_mrad():
    """20 mrad of angle noise at 20 ms frames is 1 rad/s of difference velocity noise."""
    rms, _ = _closed_loop(BENCH_EFFECTS, jitter=0.004)
    assert rms["difference"][3] > 0.8
    assert rms["kalman"][3] < 0.3 * rms["difference"][3]
    assert rms["kalman"][1] < 0.5 * rms["difference"][1]
    assert rms["kalman"][2] < rms["difference"][2]


def test_gyro_drift_is_estimated_not_subtracted_open_loop():
    """The model's drift rate is off by half; the filter finds the true one from the data."""
    effects = ("cart_viscous", "gyro_bias")
    true = dict(BENCH, gyro_bias=0.03)
    rms, ests = _closed_loop(effects, true_params=true, frames=500, noise=(1e-3, 0.002))
    kal = ests["kalman"]
    i = kal._kalman.states.index("drift_rate")
    assert abs(kal.mean[i] - 0.03) < abs(BENCH["gyro_bias"] - 0.03) / 2
    assert rms["kalman"][2] < rms["difference"][2]  # theta: open-loop subtraction drifts away


def test_first_frame_and_the_predictor_start_from_the_filtered_state():
    e = Estimator(_kalman())
    o = e.observe(0.0, 0.01, 0.005)
    assert o[0] == pytest.approx(0.01, abs=1e-5) and o[2] == pytest.approx(0.005, abs=1e-3)
    for i in range(1, 5):
        e.observe(0.02 * i, 0.0, 0.0)
        e.record(1.0)
    pred = e.observe(0.1, 0.0, 0.0)
    np.testing.assert_allclose(pred[:4], e.state, rtol=1e-6, atol=1e-9)  # the observation is the prediction
    assert pred[1] > e.mean[1]  # sent +1 commands still to act push the predicted cart to +x


# --- training environment and runner ----------------------------------------------------------

def test_environment_and_runner_give_the_same_observation_bit_for_bit(tmp_path):
    """The runner rebuilt from the written policy.json sees in the training environment's
    measurements exactly what the environment showed the policy."""
    from s2r_sysid.deploy.runner import PolicyRunner, PolicySpec
    from s2r_sysid.randomize.envs import RigObservationEnv

    effects = BENCH_EFFECTS + ("gyro_bias",)
    cfg = _kalman(effects)
    env = RigObservationEnv(params=BENCH, effects=effects, estimator=cfg, sensor_noise=(0.001, 0.02),
                            frame_jitter=0.004)
    PolicySpec(cfg, env.levels, 0.02, {"params": BENCH}).write(tmp_path / "policy.json")
    spec = PolicySpec.read(tmp_path / "policy.json")
    assert spec.estimator == cfg
    rng = np.random.default_rng(0)
    actions = [int(a) for a in rng.integers(2, size=60)]
    seen = []

    def predict(obs):
        seen.append(obs.copy())
        return actions[len(seen) - 1]

    runner = PolicyRunner(spec, predict)
    obs, info = env.reset(seed=3)
    got = [obs]
    measured = [(info["time"], *env.inner._obs_buffer[-1][[0, 2]])]
    for a in actions[:-1]:
        obs, _, term, trunc, info = env.step(a)
        got.append(obs)
        measured.append((info["time"], *env.inner._obs_buffer[-1][[0, 2]]))
        if term or trunc:
            break
    runner.reset()
    for t, x, th in measured:
        runner.act(t, float(x), float(th))
    assert len(set(np.round(np.diff([m[0] for m in measured]), 6))) > 1  # jittered frames
    np.testing.assert_array_equal(np.array(seen), np.array(got))
    # and the filter is on: the observation is not the measurement
    assert not np.allclose([g[0] for g in got], [m[1] for m in measured], atol=1e-9)


def test_policy_json_round_trips_the_estimator(tmp_path):
    from s2r_sysid.deploy.runner import PolicySpec

    cfg = _kalman(BENCH_EFFECTS + ("gyro_bias",))
    PolicySpec(cfg, (-1.0, 1.0), 0.02).write(tmp_path / "policy.json")
    doc = json.loads((tmp_path / "policy.json").read_text())
    est = doc["observation"]["estimator"]
    assert est["method"] == "kalman" and est["noise"] == {"x": 1e-3, "theta": 0.02}
    k = kalman_design(cfg)
    assert est["kalman"]["states"] == ["x", "x_dot", "theta", "theta_dot", "force", "drift", "drift_rate"]
    np.testing.assert_array_equal(np.array(est["kalman"]["A"]), k.a)
    np.testing.assert_array_equal(np.array(est["kalman"]["R"]), k.r)
    back = PolicySpec.read(tmp_path / "policy.json")
    assert back.estimator == cfg and back.to_json() == PolicySpec(cfg, (-1.0, 1.0), 0.02).to_json()
    # a sidecar without the key (an older policy) is the difference estimator
    del est["method"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    old = PolicySpec.read(tmp_path / "old.json").estimator
    assert old.method == "difference" and old == EstimatorConfig(params=BENCH, effects=cfg.effects,
                                                                 noise=cfg.noise)


def _edited(tmp_path, key, value):
    from s2r_sysid.deploy.runner import PolicySpec

    PolicySpec(_kalman(), (-1.0, 1.0), 0.02).write(tmp_path / "policy.json")
    doc = json.loads((tmp_path / "policy.json").read_text())
    doc["observation"]["estimator"]["kalman"][key] = value
    (tmp_path / "policy.json").write_text(json.dumps(doc))
    return tmp_path / "policy.json"


@pytest.mark.parametrize("key, value, needle", [
    ("A", np.zeros((4, 4)).tolist(), r"kalman.A' has shape \(4, 4\).*gives \(5, 5\)"),
    ("R", [[1e-6]], r"kalman.R' has shape \(1, 1\)"),
    ("Q", np.eye(5).tolist(), "kalman.Q' differs"),
    ("states", ["x", "x_dot", "theta", "theta_dot"], "kalman.states' is"),
    ("C", "abc", "kalman.C' must be a numeric matrix"),
])
def test_a_sidecar_whose_matrices_do_not_match_its_model_is_refused(tmp_path, key, value, needle):
    from s2r_sysid.deploy.runner import PolicySpec

    p = _edited(tmp_path, key, value)
    with pytest.raises(S2RError, match=needle) as err:
        PolicySpec.read(p)
    assert "\n" not in str(err.value) and "policy.json" in str(err.value) and "estimator.kalman" in str(err.value)


# --- options ------------------------------------------------------------------------------------

@pytest.mark.parametrize("noise", [(-0.001, 0.02), (math.nan, 0.02), (0.001, math.inf), (0.001,)])
def test_a_bad_measurement_noise_override_is_one_line(tmp_path, noise):
    from s2r_sysid.randomize.train import TrainConfig

    with pytest.raises(S2RError, match="--estimator-noise") as err:
        TrainConfig(out=tmp_path / "o", estimator="kalman", estimator_noise=noise)
    assert "\n" not in str(err.value)
    with pytest.raises(S2RError, match="estimator noise") as err:
        _kalman(noise=noise)
    assert "\n" not in str(err.value)


def test_estimator_options_are_checked_before_work(tmp_path):
    from s2r_sysid.randomize.train import TrainConfig

    with pytest.raises(S2RError, match="--estimator 'ekf'"):
        TrainConfig(out=tmp_path / "o", estimator="ekf")
    with pytest.raises(S2RError, match="needs --estimator kalman"):
        TrainConfig(out=tmp_path / "o", estimator_noise=(0.001, 0.002))
    with pytest.raises(S2RError, match="velocity_smoothing"):
        _kalman(velocity_smoothing=0.5)


def test_the_filter_noise_comes_from_the_fit_unless_overridden(tmp_path):
    from s2r_sysid.identify.result import read_fit
    from s2r_sysid.randomize.train import TrainConfig, estimator_for, resolve_model

    src = json.loads(open("docs/results/ini/identified.json").read())
    src["noise"] = {"x": 0.0004, "theta": 0.003}
    (tmp_path / "identified.json").write_text(json.dumps(src))
    assert read_fit(tmp_path / "identified.json").noise == (0.0004, 0.003)
    cfg = TrainConfig(out=tmp_path / "o", params=tmp_path / "identified.json", estimator="kalman",
                      sensor_noise=(0.01, 0.01))
    model = resolve_model(cfg)
    assert estimator_for(cfg, model).noise == (0.0004, 0.003)  # --sensor-noise is the environment's
    over = TrainConfig(out=tmp_path / "o", params=tmp_path / "identified.json", estimator="kalman",
                       estimator_noise=(0.002, 0.03))
    assert estimator_for(over, model).noise == (0.002, 0.03)
    diff = TrainConfig(out=tmp_path / "o", params=tmp_path / "identified.json")
    assert estimator_for(diff, model).method == "difference" and estimator_for(diff, model).noise is None


def test_identified_json_noise_round_trips_and_is_optional(tmp_path):
    import dataclasses

    from s2r_sysid.identify.result import read_fit

    fit = read_fit("docs/results/ini/identified.json")
    assert fit.noise is None  # an older file: the documented default applies
    fit2 = dataclasses.replace(fit, noise=(0.0005, 0.004))
    fit2.write(tmp_path / "a.json")
    assert read_fit(tmp_path / "a.json").noise == (0.0005, 0.004)
    doc = json.loads((tmp_path / "a.json").read_text())
    doc["noise"] = {"x": -1, "theta": 0.004}
    (tmp_path / "b.json").write_text(json.dumps(doc))
    with pytest.raises(S2RError, match="field 'noise.x'") as err:
        read_fit(tmp_path / "b.json")
    assert "\n" not in str(err.value)


def test_a_fit_records_its_residual_scale_per_channel():
    """``fit`` writes ``noise``: about the measurement noise of the logs (1 mm, 4 mrad here)."""
    from s2r_sysid.identify.fit import fit_episodes
    from tests.conftest import simulate_episode

    ep = simulate_episode(duration=6.0, noise=(0.001, 0.004), seed=2)
    out = fit_episodes([ep], effects=(), progress=None, analyse_fit=False)
    nx, nth = out.result.noise
    assert 0.0007 < nx < 0.0014 and 0.0028 < nth < 0.0056
    assert out.result.to_json()["noise"] == {"x": nx, "theta": nth}
