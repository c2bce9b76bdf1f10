"""Sensor models (s2r_sysid.effects.sensors) and how the virtual rig senses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from s2r_sysid.effects.sensors import (
    FrameClock,
    GaussianNoise,
    GyroDrift,
    Outliers,
    Quantise,
    RandomWalk,
    SensorChain,
    SensorTiming,
    chain_from_effects,
    sample_delayed,
)
from s2r_sysid.errors import S2RError
from s2r_sysid.rig.presets import get_preset


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


T = np.linspace(0.0, 100.0, 20001)


def test_gaussian_noise_std_and_off():
    out = SensorChain((GaussianNoise("x", 0.01),)).apply(T, {"x": np.zeros_like(T)}, rng())
    assert np.std(out["x"]) == pytest.approx(0.01, rel=0.03)
    assert abs(np.mean(out["x"])) < 1e-3
    same = SensorChain((GaussianNoise("x", 0.0),)).apply(T, {"x": np.ones_like(T)}, rng())
    np.testing.assert_array_equal(same["x"], 1.0)
    with pytest.raises(S2RError, match="std"):
        GaussianNoise("x", -1.0)


def test_gyro_drift_is_rate_times_time():
    out = SensorChain((GyroDrift("theta", 0.02),)).apply(T, {"theta": np.zeros_like(T)}, rng())
    np.testing.assert_allclose(out["theta"], 0.02 * T)


def test_random_walk_grows_like_sqrt_time():
    ends = []
    for s in range(200):
        out = SensorChain((RandomWalk("theta", 0.01),)).apply(T, {"theta": np.zeros_like(T)}, rng(s))
        ends.append(out["theta"][-1])
    assert np.std(ends) == pytest.approx(0.01 * math.sqrt(T[-1]), rel=0.15)


def test_quantise_whole_millimetres():
    v = np.array([0.1234, 0.0006, -0.0004, 0.25049])
    out = SensorChain((Quantise("range_neg", 0.001),)).apply(v, {"range_neg": v}, rng())
    np.testing.assert_allclose(out["range_neg"], [0.123, 0.001, -0.0, 0.25])
    with pytest.raises(S2RError):
        Quantise("x", 0.0)


def test_outliers_rate_and_size():
    out = SensorChain((Outliers("x", 0.05, 0.1),)).apply(T, {"x": np.zeros_like(T)}, rng())
    hit = out["x"] != 0
    assert hit.mean() == pytest.approx(0.05, rel=0.15)
    assert np.all(np.abs(out["x"][hit]) >= 0.05 - 1e-12) and np.all(np.abs(out["x"][hit]) <= 0.15 + 1e-12)
    with pytest.raises(S2RError, match="probability"):
        Outliers("x", 1.5, 0.1)


def test_same_seed_same_corruption_and_per_frame_equals_series():
    chain = SensorChain((GaussianNoise("x", 0.01), RandomWalk("theta", 0.01), Outliers("x", 0.1, 0.05),
                         Quantise("x", 0.001)))
    t = np.linspace(0, 5, 251)
    vals = {"x": np.sin(t), "theta": np.cos(t)}
    a = chain.apply(t, vals, rng(3))
    b = chain.apply(t, vals, rng(3))
    c = chain.apply(t, vals, rng(4))
    np.testing.assert_array_equal(a["x"], b["x"])
    assert not np.array_equal(a["x"], c["x"])
    real = chain.realise(t, rng(3))
    for k in (0, 17, 250):
        one = real.corrupt({"x": vals["x"][k], "theta": vals["theta"][k]}, k)
        assert one["x"] == pytest.approx(a["x"][k]) and one["theta"] == pytest.approx(a["theta"][k])


def test_chain_from_effects():
    params = {"gyro_bias": 0.03}
    assert chain_from_effects(params, ()).models == ()
    chain = chain_from_effects(params, ("gyro_bias",), extra=(GaussianNoise("x", 0.0),))
    assert isinstance(chain.models[0], GyroDrift) and chain.models[0].rate == 0.03
    assert len(chain.models) == 2
    with pytest.raises(S2RError):
        SensorChain(("not a model",))


def test_frame_clock_with_jitter():
    clock = FrameClock(0.4, 0.1)
    t = clock.times(60.0, rng())
    d = np.diff(t)
    assert t[0] == 0.0 and t[-1] <= 60.0
    assert d.min() >= 0.3 - 1e-12 and d.max() <= 0.5 + 1e-12
    assert np.mean(d) == pytest.approx(0.4, rel=0.02)
    with pytest.raises(S2RError, match="jitter"):
        FrameClock(0.02, 0.03)
    with pytest.raises(S2RError, match="period"):
        FrameClock(0.0)


def test_frame_clock_without_jitter():
    t = FrameClock(0.02, 0.0).times(1.0, rng())
    np.testing.assert_allclose(t, 0.02 * np.arange(51))


def test_sensing_latency_and_sample_delayed():
    th = np.linspace(0, 1, 11)
    np.testing.assert_allclose(sample_delayed(th, 2 * th, [0.5, 1.0], 0.25), [0.5, 1.5])
    assert SensorTiming(FrameClock(0.02), 0.01).latency == 0.01
    with pytest.raises(S2RError):
        SensorTiming(FrameClock(0.02), -0.01)


def test_study_preset_sensor_chain():
    preset = get_preset("study")
    params = preset.params()
    chain = preset.sensor_chain(params, preset.effects)
    assert isinstance(chain.models[0], GyroDrift) and chain.models[0].rate == params["gyro_bias"]
    t = np.arange(0, 30, 0.4)
    x = 0.1 * np.sin(t)
    h = preset.track_half_length
    vals = {"theta": np.zeros_like(t), "range_neg": x + h + 0.01, "range_pos": h + 0.01 - x,
            "gyro": np.zeros_like(t)}
    out = chain.apply(t, vals, rng())
    for k in ("range_neg", "range_pos"):
        np.testing.assert_allclose(out[k] * 1000, np.round(out[k] * 1000), atol=1e-9)
    xm = 0.5 * (out["range_neg"] - out["range_pos"])
    err = np.abs(xm - x)
    assert np.median(err) <= 0.0011 and err.max() > 0.01  # whole mm, with spikes
    drift = np.polyfit(t, out["theta"], 1)[0]
    assert drift == pytest.approx(params["gyro_bias"], abs=0.01)


def test_a_stream_realises_the_chain_one_frame_at_a_time():
    from s2r_sysid.effects.sensors import GyroDrift, Quantise, RandomWalk, SensorChain

    t = np.arange(0, 4000) * 0.01
    # deterministic models: the stream and the whole-series realisation agree exactly
    chain = SensorChain((GyroDrift("theta", 0.02), Quantise("x", 0.001)))
    whole = chain.realise(t, np.random.default_rng(0)).corrupt({"x": np.full(t.size, 0.1234), "theta": np.zeros(t.size)})
    stream = chain.stream(np.random.default_rng(0))
    one = [stream.corrupt({"x": 0.1234, "theta": 0.0}, float(tk)) for tk in t]
    assert np.allclose([o["theta"] for o in one], whole["theta"]) and np.allclose([o["x"] for o in one], whole["x"])
    # a random walk carries on from frame to frame: its spread grows as sqrt(t), as the whole series' does
    walk = SensorChain((RandomWalk("theta", 0.01),))
    ends = []
    for seed in range(200):
        s = walk.stream(np.random.default_rng(seed))
        ends.append([s.corrupt({"theta": 0.0}, float(tk))["theta"] for tk in (0.0, 1.0, 4.0)])
    std = np.std(np.array(ends), axis=0)
    assert std[0] == 0.0 and 0.008 < std[1] < 0.012 and 0.016 < std[2] < 0.024
    s.reset()
    assert s.corrupt({"theta": 0.0}, 0.0)["theta"] == 0.0  # a new episode starts the walk again
