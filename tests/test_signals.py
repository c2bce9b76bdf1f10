"""Ctrl-C and SIGTERM: a long command stops with exit code 130 and writes no result.

Each command runs in a subprocess, in its own session (its own process group, as a
terminal's foreground job), with SIGINT at its default: a background job of a shell
without job control starts with SIGINT ignored, and so would the command. Ctrl-C is
sent to the whole group, as a terminal does; SIGTERM to the command only, as ``kill``
does. The timeouts only guard against a hang; nothing here measures speed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, run_rig

REPO = Path(__file__).resolve().parents[1]
HANG = 30.0  # s: a hang guard, not a speed requirement
MAIN = "import sys; from s2r_sysid.cli import main; sys.exit(main())"


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    # 20 s (the mixed experiment's first block, swing): the fits reach their first solver
    # iteration sooner than on 40 s; still 1000 frames to render
    d = tmp_path_factory.mktemp("signals")
    return run_rig(RigConfig(out=d / "bench.mcap", preset="bench", experiment="mixed", duration=20.0, seed=2))


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Command:
    """``s2r-sysid ARGS`` in a new session; stderr collected by a thread."""

    def __init__(self, *args, cwd: Path):
        env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, "-c", MAIN, *map(str, args)], cwd=cwd, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                                     preexec_fn=_default_sigint)
        self.err = bytearray()
        self._out = bytearray()
        self._readers = [threading.Thread(target=self._read, args=(f, buf), daemon=True)
                         for f, buf in ((self.proc.stderr, self.err), (self.proc.stdout, self._out))]
        for r in self._readers:
            r.start()

    @staticmethod
    def _read(f, buf: bytearray) -> None:
        while True:
            b = os.read(f.fileno(), 65536)
            if not b:
                return
            buf.extend(b)

    @property
    def out(self) -> bytes:
        return bytes(self._out)

    def wait_for(self, predicate, what: str) -> None:
        t0 = time.monotonic()
        while not predicate():
            if self.proc.poll() is not None:
                self.finish()
                pytest.fail(f"the command ended (exit {self.proc.returncode}) before {what}:\n{self.err.decode()}")
            if time.monotonic() - t0 > 2 * HANG:
                self.kill()
                pytest.fail(f"no {what} after {2 * HANG:g} s:\n{self.err.decode()}")
            time.sleep(0.02)

    def wait_for_text(self, text: str) -> None:
        self.wait_for(lambda: text.encode() in self.err, repr(text))

    def interrupt(self, sig: int) -> int:
        """Send ``sig`` (SIGINT to the process group, SIGTERM to the process); the exit code."""
        if sig == signal.SIGINT:
            os.killpg(self.proc.pid, sig)
        else:
            os.kill(self.proc.pid, sig)
        try:
            self.proc.wait(timeout=HANG)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"still running {HANG:g} s after {signal.Signals(sig).name}:\n{self.err.decode()}")
        self.finish()
        return self.proc.returncode

    def finish(self) -> None:
        for r in self._readers:  # a worker left behind would hold the pipes open: do not wait for it
            r.join(timeout=2)

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()

    def group_gone(self, timeout: float = HANG) -> bool:
        """True once no process of the command's group (its workers) is left."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            try:
                os.killpg(self.proc.pid, 0)
            except ProcessLookupError:
                return True
            time.sleep(0.05)
        self.kill()
        return False


@pytest.fixture
def command(tmp_path):
    """``command(*args)`` starts ``s2r-sysid ARGS`` in ``tmp_path``; whatever is left of it
    (the process group) is killed after the test."""
    started: list[Command] = []

    def start(*args) -> Command:
        started.append(Command(*args, cwd=tmp_path))
        return started[-1]

    yield start
    for c in started:
        c.kill()


@pytest.mark.parametrize("solver,sig,marker", [
    ("casadi", signal.SIGINT, "IPOPT iteration"),
    ("casadi", signal.SIGTERM, "IPOPT iteration"),
    ("scipy", signal.SIGINT, "scipy iteration"),
])
def test_fit_stops_with_130_and_writes_nothing(log, tmp_path, command, solver, sig, marker):
    out = tmp_path / "fit"
    cmd = command("fit", log, "--solver", solver, "--max-iter", "500", "--out", out)
    cmd.wait_for_text(marker)  # inside the first solve
    rc = cmd.interrupt(sig)
    err = cmd.err.decode()
    assert rc == 130, err
    assert f"s2r-sysid: interrupted ({signal.Signals(sig).name})" in err
    assert "stage 2/2" not in err and "Traceback" not in err
    assert not (out / "identified.json").exists() and not (out / "cartpole.identified.xml").exists()
    assert b"wrote" not in cmd.out
    assert cmd.group_gone()


def test_diagnose_stops_its_workers_on_sigterm(log, tmp_path, command):
    out = tmp_path / "diag.json"
    cmd = command("diagnose", log, "--workers", "2", "--effects", "latency,cart_viscous,motor_lag",
                  "--json", out, "--report", tmp_path / "report")
    cmd.wait_for_text("diagnose: step 1")  # the candidate fits run in the worker processes
    rc = cmd.interrupt(signal.SIGTERM)
    assert rc == 130, cmd.err.decode()
    assert "Traceback" not in cmd.err.decode()
    assert not out.exists() and not (tmp_path / "report" / "report.md").exists()
    assert cmd.group_gone()  # no worker left behind


def test_rig_run_interrupted_keeps_the_old_log_and_a_partial_one(log, tmp_path, command):
    out = tmp_path / "rig.mcap"
    out.write_bytes(log.read_bytes())
    before = out.read_bytes()
    partial = tmp_path / "rig.mcap.partial"
    cmd = command("rig", "run", "--preset", "bench", "--duration", "3000", "--out", out, "--force")
    cmd.wait_for(lambda: partial.exists() and partial.stat().st_size > 100_000, "a growing rig.mcap.partial")
    rc = cmd.interrupt(signal.SIGINT)
    err = cmd.err.decode()
    assert rc == 130, err
    assert "rig.mcap.partial" in err  # where the unfinished log is
    assert out.read_bytes() == before  # the good log was not replaced by an unfinished run
    kept = read_log(partial)  # and what was simulated can be read
    assert kept.messages["/cartpole/measurement"] > 1000


def test_study_stops_its_trials_and_keeps_the_finished_ones(tmp_path, command):
    out = tmp_path / "study"
    # 21 trials of about a second: the first finishes long before the last
    cmd = command("study", "delay", "--seeds", "1", "--timesteps", "100", "--episodes", "1", "--workers", "2",
                  "--out", out)
    cmd.wait_for(lambda: (out / "trials.jsonl").exists() and (out / "trials.jsonl").read_text().count("\n") >= 1,
                 "a finished trial in trials.jsonl")
    rc = cmd.interrupt(signal.SIGINT)
    assert rc == 130, cmd.err.decode()
    assert "Traceback" not in cmd.err.decode()
    assert not (out / "study.json").exists() and not (out / "delay.png").exists()
    assert (out / "trials.jsonl").read_text().count("\n") >= 1  # what was measured is kept
    assert cmd.group_gone()  # no trial process left behind


def test_render_stops_and_leaves_no_video(log, tmp_path, command):
    out = tmp_path / "video.mp4"
    # 20 s of log: 1000 frames; small frames: stopped at 250 sooner (96x64: 10 ms a frame, 320x240: 17)
    cmd = command("render", log, "--size", "96x64", "--out", out)
    cmd.wait_for_text("render: 250/")
    rc = cmd.interrupt(signal.SIGINT)
    assert rc == 130, cmd.err.decode()
    assert "Traceback" not in cmd.err.decode()
    assert list(tmp_path.iterdir()) == []  # no video, no temporary file, no config
