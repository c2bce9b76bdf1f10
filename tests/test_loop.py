"""``s2r-sysid loop`` (issue 24): a tiny loop end to end on a served ``ideal`` rig, the
feasibility verdict, and the one-line errors for bad input."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.loop.run import FORMAT, STEPS, LoopConfig, feasibility, run_loop


def _tiny(out, **kw):
    # the served rig at twice real time (its 2 s of recording are 1 s of the host's; every time
    # in the loop is the device's: test_deploy checks a sped-up device's recording)
    # no video here: test_the_overlay_video_of_the_last_deployment renders one from a short log
    base = dict(rig="ideal", iterations=1, episodes=1, episode_s=0.5, record_s=2.0, timesteps=300, speed=2.0,
                diagnose="off", reset_s=0.0, reference_episodes=2, reference_s=3.0, target=0.5, video=False)
    base.update(kw)
    return LoopConfig(str(out), **base)


def test_tiny_loop_on_served_ideal_rig(tmp_path):
    out = tmp_path / "loop"
    result = run_loop(_tiny(out), stream=None)
    doc = json.loads((out / "loop.json").read_text())
    assert doc["format"] == FORMAT and doc["status"] == "done"
    assert (out / "loop.config.json").is_file()
    assert len(doc["iterations"]) == 1
    it = doc["iterations"][0]
    assert it["done"] == list(STEPS)
    assert [os.path.basename(r["log"]) for r in it["record"]["logs"]] == [
        "record-swing.mcap", "record-step.mcap", "record-chirp.mcap"]
    for r in it["record"]["logs"]:
        assert (out / "iter1" / "record" / os.path.basename(r["log"])).is_file()
    assert it["fit"]["status"] != "failed" and (out / "iter1" / "fit" / "identified.json").is_file()
    feas = it["feasibility"]
    assert feas["feasible"] is True and feas["frame_period_s"] == pytest.approx(0.02, rel=0.05)
    assert feas["verdict"].startswith("feasible")
    run = it["train"]["runs"][0]
    assert run["timesteps"] >= 300 and (out / "iter1" / "train" / "train-seed0" / "policy.zip").is_file()
    dep = it["deploy"]
    assert (out / "iter1" / "deploy" / "deploy.mcap").is_file() and len(dep["episodes"]) == 1
    held = sum(e["reason"] == "end_of_run" for e in dep["episodes"])
    assert dep["survival"] == held / 1
    want = "target_reached" if dep["survival"] >= 0.5 else "iterations"
    assert it["decision"] == want and doc["decision"] == want == result.decision
    # the served rig's motor is off at the end
    assert doc["rig_motor_u_at_end"] == 0.0
    report = (out / "report.html").read_text()
    assert f"Iteration 1: {want}" in report and "iter1/train/train-seed0/curve.png" in report
    assert doc["video"] == {"path": None, "note": "--no-video"} and "<video" not in report

    # the folder now holds a loop: refused without --resume; --resume of a finished loop does nothing
    with pytest.raises(S2RError, match="holds another loop"):
        run_loop(_tiny(out), stream=None)
    before = (out / "loop.json").read_bytes()
    again = run_loop(_tiny(out, resume=True), stream=None)
    assert again.decision == want and (out / "loop.json").read_bytes() == before


def test_resume_continues_from_loop_json(tmp_path):
    """--resume continues from the state in loop.json: a finished iteration is not run again."""
    from s2r_sysid.jsonio import write_json
    from s2r_sysid.loop.run import _new_state

    out = tmp_path / "loop"
    out.mkdir()
    config = _tiny(out, iterations=2)
    state = _new_state(config)
    state["status"] = "interrupted"
    state["iterations"] = [{"index": 1, "done": list(STEPS), "decision": "target_reached"}]
    write_json(out / "loop.json", state)
    (out / "iter1").mkdir()
    res = run_loop(_tiny(out, iterations=2, resume=True), stream=None)
    assert res.decision == "target_reached" and res.state["status"] == "done"
    assert len(res.state["iterations"]) == 1  # nothing re-run


def test_resuming_a_failed_loop_keeps_its_error_with_the_resumption(tmp_path):
    from s2r_sysid.jsonio import write_json
    from s2r_sysid.loop.run import _new_state

    out = tmp_path / "loop"
    out.mkdir()
    state = _new_state(_tiny(out, iterations=2))
    state.update(status="failed", error="logs from different rigs: ...")
    state["iterations"] = [{"index": 1, "done": list(STEPS), "decision": "target_reached"}]
    write_json(out / "loop.json", state)
    res = run_loop(_tiny(out, iterations=2, resume=True), stream=None)
    assert res.state["status"] == "done" and "error" not in res.state
    assert res.state["resumed"][-1]["after_error"] == "logs from different rigs: ..."


def test_infeasible_rig_names_what_it_would_need():
    from s2r_sysid.randomize.train import TrainConfig, resolve_model

    model = resolve_model(TrainConfig(out=tmp_path_unused(), model="nominal", effects=("cart_viscous", "pivot_damping",
                                                                                       "motor_lag")))
    model["track_half_length"] = 0.6
    # the reference study's rig: 400 ms frames, a frame of latency
    v = feasibility(model, period=0.4, latency=0.4, noise=(1e-3, 2e-3), episodes=3, duration=5.0, seed=0)
    assert v["feasible"] is False and v["reference_survival"] < 0.9
    assert v["verdict"].startswith("infeasible") and "400 ms frames" in v["verdict"]
    short = v["need_frame_period_same_frames_s"]
    assert short is not None and short < 0.4 and f"frames <= {short * 1e3:g} ms" in v["verdict"]
    # and the reference confirms it: it does hold the rig it names
    again = feasibility(model, period=short, latency=short, noise=(1e-3, 2e-3), episodes=3, duration=5.0, seed=0)
    assert again["feasible"] is True


def test_a_gyro_drift_in_the_fit_does_not_make_the_rig_infeasible():
    """An integrated-gyro drift the fit identified (0.015 rad/s, a MEMS gyro's) is removed by
    the reference as by a policy's estimator: the rig stays feasible (before, the reference
    took the drifting angle as the pole's and ran the cart off the track: 0%, and the verdict
    asked for "a different rig")."""
    from s2r_sysid.randomize.train import TrainConfig, resolve_model

    model = resolve_model(TrainConfig(out=tmp_path_unused(), model="nominal", effects=("cart_viscous", "pivot_damping",
                                                                                       "motor_lag", "gyro_bias")))
    model["track_half_length"] = 0.3
    model["params"]["gyro_bias"] = -0.015  # a drift removed with the wrong sign doubles: it fails too
    v = feasibility(model, period=0.02, latency=0.0, noise=(6e-4, 5e-3), episodes=2, duration=3.0, seed=0)
    assert v["feasible"] is True and v["reference_survival"] == 1.0, v["verdict"]


def tmp_path_unused():
    from pathlib import Path

    return Path(os.devnull)


def _one_line_error(capsys, argv, match):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and match in err, err


@pytest.mark.parametrize("flag,value,match", [("--target", "0", "--target 0.0"), ("--target", "1.5", "--target 1.5"),
                                              ("--iterations", "0", "--iterations")])
def test_bad_numbers_one_line(tmp_path, capsys, flag, value, match):
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--out", str(tmp_path / "o"), flag, value], match)
    assert not (tmp_path / "o").exists()


def test_speed_is_the_served_rigs_only():
    with pytest.raises(S2RError, match="--speed 2.0 .* needs --rig"):
        LoopConfig("o", port="/dev/ttyACM0", speed=2.0)
    with pytest.raises(S2RError, match="--speed"):
        LoopConfig("o", rig="ideal", speed=0.0)
    assert LoopConfig("o", rig="ideal", speed=4.0).speed == 4.0


def test_loop_speed_flag_is_refused_with_a_port_in_one_line(tmp_path, capsys):
    assert main(["loop", "--port", "/dev/ttyACM9", "--speed", "2", "--out", str(tmp_path / "o")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "--speed 2.0" in err[0] and "needs --rig" in err[0], err
    assert not (tmp_path / "o").exists()


def test_port_not_a_device_one_line(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("x")
    _one_line_error(capsys, ["loop", "--port", str(f), "--out", str(tmp_path / "o")], "is not a device")
    _one_line_error(capsys, ["loop", "--port", str(tmp_path / "none"), "--out", str(tmp_path / "o")], "no such device")
    assert not (tmp_path / "o").exists()


def test_folder_holding_another_loop_one_line(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "loop.json").write_text("{}")
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--out", str(out)], "holds another loop")
    (out / "loop.json").unlink()
    (out / "other.txt").write_text("x")
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--out", str(out)], "is not empty")
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--out", str(out), "--resume"], "no loop to continue")
    (out / "loop.json").write_text('{"format": "s2r-loop/1", "identity": {"port": null, "rig": "bench"}}')
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--out", str(out), "--resume"], "is a loop on")


def test_rig_that_never_answers_one_line(tmp_path, capsys):
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        _one_line_error(capsys, ["loop", "--port", path, "--out", str(tmp_path / "o"), "--timeout", "0.1"], path)
    finally:
        os.close(slave)
        os.close(master)
    doc = json.loads((tmp_path / "o" / "loop.json").read_text())
    assert doc["status"] == "failed" and doc["iterations"][0]["current"] == "record"


def test_ctrl_c_leaves_a_resumable_state(tmp_path, monkeypatch):
    """Ctrl-C inside a step: loop.json says interrupted at that step; --resume sets the
    step's folder aside (kept, renamed) and runs the step again."""
    from s2r_sysid.loop import run as L

    out = tmp_path / "loop"

    def interrupted(config, device, d, *, stream):
        d.mkdir(parents=True)
        (d / "partial.mcap").write_bytes(b"x")
        raise KeyboardInterrupt

    monkeypatch.setattr(L, "step_record", interrupted)
    with pytest.raises(KeyboardInterrupt) as exc:
        run_loop(_tiny(out), stream=None)
    assert "--resume" in exc.value.__notes__[-1]
    doc = json.loads((out / "loop.json").read_text())
    assert doc["status"] == "interrupted" and doc["iterations"][0]["current"] == "record"
    assert doc["iterations"][0]["done"] == []

    seen = []

    def stop_here(config, device, d, *, stream):
        seen.append(sorted(p.name for p in d.parent.iterdir()))
        raise S2RError("stop here")

    monkeypatch.setattr(L, "step_record", stop_here)
    with pytest.raises(S2RError, match="stop here"):
        run_loop(_tiny(out, resume=True), stream=None)
    assert seen == [["record.interrupted-1"]]
    assert (out / "iter1" / "record.interrupted-1" / "partial.mcap").read_bytes() == b"x"
    assert json.loads((out / "loop.json").read_text())["status"] == "failed"


def test_resume_with_more_iterations_goes_on_with_the_data_so_far(tmp_path, monkeypatch):
    from s2r_sysid.jsonio import write_json
    from s2r_sysid.loop import run as L

    out = tmp_path / "loop"
    out.mkdir()
    state = L._new_state(_tiny(out))
    state.update(status="done", decision="iterations")
    state["iterations"] = [{"index": 1, "done": list(STEPS), "decision": "iterations",
                            "record": {"logs": [{"log": "a.mcap"}, {"log": "b.mcap"}]},
                            "deploy": {"log": "d1.mcap", "survival": 0.0}}]
    write_json(out / "loop.json", state)

    def stop(config, logs, d, *, stream):
        raise S2RError(f"stop at diagnose with {logs}")

    monkeypatch.setattr(L, "step_diagnose", stop)
    with pytest.raises(S2RError, match=r"\['a.mcap', 'b.mcap', 'd1.mcap'\]"):
        run_loop(_tiny(out, iterations=2, resume=True), stream=None)
    doc = json.loads((out / "loop.json").read_text())
    assert [it["index"] for it in doc["iterations"]] == [1, 2]
    assert doc["iterations"][0]["decision"] == "continue" and doc["iterations"][1]["done"] == ["record"]
    assert doc["config"]["iterations"] == 2 and len(doc["resumed"]) == 1


def test_budget_stops_before_the_next_step(tmp_path):
    res = run_loop(_tiny(tmp_path / "loop", budget_min=1e-9), stream=None)
    doc = json.loads((tmp_path / "loop" / "loop.json").read_text())
    assert res.decision == doc["decision"] == "budget" and doc["status"] == "done"
    assert "before record of iteration 1" in doc["verdict"] and doc["iterations"][0]["done"] == []
    assert not (tmp_path / "loop" / "iter1").exists()


def test_a_noisy_sensor_is_named_when_a_quiet_one_would_do():
    from s2r_sysid.randomize.train import TrainConfig, resolve_model

    model = resolve_model(TrainConfig(out=tmp_path_unused(), model="nominal", effects=("cart_viscous", "pivot_damping",
                                                                                       "motor_lag")))
    model["track_half_length"] = 0.6
    v = feasibility(model, period=0.02, latency=0.02, noise=(1e-3, 0.3), episodes=3, duration=5.0, seed=0)
    assert v["feasible"] is False and v["reference_survival_quiet"] >= 0.9
    assert "a quieter sensor: theta noise <= 2 mrad" in v["verdict"]
    assert v["need_frame_period_s"] is None and v["need_latency_s"] is None


# --- the overlay video of the last deployment ----------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
#: a 5.25 s INI recording (one episode, commands) and a fit of those rigs: a deployment stand-in
SHORT_LOG = REPO / "logs" / "ini" / "test" / "Experiment-2500.mcap"
SHORT_FIT = REPO / "docs" / "results" / "ini" / "identified.json"


def _finished_loop(out, *, reason="fall", seconds=5.2):
    """A loop folder whose only iteration deployed (``SHORT_LOG``) and reached its target,
    interrupted before the video: ``--resume`` has only the video left to make."""
    import shutil

    from s2r_sysid.jsonio import write_json
    from s2r_sysid.loop.run import _new_state

    (out / "iter1" / "deploy").mkdir(parents=True)
    (out / "iter1" / "fit").mkdir()
    log = shutil.copyfile(SHORT_LOG, out / "iter1" / "deploy" / "deploy.mcap")
    fit = shutil.copyfile(SHORT_FIT, out / "iter1" / "fit" / "identified.json")
    state = _new_state(_tiny(out))
    state["status"] = "interrupted"
    state["iterations"] = [{"index": 1, "done": list(STEPS), "decision": "target_reached",
                            "fit": {"identified": str(fit), "effects": []},
                            "deploy": {"log": str(log), "status": "ok", "survival": 0.5,
                                       "episodes": [{"reason": "end_of_run", "seconds": 5.2, "frames": 260},
                                                    {"reason": reason, "seconds": seconds, "frames": 100}][::-1]}}]
    write_json(out / "loop.json", state)
    return log


def test_the_overlay_video_of_the_last_deployment(tmp_path):
    """The loop's end renders the last deployment (the episode that fell: its last --video-s
    seconds) with the iteration's fit overlaid, beside deploy.mcap, and report.html shows it."""
    _osmesa_or_skip()
    out = tmp_path / "loop"
    log = _finished_loop(out, reason="fall", seconds=5.2)
    res = run_loop(_tiny(out, resume=True, video=True, video_s=0.2), stream=None)
    assert res.state["status"] == "done" and res.decision == "target_reached"
    v = json.loads((out / "loop.json").read_text())["video"]
    assert v["path"] == str(out / "iter1" / "deploy" / "overlay.mp4") and os.path.getsize(v["path"]) > 1000
    assert (v["log"], v["episode"], v["reason"]) == (str(log), 0, "fall")  # the fallen one, not the held one
    assert v["start_s"] == pytest.approx(5.0) and v["frames"] == 11 and "error" not in v
    import imageio.v3 as iio

    assert sum(1 for _ in iio.imiter(v["path"])) == 11
    rc = json.loads((out / "iter1" / "deploy" / "overlay.mp4.config.json").read_text())["config"]
    assert (rc["overlay"], rc["params"], rc["log"], rc["start"]) == (True, str(out / "iter1" / "fit" / "identified.json"),
                                                                   str(log), pytest.approx(5.0))
    assert '<video controls width="640" src="iter1/deploy/overlay.mp4">' in (out / "report.html").read_text()


def test_a_video_that_cannot_be_made_is_noted_and_the_loop_ends_as_it_would(tmp_path, monkeypatch):
    from s2r_sysid.render import replay

    def no_gl(config, **kw):
        raise S2RError("no offscreen OpenGL library found: install libosmesa6")

    monkeypatch.setattr(replay, "run_render", no_gl)
    out = tmp_path / "loop"
    _finished_loop(out)
    res = run_loop(_tiny(out, resume=True, video=True), stream=None)
    assert res.state["status"] == "done" and res.decision == "target_reached"
    v = json.loads((out / "loop.json").read_text())["video"]
    assert v["path"] is None and v["error"] == "no offscreen OpenGL library found: install libosmesa6"
    report = (out / "report.html").read_text()
    assert "no overlay video of the last deployment" in report and "install libosmesa6" in report
    assert not (out / "iter1" / "deploy" / "overlay.mp4").exists()


def _osmesa_or_skip():
    import ctypes.util

    if ctypes.util.find_library("OSMesa") is None and ctypes.util.find_library("EGL") is None:
        if os.environ.get("S2R_REQUIRE_OSMESA"):
            pytest.fail("libOSMesa is not installed, and S2R_REQUIRE_OSMESA is set (make setup installs libosmesa6)")
        pytest.skip("neither libOSMesa nor libEGL is installed (make setup installs libosmesa6 as root)")


# --- --ray: the trainings of step 4 as Ray trials ------------------------------------------------

def test_ray_needs_seeds_and_a_bad_address_is_one_line_before_work(tmp_path, capsys):
    with pytest.raises(S2RError, match="--ray local: Ray runs the trainings of --seeds N; give --seeds 2"):
        LoopConfig("o", rig="ideal", ray="local")
    assert LoopConfig("o", rig="ideal", ray="local", seeds=2).ray == "local"
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--seeds", "2", "--ray", "nowhere", "--out",
                             str(tmp_path / "o")], "--ray 'nowhere': expected local, auto or HOST:PORT")
    # nothing listens on port 1 here: refused at once, in one line (as study --ray)
    _one_line_error(capsys, ["loop", "--rig", "ideal", "--seeds", "2", "--ray", "127.0.0.1:1", "--out",
                             str(tmp_path / "o")], "--ray 127.0.0.1:1: cannot connect to 127.0.0.1 port 1")
    assert not (tmp_path / "o").exists()


def test_ray_runs_each_seeds_training_as_a_job_of_json(tmp_path, monkeypatch):
    """With --ray the seeds' trainings go to processes.run_ray as JSON jobs of
    ``train_run_json`` (run here through Ray's own trial function, ``processes._ray_job``,
    without a Ray instance: study's test starts one); without it run_ray is not called."""
    from s2r_sysid import processes
    from s2r_sysid.loop import run as L

    trained = []

    def fake_train(job, *, stream=None):
        trained.append(job)
        return {"seed": job["seed"], "policy": str(Path(job["out"]) / "policy.zip"), "timesteps": job["timesteps"],
                "seconds": 1.0, "episodes": 3, "mean_length_last_50": float("nan") if job["seed"] == 0 else 20.0,
                "score_frames": {0: 5.0, 1: 40.0, 2: 30.0}.get(job["seed"], 1.0), "curve": "c.png"}

    calls = []

    def fake_ray(fn, jobs, *, address, workers, finished, describe=repr, name=""):
        calls.append((fn, address, workers, describe(jobs[0])))
        for i, job in reversed(list(enumerate(json.loads(json.dumps(jobs))))):  # out of order, as Ray's
            finished(json.loads(processes._ray_job({"fn": fn, "item": {"index": i, "job": job}})["result"]))

    monkeypatch.setattr(L, "train_run", fake_train)
    monkeypatch.setattr(processes, "run_ray", fake_ray)
    monkeypatch.setattr(processes, "default_workers", lambda: 2)  # a 2-core machine: 2 of the 3 seeds at once
    monkeypatch.chdir(tmp_path)
    config = _tiny("loop", seeds=3, ray="local")
    got = L.step_train(config, "loop/iter1/fit/identified.json", Path("loop/iter1/train"), seed0=0, stream=None)
    assert calls == [("s2r_sysid.loop.run:train_run_json", "local", 2, "training seed 0")]
    assert [j["seed"] for j in trained] == [2, 1, 0]
    assert {j["params"] for j in trained} == {str(tmp_path / "loop/iter1/fit/identified.json")}  # for the workers
    assert trained[0]["out"] == str(tmp_path / "loop/iter1/train/train-seed2")
    assert [r["seed"] for r in got["runs"]] == [0, 1, 2] and math.isnan(got["runs"][0]["mean_length_last_50"])
    assert got["chosen_seed"] == 1 and got["ray"] == "local"

    trained.clear()
    got = L.step_train(_tiny("loop", seeds=2), "fit.json", Path("train"), seed0=100, stream=None)
    assert len(calls) == 1 and [j["seed"] for j in trained] == [100, 101] and "ray" not in got
    assert trained[0] == {"out": "train/train-seed100", "params": "fit.json", "timesteps": 300, "seed": 100}


def test_an_experiment_cut_short_by_the_track_is_recorded_again(tmp_path, monkeypatch):
    """On the served study rig (400 ms frames) a step experiment runs into the track within
    seconds: the loop records it again for the seconds left (``record-step-2.mcap``, ...)
    instead of fitting five frames."""
    from s2r_sysid.loop import run as R

    monkeypatch.setattr(R, "RECORD_EXPERIMENTS", ("step",))
    config = LoopConfig(str(tmp_path), rig="study", record_s=6.0, speed=4.0, reset_s=0.0)
    rec = R.step_record(config, R.Device(config, stream=None), tmp_path / "record", stream=None)
    names = [os.path.basename(r["log"]) for r in rec["logs"]]
    assert names[0] == "record-step.mcap" and len(names) >= 2 and names[1] == "record-step-2.mcap"
    assert all((tmp_path / "record" / n).is_file() for n in names) and len(names) <= R.RECORD_MAX_LOGS
    seconds = [sum(e["seconds"] for e in r["episodes"]) for r in rec["logs"]]
    assert rec["logs"][0]["status"] == "safety_stop" and seconds[0] < 6.0
    assert sum(seconds) >= 6.0 - R.RECORD_MIN_S or rec["logs"][-1]["status"] != "safety_stop"


def test_clock_goes_to_every_recording_and_deployment(tmp_path):
    from s2r_sysid.loop.run import _runtime

    config = LoopConfig(str(tmp_path), rig="ideal", clock="device")
    assert _runtime(config, "/dev/null", tmp_path / "a.mcap", experiment="swing").clock == "device"
    assert _runtime(LoopConfig(str(tmp_path), rig="ideal"), "/dev/null", tmp_path / "a.mcap",
                    experiment="step").clock == "auto"
    with pytest.raises(S2RError, match="--clock 'host': expected one of auto, device"):
        LoopConfig(str(tmp_path), rig="ideal", clock="host")
