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
