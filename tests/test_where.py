"""Where the gap lies: regimes, command correlation, whiteness, bands, on synthetic data
whose unmodelled effect is known."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from s2r_sysid.identify.model import gymnasium_rig_model, identified_model
from s2r_sysid.diagnose.where import analyse_where
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.score import window_errors
from s2r_sysid.identify.windows import make_windows
from tests.conftest import RIG, TRUTH, fit_result, simulate_episode

NOISE = (2e-4, 1e-3)


def _where(episodes, model, *, window_s=0.5, **kw):
    w = make_windows(episodes, window_s=window_s)
    err = window_errors(w, model.values, model.active, n_init=5, gravity=model.gravity)
    return analyse_where(w, err, values=model.values, effects=model.effects, gravity=model.gravity,
                         label=model.name, **kw)


@pytest.fixture(scope="module")
def latency_episodes():
    vals = dict(TRUTH, latency=0.06)
    return [simulate_episode(vals, ("latency",), seed=20 + s, index=s, source=f"lat{s}.mcap", duration=12.0,
                             noise=NOISE) for s in range(2)]


@pytest.fixture(scope="module")
def slack_episodes():
    return [simulate_episode(seed=30 + s, index=s, source=f"slack{s}.mcap", duration=12.0, noise=NOISE,
                             slack_s=0.06, hold=(0.3, 0.8)) for s in range(2)]


@pytest.fixture(scope="module")
def clean_episodes():
    return [simulate_episode(seed=40 + s, index=s, source=f"clean{s}.mcap", duration=12.0, noise=NOISE)
            for s in range(2)]


def test_command_correlation_points_to_the_latency(latency_episodes):
    res = _where(latency_episodes, gymnasium_rig_model(latency_episodes))
    lo, hi = res.crosscorr.main[0]
    assert -0.021 <= lo <= 0.001 and 0.039 <= hi <= 0.081, (lo, hi)
    assert res.crosscorr.peak[0] > 0.3 and res.crosscorr.peak[0] > 5 * res.crosscorr.bound
    kinds = [f.kind for f in res.findings[:3]]
    assert "crosscorr" in kinds
    text = next(f.text for f in res.findings if f.kind == "crosscorr" and f.channel == "x")
    assert "lags of 0–60 ms" in text or "lags of 0–40 ms" in text or "lags of 0–80 ms" in text
    assert not any(res.at_noise_level)
    # the model with the latency leaves sensor noise, and no command correlation to speak of
    good = identified_model(fit_result(dict(TRUTH, latency=0.06), ("latency",)))
    ok = _where(latency_episodes, good)
    assert all(ok.at_noise_level)
    assert ok.findings[0].kind == "noise"
    assert abs(ok.crosscorr.peak[0]) < 0.15
    assert not any(f.kind in ("regime", "crosscorr") and f.strength > 0.05 for f in ok.findings)


def test_error_localised_after_reversals(slack_episodes):
    res = _where(slack_episodes, gymnasium_rig_model(slack_episodes))
    rev = res.regime("after_reversal")
    assert 0.05 < rev.share < 0.6
    assert rev.accel_ratio[0] > 1.3
    regime_findings = [f for f in res.findings if f.kind == "regime"]
    assert regime_findings[0].key == "after_reversal" and regime_findings[0].channel == "x"
    assert "just after a command reversal" in regime_findings[0].text
    informative = [r for r in res.regimes if r.share <= 0.9 and r.nodes >= 20]
    assert max(informative, key=lambda r: r.accel_excess[0]).name == "after_reversal"


def test_json_breakdown(latency_episodes):
    model = gymnasium_rig_model(latency_episodes)
    w = make_windows(latency_episodes, window_s=0.5, stride_s=0.1)
    err = window_errors(w, model.values, model.active, n_init=5)
    res = analyse_where(w, err, values=model.values, effects=model.effects, label="rigid")
    doc = res.to_json()
    json.dumps(doc, allow_nan=False)
    assert {"by_state", "by_horizon", "by_regime", "by_band", "whiteness", "crosscorr_command", "findings",
            "noise"} <= set(doc)
    assert set(doc["by_regime"]) == {"hanging", "upright", "mid_swing", "at_rest", "moving", "after_reversal",
                                     "track_end", "saturated"}
    for r in doc["by_regime"].values():
        assert {"rms_x", "rms_theta", "share", "ratio_x", "ratio_theta", "nodes"} <= set(r)
    st = doc["by_state"]
    assert math.isclose(st["x"]["share"] + st["theta"]["share"], 1.0)
    assert math.isclose(st["x"]["rmse"], err.rmse()[0], rel_tol=1e-9)
    assert math.isclose(sum(doc["by_band"]["share_x"]), 1.0, rel_tol=1e-9)
    assert doc["by_horizon"]["horizons_s"][-1] == pytest.approx(0.5, abs=0.011)
    h = doc["by_horizon"]["rmse_x"]
    assert h[0] < h[-1]
    assert math.isclose(doc["whiteness"]["bound"], 2.58 / math.sqrt(res.n_nodes))
    assert res.track_half_length_m == 0.5
    assert doc["findings"] == sorted(doc["findings"], key=lambda f: -f["strength"])
    # without metadata the track ends come from the data
    bare = [dataclasses.replace(ep, rig={}) for ep in latency_episodes]
    w2 = make_windows(bare, window_s=0.5)
    res2 = analyse_where(w2, window_errors(w2, model.values, model.active, n_init=5))
    assert res2.track_half_length_m == pytest.approx(np.abs(w2.y[..., 0][w2.mask]).max())


def test_slow_frames_bands_above_nyquist():
    eps = [simulate_episode(period=0.4, h=0.01, duration=40.0, seed=3, source="slow.mcap", amp=(0.05, 0.15),
                            hold=(0.4, 1.6), rig=dict(RIG))]
    model = gymnasium_rig_model(eps)
    res = _where(eps, model, window_s=2.0)
    doc = res.to_json()
    assert doc["by_band"]["share_x"][-1] is None and doc["by_band"]["share_x"][0] is not None
    json.dumps(doc, allow_nan=False)


def test_mismatched_errors_rejected(clean_episodes):
    w = make_windows(clean_episodes, window_s=0.5)
    model = gymnasium_rig_model(clean_episodes)
    err = window_errors(w, model.values, model.active)
    with pytest.raises(S2RError, match="do not match"):
        analyse_where(w.subset(np.arange(3)), err)


def test_a_cable_spring_shows_as_a_dependence_on_x(tmp_path):
    """An effect outside the catalogue (a 3 N/m cable spring on the bench rig) leaves an x
    acceleration mismatch that grows with x; the where-analysis names x, and the force
    it implies has the spring's sign and size."""
    from s2r_sysid.identify.model import ModelSpec
    from s2r_sysid.diagnose.validate import outside_effects
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.presets import get_preset, resolve_truth
    from s2r_sysid.rig.run import RigConfig, run_rig

    spring = next(e for e, _ in outside_effects() if e.name == "cable_spring")
    preset = get_preset("bench")
    truth, active = resolve_truth(preset)
    cfg = RigConfig(out=tmp_path / "cable.mcap", preset="bench", experiment="mixed", duration=40.0, seed=5,
                    catalogue=builtin_catalogue().with_effect(spring), effects=",".join(active + ("cable_spring",)),
                    overrides={"cable_stiffness": 3.0})
    episodes = read_log(run_rig(cfg)).episodes
    model = ModelSpec("truth_without_spring", dict(truth), active)  # every effect but the spring, exactly
    res = _where(episodes, model)
    dep = [f for f in res.findings if f.kind == "dependence" and f.channel == "x"]
    assert dep and "grows with x" in dep[0].text and "position-dependent force" in dep[0].text, \
        [f.text for f in res.findings]
    # the same analysis of the true model (spring included) finds no dependence on x
    cat = builtin_catalogue().with_effect(spring)
    with_spring = ModelSpec("truth", {**dict(truth), "cable_stiffness": 3.0}, active + ("cable_spring",), catalogue=cat)
    ok = _where(episodes, with_spring, catalogue=cat)
    assert not any(f.kind == "dependence" and f.channel == "x" and "with x" in f.text for f in ok.findings)
