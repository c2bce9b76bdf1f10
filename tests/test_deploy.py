"""The host runtime (``deploy``, ``record``) against the virtual device (``rig serve``)
over a real pseudo-terminal, with pyserial.

Every failure path checks the two promises: the motor is stopped, and the log is readable.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.deploy.runtime import RuntimeConfig, run_deploy, run_episodes, run_record
from s2r_sysid.logio.checks import check_log
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.presets import get_preset, resolve_truth
from s2r_sysid.rig.serve import ServeConfig, serve_in_thread
from tests.conftest import fit_result

REPO = Path(__file__).resolve().parents[1]
MAIN = "import sys; from s2r_sysid.cli import main; sys.exit(main())"


@pytest.fixture(scope="module")
def truth_fit(tmp_path_factory) -> Path:
    """identified.json holding the bench preset's truth: ``lqr:`` of it balances the bench rig."""
    p = get_preset("bench")
    truth, active = resolve_truth(p)
    path = tmp_path_factory.mktemp("fit") / "identified.json"
    dataclasses.replace(fit_result(dict(truth), active), track_half_length=p.track_half_length).write(path)
    return path


@pytest.fixture
def device():
    handles = []

    def start(**kw):
        handles.append(serve_in_thread(ServeConfig(preset=kw.pop("preset", "bench"), **kw)))
        return handles[-1]

    yield start
    for h in handles:
        h.stop()
        h.join(timeout=10)


def _config(port, log, **kw):
    kw.setdefault("reset_s", 0.0)
    kw.setdefault("duration", 2.0)
    return RuntimeConfig(port=port, log=str(log), **kw)


def _motor_stopped(handle, within: float = 3.0) -> bool:
    end = time.monotonic() + within
    while time.monotonic() < end:
        if handle.device.motor_u == 0.0:
            return True
        time.sleep(0.05)
    return handle.device.motor_u == 0.0


def _ends(log: Path) -> list[str]:
    """The end reasons of the log's episodes (also of one without a single frame)."""
    return [e.reason for e in read_log(log).events if e.event == "end"]


def test_lqr_balances_the_virtual_rig_through_the_pty(device, truth_fit, tmp_path):
    dev = device()
    res = run_deploy(_config(dev.path, tmp_path / "run.mcap", policy=f"lqr:{truth_fit}", episodes=2), stream=None)
    assert [e.reason for e in res.episodes] == ["end_of_run", "end_of_run"]
    c = res.counts
    assert c.frames >= 150 and c.bad_lines == 0 and c.dropped == 0
    assert c.commands == c.frames - c.skipped - 2  # each episode's last frame ends it, with no command
    log = read_log(res.log)
    assert [e.end_reason for e in log.episodes] == ["end_of_run", "end_of_run"]
    assert log.messages["/cartpole/command"] == c.commands + c.stop_commands  # the safe stop's U 0 is logged
    assert c.stop_commands == 2
    assert log.messages["/cartpole/measurement"] == c.frames
    assert log.messages["/cartpole/raw"] >= c.frames
    assert float(log.rig["control_period_s"]) == 0.02
    assert _motor_stopped(dev)
    med, p99 = res.latency_quantiles()
    assert 0 < med <= p99


def test_noise_and_dropped_frames_are_counted_never_fatal(device, truth_fit, tmp_path):
    # at twice real time: the faults are drawn per line and per frame, not per wall second
    dev = device(noise=0.1, drop=0.1, seed=3, speed=2.0)
    res = run_deploy(_config(dev.path, tmp_path / "noisy.mcap", policy=f"lqr:{truth_fit}"), stream=None)
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    assert res.counts.bad_lines > 5 and res.counts.dropped > 5
    assert sum(res.counts.bad_by_reason.values()) == res.counts.bad_lines
    assert _ends(res.log) == ["end_of_run"]
    assert _motor_stopped(dev)


def test_a_disconnect_stops_the_episode_and_keeps_the_log(device, truth_fit, tmp_path):
    dev = device(disconnect_after=1.0)
    res = run_deploy(_config(dev.path, tmp_path / "cut.mcap", policy=f"lqr:{truth_fit}", duration=5.0,
                             episodes=2), stream=None)
    assert [e.reason for e in res.episodes] == ["serial_loss"]
    assert 0.5 < res.episodes[0].seconds < 2.0
    assert _ends(res.log) == ["serial_loss"]
    assert _motor_stopped(dev)


def test_a_silent_line_is_a_serial_loss(device, truth_fit, tmp_path):
    dev = device(drop=1.0)  # the device answers commands but sends no frame
    res = run_deploy(_config(dev.path, tmp_path / "quiet.mcap", policy=f"lqr:{truth_fit}", timeout=0.5),
                     stream=None)
    assert [e.reason for e in res.episodes] == ["serial_loss"]
    assert _ends(res.log) == ["serial_loss"]
    assert _motor_stopped(dev)


def _controller(kind):
    def factory():
        n = [0]

        def act(t, x, theta):
            n[0] += 1
            if kind == "raise" and n[0] > 10:
                raise RuntimeError("the policy broke")
            return {"push": 1.0, "idle": 0.0}.get(kind, 0.0)

        return act

    return factory


@pytest.mark.parametrize("kind, reason", [("push", "track_limit"), ("idle", "fall"), ("raise", "runner_error")])
def test_each_limit_stops_the_motor_and_ends_the_log(device, tmp_path, kind, reason):
    dev = device()
    log = tmp_path / f"{kind}.mcap"
    # pushing, the cart reaches the stop before the pole falls past 3 rad
    config = _config(dev.path, log, policy="x", duration=10.0, angle_limit=3.0 if kind == "push" else 0.6)
    res = run_episodes(config, _controller(kind), control_period=0.02, kind="balance",
                       rig={"track_half_length_m": 0.3}, balance=True, stream=None)
    assert [e.reason for e in res.episodes] == [reason]
    assert _ends(log) == [reason]
    assert _motor_stopped(dev, within=0.5)  # U 0 and STOP were sent as the episode ended
    driven = any(u != 0 for _, u in dev.device.motor_history)
    assert driven == (kind == "push")


def test_record_a_chirp(device, tmp_path):
    dev = device()
    # the served rig's pole is held upright at ZERO (and falls from there)
    res = run_record(_config(dev.path, tmp_path / "chirp.mcap", experiment="chirp", duration=2.0, zero="upright"),
                     stream=None)
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    log = read_log(res.log)
    assert log.episodes[0].start_reason == "chirp"
    assert log.messages["/cartpole/command"] > 80 and max(abs(log.episodes[0].u)) > 0.1
    assert _motor_stopped(dev)
    # the data checks (over the device's sample times, not the host's arrival times) pass it
    assert [p.text for p in check_log(log)] == []


def test_a_recording_of_a_sped_up_device_is_on_the_device_clock(device, tmp_path):
    # rig serve --speed 2: the device's 2 s are 1 s of the host's; the log's times are the
    # device's (frames 20 ms apart, none repeated, commands after their frames), and it passes
    # the data checks and makes the fit's windows (at --speed 4 the host, 4 times slower than
    # the physics, can lose the cart to the track limit: a control problem, not a clock one)
    from s2r_sysid.identify.windows import make_windows

    dev = device(preset="ideal", speed=2.0)
    res = run_record(_config(dev.path, tmp_path / "fast.mcap", experiment="chirp", duration=2.0, zero="upright"),
                     stream=None)
    assert [e.reason for e in res.episodes] == ["end_of_run"]
    log = read_log(res.log)
    e = log.episodes[0]
    d = np.diff(e.t_meas)
    assert d.min() > 0 and abs(np.median(d) - 0.02) < 1e-3 and 1.9 < e.duration < 2.1
    assert e.t_cmd.size > 80 and np.all(np.diff(e.t_cmd) > 0)
    assert np.all(np.searchsorted(e.t_meas, e.t_cmd) > 0)  # every command after a frame
    assert [p.text for p in check_log(log)] == []
    assert len(make_windows(log.episodes, window_s=0.5).start) >= 3
    assert _motor_stopped(dev)


def test_clock_device_logs_a_real_time_device_on_its_own_clock(device, tmp_path):
    # --clock device: the rate probe finds the served ideal rig in real time, yet the log follows
    # its clock (exact 20 ms frames, not the host's arrival jitter), as for the firmware in
    # simavr, whose speed varies under load after the probe
    dev = device(preset="ideal")
    res = run_record(_config(dev.path, tmp_path / "dev.mcap", experiment="chirp", duration=0.6, zero="upright",
                             clock="device"), stream=None)
    log = read_log(res.log)
    assert float(log.metadata["clock"]["device_s_per_host_s"]) == pytest.approx(1.0, abs=0.2)
    d = np.diff(log.episodes[0].t_meas)
    assert np.allclose(d, 0.02, atol=2e-6), d
    assert _motor_stopped(dev)


def test_an_episode_on_the_host_clock_that_drifts_is_warned_about(capsys):
    import io

    from s2r_sysid.deploy.runtime import DRIFT_CHECK_S, DeviceRate, LogClock, _check_drift
    from s2r_sysid.errors import S2RError

    out = io.StringIO()
    s = int(1e9)
    assert _check_drift(((0, 0.0), (2 * s, 1.7)), stream=out) == pytest.approx(0.85)
    assert "ran 0.85 times the host's" in out.getvalue() and "--clock device" in out.getvalue()
    quiet = io.StringIO()
    assert _check_drift(((0, 0.0), (2 * s, 2.0)), stream=quiet) == pytest.approx(1.0)
    assert _check_drift(((0, 0.0), (int(DRIFT_CHECK_S * s) - 1, 0.1)), stream=quiet) is None
    assert _check_drift(None, stream=quiet) is None and quiet.getvalue() == ""
    real = DeviceRate(1.0, 0.97, 1.03)
    assert not LogClock(real).device
    assert LogClock(real, device=True).device and LogClock(None, device=True).rate == 1.0
    with pytest.raises(S2RError, match="--clock 'wall'"):
        _config("/dev/null", "x.mcap", experiment="chirp", clock="wall")


def test_an_existing_log_is_kept(device, truth_fit, tmp_path):
    dev = device()
    log = tmp_path / "old.mcap"
    first = run_deploy(_config(dev.path, log, policy=f"lqr:{truth_fit}", duration=0.5), stream=None)
    before = first.log.read_bytes()
    from s2r_sysid.errors import S2RError

    with pytest.raises(S2RError, match="refusing to overwrite"):
        run_deploy(_config(dev.path, log, policy=f"lqr:{truth_fit}", duration=0.5), stream=None)
    assert log.read_bytes() == before


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_stops_the_motor_and_keeps_a_readable_log(device, truth_fit, tmp_path, sig):
    dev = device()
    log = tmp_path / "int.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", MAIN, "deploy", "--port", dev.path, "--policy", f"lqr:{truth_fit}",
                             "--log", str(log), "--duration", "60"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        end = time.monotonic() + 60
        while not any(u != 0 for _, u in dev.device.motor_history):  # the policy is driving the motor
            assert proc.poll() is None and time.monotonic() < end, proc.stderr.read().decode()
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(proc.pid, sig)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = proc.stderr.read().decode()
    assert rc == 130, err
    assert "Traceback" not in err
    assert _ends(log) == ["interrupted"]
    assert _motor_stopped(dev)


def test_frames_that_wait_behind_a_slow_runner_are_skipped_and_counted(device, tmp_path):
    dev = device()

    def factory():
        def act(t, x, theta):
            time.sleep(0.05)  # 2.5 frames of 20 ms
            return 0.0

        return act

    res = run_episodes(_config(dev.path, tmp_path / "slow.mcap", policy="x", duration=1.0, angle_limit=3.0),
                       factory, control_period=0.02, kind="balance", rig={"track_half_length_m": 0.3},
                       balance=True, stream=None)
    c = res.counts
    assert c.skipped > 10 and c.commands < c.frames / 2
    assert c.commands + c.skipped + len(res.episodes) == c.frames  # every frame: acted on, skipped, or the end
    assert read_log(res.log).messages["/cartpole/measurement"] == c.frames  # skipped frames are still logged


def test_a_trained_policy_runs_through_its_runner(device, tmp_path, trained_policy):
    dev = device()
    res = run_deploy(_config(dev.path, tmp_path / "dqn.mcap", policy=str(trained_policy / "policy.zip"),
                             duration=1.0), stream=None)
    assert res.episodes[0].reason in ("end_of_run", "fall", "track_limit")
    assert res.counts.commands > 0
    log = read_log(res.log)
    assert log.episodes[0].u[0] == 0.0  # the first frame's U 0, while the device's frame period is checked
    assert set(log.episodes[0].u[1:-1]) <= {-1.0, 1.0}  # the policy's bang-bang levels
    assert log.episodes[0].u[-1] == 0.0  # then the safe stop's U 0
    assert _motor_stopped(dev)
