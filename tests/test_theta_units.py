"""Continuous theta and the pi offset (issue 21, section 1 and section 5 item 6, checks).

The contract lets theta be wrapped or continuous, so a range cannot tell degrees from
radians: ``logio.checks.theta_units`` decides by what radians cannot do (turn faster than
``OMEGA_MAX`` between frames, obey gravity only once scaled by pi/180, start hanging at
180). Real multi-turn data come from the virtual rig's swing experiment with a strong
motor (``rig run --experiment swing --set force_max=20`` spins the pole over the top
about ten times a minute), written as a continuous-encoder rig would write it.

A log whose theta hangs at 0 (``record`` zeroed with the pole hanging) is reported as
offset by pi, with the importer's ``--offset``, not as a flipped sign.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.logio.checks import (DEG, OMEGA_MAX, THETA_DEG, check_log, check_theta_sign, commands_at_frames,
                                    enforce, theta_units)
from s2r_sysid.logio.info import file_info
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate
from tests.conftest import BUNDLED_INI
from tests.logedit import rewrite_log
from tests.test_log_import import write_ini_csv

DEG_FIX = f"--scale theta={DEG!r}"
PI_FIX = f"--offset theta={math.pi!r}"


def retheta(src: Path, dst: Path, fn) -> Path:
    """``src`` copied to ``dst`` with each measurement's theta replaced by ``fn(theta_c)``,
    ``theta_c`` the logged theta made continuous (``logedit.rewrite_log``)."""
    return rewrite_log(src, dst, theta=fn)


def wrap(th):
    return math.remainder(th, 2 * math.pi)


@pytest.fixture(scope="module")
def spin(tmp_path_factory):
    """A 30 s swing on the bench rig with a strong motor (``rig run`` as a user runs it),
    and its continuous copies: radians (what the contract allows), radians of a rig whose
    count started 10 turns off, degrees continuous and degrees wrapped to +-180."""
    d = tmp_path_factory.mktemp("spin")
    src = d / "spin.mcap"
    assert main(["rig", "run", "--preset", "bench", "--experiment", "swing", "--set", "force_max=20",
                 "--duration", "30", "--seed", "1", "--engine", "analytic", "--out", str(src)]) == 0
    return {
        "wrapped": src,
        "rad": retheta(src, d / "rad.mcap", lambda th: th),
        "rad_10_turns": retheta(src, d / "rad10.mcap", lambda th: th - 20 * math.pi),
        "deg": retheta(src, d / "deg.mcap", math.degrees),
        "deg_wrapped": retheta(src, d / "degw.mcap", lambda th: math.degrees(wrap(th))),
    }


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error printed"
    return err[-1]


def test_the_swing_really_spins_many_turns(spin):
    """The data are what the issue asks for: the pole goes over the top many times."""
    (ep,) = read_log(spin["rad"]).episodes
    turns = (ep.theta.max() - ep.theta.min()) / (2 * math.pi)
    assert turns > 4 and np.abs(ep.theta).max() > THETA_DEG
    np.testing.assert_allclose(np.sin(ep.theta), np.sin(read_log(spin["wrapped"]).episodes[0].theta), atol=1e-9)


@pytest.mark.parametrize("case", ["wrapped", "rad", "rad_10_turns"])
def test_continuous_radians_of_many_turns_pass(spin, case):
    """The regression: the old range rule (|theta| > 2 pi + 0.5) refused the continuous copies."""
    log = read_log(spin[case])
    assert check_log(log) == []
    assert enforce(check_log(log)) == []  # what fit, compare and diagnose do
    assert not any("degrees" in w for w in file_info(spin[case]).warnings)


@pytest.mark.parametrize("case", ["deg", "deg_wrapped"])
def test_degrees_wrapped_or_continuous_are_refused(spin, case):
    (p,) = [p for p in check_log(read_log(spin[case])) if p.refuse]
    assert p.field == "theta" and p.fix == DEG_FIX
    assert "looks like degrees" in p.problem and f"faster than {OMEGA_MAX:g} rad/s" in p.problem


def test_compare_refuses_degrees_and_log_info_takes_radians(spin, capsys):
    rc = main(["compare", str(spin["deg"])])
    line = one_line_error(capsys)
    assert rc == 2 and f"{spin['deg']}: theta: " in line and DEG_FIX in line and "--force" in line
    assert main(["log", "info", str(spin["rad"])]) == 0
    assert "degrees" not in capsys.readouterr().out


def _rad_csv(path: Path, log_path: Path, *, scale=1.0, offset=0.0) -> Path:
    (ep,) = read_log(log_path).episodes
    u = commands_at_frames(ep.t_meas, ep.t_cmd, ep.u)
    rows = ["time,pos,angle,Q"]
    rows += [f"{t!r},{x!r},{scale * th + offset!r},{q!r}" for t, x, th, q in
             zip(ep.t_meas.tolist(), ep.x.tolist(), ep.theta.tolist(), u.tolist())]
    path.write_text("\n".join(rows) + "\n")
    return path


IMPORT = ["--map", "time=time,x=pos,theta=angle,u=Q", "--rig", "track_half_length_m=0.4"]


def test_log_import_of_a_continuous_angle_column(spin, tmp_path, capsys):
    """A CSV whose angle column is continuous (radians, many turns) is imported as it is;
    the same column in degrees is refused before anything is written, and imports clean
    with the suggested --scale."""
    csv = _rad_csv(tmp_path / "rad.csv", spin["rad"])
    rc = main(["log", "import", str(csv), *IMPORT, "--out", str(tmp_path / "a")])
    assert rc == 0 and "degrees" not in capsys.readouterr().out
    (ep,) = read_log(tmp_path / "a" / "rad.mcap").episodes
    assert np.abs(ep.theta).max() > 4 * 2 * math.pi
    assert check_log(read_log(tmp_path / "a" / "rad.mcap")) == []

    csv = _rad_csv(tmp_path / "deg.csv", spin["rad"], scale=180 / math.pi)
    rc = main(["log", "import", str(csv), *IMPORT, "--out", str(tmp_path / "b")])
    line = one_line_error(capsys)
    assert rc == 2 and str(csv) in line and "'angle'" in line and DEG_FIX in line
    assert not (tmp_path / "b").exists()
    rc = main(["log", "import", str(csv), *IMPORT, "--scale", f"theta={DEG!r}", "--out", str(tmp_path / "b")])
    assert rc == 0 and check_log(read_log(tmp_path / "b" / "deg.mcap")) == []


def test_bundled_ini_logs_pass_wrapped_and_continuous(tmp_path):
    """The real INI recordings: as bundled (wrapped), continuous with a count that started
    3 turns off (written back as INI CSVs and imported with --preset ini), and in degrees."""
    sources = sorted((BUNDLED_INI / "test").glob("*.mcap"))[:4]
    csvs = []
    for p in sources:
        log = read_log(p)
        assert check_log(log) == []
        ep = log.episodes[0]
        cont = replace(log, episodes=(replace(ep, theta=ep.theta_unwrapped + 6 * math.pi),))
        assert np.abs(cont.episodes[0].theta).max() > THETA_DEG
        csvs.append(write_ini_csv(tmp_path / "csv" / f"{p.stem}.csv", cont))
    assert main(["log", "import", *map(str, csvs), "--preset", "ini", "--out", str(tmp_path / "ini")]) == 0
    for c in csvs:
        assert check_log(read_log(tmp_path / "ini" / f"{c.stem}.mcap")) == []
    deg = write_ini_csv(tmp_path / "deg" / "d.csv", read_log(sources[0]))
    text = deg.read_text().splitlines()
    rows = [r.split(",") for r in text[2:]]
    for r in rows:
        r[1] = repr(math.degrees(float(r[1])) + 360.0)
    deg.write_text("\n".join(text[:2] + [",".join(r) for r in rows]) + "\n")
    assert main(["log", "import", str(deg), "--preset", "ini", "--out", str(tmp_path / "d")]) == 2


# --- each test of theta_units on its own ---------------------------------------------


def _still(theta0: float, *, n=250, period=0.02, noise=0.05, seed=0):
    """A pole at rest (``noise`` in the log's units), no cart motion: no rate, no physics."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * period
    return (t, np.zeros(n), theta0 + noise * rng.standard_normal(n), np.zeros(n))


def test_a_pole_resting_at_180_is_degrees_and_at_21_pi_is_radians():
    why = theta_units([_still(180.0, seed=s) for s in range(3)])
    assert why is not None and "start hanging at 180" in why
    assert theta_units([_still(21 * math.pi, noise=0.001, seed=s) for s in range(3)]) is None
    assert theta_units([_still(-180.0, noise=0.001)]) is not None


def test_whole_turn_jumps_are_not_rates():
    """A continuous log with a few unwrapping jumps of one turn is still radians."""
    t, x, th, u = _still(9 * math.pi, noise=0.001)
    th = th.copy()
    th[100:] += 2 * math.pi
    th[200:] -= 4 * math.pi
    assert theta_units([(t, x, th, u)]) is None
    th[150:] += 3.0  # not a whole turn: 150 rad/s, but one step in 249 is below FAST_FRACTION
    assert theta_units([(t, x, th, u)]) is None


@pytest.fixture(scope="module")
def quiet(tmp_path_factory):
    """A slow-frame rig (the study preset, 300-500 ms frames) with a weak motor: small
    swings that never turn fast, so only the gravity test can tell degrees."""
    path = tmp_path_factory.mktemp("quiet") / "quiet.mcap"
    simulate(RigConfig(out=path, preset="study", experiment="swing", duration=40.0, seed=3,
                       overrides={"force_max": 1.5}, engine="analytic"))
    return read_log(path).episodes


def test_gravity_tells_degrees_at_slow_frames(quiet):
    def recs(scale, offset=0.0):
        return [(e.t_meas, e.x, scale * (e.theta_unwrapped + offset), commands_at_frames(e.t_meas, e.t_cmd, e.u))
                for e in quiet]

    why = theta_units(recs(180 / math.pi))
    assert why is not None and "gravity acts on theta * pi / 180" in why
    assert theta_units(recs(1.0, 4 * math.pi)) is None


# --- the pi offset (section 5 item 6) --------------------------------------------------


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    d = tmp_path_factory.mktemp("offset")
    out = {}
    for preset, experiment, seconds in (("bench", "swing", 15.0), ("bench", "balance", 16.0),
                                        ("study", "swing", 40.0)):
        p = d / f"{preset}_{experiment}.mcap"
        simulate(RigConfig(out=p, preset=preset, experiment=experiment, duration=seconds, seed=2, engine="analytic"))
        out[preset, experiment] = p
    return d, out


@pytest.mark.parametrize("rig", [("bench", "swing"), ("study", "swing"), ("bench", "balance")])
def test_a_log_hanging_at_zero_is_offset_by_pi_not_flipped(rigs, rig):
    """``record`` zeroed with the pole hanging logs theta - pi: the checks name the offset
    (the old checks said ``--sign theta=-1``, which makes it worse)."""
    d, logs = rigs
    src = logs[rig]
    assert check_log(read_log(src)) == []
    off = retheta(src, d / f"{src.stem}_off.mcap", lambda th: wrap(th - math.pi))
    (p,) = check_log(read_log(off))
    assert p.refuse and p.field == "theta" and p.fix == PI_FIX and "offset by pi" in p.problem
    flipped = retheta(src, d / f"{src.stem}_flip.mcap", lambda th: wrap(-th))
    assert [q.fix for q in check_log(read_log(flipped))] == ["--sign theta=-1"]


def test_offset_and_flipped_names_both_fixes(rigs):
    d, logs = rigs
    src = logs["bench", "swing"]
    both = retheta(src, d / "both.mcap", lambda th: wrap(math.pi - th))
    (p,) = check_log(read_log(both))
    assert p.fix == f"{PI_FIX} --sign theta=-1"


def test_fit_refuses_a_log_hanging_at_zero_naming_the_offset(rigs, tmp_path, capsys):
    d, logs = rigs
    off = retheta(logs["bench", "swing"], d / "fit_off.mcap", lambda th: wrap(th + math.pi))
    rc = main(["fit", str(off), "--out", str(tmp_path / "fit"), "--max-iter", "2"])
    line = one_line_error(capsys)
    assert rc == 2 and f"{off}: theta: looks offset by pi" in line and PI_FIX in line and "--sign" not in line
    assert not (tmp_path / "fit").exists()


def test_log_import_offset_fixes_it(rigs, tmp_path, capsys):
    """The fix the message names works: a CSV hanging at 0 imported with --offset passes."""
    d, logs = rigs
    off = retheta(logs["bench", "swing"], d / "csv_off.mcap", lambda th: wrap(th - math.pi))
    csv = _rad_csv(tmp_path / "zero_hanging.csv", off)
    assert main(["log", "import", str(csv), *IMPORT, "--out", str(tmp_path / "a")]) == 0
    assert "--offset theta=" in capsys.readouterr().out
    assert [p.fix for p in check_log(read_log(tmp_path / "a" / "zero_hanging.mcap"))] == [PI_FIX]
    assert main(["log", "import", str(csv), *IMPORT, "--offset", f"theta={math.pi!r}",
                 "--out", str(tmp_path / "b")]) == 0
    assert check_log(read_log(tmp_path / "b" / "zero_hanging.mcap")) == []


def test_sign_check_alone_on_recordings(rigs):
    """``check_theta_sign`` on raw recordings: a pi-offset swing, a flipped one, a clean one."""
    _, logs = rigs
    (ep,) = read_log(logs["bench", "swing"]).episodes
    u = commands_at_frames(ep.t_meas, ep.t_cmd, ep.u)
    th = ep.theta_unwrapped
    assert check_theta_sign("L", [(ep.t_meas, ep.x, th, u)]) is None
    assert check_theta_sign("L", [(ep.t_meas, ep.x, th + math.pi, u)]).fix == PI_FIX
    assert check_theta_sign("L", [(ep.t_meas, ep.x, -th, u)]).fix == "--sign theta=-1"
