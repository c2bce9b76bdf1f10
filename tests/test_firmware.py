"""The Arduino firmware (firmware/): its C++ protocol code against the test vectors, its
size on the Uno, and its self-test build under simavr read by the Python host parser.

The tools (g++, avr-gcc with avr-libc, simavr, make) are Debian packages; without them these
tests skip, unless S2R_REQUIRE_AVR=1 (CI), where they fail. Every build goes into the test's
own tmp_path (make BUILD=...), so that pytest-xdist workers never share a build folder."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

from s2r_sysid.protocol import Ack, Err, Event, Frame, Hello, ProtocolError, parse_line
from tests.conftest import REPO

FIRMWARE = REPO / "firmware"
VECTORS = FIRMWARE / "protocol" / "vectors.json"
PACKAGES = "gcc-avr avr-libc simavr"
SIM_FRAMES = 120  # 2.4 s of simulated time: the triangle turns at 2 s
SIM_PERIOD_MS = 20
SPAN_MM = 1000  # S2R_TRACK_SPAN_MM, the firmware's default
FLASH_MAX = 32256  # the Uno's flash less the 512-byte bootloader
RAM_MAX = 2048


def need(*tools: str) -> None:
    missing = [t for t in tools if shutil.which(t) is None]
    if not missing:
        return
    why = (f"{', '.join(missing)} not found: install the Debian packages {PACKAGES} g++ make "
           f"(sudo apt-get install {PACKAGES} g++ make)")
    if os.environ.get("S2R_REQUIRE_AVR") == "1":
        pytest.fail(f"S2R_REQUIRE_AVR=1 and {why}")
    pytest.skip(why)


def make(tmp_path, *targets: str, timeout: float = 240) -> subprocess.CompletedProcess:
    cmd = ["make", "--no-print-directory", "-C", str(FIRMWARE), f"BUILD={tmp_path / 'build'}", *targets]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    return r


def test_cpp_parser_passes_every_vector(tmp_path):
    need("make", "g++")
    r = make(tmp_path, "test")
    doc = json.loads(VECTORS.read_text())
    nv, ni = len(doc["valid"]), len(doc["invalid"])
    m = re.search(r"vectors: (\d+)/(\d+) valid and (\d+)/(\d+) invalid passed .*; (\d+) checks, (\d+) failed",
                  r.stdout)
    assert m, r.stdout
    assert [int(g) for g in m.groups()[:4]] == [nv, nv, ni, ni], r.stdout
    assert int(m.group(6)) == 0 and int(m.group(5)) > nv + ni, r.stdout


def test_cpp_vector_test_fails_on_a_wrong_vector(tmp_path):
    """The vector program is not a rubber stamp: a vector with a wrong reason or value fails it."""
    need("make", "g++")
    make(tmp_path, str(tmp_path / "build" / "test_vectors"))
    doc = json.loads(VECTORS.read_text())
    doc["invalid"][0]["reason"] = "range" if doc["invalid"][0]["reason"] != "range" else "syntax"
    doc["valid"][2]["fields"]["gyro"] += 1
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    r = subprocess.run([str(tmp_path / "build" / "test_vectors"), str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stdout
    assert r.stdout.count("FAIL ") == 2, r.stdout


def avr_size(elf) -> tuple[int, int, int]:
    r = subprocess.run(["avr-size", "-B", str(elf)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    text, data, bss = (int(v) for v in r.stdout.splitlines()[1].split()[:3])
    return text, data, bss


def test_firmware_builds_and_fits_the_uno(tmp_path):
    need("make", "avr-g++", "avr-size", "avr-objcopy")
    r = make(tmp_path)
    build = tmp_path / "build"
    assert (build / "s2r_uno.hex").stat().st_size > 0
    text, data, bss = avr_size(build / "s2r_uno.elf")
    assert 1000 < text + data < FLASH_MAX, (text, data, bss)
    assert data + bss < RAM_MAX, (text, data, bss)
    assert f"flash {text + data} of {FLASH_MAX} bytes, RAM (data+bss) {data + bss} of {RAM_MAX}" in r.stdout


ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
LINE = re.compile(r"[A-Z]{1,8},.*\*[0-9A-F]{2}")


def uart_lines(stderr: str) -> list[str]:
    """The device's lines in simavr's stderr: colour codes stripped, and whatever simavr
    puts around each line (a prefix, the '\\n' shown as '.')."""
    out = []
    for raw in stderr.splitlines():
        s = ANSI.sub("", raw).strip()
        if s.endswith("."):
            s = s[:-1]
        m = LINE.search(s)
        if m and m.end() == len(s):
            out.append(m.group(0))
    return out


def triangle_um(p_us: float) -> float:
    p = p_us % 4e6
    return -100000 + p / 10 if p < 2e6 else 100000 - (p - 2e6) / 10


@pytest.fixture(scope="module")
def selftest_run(tmp_path_factory):
    need("make", "avr-g++", "simavr")
    tmp = tmp_path_factory.mktemp("fw-sim")
    elf = tmp / "build" / "s2r_uno_sim.elf"
    make(tmp, f"SIM_FRAMES={SIM_FRAMES}", f"SIM_PERIOD_MS={SIM_PERIOD_MS}", str(elf))
    r = subprocess.run(["simavr", "-m", "atmega328p", "-f", "16000000", str(elf)], capture_output=True,
                       text=True, errors="replace", timeout=120)
    assert r.returncode == 0, f"simavr: {r.returncode}\n{r.stdout}\n{r.stderr[-2000:]}"
    lines = uart_lines(r.stderr)
    assert lines, f"no protocol lines in simavr's stderr:\n{r.stderr[:2000]}"
    msgs = []
    for line in lines:
        try:
            msgs.append(parse_line(line, direction="device"))
        except ProtocolError as exc:
            pytest.fail(f"the firmware sent an invalid line {line!r}: {exc}")
    return msgs


def test_selftest_under_simavr_hello_and_frames(selftest_run):
    msgs = selftest_run
    hello = msgs[0]
    assert isinstance(hello, Hello), msgs[:3]
    assert (hello.protocol, hello.device, hello.mode) == (1, "s2r-uno", "selftest")
    frames = [m for m in msgs if isinstance(m, Frame)]
    assert not [m for m in msgs if isinstance(m, (Ack, Err))]  # no host, so nothing to answer
    assert len(frames) == SIM_FRAMES
    assert [f.seq for f in frames] == list(range(SIM_FRAMES))
    dt = np.diff([f.t_us for f in frames])
    assert np.all(np.abs(dt - SIM_PERIOD_MS * 1000) <= 200), dt  # the period, to within the loop's jitter
    for f in frames:
        assert f.flag("selftest"), f
        assert not (f.flags & 0xF), f  # both ranges, the IMU, and they agree
        assert (f.u, f.cmd_seq, f.ax, f.ay, f.az) == (0, 0, 0, 0, 9810), f
        assert f.range_neg + f.range_pos == SPAN_MM, f
        assert f.x == (f.range_neg - f.range_pos) * 1000 // 2, f


def test_selftest_x_follows_the_triangle(selftest_run):
    frames = [m for m in selftest_run if isinstance(m, Frame)]
    t = np.array([f.t_us for f in frames], float) - frames[0].t_us
    x = np.array([f.x for f in frames], float)
    # the triangle's phase at the first frame, from its x: on the way up or on the way down
    x0 = x[0]
    fits = []
    for p0 in ((x0 + 100000) * 10, 2e6 + (100000 - x0) * 10):
        want = np.array([triangle_um(p0 + ti) for ti in t])
        fits.append(np.max(np.abs(x - want)))
    assert min(fits) <= 1000 + 10, fits  # the ranges are whole mm: x to 1 mm
    d = np.diff(x)
    assert (d > 0).any() and (d < 0).any(), "2.4 s of frames should include a turn of the triangle"
    assert x.max() >= 99000 and x.min() <= -60000, (x.min(), x.max())


def test_selftest_gyro_is_a_1hz_sine_and_theta_its_integral(selftest_run):
    frames = [m for m in selftest_run if isinstance(m, Frame)]
    t = np.array([f.t_us for f in frames], float) * 1e-6
    g = np.array([f.gyro for f in frames], float)
    theta = np.array([f.theta for f in frames], float)
    w = 2 * math.pi  # 1 Hz
    a, b = np.linalg.lstsq(np.column_stack([np.sin(w * t), np.cos(w * t)]), g, rcond=None)[0]
    assert abs(math.hypot(a, b) - 500) < 2, (a, b)
    assert np.max(np.abs(g - a * np.sin(w * t) - b * np.cos(w * t))) < 2
    # theta = integral of gyro: (-a cos + b sin) / w in mrad, + a constant; in urad
    shape = 1000 * (-a * np.cos(w * t) + b * np.sin(w * t)) / w
    c = np.mean(theta - shape)
    assert np.max(np.abs(theta - shape - c)) < 100, np.max(np.abs(theta - shape - c))


def test_selftest_watchdog_stops_the_motor_once(selftest_run):
    """No U ever arrives: 500 ms (the default) after the start, EVENT WATCHDOG once, then
    flag 10 instead of 40 in every frame; the frames go on."""
    msgs = selftest_run
    events = [m for m in msgs if isinstance(m, Event)]
    assert [e.name for e in events] == ["WATCHDOG"], events
    i = msgs.index(events[0])
    before = [m for m in msgs[:i] if isinstance(m, Frame)]
    after = [m for m in msgs[i:] if isinstance(m, Frame)]
    assert before and after
    assert all(f.flag("motor_enabled") and not f.flag("watchdog") for f in before)
    assert all(f.flag("watchdog") and not f.flag("motor_enabled") for f in after)
    # the start is one period before frame 0 (to within the loop's jitter); the timeout counts from there
    start = before[0].t_us - SIM_PERIOD_MS * 1000
    assert 500000 - 200 <= events[0].t_us - start <= 500000 + 200, events[0].t_us - start
    assert before[-1].t_us < events[0].t_us <= after[0].t_us


def test_scripted_host_under_simavr(tmp_path):
    """The command handling, with the scripted host of firmware/s2r_uno/sim_script.h: the
    replies in order, U applied in the next frame, the watchdog, SELFTEST 0 (no sensors
    under simavr: flags 2, 4, 8 and empty values), STOP."""
    need("make", "avr-g++", "simavr")
    elf = tmp_path / "build" / "s2r_uno_script.elf"
    make(tmp_path, str(elf))
    r = subprocess.run(["simavr", "-m", "atmega328p", "-f", "16000000", str(elf)], capture_output=True,
                       text=True, errors="replace", timeout=120)
    assert r.returncode == 0, f"simavr: {r.returncode}\n{r.stderr[-2000:]}"
    msgs = [parse_line(line, direction="device") for line in uart_lines(r.stderr)]

    def key(m):
        if isinstance(m, Hello):
            return ("HELLO", m.mode)
        if isinstance(m, Event):
            return ("EVENT", m.name)
        return (type(m).__name__.upper(), *m)

    replies = [key(m) for m in msgs if not isinstance(m, Frame)]
    assert replies == [
        ("HELLO", "selftest"), ("ACK", 1, "PING"), ("ERR", 2, "state"), ("ACK", 3, "PERIOD"),
        ("EVENT", "ZEROED"), ("ACK", 4, "ZERO"), ("EVENT", "STARTED"), ("ACK", 5, "START"),
        ("ACK", 7, "DEADBAND"), ("ERR", None, "checksum"), ("ERR", 9, "range"), ("ERR", 10, "unknown_type"),
        ("HELLO", "selftest"), ("ACK", 11, "HELLO"), ("ERR", None, "no_checksum"), ("ERR", None, "too_long"),
        ("EVENT", "WATCHDOG"), ("ACK", 15, "SELFTEST"), ("HELLO", "run"), ("ACK", 16, "HELLO"),
        ("EVENT", "STOPPED"), ("ACK", 18, "STOP"), ("ERR", 19, "state"),
    ], replies

    frames = [m for m in msgs if isinstance(m, Frame)]
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert np.all(np.abs(np.diff([f.t_us for f in frames]) - 50000) <= 200)  # PERIOD,3,50
    started = next(m for m in msgs if isinstance(m, Event) and m.name == "STARTED")
    assert abs(frames[0].t_us - started.t_us - 50000) <= 200
    stopped = next(m for m in msgs if isinstance(m, Event) and m.name == "STOPPED")
    assert msgs.index(stopped) > msgs.index(frames[-1]) and frames[-1].t_us < stopped.t_us
    wd = next(m for m in msgs if isinstance(m, Event) and m.name == "WATCHDOG")
    assert 640000 <= wd.t_us <= 642000, wd  # U,6 at 140 ms + 500 ms
    selftest_off = msgs.index(next(m for m in msgs if isinstance(m, Ack) and m.command == "SELFTEST"))
    for f in frames:
        i = msgs.index(f)
        if f.t_us < 140000:  # before U,6
            assert (f.u, f.cmd_seq, f.flags) == (0, 0, 0x60), f
        elif f.t_us < wd.t_us:  # U,6 applied; in self-test the motor pins stay low (u echoes it)
            assert (f.u, f.cmd_seq, f.flags) == (350, 6, 0x60), f
        elif f.t_us < 800000:  # the watchdog stopped the motor: u 0, flag 10, frames go on
            assert (f.u, f.cmd_seq, f.flags) == (0, 6, 0x30), f
        elif i < selftest_off:
            raise AssertionError(f"no frame expected between U,14 and SELFTEST,15,0: {f}")
        else:  # run mode: no US-100 nor MPU6050 under simavr
            assert f.flags == 0x4E, f
            assert (f.range_neg, f.range_pos, f.gyro, f.ax, f.ay, f.az, f.x, f.theta) == (None,) * 8, f
            assert (f.u, f.cmd_seq) == ((500, 17) if f.t_us > 900000 else (0, 14)), f
    assert any(f.flags == 0x4E for f in frames) and any(f.u == 350 for f in frames)
