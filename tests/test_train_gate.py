"""Issue 23 sections 2 and 4: the shared progress bar, the training budget in simulated
seconds, the evaluation gate (``passed``), ``train --seeds N`` and the sensor-noise ranges
taken from the fit's residual scale. Tiny budgets: each test well under 3 s."""

from __future__ import annotations

import io
import json
import math
import sys

import pytest

from s2r_sysid.errors import S2RError


class _Tty(io.StringIO):
    def isatty(self):
        return True


# ---- progress (section 4) ---------------------------------------------------------------


def test_progress_is_quiet_off_a_terminal_and_keeps_its_lines(monkeypatch):
    from s2r_sysid.progress import Progress

    monkeypatch.setattr(sys, "stdout", _Tty())
    out = io.StringIO()  # a log file, not a terminal
    with Progress(total=3, desc="study", unit="trial", stream=out) as bar:
        assert not bar.shown
        bar.write("trial 1: survived 50%")
        bar.update(1, survival="50%")
    assert out.getvalue() == "trial 1: survived 50%\n"  # the line, no bar


def test_progress_is_quiet_when_stdout_is_not_a_terminal_or_with_no_progress(monkeypatch):
    from s2r_sysid.progress import Progress, wanted

    monkeypatch.setattr(sys, "stdout", io.StringIO())  # train ... > log
    assert not wanted(True, _Tty())
    monkeypatch.setattr(sys, "stdout", _Tty())
    assert wanted(True, _Tty()) and not wanted(False, _Tty()) and not wanted(True, None)
    err = _Tty()
    with Progress(total=3, desc="train", unit="step", stream=err, enabled=False) as bar:
        bar.update(2)
    assert err.getvalue() == ""


def test_progress_on_a_terminal_shows_done_total_eta_and_the_survival(monkeypatch):
    from s2r_sysid.progress import Progress

    monkeypatch.setattr(sys, "stdout", _Tty())
    err = _Tty()
    with Progress(total=4, desc="study", unit="trial", stream=err) as bar:
        assert bar.shown
        bar.update(1, survival="25%")
        bar.write("trial 1 done")
        bar.update(2, survival="75%")
        assert bar.n == 3
        bar.goto(99)  # never past the total
        assert bar.n == 4
    text = err.getvalue()
    assert "study" in text and "4/4" in text and "survival=75%" in text and "trial 1 done" in text
    assert "<" in text  # elapsed<ETA


def test_every_long_command_has_no_progress():
    from s2r_sysid.cli import build_parser

    parser = build_parser()
    for argv in (["train", "--no-progress"], ["study", "frontier", "--no-progress"],
                 ["validate", "--no-progress"], ["bench", "transfer", "--no-progress"]):
        assert parser.parse_args(argv).no_progress is True, argv


# ---- budget in simulated seconds (section 2) ----------------------------------------------


def test_the_default_budget_is_simulated_seconds_at_the_frame_period(tmp_path):
    from s2r_sysid.randomize.train import DEFAULT_BUDGET_S, DEFAULT_TIMESTEPS_RANGE, TrainConfig, resolve_timesteps

    cfg = TrainConfig(out=tmp_path / "o")
    lo, hi = DEFAULT_TIMESTEPS_RANGE
    assert resolve_timesteps(cfg, 0.02)[0] == round(DEFAULT_BUDGET_S / 0.02) == 200_000  # a 20 ms rig is not starved
    assert resolve_timesteps(cfg, 0.04)[0] == 100_000  # the same simulated time, half the steps
    assert resolve_timesteps(cfg, 0.4)[0] == lo  # slow frames: DQN's floor
    assert resolve_timesteps(cfg, 0.002)[0] == hi  # fast frames: the time cap
    assert resolve_timesteps(TrainConfig(out=tmp_path / "o", budget_s=30.0), 0.02) == (
        1500, "--budget-s 30 s at 0.02 s frames")
    assert resolve_timesteps(TrainConfig(out=tmp_path / "o", timesteps=1234), 0.3) == (1234, "--timesteps")


@pytest.mark.parametrize("kwargs, needle", [
    (dict(timesteps=100, budget_s=10.0), "exclude each other"),
    (dict(budget_s=-1.0), "--budget-s"), (dict(budget_s=math.nan), "--budget-s"), (dict(budget_s=0.0), "--budget-s")])
def test_bad_budgets_are_one_line(tmp_path, kwargs, needle):
    from s2r_sysid.randomize.train import TrainConfig

    with pytest.raises(S2RError, match=needle) as err:
        TrainConfig(out=tmp_path / "o", **kwargs)
    assert "\n" not in str(err.value)


# ---- the evaluation gate (section 2) ----------------------------------------------------


class _Model:
    def __init__(self):
        import torch

        self.q_net = torch.nn.Linear(2, 2)
        self.num_timesteps = 0


class _Callback:
    def __init__(self, model):
        self.model, self.locals = model, {"infos": ()}


def _progress(scores, *, stop_at):
    from pathlib import Path

    from s2r_sysid.randomize.train import _Progress

    return _Progress(total=100, stream=None, checkpoint_dir=Path("/nonexistent"), checkpoint_every=10**9, curve=[],
                     start=0, scorer=lambda model: next(scores), eval_every=10, stop_at=stop_at)


def test_training_stops_at_the_first_evaluation_that_passes_and_ranks_survival_first():
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.train import GreedyScore

    scores = iter([GreedyScore(300.0, 0.5), GreedyScore(400.0, 0.4), GreedyScore(350.0, 0.9),
                   GreedyScore(500.0, 1.0), GreedyScore(500.0, 1.0)])
    m = _Model()
    prog = _progress(scores, stop_at=0.9)
    go = []
    for step in (10, 20, 30, 40):
        m.num_timesteps = step
        go.append(prog.on_step(_Callback(m)))
        if not go[-1]:
            break
    assert go == [True, True, False]  # 90% at step 30 passes: stop there
    assert prog.stopped_at == 30 and prog.best[1] == 30 and prog.best_survival == 0.9
    assert prog.best[1] != 20  # 400 frames but 40%: survival ranks first


def test_training_goes_on_while_no_evaluation_passes():
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.train import GreedyScore

    scores = iter([GreedyScore(100.0, 0.8)] * 5)
    m = _Model()
    prog = _progress(scores, stop_at=0.95)
    for step in (10, 20, 30):
        m.num_timesteps = step
        assert prog.on_step(_Callback(m))
    assert prog.stopped_at is None and prog.best[1] == 30  # ties: the later


def _read(path):
    return json.loads(path.read_text())


def test_a_policy_that_never_passes_exits_0_and_records_passed_false(tmp_path, capsys):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.cli import main

    out = tmp_path / "p"
    rc = main(["train", "--model", "nominal", "--preset", "study", "--predictor", "none", "--timesteps", "200",
               "--eval-every", "100", "--eval-episodes", "2", "--target-survival", "1", "--checkpoint-every", "400",
               "--no-progress", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr()
    assert "passed: false" in text.out + text.err
    side, res = _read(out / "policy.json")["training"], _read(out / "train.result.json")
    for doc in (side, res):
        assert doc["passed"] is False and 0.0 <= doc["survival"] < 1.0 and doc["target_survival"] == 1.0
        assert doc["stopped_early_at"] is None
    assert res["timesteps"] == 200 and side["selected"]["survival"] == res["survival"]


def test_a_policy_that_passes_stops_early_and_records_passed_true(tmp_path):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.train import TrainConfig, run_train

    # 0.1 s episodes (5 frames): the untrained greedy policy cannot drop the pole in time
    out = tmp_path / "p"
    res = run_train(TrainConfig(out=out, model="nominal", preset="study", predictor="none", timesteps=2000,
                                eval_every=100, eval_episodes=2, episode_s=0.1, checkpoint_every=2000,
                                progress=False), stream=None)
    assert res["passed"] is True and res["survival"] == 1.0 and res["stopped_early_at"] == 100
    assert res["timesteps"] == 100
    assert _read(out / "policy.json")["training"]["passed"] is True


def test_a_bad_target_is_one_line(tmp_path):
    from s2r_sysid.randomize.train import TrainConfig

    for bad in (0.0, 1.5, math.nan, True):
        with pytest.raises(S2RError, match="--target-survival"):
            TrainConfig(out=tmp_path / "o", target_survival=bad)


# ---- train --seeds N (section 2) --------------------------------------------------------


def test_seeds_0_is_one_line(tmp_path, capsys):
    from s2r_sysid.cli import main
    from s2r_sysid.randomize.train import TrainConfig

    with pytest.raises(S2RError, match=r"--seeds 0 must be an integer in \[1, 64\]"):
        TrainConfig(out=tmp_path / "o", seeds=0)
    rc = main(["train", "--model", "nominal", "--seeds", "0", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "--seeds 0" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()
    with pytest.raises(S2RError, match="--resume with --seeds 2"):
        TrainConfig(out=tmp_path / "o", seeds=2, resume=True)


def test_seeds_train_in_their_own_folders_and_the_best_held_out_one_is_kept(tmp_path, capsys):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize.train import SELECTION_SEED, TrainConfig, run_train

    out = tmp_path / "p"
    summary = run_train(TrainConfig(out=out, model="nominal", preset="study", predictor="none", timesteps=64,
                                    seed=3, seeds=2, workers=1, eval_every=0, select_episodes=2, episode_s=0.5,
                                    checkpoint_every=300, progress=False), stream=None)
    for s in (3, 4):
        for name in ("policy.zip", "policy.json", "train.config.json", "train.result.json"):
            assert (out / f"seed-{s}" / name).is_file(), name
        assert _read(out / f"seed-{s}" / "policy.json")["training"]["seed"] == s
    sel = _read(out / "policy.json")["training"]["selection"]
    assert [r["seed"] for r in sel["seeds"]] == [3, 4] and sel["episode_seed"] == SELECTION_SEED
    best = max(sel["seeds"], key=lambda r: (r["held_out_survival"], r["held_out_frames"], -r["seed"]))
    assert sel["chosen_seed"] == best["seed"] == summary["chosen_seed"]
    chosen = out / f"seed-{best['seed']}"
    assert (out / "policy.zip").read_bytes() == (chosen / "policy.zip").read_bytes()
    assert _read(out / "train.result.json")["chosen_seed"] == best["seed"]
    assert _read(out / "train.config.json")["config"]["seeds"] == 2
    table = capsys.readouterr().out
    assert "<- chosen" in table and table.count("held-out") >= 1
    from s2r_sysid.deploy.runner import load_policy

    assert load_policy(out / "policy.zip").control_period == 0.02  # the runner takes the chosen copy


def test_a_seed_job_pickles_for_the_process_pool(tmp_path):
    import pickle

    from s2r_sysid.randomize.train import TrainConfig, _config_kwargs, _seed_config, _train_seed

    cfg = TrainConfig(out=tmp_path / "o", model="nominal", seeds=2, hyperparameters={"gamma": 0.9})
    job = {"config": dict(_config_kwargs(cfg), out=tmp_path / "o" / "seed-0", seeds=1)}
    again = TrainConfig(**pickle.loads(pickle.dumps(job))["config"])
    assert again.hyperparameters == {"gamma": 0.9} and again.seeds == 1
    assert pickle.loads(pickle.dumps(_train_seed)) is _train_seed  # a module-level function
    from s2r_sysid.jsonio import to_jsonable

    cfg = TrainConfig(out=tmp_path / "o", model="nominal", seeds=2, effects="cart_viscous,latency",
                      sensor_noise=(0.001, 0.02), hyperparameters={"gamma": 0.9})
    text = json.loads(json.dumps(to_jsonable({"config": _config_kwargs(cfg)})))  # a Ray job is JSON
    assert _seed_config(text) == cfg
    from s2r_sysid.randomize.train import seed_jobs

    jobs = seed_jobs(TrainConfig(out=tmp_path / "o", model="nominal", seed=7, seeds=3, ray="local", workers=2))
    configs = [_seed_config(json.loads(json.dumps(to_jsonable(j)))) for j in jobs]
    assert [(c.seed, c.seeds, c.ray, c.progress, c.out) for c in configs] == [
        (s, 1, None, False, tmp_path / "o" / f"seed-{s}") for s in (7, 8, 9)]  # alone, quiet, in its own folder


def test_ray_needs_seeds_and_a_bad_address_is_one_line_before_work(tmp_path):
    from s2r_sysid.randomize.train import TrainConfig, run_train

    with pytest.raises(S2RError, match="--ray local: Ray runs the seeds of --seeds N"):
        TrainConfig(out=tmp_path / "o", ray="local")
    with pytest.raises(S2RError, match="--ray 'nowhere': expected local, auto or HOST:PORT"):
        run_train(TrainConfig(out=tmp_path / "o", model="nominal", seeds=2, ray="nowhere"), stream=None)
    assert not (tmp_path / "o").exists()


# ---- sensor-noise ranges from the fit's residual scale (section 2) ------------------------


def _fit_with_noise(tmp_path, noise):
    from tests.conftest import REPO

    src = json.loads((REPO / "docs" / "results" / "ini" / "identified.json").read_text())
    src["noise"] = None if noise is None else {"x": noise[0], "theta": noise[1]}
    path = tmp_path / "identified.json"
    path.write_text(json.dumps(src))
    return path


def test_sensor_noise_ranges_come_from_the_fit_residual_scale(tmp_path):
    from s2r_sysid.randomize.distribution import read_distribution
    from s2r_sysid.randomize.train import TrainConfig, make_sampler_for, resolve_model

    shipped = read_distribution()
    lo, hi = shipped.noise_from_fit
    assert lo < 1 < hi
    noisy = _fit_with_noise(tmp_path, (0.001, 0.02))  # a 20 mrad rig: no --dr file needed
    cfg = TrainConfig(out=tmp_path / "o", params=noisy, randomize=True, control_period=0.02)
    d = make_sampler_for(cfg, resolve_model(cfg)).distribution
    assert d.noise_theta == pytest.approx((lo * 0.02, hi * 0.02)) and d.noise_x == pytest.approx((lo * 0.001, hi * 0.001))
    assert d.noise_theta[1] > shipped.noise_theta[1]  # wider than the file's fixed range
    # the file's fixed ranges without a residual scale, --sensor-noise over both
    (tmp_path / "old").mkdir()
    old = _fit_with_noise(tmp_path / "old", None)
    cfg = TrainConfig(out=tmp_path / "o", params=old, randomize=True, control_period=0.02)
    d = make_sampler_for(cfg, resolve_model(cfg)).distribution
    assert d.noise_theta == shipped.noise_theta and d.noise_x == shipped.noise_x
    cfg = TrainConfig(out=tmp_path / "o", params=noisy, randomize=True, control_period=0.02,
                      sensor_noise=(0.0005, 0.004))
    d = make_sampler_for(cfg, resolve_model(cfg)).distribution
    assert d.noise_theta == (0.004, 0.004) and d.noise_x == (0.0005, 0.0005)


def test_from_fit_round_trips_and_a_bad_one_is_one_line(tmp_path):
    from s2r_sysid.randomize.distribution import Distribution, read_distribution

    d = read_distribution()
    assert Distribution.from_json(d.to_json(), where=d.source) == d
    assert d.to_json()["sensor_noise"]["from_fit"] == list(d.noise_from_fit)
    without = Distribution.from_json({"format": "s2r-dr/1", "sensor_noise": {"x": [0, 0.001], "theta": [0, 0.002]}})
    assert without.noise_from_fit is None and without.with_fit_noise((0.001, 0.02)) is without
    for bad in ([2.0, 1.0], [-1.0, 1.0], "wide", [0.5, math.nan]):
        with pytest.raises(S2RError, match="sensor_noise.from_fit") as err:
            Distribution.from_json({"format": "s2r-dr/1", "sensor_noise": {"from_fit": bad}}, where="my-dr.json")
        assert "my-dr.json" in str(err.value) and "\n" not in str(err.value)


# ---- the one-line errors of "Done when" through the command line ----------------------------


@pytest.mark.parametrize("value", ["-0.001,0.02", "nan,0.02", "0.001,-1"])
def test_a_negative_or_nan_measurement_noise_override_is_one_line_on_the_command_line(tmp_path, capsys, value):
    from s2r_sysid.cli import main

    rc = main(["train", "--model", "nominal", "--estimator", "kalman", f"--estimator-noise={value}",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "--estimator-noise" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()
