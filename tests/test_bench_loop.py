"""``s2r-sysid bench loop``: its option checks (one line, before any work), the goals it
judges and the ``s2r-bench-loop/1`` JSON it writes (the loops themselves stubbed: a real
loop is ``tests/test_loop.py``'s, the benchmark's runs are minutes each)."""

from __future__ import annotations

import json

import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.loop import bench as B
from s2r_sysid.loop.run import LoopResult


def _one_line(capsys, argv, match):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and match in err, err


@pytest.mark.parametrize("argv,match", [
    (["--rigs", "lagged,nosuch"], "--rigs 'nosuch': unknown rig"),
    (["--rigs", "lagged,lagged"], "named twice"),
    (["--seeds", "0"], "--seeds"),
    (["--iterations", "0"], "--iterations"),
    (["--episodes", "0"], "--episodes"),
    (["--speed", "0"], "--speed"),
    (["--resume"], "--resume continues the loops in --work DIR"),
])
def test_bad_options_one_line(capsys, argv, match):
    _one_line(capsys, ["bench", "loop", *argv], match)


def test_a_used_work_folder_is_refused_before_any_loop(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("s2r_sysid.loop.run.run_loop", lambda *a, **k: pytest.fail("a loop ran"))
    (tmp_path / "study-seed0").mkdir()
    (tmp_path / "study-seed0" / "loop.json").write_text("{}")
    _one_line(capsys, ["bench", "loop", "--rigs", "study", "--seeds", "1", "--work", str(tmp_path)],
              "is not empty; give another --work, or --resume")


def test_lagged2x_doubles_the_presets_dead_time_and_noisy_is_served():
    from s2r_sysid.rig.presets import PRESET_NAMES, get_preset

    rig = B.bench_rig("lagged2x")
    assert rig.preset == "lagged" and rig.overrides == {"latency": 2 * get_preset("lagged").truth["latency"]}
    assert rig.goal == "survive_or_infeasible" and B.bench_rig("study").goal == "infeasible"
    cfg = B.BenchLoopConfig(seeds=1)
    assert "noisy" in PRESET_NAMES  # the policy issue's preset: served, so not skipped
    assert cfg.skipped == () and cfg.rig_names == ("lagged", "noisy", "lagged2x", "study")
    assert B.bench_rig("noisy").goal == "survive"
    lcs = cfg.loop_configs(B.Path("/w"))
    k = [r.name for r, _s, _lc in lcs].index("lagged2x")
    assert [(r.name, s, lc.out) for r, s, lc in lcs][k] == ("lagged2x", 0, "/w/lagged2x-seed0")
    assert lcs[k][2].overrides == rig.overrides and lcs[k][2].video is False


def _state(decision, survival, *, feas=None, done=None):
    its = []
    for k, s in enumerate(survival):
        it = {"index": k + 1, "done": done or ["record", "diagnose", "fit", "feasibility", "train", "deploy",
                                               "decision"], "seconds": {"record": 10.0, "train": 5.0}}
        if s is not None:
            it["deploy"] = {"survival": s}
        if feas is not None:
            it["feasibility"] = feas
        its.append(it)
    return {"status": "done", "decision": decision, "verdict": (feas or {}).get("verdict"), "iterations": its,
            "wall_s": 12.0}


def test_goals_and_the_json(tmp_path, monkeypatch):
    """Each rig's goal is judged from its loop's state; the JSON (and its config sidecar) is
    written, with the reference on the truth for an infeasible verdict."""
    infeasible = {"frame_period_s": 0.4, "latency_s": 0.3, "verdict": "infeasible: ...",
                  "need_frame_period_s": None, "need_frame_period_same_frames_s": 0.16, "need_latency_s": None}
    states = {"lagged": _state("target_reached", [0.5, 1.0]), "study": _state(
        "infeasible", [None], feas=infeasible, done=["record", "diagnose", "fit", "feasibility"])}
    seen = []

    def fake_loop(lc, *, stream):
        seen.append(lc)
        return LoopResult(states[lc.rig], tmp_path)

    truths = []

    def fake_truth(rig, feas, **kw):
        truths.append(rig.name)
        return {"frame_period_s": 0.4, "latency_s": 0.4, "survival": 0.0, "confirms_infeasible": True,
                "need_frame_period_same_frames_s": {"frame_period_s": 0.16, "latency_s": 0.16, "survival": 1.0}}

    monkeypatch.setattr(B, "truth_check", fake_truth)
    monkeypatch.setattr("s2r_sysid.loop.run.run_loop", fake_loop)
    out = tmp_path / "bench.json"
    cfg = B.BenchLoopConfig(rigs="lagged,study", seeds=2, seed=5, json=out, work=tmp_path / "w")
    res = B.run_bench_loop(cfg, stream=None)
    assert [(lc.rig, lc.seed) for lc in seen] == [("lagged", 5), ("lagged", 6), ("study", 5), ("study", 6)]
    doc = json.loads(out.read_text())
    assert doc["format"] == "s2r-bench-loop/1" and len(doc["runs"]) == 4
    lag, study = doc["runs"][0], doc["runs"][2]
    assert lag["goal_met"] is True and lag["survival"] == [0.5, 1.0] and lag["iteration_s"] == [15.0, 15.0]
    assert lag["step_s"][0] == {"record": 10.0, "train": 5.0} and lag["truth"] is None
    assert study["goal_met"] is True and study["decision"] == "infeasible" and truths == ["study", "study"]
    assert json.loads((tmp_path / "bench.json.config.json").read_text())["config"]["rigs"] == "lagged,study"
    assert (tmp_path / "w" / "bench-loop.config.json").is_file()
    assert "MET" in res.table() and "at the named" in res.table()


def test_goal_not_met():
    lag, study, x2 = B.bench_rig("lagged"), B.bench_rig("study"), B.bench_rig("lagged2x")
    kw = dict(feas=None, stopped_at=[], wall_s=10.0, truth=None)
    # 95% only at iteration 4, or never
    assert B.goal_of(lag, decision="target_reached", iterations=4, survival=[0.1, 0.2, 0.9, 1.0], **kw)[0] is False
    assert B.goal_of(lag, decision="iterations", iterations=3, survival=[0.1, 0.2, 0.9], **kw)[0] is False
    feas = {"need_frame_period_s": None, "need_frame_period_same_frames_s": None, "need_latency_s": None}
    ok, why = B.goal_of(study, decision="infeasible", iterations=1, survival=[None], feas=feas,
                        stopped_at=["feasibility"], wall_s=60.0, truth=None)
    assert ok is False and "no frame period or latency named" in why
    ok, why = B.goal_of(study, decision="infeasible", iterations=1, survival=[None],
                        feas=dict(feas, need_latency_s=0.1), stopped_at=["feasibility"], wall_s=16 * 60.0, truth=None)
    assert ok is False and "16.0 min" in why
    # a doubled dead time: infeasible counts only when the reference on the truth confirms it
    assert B.goal_of(x2, decision="infeasible", iterations=1, survival=[None], feas=feas,
                     stopped_at=["feasibility"], wall_s=1.0, truth={"confirms_infeasible": False})[0] is False
    assert B.goal_of(x2, decision="infeasible", iterations=1, survival=[None], feas=feas,
                     stopped_at=["feasibility"], wall_s=1.0, truth={"confirms_infeasible": True})[0] is True


def test_the_reference_on_the_study_rigs_truth_confirms_it_is_infeasible():
    feas = {"frame_period_s": 0.4, "latency_s": 0.3, "need_frame_period_s": None,
            "need_frame_period_same_frames_s": 0.05, "need_latency_s": None}
    t = B.truth_check(B.bench_rig("study"), feas, episodes=2, duration=3.0, seed=0)
    assert t["frame_period_s"] == 0.4 and t["latency_s"] == 0.4 and t["survival"] < 0.9
    assert t["confirms_infeasible"] is True
    named = t["need_frame_period_same_frames_s"]
    assert named["frame_period_s"] == 0.05 and named["latency_s"] == pytest.approx(0.05)  # a frame, as the truth's
    assert 0.0 <= named["survival"] <= 1.0 and "need_latency_s" not in t
