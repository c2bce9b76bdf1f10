"""The identified model as a stochastic forecaster (``diagnose.ensemble``): the CRPS
estimator, process-noise calibration on known truths, the zero-noise limit, the compare
row and its CLI."""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.diagnose import ensemble as ens_mod
from s2r_sysid.diagnose.compare import CompareConfig, compare_models
from s2r_sysid.diagnose.ensemble import (EnsembleOptions, ProcessNoise, calibrate, crps, fit_ensemble)
from s2r_sysid.identify.model import identified_model
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.score import estimate_states, window_errors
from s2r_sysid.identify.windows import make_windows
from tests.conftest import TRUTH, fit_result, simulate_episode


@pytest.fixture(scope="module")
def model():
    return identified_model(fit_result(TRUTH, ()))


@pytest.fixture(scope="module")
def episodes():
    train = [simulate_episode(seed=s, index=s, source=f"train{s}.mcap", duration=12.0) for s in range(3)]
    scored = [simulate_episode(seed=20 + s, index=s, source=f"scored{s}.mcap", duration=10.0) for s in range(2)]
    return train, scored


def test_crps_estimator():
    rng = np.random.default_rng(0)
    y = np.zeros((50, 4, 2))
    mask = np.ones((50, 4), bool)
    w = SimpleNamespace(y=y, mask=mask)
    one = rng.normal(size=(1,) + y.shape)
    # one run: the mean absolute error
    assert crps(w, one) == pytest.approx((np.mean(np.abs(one[0, ..., 0])), np.mean(np.abs(one[0, ..., 1]))))
    # N(0, sigma) at its own mean: sigma (sqrt(2) - 1) / sqrt(pi)
    sigma = np.array([0.01, 2.0])
    runs = rng.normal(size=(400,) + y.shape) * sigma
    exact = sigma * (math.sqrt(2.0) - 1.0) / math.sqrt(math.pi)
    np.testing.assert_allclose(crps(w, runs), exact, rtol=0.03)
    # a spread too narrow or too wide scores worse than the right one
    truth = rng.normal(size=y.shape) * sigma
    w2 = SimpleNamespace(y=truth, mask=mask)
    scores = [crps(w2, rng.normal(size=(64,) + y.shape) * sigma * f)[1] for f in (0.1, 1.0, 10.0)]
    assert scores[1] < scores[0] and scores[1] < scores[2]


def _stochastic_windows(train, model, noise, *, seed):
    """The training windows with their measurements replaced by one run of the
    stochastic model with ``noise`` (a known truth)."""
    w = make_windows(train, window_s=1.0, stride_s=0.5)
    s0 = estimate_states(w, model.values, model.active)
    xi = np.random.default_rng(seed).standard_normal((1, w.n, w.n_intervals, 2))
    y = ens_mod._runs(w, model.values, model.active, s0, noise, xi, gravity=model.gravity)[0]
    return dataclasses.replace(w, y=y)


@pytest.mark.parametrize("truth,ok_x,ok_theta", [
    ((0.03, 1.0), (0.01, 0.1), (0.5, 2.0)),
    ((0.1, 0.3), (0.03, 0.3), (0.2, 0.5)),
    ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0)),
])
def test_calibration_recovers_the_injected_noise(episodes, model, truth, ok_x, ok_theta):
    train, _ = episodes
    w = _stochastic_windows(train, model, ProcessNoise(*truth), seed=7)
    cal = calibrate(w, model.values, model.active, gravity=model.gravity, options=EnsembleOptions(seed=3))
    assert ok_x[0] <= cal.noise.x <= ok_x[1], cal.table
    assert ok_theta[0] <= cal.noise.theta <= ok_theta[1], cal.table
    assert cal.windows == w.n and len(cal.table) >= len(ens_mod.THETA_GRID)


def test_zero_noise_is_the_point_forecast_and_noise_changes_the_mean(episodes, model):
    train, scored = episodes
    w = make_windows(scored, window_s=1.0, stride_s=0.5)
    point = window_errors(w, model.values, model.active)
    f = fit_ensemble(make_windows(train, window_s=1.0, stride_s=0.5), model.values, model.active,
                     gravity=model.gravity, options=EnsembleOptions(members=4, calibration_members=4))
    quiet = dataclasses.replace(f, calibration=dataclasses.replace(f.calibration, noise=ProcessNoise(0.0, 0.0)))
    e0, c0 = quiet.window_errors(w)
    np.testing.assert_allclose(e0.error, point.error, atol=1e-12)
    assert c0["ensemble"] == pytest.approx(c0["point"])
    loud = dataclasses.replace(f, calibration=dataclasses.replace(f.calibration, noise=ProcessNoise(0.1, 2.0)))
    e1, c1 = loud.window_errors(w)
    assert np.nanmax(np.abs(e1.error[:, -1] - point.error[:, -1])) > 1e-3
    # same seed, same forecast
    np.testing.assert_array_equal(loud.window_errors(w)[0].error, e1.error)


def test_options_and_noise_are_checked():
    for kw in ({"members": 1}, {"calibration_members": 0}, {"seed": -1}, {"members": 2.5}):
        with pytest.raises(S2RError, match=next(iter(kw))):
            EnsembleOptions(**kw)
    with pytest.raises(S2RError, match="theta"):
        ProcessNoise(0.0, math.nan)
    with pytest.raises(S2RError, match="--seed"):
        CompareConfig(logs=("a.mcap",), seed=-1)
    assert CompareConfig(logs=("a.mcap",), seed=4).arx_options().seed == 4


def test_compare_row(episodes, model):
    train, scored = episodes
    opts = EnsembleOptions(members=8, calibration_members=4, seed=1)
    res = compare_models(scored, [model], horizons=(0.3, 1.0), ensemble_train=train, ensemble_options=opts)
    e, i = res.model("identified_ensemble"), res.model("identified")
    assert e.errors.error.shape == i.errors.error.shape
    assert np.array_equal(e.errors.states0, i.errors.states0)
    doc = res.to_json()["models"]["identified_ensemble"]
    assert {"q_x", "q_theta", "members", "seed", "calibration", "crps"} <= set(doc["ensemble"])
    assert doc["ensemble"]["members"] == 8 and doc["ensemble"]["calibration"]["windows"] > 0
    again = compare_models(scored, [model], horizons=(0.3, 1.0), ensemble_train=train, ensemble_options=opts)
    assert again.model("identified_ensemble").rmse_theta == e.rmse_theta
    nominal = dataclasses.replace(model, name="other")
    with pytest.raises(S2RError, match="--params"):
        compare_models(scored, [nominal], horizons=(0.5,), ensemble_train=train)
    with pytest.raises(S2RError, match="--train"):
        compare_models(scored, [model], horizons=(0.5,), ensemble_train=scored[:1])


def test_cli(episodes, tmp_path, capsys):
    from tests.test_compare import _write_log

    train, scored = episodes
    tr = [str(_write_log(tmp_path / f"t{i}.mcap", e)) for i, e in enumerate(train)]
    sc = [str(_write_log(tmp_path / f"s{i}.mcap", e)) for i, e in enumerate(scored)]
    params = str(fit_result(TRUTH, ()).write(tmp_path / "identified.json"))
    for argv, what in ((["compare", *sc, "--model", "ensemble", "--train", *tr], "--params"),
                       (["compare", *sc, "--params", params, "--model", "ensemble"], "--train"),
                       (["compare", *sc, "--params", params, "--model", "ensemble", "--train", *tr,
                         "--members", "1"], "--members")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("s2r-sysid: error:") and "\n" not in err and what in err, err
    out = tmp_path / "c.json"
    assert main(["compare", *sc, "--params", params, "--model", "ensemble", "--train", *tr, "--members", "4",
                 "--horizons", "0.3,1", "--json", str(out)]) == 0
    assert "identified_ensemble" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["models"]["identified_ensemble"]["ensemble"]["members"] == 4
    config = json.loads(out.with_name("c.json.config.json").read_text())
    assert config["config"]["ensemble"] is True and config["config"]["members"] == 4
    with pytest.raises(S2RError, match="--model ensemble"):
        CompareConfig(logs=(sc[0],), ensemble=True)
