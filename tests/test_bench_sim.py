"""``s2r-sysid bench sim`` in a tiny configuration: the JSON has every figure, positive.
No timing thresholds here: ratios are reported by the full bench, not asserted."""

from __future__ import annotations

import json

import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.sim.bench import FIGURES, GOALS, BenchSimConfig, run_bench_sim

KEYS = ("gymnasium_env_steps_per_s", "analytic_vec_steps_per_s", "mujoco_env_steps_per_s",
        "mujoco_rollout_steps_per_s")


def test_run_bench_sim_tiny(tmp_path):
    out = tmp_path / "bench.json"
    result = run_bench_sim(BenchSimConfig.quick(json=out))
    doc = json.loads(out.read_text())
    assert FIGURES == KEYS
    for k in KEYS:
        assert doc[k] > 0 and getattr(result, k) == doc[k]
        assert doc["ratios_to_gymnasium"][k] > 0
    assert doc["ratios_to_gymnasium"]["gymnasium_env_steps_per_s"] == pytest.approx(1.0)
    assert set(doc["goals"]) == set(GOALS)
    assert doc["format"] == "s2r-bench-sim/1" and doc["config"]["json"] == str(out)
    assert doc["machine"]["cpu_count"] >= 1 and doc["mujoco_rollout_states_only_steps_per_s"] > 0
    table = result.table()
    for k in KEYS:
        assert k in table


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
