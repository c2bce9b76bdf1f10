"""Units, signs and scales (issue 9, section 3): no silent wrong fits.

Every row of the issue's table is reproduced on a short virtual-rig log corrupted the way
a wrong unit setting corrupts it; the data checks (``logio.checks``) name the log, the
field, the value and the fix, in ``log info``, ``log import``, ``fit``, ``compare`` and
``diagnose`` alike; ``--force`` goes on. A fit that ends at bounds with an absurd error
is failed, and an absurd problem size is refused before anything is allocated.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import s2r_sysid.identify.fit  # noqa: F401  (imported here, run_fit's default progress stream is not a capsys one)
from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.result import ParamEstimate, Rmse, implausible_fit
from s2r_sysid.identify.windows import ProblemSizeError, check_size, make_windows
from s2r_sysid.logio.checks import DEG, DataProblem, check_log
from s2r_sysid.logio.info import file_info
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate
from tests.logedit import rewrite_log

#: The table of the issue: corrupted copy -> (field, fix in the message).
CASES = {
    "mm": (dict(scale={"x": 1000.0}), "x", "--scale x=0.001"),
    "degrees": (dict(scale={"theta": 1.0 / DEG}), "theta", f"--scale theta={DEG!r}"),
    "u255": (dict(scale={"u": 255.0}), "u", "--scale u=0.00392156862745098"),
    "flipped": (dict(scale={"theta": -1.0}), "theta", "--sign theta=-1"),
    "ms": (dict(time_scale=1000.0), "time", "--scale time=0.001"),
}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A 30 s bench-rig log (a swing and a balance episode) and its corrupted copies."""
    d = tmp_path_factory.mktemp("checks")
    good = d / "good.mcap"
    simulate(RigConfig(out=good, preset="bench", experiment="mixed", duration=30.0, seed=1))
    out = {"good": good}
    for name, (kw, _, _) in CASES.items():
        out[name] = rewrite_log(good, d / f"{name}.mcap", **kw)
    return out


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error printed"
    return err[-1]


def test_clean_log_passes_every_check(logs):
    assert check_log(read_log(logs["good"])) == []


@pytest.mark.parametrize("case", list(CASES))
def test_each_corruption_is_found_with_its_fix(logs, case):
    _, field, fix = CASES[case]
    problems = check_log(read_log(logs[case]))
    refused = [p for p in problems if p.refuse]
    assert len(refused) == 1, problems
    p = refused[0]
    assert isinstance(p, DataProblem) and p.log == str(logs[case]) and p.field == field
    assert p.fix.startswith(fix)
    assert math.isfinite(p.value)
    assert str(logs[case]) in p.line() and fix in p.line() and "\n" not in p.line()


def test_log_info_reports_time_in_ms_and_a_flipped_sign(logs):
    assert any("looks like ms" in w and "--scale time=0.001" in w for w in file_info(logs["ms"]).warnings)
    assert any("--sign theta=-1" in w for w in file_info(logs["flipped"]).warnings)
    assert not any("--sign" in w or "--scale" in w for w in file_info(logs["good"]).warnings)


@pytest.mark.parametrize("case", list(CASES))
def test_fit_refuses_with_one_line_naming_log_field_and_fix(logs, case, tmp_path, capsys):
    _, field, fix = CASES[case]
    rc = main(["fit", str(logs[case]), "--out", str(tmp_path / "fit"), "--max-iter", "2"])
    line = one_line_error(capsys)
    assert rc == 2
    assert line.startswith(f"s2r-sysid: error: {logs[case]}: {field}: ")
    assert fix in line and "--force" in line
    assert not (tmp_path / "fit").exists()


@pytest.mark.parametrize("command", ["compare", "diagnose"])
@pytest.mark.parametrize("case", ["mm", "flipped", "ms"])
def test_compare_and_diagnose_refuse_too(logs, command, case, capsys):
    _, field, fix = CASES[case]
    rc = main([command, str(logs[case])])
    line = one_line_error(capsys)
    assert rc == 2 and f"{logs[case]}: {field}: " in line and fix in line


def test_heldout_logs_are_checked_too(logs, tmp_path, capsys):
    rc = main(["fit", str(logs["good"]), "--heldout", str(logs["u255"]), "--out", str(tmp_path / "f")])
    assert rc == 2 and f"{logs['u255']}: u: " in one_line_error(capsys)


def test_force_goes_on_with_a_warning(logs, capsys):
    rc = main(["compare", str(logs["u255"]), "--force", "--horizons", "0.5", "--stride", "2"])
    captured = capsys.readouterr()
    assert rc == 0
    assert "warning" in captured.err and "--scale u=" in captured.err
    assert "ranking" in captured.out


def test_time_in_ms_with_force_is_refused_before_any_allocation(logs, capsys):
    """The issue's 'fit ran over 10 minutes at 3.5 GB': a window of 3 frames would span
    60 s; it is refused by the problem-size limit before any array is built."""
    episodes = read_log(logs["ms"]).episodes
    with pytest.raises(ProblemSizeError, match="time in ms"):
        make_windows(episodes, window_s=0.5)
    rc = main(["fit", str(logs["ms"]), "--force", "--max-iter", "1"])
    assert rc == 2 and "would span" in one_line_error(capsys)


def test_problem_size_limit(logs):
    windows = make_windows(read_log(logs["good"]).episodes, window_s=0.5)
    n = windows.n * windows.n_intervals * windows.n_sub
    assert check_size(windows) == n
    with pytest.raises(ProblemSizeError, match="RK4 substeps") as exc:
        check_size(windows, limit=n - 1)
    assert "\n" not in str(exc.value) and isinstance(exc.value, S2RError)


def _param(name, value, lower, upper, at_bound):
    return ParamEstimate(name, "", value, None, True, False, at_bound, lower, upper, "fit")


def test_implausible_fit_rule():
    params = (_param("cart_viscous", 0.0, 0.0, 200.0, True), _param("mass_cart", 0.8, 0.01, 20.0, False))
    good = Rmse(0.0005, 0.003)
    assert implausible_fit(params, good, x_range=0.3, theta_range=6.0, track_length=0.8) is None
    # at a bound with an error beyond the data's own range: failed
    why = implausible_fit(params, Rmse(0.5, 0.003), x_range=0.3, theta_range=6.0)
    assert "cart_viscous" in why and "range" in why
    # the same error without a parameter at a bound is a bad model, not an absurd one
    assert implausible_fit(params[1:], Rmse(0.5, 0.003), x_range=0.3, theta_range=6.0) is None
    # absurd on its own: larger than the track, more than a full turn, not finite
    assert "track" in implausible_fit(params[1:], Rmse(104.6, 0.003), x_range=300.0, theta_range=6.0,
                                      track_length=0.8)
    assert "full turn" in implausible_fit(params[1:], Rmse(0.01, 14.3), x_range=0.3, theta_range=360.0)
    assert "not finite" in implausible_fit(params[1:], Rmse(math.nan, 0.1), x_range=0.3, theta_range=6.0)


def test_fit_of_millimetres_with_force_is_failed_not_converged(logs, tmp_path, capsys):
    """The issue's first row: with --force the fit of x in mm must not say 'converged'."""
    out = tmp_path / "fit"
    rc = main(["fit", str(logs["mm"]), "--force", "--effects", "none", "--max-iter", "10", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 1
    assert "FAILED" in captured.err.strip().splitlines()[-1]
    doc = json.loads((out / "identified.json").read_text())
    assert doc["status"] == "failed"
    assert any(n.startswith("FAILED: ") for n in doc["notes"])


# --- log import -------------------------------------------------------------------


def _csv(path, episode, *, x=1.0, theta=1.0, u=1.0, time=1.0):
    k = np.clip(np.searchsorted(episode.t_cmd, episode.t_meas, side="right") - 1, 0, None)
    rows = ["time,pos,angle,Q"]
    for t, xv, th, uv in zip(episode.t_meas.tolist(), episode.x.tolist(), episode.theta.tolist(),
                             episode.u[k].tolist()):
        rows.append(f"{time * t!r},{x * xv!r},{theta * th!r},{u * uv!r}")
    path.write_text("\n".join(rows) + "\n")
    return path


IMPORT_MAP = ["--map", "time=time,x=pos,theta=angle,u=Q", "--rig", "track_half_length_m=0.4"]


@pytest.mark.parametrize("case, kw, column, fix", [
    ("mm", dict(x=1000.0), "'pos'", "--scale x=0.001"),
    ("degrees", dict(theta=1.0 / DEG), "'angle'", "--scale theta="),
    ("u255", dict(u=255.0), "'Q'", "--scale u=0.0039215686"),
    ("ms", dict(time=1000.0), "'time'", "--scale time=0.001"),
])
def test_log_import_checks_units_before_writing(logs, tmp_path, capsys, case, kw, column, fix):
    ep = read_log(logs["good"]).episodes[0]
    csv = _csv(tmp_path / f"{case}.csv", ep, **kw)
    out = tmp_path / "out"
    rc = main(["log", "import", str(csv), *IMPORT_MAP, "--out", str(out)])
    line = one_line_error(capsys)
    assert rc == 2 and str(csv) in line and column in line and fix in line and "--no-unit-check" in line
    assert not out.exists()
    # --no-unit-check imports it, with the finding as a warning
    rc = main(["log", "import", str(csv), *IMPORT_MAP, "--no-unit-check", "--out", str(out)])
    assert rc == 0 and fix in capsys.readouterr().out and (out / f"{case}.mcap").is_file()


def test_log_import_with_the_suggested_fixes_is_clean_and_fit_catches_a_flipped_sign(logs, tmp_path, capsys):
    ep = read_log(logs["good"]).episodes[0]
    csv = _csv(tmp_path / "raw.csv", ep, x=1000.0, theta=-1.0 / DEG, u=255.0, time=1000.0)
    scales = ["--scale", f"x=0.001,theta={DEG!r},u={1 / 255.0!r},time=0.001"]
    rc = main(["log", "import", str(csv), *IMPORT_MAP, *scales, "--out", str(tmp_path / "a")])
    text = capsys.readouterr().out
    assert rc == 0 and "outside [-1, 1]" not in text and "theta contradicts" in text
    # the imported log keeps the flipped sign: fit refuses it, naming the fix
    rc = main(["fit", str(tmp_path / "a" / "raw.mcap"), "--out", str(tmp_path / "fit")])
    assert rc == 2 and "--sign theta=-1" in one_line_error(capsys)
    rc = main(["log", "import", str(csv), *IMPORT_MAP, *scales, "--sign", "theta=-1", "--out", str(tmp_path / "b")])
    assert rc == 0 and "contradict" not in capsys.readouterr().out
    assert check_log(read_log(tmp_path / "b" / "raw.mcap")) == []


# --- a host's arrival times are not sample times ------------------------------------------------


def _served_fall(path, *, seed: int, sign: float = 1.0, late: float = 0.1, delay: float = 1e-3):
    """2 s of a pole released near upright under a chirp and a PD hold of the cart, logged
    as ``record`` logs a served rig: x in whole mm, each frame stamped when a loaded host
    read it (0.2 ms + an exponential delay of mean ``delay`` after the sample; with
    probability ``late`` a read late, together with the next frame) and the device's
    sample time as ``publish_time``. ``sign`` -1: theta logged with the wrong sign."""
    from s2r_sysid.logio.writer import LogWriter
    from s2r_sysid.rig.engine import command_map, make_engine
    from s2r_sysid.rig.presets import get_preset, resolve_truth

    p = get_preset("ideal")
    truth, active = resolve_truth(p)
    eng = make_engine("analytic", truth, active, track_half_length=p.track_half_length)
    eng.reset(0.0, 0.02)
    rng = np.random.default_rng(seed)
    t0 = 1_700_000_000 * 10**9

    def run_to(t):
        while eng.time + eng.dt <= t + 1e-9:
            eng.step()

    n = 100
    sampled = 0.02 * np.arange(n)
    read = sampled + 2e-4 + rng.exponential(delay, n)
    together = np.flatnonzero(rng.random(n - 1) < late)
    read[together] = read[together + 1]  # read together with the next frame: one stamp, file order kept
    read = np.minimum.accumulate(read[::-1])[::-1]
    with LogWriter(path, rig={"track_half_length_m": p.track_half_length}) as w:
        w.start_episode(t0, "chirp")
        for k in range(n):
            run_to(sampled[k])
            x, xd, th, _ = eng.state()
            x = round(x, 3)
            w.measurement(t0 + int(read[k] * 1e9), x=x, theta=sign * th, publish_time_ns=t0 + int(sampled[k] * 1e9))
            if k + 1 < n and read[k + 1] == read[k]:
                continue  # the host acts on the newer frame only
            u = float(np.clip(0.5 * math.sin(2 * math.pi * (0.5 + 2.0 * sampled[k]) * sampled[k]) - 2.0 * x
                              - 0.5 * xd, -1, 1))
            run_to(read[k] + 3e-4)
            eng.send(command_map(u, truth, active))
            w.command(t0 + int((read[k] + 3e-4) * 1e9), u=u)
        w.end_episode(t0 + 2 * 10**9, "end_of_run")
    return path


@pytest.mark.parametrize("seed", [1, 4, 5])
def test_arrival_jitter_neither_refuses_a_fall_from_upright_nor_hides_a_flipped_sign(tmp_path, seed):
    # the derivatives of x and theta are taken over the rig's sample times (publish_time),
    # not over when a loaded host read the frames: that jitter is common to x and theta, so
    # the regressions saw a coupling of either sign (a served chirp from upright was called
    # "flipped", t = 4.4) or, as here, no cart acceleration from u at all (the flip passed)
    log = read_log(_served_fall(tmp_path / "fall.mcap", seed=seed))
    e = log.episodes[0]
    assert np.any(np.diff(e.t_meas) == 0) and e.theta_unwrapped.min() < -math.pi  # read late; over the bottom
    assert [p.text for p in check_log(log)] == []
    flipped = check_log(read_log(_served_fall(tmp_path / "flipped.mcap", seed=seed, sign=-1.0)))
    assert [(p.field, p.fix, p.refuse) for p in flipped] == [("theta", "--sign theta=-1", True)]
