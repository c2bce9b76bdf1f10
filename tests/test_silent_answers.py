"""Issue 21 section 3: no silent wrong answers. Each option or input that used to be
ignored, or taken for something else, is now honoured or refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from tests.conftest import TRUTH, fit_result


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert err.startswith("s2r-sysid: error:") and "\n" not in err, err
    for w in words:
        assert w in err, (w, err)
    return err


def _write_log(path: Path, *, period: float, n: int = 12, commands: bool = True, rig=None) -> Path:
    """A small contract log: one episode of ``n`` frames ``period`` s apart."""
    from s2r_sysid.logio.writer import LogWriter

    t0 = 1_700_000_000 * 10**9
    with LogWriter(path, rig=rig or {}) as w:
        w.start_episode(t0, "balance")
        for k in range(n):
            t = t0 + int(round(k * period * 1e9))
            if commands:
                w.command(t, 0.1 * (-1) ** k)
            w.measurement(t + 1000, 0.001 * k, 0.01 * k)
        w.end_episode(t0 + int(round(n * period * 1e9)), "end_of_run")
    return path


def _write_fit(path: Path, *, effects=("cart_viscous",), logs=("test",), track=None) -> Path:
    import dataclasses

    fit = dataclasses.replace(fit_result(TRUTH, effects), logs=tuple(str(p) for p in logs), track_half_length=track)
    fit.write(path)
    return path


# --- train --------------------------------------------------------------------------------------

def test_train_refuses_a_fit_naming_an_unknown_effect(tmp_path, capsys):
    fit = _write_fit(tmp_path / "identified.json")
    doc = json.loads(fit.read_text())
    doc["effects"] = ["cart_viscuos"]  # a typo: trained without the effect, before
    fit.write_text(json.dumps(doc))
    out = tmp_path / "run"
    assert main(["train", "--params", str(fit), "--timesteps", "10", "--eval-every", "0", "--no-progress",
                 "--out", str(out)]) == 2
    _one_line_error(capsys, str(fit), "'effects'", "'cart_viscuos'", "cart_viscous")
    assert not out.exists()


def _captured_train_config(monkeypatch, argv):
    """The ``TrainConfig`` the CLI builds for ``argv`` (nothing trained)."""
    import s2r_sysid.randomize.train as T

    got = []
    monkeypatch.setattr(T, "run_train", lambda config, **kw: got.append(config) or {})
    assert main(argv) == 0
    return got[0]


def test_train_takes_the_fit_logs_frame_period(tmp_path, monkeypatch):
    from s2r_sysid.randomize.train import resolve_control_period, resolve_model

    log = _write_log(tmp_path / "slow.mcap", period=0.3, rig={"control_period_s": 0.3})
    fit = _write_fit(tmp_path / "identified.json", logs=[log])
    config = _captured_train_config(monkeypatch, ["train", "--params", str(fit), "--out", str(tmp_path / "p")])
    model = resolve_model(config)
    assert resolve_control_period(config, model) == pytest.approx(0.3)  # was 0.02, the CLI's default
    from s2r_sysid.randomize.train import control_period_and_source

    period, source = control_period_and_source(config, model)
    assert period == pytest.approx(0.3) and str(fit) in source
    # without the metadata key: the logs' median frame interval
    log2 = _write_log(tmp_path / "slow2.mcap", period=0.25)
    fit2 = _write_fit(tmp_path / "identified2.json", logs=[log2])
    config = _captured_train_config(monkeypatch, ["train", "--params", str(fit2), "--out", str(tmp_path / "p")])
    assert resolve_control_period(config, resolve_model(config)) == pytest.approx(0.25, rel=1e-3)
    # an explicit option still wins, and says so
    config = _captured_train_config(monkeypatch, ["train", "--params", str(fit), "--control-period", "0.05",
                                                  "--out", str(tmp_path / "p")])
    assert control_period_and_source(config, resolve_model(config)) == (0.05, "--control-period")
    # logs not at hand: the default, and the source names them
    fit3 = _write_fit(tmp_path / "identified3.json", logs=[tmp_path / "gone.mcap"])
    config = _captured_train_config(monkeypatch, ["train", "--params", str(fit3), "--out", str(tmp_path / "p")])
    period, source = control_period_and_source(config, resolve_model(config))
    assert period == 0.02 and "gone.mcap" in source and "not at hand" in source


def test_train_randomize_honours_sensor_noise(tmp_path, monkeypatch):
    from s2r_sysid.randomize.train import make_sampler_for, resolve_model

    config = _captured_train_config(monkeypatch, ["train", "--model", "nominal", "--randomize", "--sensor-noise",
                                                  "0.003,0.04", "--control-period", "0.02", "--out",
                                                  str(tmp_path / "p")])
    sampler = make_sampler_for(config, resolve_model(config))
    d = sampler.distribution
    assert (d.noise_x, d.noise_theta) == ((0.003, 0.003), (0.04, 0.04))  # was the file's (0, 0.001), (0, 0.005)
    rng = np.random.default_rng(0)
    draws = [sampler.sample(rng) for _ in range(5)]
    assert {(e.noise_x, e.noise_theta) for e in draws} == {(0.003, 0.04)}
    # without --sensor-noise the file's ranges are drawn, as before
    config = _captured_train_config(monkeypatch, ["train", "--model", "nominal", "--randomize", "--control-period",
                                                  "0.02", "--out", str(tmp_path / "p")])
    d = make_sampler_for(config, resolve_model(config)).distribution
    assert d.noise_x[0] < d.noise_x[1] and d.noise_theta[0] < d.noise_theta[1]


def test_the_resolved_config_says_where_the_period_came_from(tmp_path, monkeypatch):
    import dataclasses

    from s2r_sysid.randomize.train import control_period_and_source, resolve_model, resolved_config

    log = _write_log(tmp_path / "slow.mcap", period=0.3, rig={"control_period_s": 0.3})
    fit = _write_fit(tmp_path / "identified.json", logs=[log])
    config = _captured_train_config(monkeypatch, ["train", "--params", str(fit), "--out", str(tmp_path / "p")])
    period, source = control_period_and_source(config, resolve_model(config))
    doc = json.loads(json.dumps(resolved_config(dataclasses.replace(config, control_period=period), source)))
    assert doc["control_period"] == pytest.approx(0.3) and str(fit) in doc["control_period_source"]
    assert doc["params"] == str(fit)


# --- study --------------------------------------------------------------------------------------

def _captured_study_config(monkeypatch, argv):
    import s2r_sysid.study.sweeps as S

    got = []
    monkeypatch.setattr(S, "run_study", lambda config, **kw: got.append(config))
    assert main(argv) == 0
    return got[0]


def test_study_quick_yields_to_explicit_options(tmp_path, monkeypatch):
    out = ["--out", str(tmp_path / "s")]
    c = _captured_study_config(monkeypatch, ["study", "delay", "--quick", "--timesteps", "3000"] + out)
    assert c.timesteps == 3000  # was 1000, --quick's
    assert (c.seeds, c.episodes, c.episode_s) == (1, 2, 2.0)  # the rest of --quick
    c = _captured_study_config(monkeypatch, ["study", "delay", "--quick", "--seeds", "3", "--episodes", "5"] + out)
    assert (c.seeds, c.episodes, c.timesteps) == (3, 5, 1000)
    c = _captured_study_config(monkeypatch, ["study", "frontier", "--quick", "--periods", "0.05,0.1"] + out)
    assert c.periods == (0.05, 0.1)
    c = _captured_study_config(monkeypatch, ["study", "frontier", "--quick"] + out)
    assert c.periods == (0.02, 0.4) and c.episodes == 2
    c = _captured_study_config(monkeypatch, ["study", "frontier"] + out)
    assert (c.seeds, c.timesteps, c.episodes) == (3, 50_000, 10) and len(c.periods) == 7
    c = _captured_study_config(monkeypatch, ["study", "noise"] + out)
    assert (c.seeds, c.timesteps, c.episodes, c.episode_s) == (3, 50_000, 20, 10.0)


def test_study_quick_checks_explicit_options_as_without_it(tmp_path, monkeypatch, capsys):
    import s2r_sysid.study.sweeps as S

    monkeypatch.setattr(S, "run_study", lambda config, **kw: None)  # old code ran the sweep
    for quick in ([], ["--quick"]):
        assert main(["study", "frontier", *quick, "--periods", "0", "--out", str(tmp_path / "s")]) == 2
        _one_line_error(capsys, "--periods 0")
        assert main(["study", "delay", *quick, "--timesteps", "0", "--out", str(tmp_path / "s")]) == 2
        _one_line_error(capsys, "--timesteps 0")


def test_frontier_trains_on_its_noise_ranges_and_scores_at_the_point(tmp_path):
    """--sensor-noise now fixes a randomised training's noise: the frontier keeps drawing its
    training noise from its randomisation files, and scores at the point's noise."""
    from s2r_sysid.study.frontier import NOISE_X, frontier_trials
    from s2r_sysid.study.sweeps import StudyConfig
    from s2r_sysid.study.trials import _train_config, scoring_env

    config = StudyConfig(study="frontier", out=tmp_path, quick=True)
    trials, layout = frontier_trials(config, tmp_path)
    t = trials[0]
    assert t.train.get("sensor_noise") is None and t.sensor_noise == (NOISE_X, layout[0]["coords"]["theta_noise_rad"])
    _env, _, _, noise = scoring_env(_train_config(t, tmp_path / "p"), sensor_noise=t.sensor_noise)
    assert noise == t.sensor_noise


# --- fit --rig-metadata ---------------------------------------------------------------------------

def test_rig_metadata_refuses_a_misspelt_key(tmp_path, capsys):
    from s2r_sysid.identify.priors import read_rig_metadata

    p = tmp_path / "rig.json"
    p.write_text(json.dumps({"mass_kart_kg": 0.6, "pole_length_m": 0.5}))
    with pytest.raises(S2RError, match=r"mass_kart_kg.*did you mean 'mass_cart_kg'"):
        read_rig_metadata(p)
    p.write_text(json.dumps({"rig": {"belt": 3}}))
    with pytest.raises(S2RError, match=r"'belt'; known: mass_cart_kg"):
        read_rig_metadata(p)
    p.write_text(json.dumps({"mass_cart_kg": 0.6, "track_half_length_m": 0.5, "control_period_s": 0.02}))
    assert read_rig_metadata(p)["mass_cart_kg"] == 0.6  # every contract key is taken
    log = _write_log(tmp_path / "a.mcap", period=0.02)
    p.write_text(json.dumps({"mass_kart_kg": 0.6}))
    assert main(["fit", str(log), "--rig-metadata", str(p), "--out", str(tmp_path / "fit")]) == 2
    _one_line_error(capsys, str(p), "'mass_kart_kg'", "'mass_cart_kg'")
    assert not (tmp_path / "fit").exists()


# --- render ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lqr_fit(tmp_path_factory) -> Path:
    """identified.json holding the ideal preset's truth (its ``lqr:`` balances that rig)."""
    import dataclasses

    from s2r_sysid.rig.presets import get_preset, resolve_truth

    p = get_preset("ideal")
    truth, active = resolve_truth(p)
    path = tmp_path_factory.mktemp("fit") / "identified.json"
    dataclasses.replace(fit_result(dict(truth), active), track_half_length=p.track_half_length).write(path)
    return path


def test_render_overlay_refuses_a_log_without_commands(tmp_path, capsys):
    log = _write_log(tmp_path / "meas.mcap", period=0.02, n=60, commands=False)
    out = tmp_path / "v.gif"
    assert main(["render", str(log), "--overlay", "--size", "64x48", "--fps", "5", "--out", str(out)]) == 2
    _one_line_error(capsys, "--overlay", str(log), "no commands")
    assert not out.exists() and not list(tmp_path.glob("v*"))


def test_render_takes_an_lqr_policy(tmp_path, lqr_fit, capsys):
    out = tmp_path / "lqr.gif"
    assert main(["render", "--policy", f"lqr:{lqr_fit}", "--rig", "ideal", "--duration", "0.4", "--fps", "10",
                 "--size", "64x48", "--out", str(out)]) == 0  # was "policy file not found"
    assert out.stat().st_size > 0
    assert main(["render", "--policy", f"lqr:{tmp_path / 'none.json'}", "--rig", "ideal", "--out",
                 str(tmp_path / "x.gif")]) == 2
    _one_line_error(capsys, "none.json")


def test_render_policy_episode_is_evaluates_episode(tmp_path, lqr_fit):
    from s2r_sysid.deploy.evaluate import evaluate_on_rig
    from s2r_sysid.deploy.runner import load_policy
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.render.replay import RenderConfig, _policy_episode
    from s2r_sysid.rig.presets import get_preset

    policy = f"lqr:{lqr_fit}"
    config = RenderConfig(out=str(tmp_path / "v.gif"), policy=policy, rig="ideal", episode=2, duration=0.3, seed=4)
    (tmp_path / "r").mkdir()
    episode, title = _policy_episode(config, tmp_path / "r")
    runner = load_policy(policy, control_period=get_preset("ideal").clock.period)
    evaluate_on_rig(runner, "ideal", episodes=3, duration=0.3, seed=4, out_log=tmp_path / "ev.mcap")
    wanted = read_log(tmp_path / "ev.mcap").episodes
    assert np.array_equal(episode.x, wanted[2].x) and np.array_equal(episode.theta, wanted[2].theta)
    assert not np.array_equal(episode.x, wanted[0].x)  # old code drew episode 0 whatever --episode said
    assert "episode 2" in title


# --- deploy -----------------------------------------------------------------------------------------

def test_check_device_period():
    from s2r_sysid.deploy.runtime import check_device_period

    assert check_device_period((0.0, 0), (0.021, 1), 0.02, port="p") == pytest.approx(0.021)
    assert check_device_period((0.0, 0), (0.06, 3), 0.02, port="p") == pytest.approx(0.02)  # 2 frames lost
    assert check_device_period((0.0, 0), (0.4, 1), 0.3, port="p") == pytest.approx(0.4)  # the slow rig's jitter
    with pytest.raises(S2RError, match=r"--port p: the device sends frames 300 ms apart.*20 ms"):
        check_device_period((0.0, 0), (0.3, 1), 0.02, port="p")


def test_deploy_refuses_a_device_streaming_at_another_period(tmp_path, lqr_fit, monkeypatch):
    """A device that acknowledges PERIOD but keeps its own (the slow preset's 300 ms) against a
    policy at 20 ms: refused before the runner's first command."""
    from s2r_sysid.deploy.runtime import RuntimeConfig, run_deploy
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig import serve
    from s2r_sysid.rig.serve import ServeConfig, serve_in_thread

    monkeypatch.setattr(serve.VirtualDevice, "_cmd_period", lambda self, msg, now: self._ack(msg))
    handle = serve_in_thread(ServeConfig(preset="slow"))
    try:
        log = tmp_path / "d.mcap"
        config = RuntimeConfig(port=handle.path, log=str(log), policy=f"lqr:{lqr_fit}", period=0.02, duration=2.0,
                               reset_s=0.0, episodes=2)
        with pytest.raises(S2RError, match=r"frames \d+ ms apart, but the control period is 20 ms"):
            run_deploy(config, stream=None)
        assert handle.device.motor_u == 0.0
    finally:
        handle.stop()
        handle.join(timeout=10)
    got = read_log(log)
    sent = got.episodes[0].u
    assert sent.size >= 1 and not sent.any()  # U 0 only (the first frame's, the safe stop's): never driven
    assert [e.reason for e in got.events if e.event == "end"] == ["period_mismatch"]
