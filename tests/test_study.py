"""The study sweeps, the frame-period frontier and where trials run (issue 11)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.randomize.train import TrainConfig, resolve_model
from s2r_sysid.study.sweeps import StudyConfig, settings, trials_for
from s2r_sysid.study.trials import Trial, mean_ci, run_trial, run_trials


def _tiny_trial(index=0, **train):
    # 200 steps (one rollout of the tuned preset's 256; DQN learns from step 1000): exploration,
    # seeding and scoring are what a trial's equality checks see
    base = dict(model="gymnasium", timesteps=200, predictor="none", eval_every=0, checkpoint_every=10**6)
    return Trial(index, f"tiny {index}", {}, 0, "dqn", dict(base, **train), 2, 1.0, 5)


# --- the sweep definitions -----------------------------------------------------------------------

def test_full_sweeps_cover_the_study_values(tmp_path):
    hyper = settings(StudyConfig(study="hyper", out=tmp_path))
    lrs = [s.coords["learning_rate"] for s in hyper if s.panel == "learning rate"]
    assert lrs == [1e-1, 1e-2, 1e-3, 1e-4, 1e-5]
    assert [s.coords["gamma"] for s in hyper if s.panel == "gamma"] == [0.05, 0.5, 0.99]
    assert len([s for s in hyper if s.panel == "epsilon"]) == 3
    delay = settings(StudyConfig(study="delay", out=tmp_path))
    assert [(s.coords["observation"], s.coords["delay_steps"]) for s in delay] == \
        [(o, k) for o in ("plain", "plain+commands", "predictor") for k in range(7)]
    plain = [s.train for s in delay if s.coords["observation"] == "plain"]
    assert {(t["predictor"], t["history"]) for t in plain} == {("none", 0)}  # the study's observation
    assert [s.train["latency"] for s in delay if s.coords["observation"] == "predictor"] == \
        pytest.approx([0.02 * k for k in range(7)])
    track = settings(StudyConfig(study="track", out=tmp_path))
    assert [s.train["track_half_length"] for s in track] == [2.4, 1.2, 0.6, 0.3]
    final = settings(StudyConfig(study="final", out=tmp_path))
    assert {(s.train["latency"], s.train["sensor_noise"], s.train["track_half_length"]) for s in final} == \
        {(0.02, (0.05, 0.05), 0.6)}


def test_settings_equal_to_the_base_share_their_trials(tmp_path):
    # lr 1e-4, gamma 0.5 and eps 0.9 -> 0.05 are the study preset itself: one trial per seed for all three
    config = StudyConfig(study="hyper", out=tmp_path, seeds=2)
    sets = settings(config)
    trials, members = trials_for(config, sets)
    assert len(sets) == 11 and len(trials) == (11 - 2) * 2
    base = [m for s, m in zip(sets, members) if s.label in ("lr 0.0001", "gamma 0.5", "eps 0.9 -> 0.05")]
    assert base[0] == base[1] == base[2]
    assert len({tuple(m) for m in members}) == 9


def test_quick_keeps_the_ends_and_the_frontier_corners(tmp_path):
    quick = StudyConfig(study="delay", out=tmp_path, quick=True)
    assert [s.coords["delay_steps"] for s in settings(quick)] == [0, 6] * 3
    assert quick.seeds == 1 and quick.timesteps <= 1000
    f = StudyConfig(study="frontier", out=tmp_path, quick=True)
    assert f.periods == (0.02, 0.4) and f.theta_noise == (0.002, 0.02)


@pytest.mark.parametrize("kwargs, message", [
    (dict(study="nope"), "study 'nope'"),
    (dict(study="frontier", periods=(0.0,)), "--periods 0.0"),
    (dict(study="frontier", theta_noise=(math.nan,)), "--theta-noise nan"),
    (dict(study="delay", params="identified.json"), "--params is an option of study frontier"),
    (dict(study="delay", workers=0), "--workers 0"),
    (dict(study="delay", seeds=0), "--seeds 0"),
    (dict(study="delay", preset="best"), "--preset 'best'"),
    (dict(study="frontier", actions=1), "--actions 1"),
])
def test_bad_study_options_are_one_line_errors(tmp_path, kwargs, message):
    with pytest.raises(S2RError, match=message.replace("(", r"\(").replace("+", r"\+")):
        StudyConfig(out=tmp_path, **kwargs)


def test_train_config_study_overrides_are_checked():
    for kw, msg in ((dict(latency=-0.1), "--latency -0.1"), (dict(track_half_length=0.0), "--track-half-length 0.0"),
                    (dict(sensor_noise=(0.1,)), "--sensor-noise"), (dict(hyperparameters={"tau": 1.0}), "--hp tau"),
                    (dict(hyperparameters={"gamma": 2.0}), "--hp gamma=2.0"), (dict(effects="friction"), "friction")):
        with pytest.raises(S2RError, match=msg):
            TrainConfig(out="x", model="gymnasium", **kw)


def test_resolve_model_applies_latency_effects_and_track():
    m = resolve_model(TrainConfig(out="x", model="gymnasium", latency=0.04, track_half_length=0.6))
    assert m["effects"] == ["latency"] and m["params"]["latency"] == 0.04 and m["track_half_length"] == 0.6
    nominal = resolve_model(TrainConfig(out="x", model="nominal"))
    assert "latency" in nominal["effects"] and "cart_coulomb" in nominal["effects"]
    m = resolve_model(TrainConfig(out="x", model="nominal", latency=0.0, effects=("cart_viscous", "motor_lag")))
    assert m["effects"] == ["cart_viscous", "motor_lag"] and m["params"]["latency"] == 0.0
    assert m["params"]["motor_tau"] == nominal["params"]["motor_tau"]


def test_train_command_takes_the_study_conditions(tmp_path):
    out = tmp_path / "p"
    assert main(["train", "--model", "nominal", "--timesteps", "300", "--eval-every", "0", "--no-progress",
                 "--latency", "0.04", "--effects", "cart_viscous", "--sensor-noise", "0.001,0.002",
                 "--track-half-length", "1.0", "--hp", "gamma=0.9", "--hp", "learning_rate=0.01",
                 "--out", str(out)]) == 0
    spec = json.loads((out / "policy.json").read_text())
    assert spec["training"]["hyperparameters"]["gamma"] == 0.9
    assert spec["training"]["hyperparameters"]["learning_rate"] == 0.01
    assert spec["model"]["effects"] == ["cart_viscous", "latency"]
    assert spec["model"]["track_half_length"] == 1.0 and spec["model"]["params"]["latency"] == 0.04
    cfg = json.loads((out / "train.config.json").read_text())["config"]
    assert cfg["sensor_noise"] == [0.001, 0.002] and cfg["hyperparameters"] == {"gamma": 0.9, "learning_rate": 0.01}
    assert main(["train", "--model", "nominal", "--sensor-noise", "0.001", "--out", str(tmp_path / "q")]) == 2


def test_mean_ci_is_the_student_t_interval():
    m, h = mean_ci([0.0, 1.0])
    assert m == 0.5 and h == pytest.approx(12.7062 * 0.5, rel=1e-4)
    assert mean_ci([0.3]) == (0.3, 0.0)
    m, h = mean_ci([1.0, 1.0, 1.0])
    assert (m, h) == (1.0, 0.0)


# --- running trials --------------------------------------------------------------------------------

def test_a_trial_is_a_function_of_its_seed():
    a, b = run_trial(_tiny_trial()), run_trial(_tiny_trial()._asdict())
    assert a.comparable() == b.comparable()
    assert a.timesteps >= 200 and len(a.balance_s) == 2 and a.curve
    c = run_trial(_tiny_trial()._replace(seed=1))
    assert c.curve != a.curve


def test_the_reference_trial_balances_where_it_must_and_falls_where_it_cannot():
    ok = run_trial(Trial(0, "ref", {}, 0, "reference", dict(model="gymnasium", latency=0.02), 3, 10.0, 1))
    assert ok.survival == 1.0 and ok.curve == [] and ok.timesteps == 0
    slow = dict(model="nominal", effects=["cart_viscous", "pivot_damping", "motor_lag"], control_period=0.4,
                latency=0.4, sensor_noise=(0.001, 0.02), track_half_length=0.6)
    bad = run_trial(Trial(0, "ref", {}, 0, "reference", slow, 3, 10.0, 1))
    assert bad.survival == 0.0


def test_progress_keeps_every_finished_trial(tmp_path):
    progress = tmp_path / "trials.jsonl"
    trials = [_tiny_trial(0), _tiny_trial(1, track_half_length=1.2)]
    results = run_trials(trials, workers=1, progress=progress, stream=None)
    lines = [json.loads(s) for s in progress.read_text().splitlines()]
    assert [d["trial"]["index"] for d in lines] == [0, 1]
    assert [d["result"]["survival"] for d in lines] == [r.survival for r in results]


def test_reuse_takes_identical_trials_and_runs_only_the_new_ones(tmp_path):
    from s2r_sysid.study.trials import read_progress

    first = tmp_path / "first.jsonl"
    old = run_trials([_tiny_trial(0)], workers=1, progress=first, stream=None)
    # the same trial under another index and label, plus a new one
    trials = [_tiny_trial(1, latency=0.04), _tiny_trial(0)._replace(index=0, group="renamed")]
    trials = [trials[0]._replace(index=0), trials[1]._replace(index=1)]
    second = tmp_path / "second.jsonl"
    new = run_trials(trials, workers=1, progress=second, reuse=read_progress(first), stream=None)
    assert new[1].comparable()[1:] == old[0].comparable()[1:] and new[1].train_s == old[0].train_s
    assert new[0].train_s != old[0].train_s
    assert len(second.read_text().splitlines()) == 2
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{}\n")
    with pytest.raises(S2RError, match="line 1 is not a trial record"):
        read_progress(bad)


#: Three trials of three settings: on two pool workers, one worker runs two of them (a
#: trial must not depend on what its process ran before).
POOL_TRIALS = (_tiny_trial(0), _tiny_trial(1, latency=0.04), _tiny_trial(2, sensor_noise=(0.01, 0.01)))


@pytest.fixture(scope="module")
def one_process():
    """``POOL_TRIALS`` run in this process, one after the other."""
    return run_trials(POOL_TRIALS, workers=1, stream=None)


def test_the_process_pool_gives_the_same_results_as_one_process(one_process):
    pool = run_trials(POOL_TRIALS, workers=2, stream=None)
    assert [r.comparable() for r in pool] == [r.comparable() for r in one_process]


#: Two reference trials whose results differ (a swapped or lost result shows): no torch in
#: Ray's trial processes, whose start-up is most of the test. A DQN trial in another process
#: is the pool test's (the trial code is the same under Ray). The noisy one reads its model
#: from a relative path (``fit.json``, in the test's working directory).
RAY_TRIALS = (Trial(0, "ref quiet", {}, 0, "reference", _tiny_trial(0).train, 3, 3.0, 5),
              Trial(1, "ref noisy", {}, 0, "reference", {"params": "fit.json", "eval_every": 0}, 3, 3.0, 5,
                    (0.05, 0.3)))


def test_ray_local_gives_the_same_results_as_one_process(monkeypatch, tmp_path):
    """... and finds the trials' input files by the paths the driver was given: relative ones
    too (Ray Tune would run each trial in its own trial folder: ``processes.run_ray`` keeps the
    driver's working directory, else ``train --ray --out runs/x`` wrote its seeds there)."""
    import shutil
    from pathlib import Path

    pytest.importorskip("ray", reason="Ray is not installed: pip install 's2r-sysid[ray]' (make setup installs it)")
    # no Python workers started ahead for the driver (Tune's trials get their own): a cheaper start
    monkeypatch.setenv("RAY_prestart_worker_first_driver", "0")
    monkeypatch.chdir(tmp_path)
    shutil.copyfile(Path(__file__).resolve().parents[1] / "docs" / "results" / "ini" / "identified.json", "fit.json")
    trials = RAY_TRIALS
    here = run_trials(trials, workers=1, stream=None)
    assert here[0].comparable()[1:] != here[1].comparable()[1:]  # the noisy rig is not balanced as well
    ray = run_trials(trials, workers=2, ray="local", stream=None)
    assert [r.comparable() for r in ray] == [r.comparable() for r in here]


# --- the commands ----------------------------------------------------------------------------------

@pytest.mark.parametrize("study", ["hyper", "delay", "noise", "track", "final"])
def test_every_sweep_runs_quick_from_the_command_line(tmp_path, study):
    out = tmp_path / study
    # 50 steps of the study preset, not --quick's 1000: the sweep's groups, figures and files are
    # checked, not its policies
    assert main(["study", study, "--quick", "--preset", "study", "--timesteps", "50", "--workers", "1",
                 "--out", str(out)]) == 0
    doc = json.loads((out / "study.json").read_text())
    assert doc["format"] == "s2r-study/1" and doc["study"] == study
    n = {"hyper": 6, "delay": 6, "noise": 2, "track": 2, "final": 3}[study]
    assert len(doc["groups"]) == n
    for g in doc["groups"]:
        assert 0.0 <= g["survival"]["mean"] <= 1.0 and len(g["curve"]["mean"]) == 20
    assert (out / f"{study}.png").stat().st_size > 10_000
    assert len((out / "trials.jsonl").read_text().splitlines()) == len(doc["trials"])
    assert json.loads((out / "study.config.json").read_text())["command"] == f"study {study}"
    if study == "delay":
        assert (out / "delay-survival.png").stat().st_size > 10_000


def test_frontier_quick_keeps_the_corners_and_writes_the_contract(tmp_path, capfd):
    out, js = tmp_path / "f", tmp_path / "frontier-copy.json"
    # 50 steps of the study preset (4 steps a rollout, where tuned's are 256): the policies are not
    # judged here (their figures are the study's), the grid, the reference's corners and the contract are
    assert main(["study", "frontier", "--quick", "--preset", "study", "--timesteps", "50", "--workers", "1",
                 "--out", str(out), "--json", str(js)]) == 0
    doc = json.loads((out / "frontier.json").read_text())
    assert doc == json.loads(js.read_text())
    assert doc["format"] == "s2r-frontier/1"
    keys = {"frame_period_s", "latency_s", "theta_noise_rad", "survival_policy", "survival_reference", "episodes"}
    corners = {(p["frame_period_s"], p["latency_s"] > 0, p["theta_noise_rad"]) for p in doc["points"]}
    assert corners == {(t, lat, n) for t in (0.02, 0.4) for lat in (False, True) for n in (0.002, 0.02)}
    for p in doc["points"]:
        assert keys <= set(p) and p["episodes"] == 2
        assert p["latency_s"] in (0.0, p["frame_period_s"])
    by = {(p["frame_period_s"], p["latency_s"] > 0, p["theta_noise_rad"]): p for p in doc["points"]}
    assert by[(0.02, False, 0.002)]["survival_reference"] == 1.0  # fast frames: the reference holds
    assert by[(0.4, True, 0.02)]["survival_reference"] == 0.0  # beyond the frontier: it cannot
    assert (out / "frontier.png").stat().st_size > 10_000
    assert len(list((out / "dr").glob("*.json"))) == 8
    assert "frame s" in capfd.readouterr().err


def test_study_refuses_to_overwrite_a_result_before_any_work(tmp_path, capsys):
    out = tmp_path / "s"
    out.mkdir()
    (out / "study.json").write_text("{}")
    assert main(["study", "track", "--quick", "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "study.json" in err and "trials on" not in err
    assert (out / "study.json").read_text() == "{}"


def test_frontier_names_a_missing_params_file(tmp_path, capsys):
    assert main(["study", "frontier", "--quick", "--params", str(tmp_path / "no.json"),
                 "--out", str(tmp_path / "f")]) == 2
    assert "no.json" in capsys.readouterr().err


def test_frontier_points_use_their_own_randomisation(tmp_path):
    from s2r_sysid.randomize.distribution import read_distribution
    from s2r_sysid.study.frontier import frontier_trials

    config = StudyConfig(study="frontier", out=tmp_path, quick=True)
    trials, layout = frontier_trials(config, tmp_path)
    assert len(trials) == 8 * 2 and {t.kind for t in trials} == {"dqn", "reference"}
    t = next(t for t in trials if t.coords == {"frame_period_s": 0.4, "latency_s": 0.4, "theta_noise_rad": 0.02})
    d = read_distribution(t.train["dr"])
    # training draws its noise from the point's file; the point's own noise is the scoring episodes'
    assert d.noise_theta == pytest.approx((0.01, 0.03)) and t.sensor_noise == (0.001, 0.02)
    assert "sensor_noise" not in t.train
    assert t.train["randomize"] and t.train["predictor"] == "model"
    # the same scoring episodes for the policy and the reference of a point
    assert len({u.eval_seed for u in trials if u.coords == t.coords}) == 1
    assert np.unique([u.eval_seed for u in trials]).size == 8


def test_trials_are_scored_by_the_evaluate_loop(monkeypatch):
    """One scoring loop: `evaluate --params` and every study trial call
    deploy.evaluate.evaluate_in_env."""
    from s2r_sysid.deploy import evaluate

    calls = []
    real = evaluate.evaluate_in_env

    def spy(runner, env, **kw):
        calls.append(type(runner).__name__)
        return real(runner, env, **kw)

    monkeypatch.setattr(evaluate, "evaluate_in_env", spy)
    run_trial(Trial(0, "ref", {}, 0, "reference", dict(model="gymnasium"), 1, 0.5, 1))
    run_trial(_tiny_trial())
    assert calls == ["ReferenceController", "PolicyRunner"]
