"""Training, randomisation, the policy sidecar and the shared estimator (issue 10)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig
from s2r_sysid.effects import default_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.randomize.distribution import (Distribution, make_sampler, read_distribution,
                                              default_distribution_path)

BENCH = {"mass_cart": 0.8, "mass_pole": 0.12, "pole_length": 0.5, "force_max": 6.0, "cart_viscous": 1.5,
         "cart_coulomb": 0.25, "motor_tau": 0.03, "latency": 0.02}
BENCH_EFFECTS = ("cart_viscous", "cart_coulomb", "motor_lag", "latency")

def _sampler(stds, **kw):
    return make_sampler(BENCH, stds, effects=BENCH_EFFECTS, control_period=0.02,
                        distribution=kw.pop("distribution", read_distribution()), **kw)


# --- the distribution and its samples ------------------------------------------------------------

def test_shipped_distribution_reads_and_round_trips(tmp_path):
    d = read_distribution()
    assert d.widen > 1 and d.min_rel_spread > 0
    p = tmp_path / "dr.json"
    p.write_text(json.dumps(d.to_json()))
    assert read_distribution(p) == Distribution.from_json(d.to_json(), where=str(p))
    assert default_distribution_path().is_file()


def test_samples_never_leave_the_parameter_bounds():
    cat = default_catalogue()
    # huge stds and an unidentifiable parameter: draws would leave the bounds if not clipped
    stds = {k: 10 * abs(v) + 1.0 for k, v in BENCH.items()}
    s = _sampler(stds, identifiable={"cart_coulomb": False})
    rng = np.random.default_rng(0)
    for _ in range(2000):
        d = s.sample(rng)
        for name, v in d.params.items():
            par = cat.parameter(name)
            assert par.lower <= v <= par.upper, (name, v)
        assert d.control_period > 0 and d.noise_x >= 0 and d.noise_theta >= 0


def test_spread_is_widened_std_with_a_floor_and_off_effects_stay_off():
    d = read_distribution()
    s = _sampler({"mass_cart": 0.001, "force_max": 0.2})
    by = {sp.name: sp for sp in s.spreads}
    assert by["mass_cart"].kind == "normal"
    assert by["mass_cart"].std == pytest.approx(d.min_rel_spread * 0.8)  # the floor wins over 3 x 0.001
    assert by["force_max"].std == pytest.approx(d.widen * 0.2)  # within max_rel_spread: widened
    assert by["latency"].kind == "uniform"  # no std given: the stated range
    assert by["pivot_damping"].kind == "fixed" and by["pivot_damping"].mean == 0.0  # its effect is off
    assert by["gyro_bias"].kind == "fixed"


def test_same_seed_same_samples_different_seed_different():
    s = _sampler({k: 0.1 * v for k, v in BENCH.items()})
    a = [s.sample(np.random.default_rng(7)) for _ in range(3)]
    b = [s.sample(np.random.default_rng(7)) for _ in range(3)]
    c = s.sample(np.random.default_rng(8))
    assert a == b
    assert c.params != a[0].params


def test_a_fit_of_ratios_is_randomised_through_its_ratios():
    # a fit without a known mass or force (identified.json of the firmware recording):
    # masses, force and frictions not identifiable, their ratios known to a few percent
    unknown = ("mass_cart", "mass_pole", "force_max", "cart_viscous", "cart_coulomb")
    ratios = {"force_max/mass_total": (6.52, 0.1), "mass_pole/mass_total": (0.13, 0.005),
              "cart_viscous/mass_total": (1.63, 0.05), "cart_coulomb/mass_total": (0.27, 0.01)}
    s = _sampler({k: 0.01 * v for k, v in BENCH.items()}, identifiable={k: False for k in unknown}, ratios=ratios)
    d = read_distribution()
    rng = np.random.default_rng(1)
    for _ in range(300):
        p = s.sample(rng).params
        total = p["mass_cart"] + p["mass_pole"]
        assert p["mass_pole"] == BENCH["mass_pole"]  # the scale the fit pinned
        for name, (value, std) in ratios.items():
            num = p["mass_pole"] if name.startswith("mass_pole") else p[name.split("/")[0]]
            half = d.clip_sigma * d.spread(value, std)
            assert value - half - 1e-9 <= num / total <= value + half + 1e-9, (name, num / total)
    assert s.to_json()["ratios"]["force_max/mass_total"]["parameter"] == "force_max"
    # without the ratios, each was uniform within 50% on its own: force/mass over a factor of ~6
    old = _sampler({}, identifiable={k: False for k in unknown})
    f = [q["force_max"] / (q["mass_cart"] + q["mass_pole"]) for q in (old.sample(rng).params for _ in range(300))]
    assert max(f) / min(f) > 3


def test_widening_an_ill_determined_parameter_stops_at_max_rel_spread():
    d = Distribution(widen=3.0, min_rel_spread=0.01, max_rel_spread=0.2)
    assert d.spread(10.0, 0.1) == pytest.approx(0.3)  # well determined: widened
    assert d.spread(10.0, 1.0) == pytest.approx(2.0)  # 3 x 1 capped at 20% of the value
    assert d.spread(0.19, 0.2) == pytest.approx(0.2)  # std above 20%: the fit's own std, not 3 x it
    assert d.spread(10.0, 0.0) == pytest.approx(0.1)  # the floor
    assert Distribution(widen=3.0).spread(0.19, 0.2) == pytest.approx(0.6)  # no cap: as before
    assert Distribution.from_json(d.to_json()) == dataclasses_replace_source(d)


def dataclasses_replace_source(d):
    import dataclasses

    return dataclasses.replace(d, source="distribution")


@pytest.mark.parametrize("doc, needle", [
    ({"format": "s2r-dr/2"}, "format"),
    ({"format": "s2r-dr/1", "parameterz": {}}, "parameterz"),
    ({"format": "s2r-dr/1", "parameters": {"widen": -1}}, "parameters.widen"),
    ({"format": "s2r-dr/1", "sensor_noise": {"x": [0.1, 0.0]}}, "sensor_noise.x"),
    ({"format": "s2r-dr/1", "parameters": {"overrides": {"mass_cart": {"low": 30, "high": 40}}}}, "mass_cart"),
])
def test_bad_distribution_files_give_one_line(tmp_path, doc, needle):
    p = tmp_path / "dr.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(S2RError, match=needle) as err:
        make_sampler(BENCH, {}, effects=BENCH_EFFECTS, control_period=0.02, distribution=read_distribution(p))
    assert "\n" not in str(err.value)


# --- the estimator ------------------------------------------------------------------------------

def _config(**kw):
    return EstimatorConfig(params=BENCH, effects=BENCH_EFFECTS, **kw)


def test_predictor_horizon_is_latency_plus_motor_lag_and_switchable():
    assert _config().resolved_horizon() == pytest.approx(0.05)
    assert _config(predictor="none").resolved_horizon() == 0.0
    assert EstimatorConfig.from_json(_config(history=5).to_json()) == _config(history=5)


def test_predictor_moves_the_state_the_way_the_commands_push():
    """Sent +1 commands the motor has not yet acted on push the predicted cart toward +x."""
    pred, raw = Estimator(_config()), Estimator(_config(predictor="none"))
    for e in (pred, raw):
        for k in range(5):
            e.observe(0.02 * k, 0.0, 0.0)
            e.record(1.0)
    a, b = pred.observe(0.1, 0.0, 0.0), raw.observe(0.1, 0.0, 0.0)
    assert b[1] == 0.0 and a[1] > 0.01  # predicted cart velocity from the pending pushes
    assert a[3] < 0  # and the pole tips back, toward -theta
    assert list(a[4:]) == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("effect,extra", [("back_emf", {"back_emf": 2.0}),
                                          ("pole_inertia", {"pole_com_ratio": 1.3, "pole_gyration_ratio": 0.3})])
def test_the_predictor_models_the_motor_and_the_pole_effects(effect, extra):
    """The predictor integrates with every dynamic effect of the model: a back-EMF motor or
    a tip-mass pole predicts another state than the same model without it (once it passed
    only the friction hooks to its RK4 step, and predicted both as the rigid model)."""
    def run(effects):
        e = Estimator(EstimatorConfig(params={**BENCH, "latency": 0.05, **extra}, effects=effects))
        out = None
        for k in range(8):
            out = e.observe(0.02 * k, 0.01 * k, 0.2)
            e.record(1.0)
        return out

    with_it, without = run(("latency", effect)), run(("latency",))
    assert abs(with_it[1] - without[1]) > 1e-4 or abs(with_it[3] - without[3]) > 1e-4, (with_it, without)


def test_scalar_rk4_is_rk4_step_bit_for_bit():
    """The predictor's stepper (``analytic.scalar_rk4``) gives ``rk4_step``'s floats
    exactly, with every kind of effect hook (cart force, pivot torque, motor force, the
    pole's geometry) and without any."""
    from s2r_sysid.sim import analytic
    from s2r_sysid.sim.ops import SCALAR

    cat = default_catalogue()
    rng = np.random.default_rng(5)
    for names in ((), ("cart_viscous",), ("pivot_damping",), ("back_emf",), ("pole_inertia",),
                  ("cart_viscous", "cart_coulomb", "stribeck", "pivot_damping", "back_emf", "pole_inertia")):
        p = dict(cat.params({**BENCH, "pole_com_ratio": 0.9, "pole_gyration_ratio": 1.3, "pivot_damping": 0.004,
                             "back_emf": 2.0, "cart_static_excess": 0.3}).with_effects(names))
        eff = cat.active(names)
        step = analytic.scalar_rk4(p, eff)
        for _ in range(100):
            s = tuple(float(v) for v in rng.normal(0.0, [0.2, 1.0, 2.0, 5.0]))
            f, h = float(rng.uniform(-6, 6)), float(rng.choice([0.005, 0.004, 1e-3 / 3]))
            assert step(s, f, h) == analytic.rk4_step(SCALAR, s, f, h, p, eff), names


class _GenericPredictor(Estimator):
    """The predictor as first written: ``analytic.motor_step`` and ``rk4_step`` each substep."""

    def _predict_state(self, t, s):
        from s2r_sysid.sim import analytic

        pieces, _ = self._pieces(t, t + self._horizon, consume=False)
        p, force = self._p, self._force
        for d, u in pieces:
            n = max(1, int(math.ceil(d / self.config.substep - 1e-9)))
            h = d / n
            for _ in range(n):
                applied = p["force_max"] * u
                if self._lag:
                    applied, force = analytic.motor_step(self._ops, force, applied, h, p["motor_tau"])
                s = analytic.rk4_step(self._ops, s, applied, h, p, self._dyn)
        return tuple(float(v) for v in s)


@pytest.mark.parametrize("effects", [BENCH_EFFECTS, ("cart_viscous", "latency", "deadband"), ("motor_lag",)])
def test_the_predictor_is_bit_for_bit_the_generic_rk4(effects):
    """The estimator's fast predictor gives the generic ``rk4_step`` loop's state exactly,
    over jittered frames and random commands (with and without the motor lag)."""
    cfg = EstimatorConfig(params={**BENCH, "deadband": 0.05}, effects=effects)
    fast, ref = Estimator(cfg), _GenericPredictor(cfg)
    rng = np.random.default_rng(2)
    t = 0.0
    for k in range(60):
        t += 0.02 + float(rng.uniform(-0.003, 0.003))
        x, th = float(rng.normal(0, 0.1)), float(rng.normal(0, 0.2))
        a, b = fast.observe(t, x, th), ref.observe(t, x, th)
        assert fast.state.tolist() == ref.state.tolist() and a.tolist() == b.tolist()
        u = float(rng.choice([-1.0, -0.3, 0.0, 1.0]))
        fast.record(u)
        ref.record(u)
    assert abs(fast.state[1] - x) > 0  # it predicted something


def test_estimator_unwraps_theta_and_removes_identified_drift():
    cfg = EstimatorConfig(params={**BENCH, "gyro_bias": 0.1}, effects=("gyro_bias",), predictor="none")
    e = Estimator(cfg)
    e.observe(0.0, 0.0, math.pi - 0.01)
    o = e.observe(1.0, 0.0, -math.pi + 0.01 + 0.1)  # wrapped, and 1 s of 0.1 rad/s drift
    assert o[2] == pytest.approx(math.pi + 0.01, abs=1e-6)
    assert o[3] == pytest.approx(0.02, abs=1e-6)


def test_estimator_refuses_bad_measurements():
    e = Estimator(_config())
    e.observe(0.0, 0.0, 0.0)
    with pytest.raises(S2RError, match="not after"):
        e.observe(0.0, 0.0, 0.0)
    with pytest.raises(S2RError, match="non-finite"):
        e.observe(0.1, math.nan, 0.0)
    with pytest.raises(S2RError, match="outside"):
        e.record(2.0)


def test_environment_and_runner_share_the_estimator():
    """The training environment's observations are what a runner's estimator makes of the
    same measurements: the env reads only measured x, theta and frame times."""
    from s2r_sysid.randomize.envs import RigObservationEnv

    env = RigObservationEnv(params=BENCH, effects=BENCH_EFFECTS, estimator=_config(), sensor_noise=(0.001, 0.002),
                            frame_jitter=0.002)
    obs, info = env.reset(seed=3)
    inner = env.inner
    mirror = Estimator(_config())
    rng = np.random.default_rng(0)
    measured = []
    got = [obs]
    last = inner._obs_buffer[-1]
    measured.append((info["time"], float(last[0]), float(last[2])))
    for _ in range(40):
        a = int(rng.integers(2))
        obs, _, term, trunc, info = env.step(a)
        last = inner._obs_buffer[-1]
        measured.append((info["time"], float(last[0]), float(last[2]), env.levels[a]))
        got.append(obs)
        if term or trunc:
            break
    times = [m[0] for m in measured]
    assert len(set(np.round(np.diff(times), 6))) > 1  # jittered frames
    exp = [mirror.observe(*measured[0])]
    for m in measured[1:]:
        mirror.record(m[3])
        exp.append(mirror.observe(m[0], m[1], m[2]))
    np.testing.assert_array_equal(np.array(got), np.array(exp))
    # and not MuJoCo's velocities
    assert not np.allclose(obs[[1, 3]], info["state"][[1, 3]], atol=1e-6)


def test_randomised_env_draws_new_physics_each_episode():
    from s2r_sysid.randomize.envs import RigObservationEnv

    s = _sampler({k: 0.1 * v for k, v in BENCH.items()})
    env = RigObservationEnv(params=BENCH, effects=BENCH_EFFECTS, estimator=_config(), sampler=s)
    env.reset(seed=1)
    m1 = float(env.inner.params["mass_cart"])
    env.reset()
    m2 = float(env.inner.params["mass_cart"])
    assert m1 != m2
    env2 = RigObservationEnv(params=BENCH, effects=BENCH_EFFECTS, estimator=_config(), sampler=s)
    env2.reset(seed=1)
    assert float(env2.inner.params["mass_cart"]) == m1


# --- training, the sidecar and the runner ----------------------------------------------------------

def test_train_writes_the_contract_files(trained_policy):
    for name in ("policy.zip", "policy.json", "train.config.json", "train.result.json", "curve.csv", "curve.png"):
        assert (trained_policy / name).is_file(), name
    doc = json.loads((trained_policy / "policy.json").read_text())
    assert doc["format"] == "s2r-policy/1"
    assert doc["actions"]["levels"] == [-1.0, 1.0]
    assert doc["control_period"] == 0.02
    assert doc["observation"]["size"] == 7
    assert doc["model"]["name"] == "nominal"
    assert doc["training"]["seed"] == 0 and "torch" in doc["training"]["versions"]
    assert sorted((trained_policy / "checkpoints").glob("step-*.zip"))


def test_tiny_policy_balances_the_ideal_rig_better_than_chance(trained_policy):
    from s2r_sysid.deploy.evaluate import evaluate_on_rig
    from s2r_sysid.deploy.runner import load_policy

    class Coin:
        control_period = 0.02

        def __init__(self):
            self.rng = np.random.default_rng(0)

        def reset(self):
            pass

        def act(self, t, x, theta):
            return float(self.rng.choice([-1.0, 1.0]))

    runner = load_policy(trained_policy / "policy.zip")
    trained = evaluate_on_rig(runner, "ideal", episodes=8, duration=5.0, seed=3)
    chance = evaluate_on_rig(Coin(), "ideal", episodes=8, duration=5.0, seed=3)
    med = lambda ev: float(np.median([e.seconds for e in ev.ends]))  # noqa: E731
    assert med(trained) > 3 * med(chance), (trained.format(), chance.format())


def test_runner_api(trained_policy):
    from s2r_sysid.deploy import load_policy

    r = load_policy(trained_policy / "policy.zip")
    assert r.control_period == 0.02
    r.reset()
    us = [r.act(0.02 * k, 0.0, 0.01) for k in range(5)]
    assert all(u in (-1.0, 1.0) for u in us)
    r.reset()
    assert [r.act(0.02 * k, 0.0, 0.01) for k in range(5)] == us


def test_same_seed_same_policy(tmp_path, monkeypatch):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    import tempfile

    import torch

    # SB3's default logger leaves an empty SB3-<date> folder in the temporary directory per training
    scratch = tmp_path / "tmpdir"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)

    from s2r_sysid.randomize.train import TrainConfig, train

    def weights(out, seed):
        # 1001 steps: one round of gradient steps (DQN learns from step 1000, every 256 steps)
        train(TrainConfig(out=out, model="nominal", randomize=True, timesteps=1001, seed=seed, progress=False,
                          eval_episodes=1),
              stream=None, plot=False)
        from stable_baselines3 import DQN

        m = DQN.load(str(out / "policy.zip"), device="cpu")
        return torch.cat([p.detach().flatten() for p in m.q_net.parameters()])

    a, b, c = weights(tmp_path / "a", 5), weights(tmp_path / "b", 5), weights(tmp_path / "c", 6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert [p.name for p in scratch.iterdir() if p.name.startswith("SB3-")] == []


def _copy_policy(src: Path, dst: Path, **changes) -> Path:
    dst.mkdir()
    (dst / "policy.zip").write_bytes((src / "policy.zip").read_bytes())
    doc = json.loads((src / "policy.json").read_text())
    for path, value in changes.items():
        node = doc
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    (dst / "policy.json").write_text(json.dumps(doc))
    return dst / "policy.zip"


@pytest.mark.parametrize("changes, needle", [
    ({"observation.estimator.history": 5, "observation.size": 9}, "observes"),
    ({"actions.levels": [-1.0, 0.0, 1.0]}, "3 levels"),
    ({"format": "s2r-policy/2"}, "cannot read"),
    ({"observation.size": 8}, "observation.size"),
])
def test_sidecar_that_does_not_match_is_refused(trained_policy, tmp_path, changes, needle):
    from s2r_sysid.deploy import load_policy

    p = _copy_policy(trained_policy, tmp_path / "bad", **changes)
    with pytest.raises(S2RError, match=needle) as err:
        load_policy(p)
    assert "\n" not in str(err.value)


def test_period_mismatch_is_refused(trained_policy):
    from s2r_sysid.deploy import load_policy
    from s2r_sysid.deploy.evaluate import evaluate_on_rig

    with pytest.raises(S2RError, match="control period"):
        evaluate_on_rig(load_policy(trained_policy / "policy.zip"), "slow", episodes=1, duration=1.0, seed=0)


def test_evaluate_cli_writes_json(trained_policy, tmp_path, capsys):
    # in this process (`python -m s2r_sysid` itself is test_params'): the command, its flags and its JSON
    from s2r_sysid.cli import main

    out = tmp_path / "ev.json"
    rc = main(["evaluate", "--policy", str(trained_policy / "policy.zip"), "--rig", "ideal", "--episodes", "2",
               "--duration", "1", "--json", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    doc = json.loads(out.read_text())
    assert doc["episodes"] == 2 and 0.0 <= doc["survival_rate"] <= 1.0
    assert set(doc["ends"]) == {"survived", "fall", "track_limit"}
    assert "survived" in captured.out


def test_train_refuses_bad_options_before_work(tmp_path):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.train import TrainConfig, train

    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(S2RError, match="--out"):
        train(TrainConfig(out=afile, model="nominal", timesteps=10**6), stream=None)  # refused at once

    with pytest.raises(S2RError, match="--dr"):
        TrainConfig(out=tmp_path, dr=tmp_path / "x.json")
    with pytest.raises(S2RError, match="--actions"):
        TrainConfig(out=tmp_path / "never", actions=1)
    assert not (tmp_path / "never").exists()
    from s2r_sysid.deploy.evaluate import EvaluateConfig

    with pytest.raises(S2RError, match="--rig 'nope'"):
        EvaluateConfig(policy=tmp_path / "p.zip", rig="nope")
    with pytest.raises(S2RError, match="--timesteps"):
        TrainConfig(out=tmp_path, timesteps=0)
    with pytest.raises(S2RError, match="--params"):
        TrainConfig(out=tmp_path, params=tmp_path / "i.json", model="gymnasium")


def test_resume_continues_from_the_last_checkpoint(tmp_path):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.train import TrainConfig, train

    out = tmp_path / "run"
    cfg = TrainConfig(out=out, model="gymnasium", timesteps=500, seed=1, progress=False, checkpoint_every=250,
                      eval_episodes=1)
    first = train(cfg, stream=None)
    assert first["timesteps"] >= 500
    with pytest.raises(S2RError, match="exists"):
        train(cfg, stream=None)  # never overwrites a policy
    more = train(TrainConfig(out=out, model="gymnasium", timesteps=1000, seed=1, progress=False,
                             checkpoint_every=250, eval_episodes=1, resume=True), stream=None)
    assert more["timesteps"] >= 1000
    assert more["episodes"] > first["episodes"]


def test_the_best_evaluated_weights_are_kept_ties_go_to_the_later():
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    import torch

    from s2r_sysid.randomize.train import _Progress

    scores = iter([50.0, 200.0, 120.0, 200.0])

    class Model:
        def __init__(self):
            self.q_net = torch.nn.Linear(2, 2)
            self.num_timesteps = 0

    m = Model()
    prog = _Progress(total=100, stream=None, every_s=1.0, checkpoint_dir=Path("/nonexistent"),
                     checkpoint_every=10**9, curve=[], start=0, scorer=lambda model: next(scores), eval_every=10)
    marks = []
    for step in (10, 20, 30, 40):
        m.num_timesteps = step
        with torch.no_grad():
            m.q_net.weight.fill_(step)
        prog.evaluate(m)
        marks.append(prog.best[1])
    assert marks == [10, 20, 20, 40]
    assert float(prog.best[2]["weight"][0, 0]) == 40.0  # a copy, not the live weights
    assert prog.evals == [(10, 50.0), (20, 200.0), (30, 120.0), (40, 200.0)]


def test_bench_transfer_quick_runs_the_whole_chain(tmp_path):
    """rig run -> fit -> train -> evaluate, tiny: the table has the rows it trained."""
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.transfer import BenchTransferConfig, run_bench_transfer

    # smaller than --quick (10 s of log, which the all-effects fit still fits (converged); 200
    # steps, one rollout: DQN learns from step 1000, so the policies are untrained): the chain and
    # its table are checked, not its figures
    cfg = BenchTransferConfig(quick=True, rigs="ideal", policies="identified,identified+randomize-nopredictor",
                              work=tmp_path / "w", json=tmp_path / "t.json", timesteps=200, duration=10.0)
    res = run_bench_transfer(cfg, stream=None)
    assert [(r.rig, r.policy) for r in res.rows] == [("ideal", "identified"),
                                                     ("ideal", "identified+randomize-nopredictor")]
    assert all(0.0 <= r.survival <= 1.0 and r.train_s > 0 for r in res.rows)
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["fits"]["ideal"]["status"] in ("converged", "acceptable")
    side = json.loads((tmp_path / "w" / "ideal" / "identified-randomize-nopredictor-0" / "policy.json").read_text())
    assert side["observation"]["estimator"]["predictor"] == "none" and side["randomization"] is not None
    assert "identified+randomize-nopredictor" in res.table()
    with pytest.raises(S2RError, match="--policies"):
        BenchTransferConfig(policies="nope")
