"""The firmware in the loop: the unmodified s2r_uno.elf in the simavr harness (firmware/hil/)
with the MPU6050, US-100 and motor models on the virtual rig's plant, driven over its pty by
the project's own host runtime.

Needs Debian's gcc-avr, avr-libc, libsimavr-dev (and make, cc). Without them these tests
skip, naming the packages; with S2R_REQUIRE_AVR=1 (CI, .ci/run) they fail. Everything is
built into the test's own tmp_path. The episodes are short (<= 2.5 s emulated): simavr runs
at ~0.25-0.5 of real time on a loaded 2-core machine."""

from __future__ import annotations

import math
import os
import shutil
import sys

import numpy as np
import pytest

from s2r_sysid.deploy.runtime import END_REASONS
from s2r_sysid.errors import S2RError
from s2r_sysid.rig.firmware import STEP_S as STEP
from s2r_sysid.rig.firmware import Fault

PACKAGES = "gcc-avr avr-libc libsimavr-dev libsimavrparts1 make gcc"
SPEED_OF_SOUND_MM_PER_US = 0.1715
TICK_US = 4  # the firmware's clock_us() resolution (Timer2 at clk/64)
#: an echo's edges are timed in the INT0/INT1 handlers: 2 ticks of slack for the tick and
#: the handlers' latency (another interrupt, a cli() in clock_us)
SLACK_US = 2 * TICK_US
BIAS = 0.03  # rad/s (1.7 deg/s: an MPU6050's offset is up to 20 deg/s uncalibrated)


def _have_simavr_dev() -> bool:
    return os.path.exists("/usr/include/simavr/sim_avr.h") and any(
        os.path.exists(p) for p in ("/usr/lib/x86_64-linux-gnu/libsimavr.so", "/usr/lib/aarch64-linux-gnu/libsimavr.so",
                                    "/usr/lib/libsimavr.so", "/usr/local/lib/libsimavr.so"))


def need() -> None:
    missing = [t for t in ("make", "cc", "avr-g++") if shutil.which(t) is None]
    if not _have_simavr_dev():
        missing.append("libsimavr-dev")
    if not missing:
        return
    why = f"{', '.join(missing)} not found: install the Debian packages {PACKAGES} (sudo apt-get install {PACKAGES})"
    if os.environ.get("S2R_REQUIRE_AVR") == "1":
        pytest.fail(f"S2R_REQUIRE_AVR=1 and {why}")
    pytest.skip(why)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(elf, harness): `make -C firmware` and `make -C firmware/hil`, into a tmp dir."""
    need()
    from s2r_sysid.rig.firmware import build_firmware, build_harness

    d = tmp_path_factory.mktemp("hil")
    return build_firmware(d / "fw"), build_harness(d / "hil")


def _episode(built, tmp_path, *, duration: float, controller, faults=(), gyro_bias=0.01, seed=1, balance=False,
             episodes=1, watchdog_ms=500, timeout=3.0):
    from s2r_sysid.deploy.runtime import RuntimeConfig, run_episodes
    from s2r_sysid.rig.firmware import FirmwareConfig, serve_firmware_in_thread

    elf, harness = built
    cfg = FirmwareConfig("bench", elf=elf, harness=harness, seed=seed, speed=1.0, gyro_bias=gyro_bias,
                         faults=tuple(faults))
    handle = serve_firmware_in_thread(cfg)
    rc = RuntimeConfig(port=handle.path, log=str(tmp_path / "hil.mcap"), episodes=episodes, duration=duration,
                       policy="test", reset_s=0.0, timeout=timeout, watchdog_ms=watchdog_ms)
    try:
        result = run_episodes(rc, controller, control_period=0.02, kind="swing", rig={"track_half_length_m": 0.4},
                              balance=balance, stream=None)
    finally:
        handle.stop()
        stats = handle.join(30)
    assert stats is not None
    return result, handle.record, stats


def test_frames_agree_with_the_plant(built, tmp_path):
    """An open-loop episode (the pole falls and swings through the bottom at ~10 rad/s):
    every range is the echo the US-100 model sent to within the firmware's floor and its
    4 us clock; x is half their difference; theta is the integral of the gyro the MPU6050
    model served, and it follows the plant's angle by the modelled gyro bias alone."""
    seen = []

    def controller():
        def act(t, x, theta):
            seen.append((t, x, theta))
            return 0.35 * math.sin(2 * math.pi * 1.5 * t)
        return act

    result, rec, stats = _episode(built, tmp_path, duration=1.6, controller=controller, gyro_bias=BIAS)
    assert [e.reason for e in result.episodes] == ["end_of_run"]
    steps, echoes = rec.arrays()
    t, u, x, _xd, th, thd, held, gyro = steps.T
    assert len(rec.starts) == 1 and len(rec.frames) >= 70
    # one boot: the runtime's HELLO gets a HELLO reply, which is not a banner
    assert len(rec.boots) == 1 and stats.boots == 1, rec.boots
    t0 = rec.starts[0]
    # the motor: the PWM the harness read follows the host's commands (|u| <= 0.35, both signs)
    moving = (t > t0 + 0.1) & (held == 0)
    assert 0.3 < u[moving].max() <= 0.351 and -0.351 <= u[moving].min() < -0.3
    assert np.abs(thd).max() > 9.0  # the fall passes the bottom fast: beyond the old +-500 deg/s (8.7 rad/s)

    frames = [(tl, f) for tl, f in rec.frames if f.t_us * 1e-6 > t0]
    width_s = echoes[:, 2] * 1e3 / SPEED_OF_SOUND_MM_PER_US * 1e-6  # range m -> echo pulse s
    fall = echoes[:, 0] + width_s
    max_tick_mm = SLACK_US * SPEED_OF_SOUND_MM_PER_US
    for _tl, f in frames:
        tf = f.t_us * 1e-6  # the AVR's clock: emulated s since its reset (one boot here)
        assert f.range_neg is not None and f.range_pos is not None and f.theta is not None, f
        truth_mm = []
        for k, r_mm in ((0, f.range_neg), (1, f.range_pos)):
            done = np.flatnonzero((echoes[:, 1] == k) & (fall < tf))
            # the latest finished echo (or the one before, when the main loop has not yet seen it)
            cand = [echoes[i, 2] * 1000.0 for i in done[-2:]]
            err = [r_mm - c for c in cand]
            best = min(err, key=abs)
            assert -1.0 - max_tick_mm <= best <= max_tick_mm, (k, tf, r_mm, cand)
            truth_mm.append(cand[int(np.argmin(np.abs(err)))])
        assert f.x is not None
        assert abs(f.x * 1e-3 - 0.5 * (truth_mm[0] - truth_mm[1])) <= 0.5 * (1.0 + 2 * max_tick_mm)
    # the served gyro, integrated exactly (it is constant over each 2 ms step) from ZERO: the
    # firmware zeroes theta when the host sends ZERO, just before START; the pole is held
    # still then, so the integral from the last held step is the one the firmware computes
    # up to the <= 4 ms between ZERO and START (bias x 4 ms = 0.04 mrad)
    dt = np.diff(t, prepend=t[0])
    cum = np.cumsum(gyro * dt)
    i0 = np.searchsorted(t, t0)
    frame_t = np.array([f.t_us * 1e-6 for _, f in frames])
    frame_th = np.array([f.theta * 1e-6 for _, f in frames])
    model = np.interp(frame_t, t, cum) - cum[i0]
    # within 2 mrad plus 1.2 ms of the rate: the firmware stamps each IMU sample with the
    # main loop's clock reading, taken before the 14-byte read (and the echo trigger) that
    # fetches it; measured here the samples are ~0.9 ms later than their stamps
    rate = np.abs(np.interp(frame_t, t, gyro))
    err = frame_th - model
    assert (np.abs(err) <= 2e-3 + 1.2e-3 * rate).all(), (err, rate)
    # against the plant: while the pole is still slow (the first 0.4 s), theta is the true
    # angle, late by the 44 Hz low-pass and half a step, plus the bias times the time since ZERO
    slow = frame_t < t0 + 0.4
    lag = 1.0 / (2 * math.pi * 44.0) + 0.001
    truth = np.interp(frame_t[slow] - lag, t, th)
    drift = BIAS * (frame_t[slow] - t0)
    # (2 ms of timing slack: when the IMU sample falls in the main loop depends on when the
    # host's bytes arrive, which varies with the emulation's speed)
    tol = 0.5e-3 + 2.0e-3 * np.abs(np.interp(frame_t[slow], t, thd))
    assert (np.abs(frame_th[slow] - truth - drift) <= tol).all()
    assert (np.abs(frame_th[slow] - truth) > tol)[-5:].all()  # the bias is there, and shows
    # the host saw the same frames over the pty (its t is the device clock since the first frame)
    host = np.array(seen)
    # (the runtime acts on the newest frame only when several wait: with the driver in this
    # process, sharing its GIL, on a loaded machine it skips some; each it acts on is one sent)
    in_episode = frame_t - frame_t[0] <= host[-1, 0] + 1e-6
    assert len(host) >= 0.6 * in_episode.sum()
    # the host's t is the device clock since EVENT ZEROED (just before START, so before the
    # first frame): the one offset between the two clocks under which every sampled frame the
    # host acted on is a frame the device sent
    def same_frames(offset):
        for t_host, _x, th_host in host[:: max(1, len(host) // 20)]:
            j = np.argmin(np.abs(frame_t - offset - t_host))
            if abs(th_host - frame_th[j]) >= 1e-6:
                return False
        return True

    offsets = [frame_t[k] - host[0, 0] for k in range(min(6, len(frame_t)))]
    assert any(same_frames(o) for o in offsets)
    assert stats.ratio > 0 and stats.frames >= len(frames)
    # the plant is the virtual rig's engine (not a port): the PWM the harness read, replayed
    # through a fresh engine of the preset from the release, gives the same trajectory
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.rig.engine import command_map, make_engine
    from s2r_sysid.rig.presets import get_preset, resolve_truth

    preset = get_preset("bench")
    truth, active = resolve_truth(preset, catalogue=builtin_catalogue())
    effects = builtin_catalogue().active(active)
    eng = make_engine("mujoco", truth, active, track_half_length=preset.track_half_length)
    t_rel, x0, _, _, thd0 = rec.releases[0]
    eng.reset(x0, 0.0, 0.0, thd0)
    k0 = int(np.flatnonzero(t >= t_rel - 1e-12)[0])
    last = None
    worst = 0.0
    # until the operator holds the pole again (ACK STOP): the engine is reset there
    again = np.flatnonzero(held[k0:] != 0)
    k1 = k0 + int(again[0]) if again.size else len(t)
    for k in range(k0, k1):
        if u[k] != last:
            eng.send(command_map(u[k], truth, effects))
            last = u[k]
        eng.step()
        worst = max(worst, float(np.abs(np.array(eng.state()) - steps[k, [2, 3, 4, 5]]).max()))
    assert k1 - k0 > 500 and worst < 1e-9, worst


def _sine():
    def act(t, x, theta):
        return 0.3 * math.sin(2 * math.pi * 1.5 * t)
    return act


WATCHDOG_MS = 100
FAULT_AT = 0.3  # emulated s after START


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["imu_nack", "imu_stall", "echo_neg", "mute", "reset"])
def test_faults_end_with_the_motor_off(built, tmp_path, kind):
    """Each fault as docs/deploy.md's safe stop says: the device flags what it lost (IMU
    flag 8, range flag 2), the watchdog stops the motor when the host's commands stop
    arriving (flag 10, EVENT WATCHDOG), a reset reboots with the motor off and the host
    ends the episode (serial_loss); in the harness's own record the PWM is 0 at the end,
    and from the moment the firmware had to stop it."""
    result, rec, _stats = _episode(built, tmp_path, duration=1.2, controller=_sine,
                                   faults=[Fault(kind, FAULT_AT)], watchdog_ms=WATCHDOG_MS, timeout=1.0)
    steps, _ = rec.arrays()
    t, u = steps[:, 0], steps[:, 1]
    t0 = rec.starts[0]
    tf = t0 + FAULT_AT
    assert np.abs(u[(t > t0 + 0.05) & (t < tf)]).max() > 0.1  # the motor ran before the fault
    assert u[-1] == 0.0
    after = [f for tl, f in rec.frames if tl > tf + 0.05]
    reasons = [e.reason for e in result.episodes]
    if kind in ("imu_nack", "imu_stall"):
        assert after and all(f.flag("imu_failed") and f.theta is None and f.gyro is None for f in after)
        # this runtime holds its last angle to the episode's end (docs/deploy.md); any safe stop will do
        assert len(reasons) == 1 and reasons[0] in END_REASONS and reasons[0] != "runner_error"
    elif kind == "echo_neg":
        assert after and all(f.flag("range_neg_missing") and f.x is None for f in after)
        assert len(reasons) == 1 and reasons[0] in END_REASONS and reasons[0] != "runner_error"
    elif kind == "mute":
        # the host's U no longer arrive: the watchdog stops the motor WATCHDOG_MS later (a host
        # starved by a loaded machine may have let it fire before the fault as well: that is the
        # watchdog doing its job, and the motor ran again with the next U)
        fired = [w for w in rec.watchdogs if w > tf]
        assert fired and fired[0] <= tf + WATCHDOG_MS / 1000 + 0.03, rec.watchdogs
        off = t >= fired[0] + 0.002
        assert np.all(u[off] == 0.0)
        assert all(f.flag("watchdog") and f.u == 0 for tl, f in rec.frames if tl > fired[0] + 0.01)
    elif kind == "reset":
        assert len(rec.resets) == 1 and tf <= rec.resets[0] < tf + 2 * STEP
        assert len(rec.boots) == 2 and rec.boots[0] < t0 and rec.boots[1] > rec.resets[0], rec.boots  # power-on, reset
        assert np.all(u[t > rec.resets[0]] == 0.0)  # the reset stops the PWM at once (the step it is in)
        assert not [f for tl, f in rec.frames if tl > rec.resets[0] + 0.01]  # the rebooted firmware is stopped
        # the rebooted firmware's banner reaches the host whole (its empty line first ends the
        # line the reset cut short: before, the host read "F,1...HELLO,1,..." as one bad line
        # and waited for its timeout, serial_loss), so the host ends the episode as
        # device_reset (docs/deploy.md), within a few ms of the reset
        assert reasons == ["device_reset"], reasons


@pytest.mark.slow
def test_rig_serve_firmware_cli(built, tmp_path):
    """`rig serve --firmware ELF --preset bench` prints the pty like `rig serve`; the
    firmware answers the runtime's handshake there, and the serve ends when the peer hangs up."""
    import re
    import subprocess

    from s2r_sysid import protocol as P
    from s2r_sysid.deploy.runtime import Link
    from tests.conftest import REPO

    elf, _harness = built
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "s2r_sysid", "rig", "serve", "--firmware", str(elf), "--preset",
                             "bench"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        line = proc.stdout.readline()
        m = re.fullmatch(r"serving preset bench through the firmware on (/dev/pts/\d+)\n", line)
        assert m, line
        link = Link(m.group(1), baud=115200, timeout=3.0)
        try:
            hello = link.request("HELLO", expect="HELLO")
            assert isinstance(hello, P.Hello) and hello.device == "s2r-uno" and hello.mode == "run"
            assert isinstance(link.request("PING"), P.Ack)
        finally:
            link.close()
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert re.search(r"rig serve --firmware: .* emulated .*ended by hangup", err), err


def test_fault_names_are_checked():
    assert Fault.parse("imu_nack@2+1") == Fault("imu_nack", 2.0, 1.0)
    with pytest.raises(S2RError, match="unknown fault"):
        Fault.parse("gremlin@1")
    with pytest.raises(S2RError, match="KIND@T"):
        Fault.parse("reset")


def test_the_pace_gives_up_lost_time_instead_of_bursting():
    """After the emulation stalls (simavr starved of CPU), it goes on at `speed` x the wall
    clock, not faster to catch up: the device clock's rate, which the host measures once
    before its episodes, must not jump above `speed` (it did: 1.44 measured with simavr at 0.66
    of real time)."""
    from s2r_sysid.rig.firmware import PACE_SLACK_S, Pacer

    wall = [0.0]
    pacer = Pacer(1.0, now=lambda: wall[0])
    t = 0.0
    for _ in range(100):  # in step with the wall clock: wait out each 2 ms step
        t += STEP
        wall[0] += 0.0005
        assert pacer.wait(t) == pytest.approx(t - wall[0])
        wall[0] = t
    wall[0] += 1.0  # a 1 s stall
    t += STEP
    assert pacer.wait(t) == 0.0
    t_stalled, wall_stalled = t, wall[0]
    for _ in range(200):  # then a fast emulation (0.1 ms per step) is held to real time
        t += STEP
        wall[0] += 0.0001
        wall[0] += pacer.wait(t)
    rate = (t - t_stalled) / (wall[0] - wall_stalled)
    assert rate <= 1.0 + PACE_SLACK_S / (wall[0] - wall_stalled) + 1e-9
    assert rate == pytest.approx(1.0, abs=0.06)
    half = Pacer(0.5, now=lambda: wall[0])  # --speed 0.5: 2 wall s per emulated s
    assert half.wait(0.1) == pytest.approx(0.2)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
