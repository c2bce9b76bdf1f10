"""``s2r-sysid bench sim`` in a tiny configuration: the JSON has every figure, positive and
consistent, and what is timed computes the right trajectories. No timing thresholds here:
ratios are reported by the full bench, not asserted."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.sim.bench import FIGURES, GOALS, BenchSimConfig, run_bench_sim

KEYS = ("gymnasium_env_steps_per_s", "analytic_vec_steps_per_s", "mujoco_env_steps_per_s",
        "mujoco_rollout_steps_per_s")


def test_run_bench_sim_tiny(tmp_path, monkeypatch):
    """Every figure is a positive, finite rate; ratios, us/step and goal flags follow from
    the reported rates (recomputed here); the rollouts it times produce the trajectories
    of a reference run (one state at a time, one thread, models compiled apart)."""
    import s2r_sysid.sim.rollout as rollout_mod

    timed = []
    real = rollout_mod.rollout_batch

    def recording(mb, **kw):
        res = real(mb, **kw)
        timed.append((mb, kw, res))
        return res

    monkeypatch.setattr(rollout_mod, "rollout_batch", recording)
    out = tmp_path / "bench.json"
    config = BenchSimConfig.quick(json=out)
    result = run_bench_sim(config)
    doc = json.loads(out.read_text())
    assert FIGURES == KEYS
    ref = doc["gymnasium_env_steps_per_s"]
    for k in KEYS + ("mujoco_rollout_states_only_steps_per_s",):
        assert math.isfinite(doc[k]) and doc[k] > 0, k
        assert getattr(result, k) == doc[k]
    for k in KEYS:
        assert doc["ratios_to_gymnasium"][k] == pytest.approx(doc[k] / ref, rel=1e-12)
        assert doc["us_per_step"][k] == pytest.approx(1e6 / doc[k], rel=1e-12)
    assert doc["mujoco_rollout_states_only_ratio"] == pytest.approx(
        doc["mujoco_rollout_states_only_steps_per_s"] / ref, rel=1e-12)
    assert set(doc["goals"]) == set(GOALS)
    for k, goal in GOALS.items():
        assert doc["goals"][k] == {"ratio_at_least": goal, "met": doc[k] / ref >= goal}
    assert doc["format"] == "s2r-bench-sim/1" and doc["config"]["json"] == str(out)
    assert doc["machine"]["cpu_count"] >= 1 and doc["rollout_compile_s"] > 0
    table = result.table()
    for k in KEYS:
        assert k in table

    # what was timed: rollouts of rollout_states states (with and without MuJoCo sensors)
    assert len(timed) >= 2
    by_sensors = {}
    for mb, kw, res in timed:
        assert res.batch_size == config.rollout_states and res.n_steps >= 1
        assert np.isfinite(res.states).all() and np.ptp(res.states[:, :, 0]) > 0  # the carts moved
        by_sensors[mb.sensordata] = (mb, kw, res)
    assert set(by_sensors) == {True, False}
    mb, kw, res = by_sensors[True]
    for i in range(res.batch_size):
        one = real(mb.params[i], x0=kw["x0"][i:i + 1], controls=kw["controls"][i:i + 1],
                   control_period=kw["control_period"], effects=mb.effects, seed=kw.get("seed"), nthread=0)
        np.testing.assert_allclose(res.states[i], one.states[0], rtol=0, atol=1e-12)
        for ch in ("x", "theta", "gyro"):
            np.testing.assert_allclose(res.measured[ch][i], one.measured[ch][0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(by_sensors[False][2].states, res.states, rtol=0, atol=1e-12)  # same physics


def test_cli_bench_sim_quick(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bench", "sim", "--quick", "--json", str(out), "--nthread", "1"]) == 0
    printed = capsys.readouterr().out
    assert "mujoco_rollout_steps_per_s" in printed and "x gymnasium" in printed
    assert json.loads(out.read_text())["config"]["nthread"] == 1


def test_bad_config():
    with pytest.raises(S2RError, match="repeats"):
        BenchSimConfig(repeats=0)
    with pytest.raises(S2RError, match="nthread"):
        BenchSimConfig(nthread=-2)
