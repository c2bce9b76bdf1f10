"""``bench sim`` reports the rollouts against this machine's floor (``mj_step`` on the
bare rigid model) and the all-sensors rollout; its JSON carries ``format`` like every
other format of the package. Figures are positive; no timing is asserted."""

from __future__ import annotations

import json

from s2r_sysid.sim.bench import BenchSimConfig, run_bench_sim


def test_floor_and_format(tmp_path):
    out = tmp_path / "bench.json"
    result = run_bench_sim(BenchSimConfig.quick(json=out, nthread=1))
    doc = json.loads(out.read_text())
    assert doc["format"] == "s2r-bench-sim/1" and "schema" not in doc
    assert doc["mj_step_floor_steps_per_s"] > 0 and doc["mujoco_rollout_all_sensors_steps_per_s"] > 0
    r = doc["ratios_to_floor"]
    assert r["mujoco_rollout_steps_per_s"] == doc["mujoco_rollout_steps_per_s"] / doc["mj_step_floor_steps_per_s"]
    assert set(r) == {"mujoco_rollout_steps_per_s", "mujoco_rollout_all_sensors_steps_per_s",
                      "gymnasium_env_steps_per_s"}
    table = result.table()
    assert "mj_step on the bare rigid model" in table and "every MuJoCo sensor" in table


def test_headline_rollout_skips_the_sensor_stage(monkeypatch):
    """The headline rollout reads x and theta only, so MuJoCo's sensors are not computed."""
    from s2r_sysid.sim import bench, rollout

    seen = []
    real = rollout.compile_models

    def spy(*args, **kw):
        seen.append(kw.get("sensordata", True))
        return real(*args, **kw)

    monkeypatch.setattr(rollout, "compile_models", spy)
    bench.bench_rollout(BenchSimConfig.quick(nthread=1))
    assert seen == [False]
