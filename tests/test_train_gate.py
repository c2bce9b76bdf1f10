"""Issue 23 sections 2 and 4: the shared progress bar, the training budget in simulated
seconds, the evaluation gate (``passed``), ``train --seeds N`` and the sensor-noise ranges
taken from the fit's residual scale. Tiny budgets: each test well under 3 s."""

from __future__ import annotations

import io
import json
import math
import sys

import pytest

from s2r_sysid.errors import S2RError


class _Tty(io.StringIO):
    def isatty(self):
        return True


# ---- progress (section 4) ---------------------------------------------------------------


def test_progress_is_quiet_off_a_terminal_and_keeps_its_lines(monkeypatch):
    from s2r_sysid.progress import Progress

    monkeypatch.setattr(sys, "stdout", _Tty())
    out = io.StringIO()  # a log file, not a terminal
    with Progress(total=3, desc="study", unit="trial", stream=out) as bar:
        assert not bar.shown
        bar.write("trial 1: survived 50%")
        bar.update(1, survival="50%")
    assert out.getvalue() == "trial 1: survived 50%\n"  # the line, no bar


def test_progress_is_quiet_when_stdout_is_not_a_terminal_or_with_no_progress(monkeypatch):
    from s2r_sysid.progress import Progress, wanted

    monkeypatch.setattr(sys, "stdout", io.StringIO())  # train ... > log
    assert not wanted(True, _Tty())
    monkeypatch.setattr(sys, "stdout", _Tty())
    assert wanted(True, _Tty()) and not wanted(False, _Tty()) and not wanted(True, None)
    err = _Tty()
    with Progress(total=3, desc="train", unit="step", stream=err, enabled=False) as bar:
        bar.update(2)
    assert err.getvalue() == ""


def test_progress_on_a_terminal_shows_done_total_eta_and_the_survival(monkeypatch):
    from s2r_sysid.progress import Progress

    monkeypatch.setattr(sys, "stdout", _Tty())
    err = _Tty()
    with Progress(total=4, desc="study", unit="trial", stream=err) as bar:
        assert bar.shown
        bar.update(1, survival="25%")
        bar.write("trial 1 done")
        bar.update(2, survival="75%")
        assert bar.n == 3
        bar.goto(99)  # never past the total
        assert bar.n == 4
    text = err.getvalue()
    assert "study" in text and "4/4" in text and "survival=75%" in text and "trial 1 done" in text
    assert "<" in text  # elapsed<ETA


def test_every_long_command_has_no_progress():
    from s2r_sysid.cli import build_parser

    parser = build_parser()
    for argv in (["train", "--no-progress"], ["study", "frontier", "--no-progress"],
                 ["validate", "--no-progress"], ["bench", "transfer", "--no-progress"]):
        assert parser.parse_args(argv).no_progress is True, argv


# ---- budget in simulated seconds (section 2) ----------------------------------------------


def test_the_default_budget_is_simulated_seconds_at_the_frame_period(tmp_path):
    from s2r_sysid.randomize.train import DEFAULT_BUDGET_S, DEFAULT_TIMESTEPS_RANGE, TrainConfig, resolve_timesteps

    cfg = TrainConfig(out=tmp_path / "o")
    lo, hi = DEFAULT_TIMESTEPS_RANGE
    assert resolve_timesteps(cfg, 0.02)[0] == round(DEFAULT_BUDGET_S / 0.02) == 200_000  # a 20 ms rig is not starved
    assert resolve_timesteps(cfg, 0.04)[0] == 100_000  # the same simulated time, half the steps
    assert resolve_timesteps(cfg, 0.4)[0] == lo  # slow frames: DQN's floor
    assert resolve_timesteps(cfg, 0.002)[0] == hi  # fast frames: the time cap
    assert resolve_timesteps(TrainConfig(out=tmp_path / "o", budget_s=30.0), 0.02) == (
        1500, "--budget-s 30 s at 0.02 s frames")
    assert resolve_timesteps(TrainConfig(out=tmp_path / "o", timesteps=1234), 0.3) == (1234, "--timesteps")


@pytest.mark.parametrize("kwargs, needle", [
    (dict(timesteps=100, budget_s=10.0), "exclude each other"),
    (dict(budget_s=-1.0), "--budget-s"), (dict(budget_s=math.nan), "--budget-s"), (dict(budget_s=0.0), "--budget-s")])
def test_bad_budgets_are_one_line(tmp_path, kwargs, needle):
    from s2r_sysid.randomize.train import TrainConfig

    with pytest.raises(S2RError, match=needle) as err:
        TrainConfig(out=tmp_path / "o", **kwargs)
    assert "\n" not in str(err.value)
