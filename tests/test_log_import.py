"""``log import``: CSV to contract logs, physics sign checks, the INI recordings."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.logio.checks import CONTRADICTS, OK, check_signs
from s2r_sysid.logio.importers import ImportConfig, run_import
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, run_rig
from tests.conftest import BUNDLED_INI as BUNDLED

INI = Path(__file__).resolve().parents[2] / "shared" / "data" / "ini-cartpole"
needs_ini = pytest.mark.skipif(not INI.is_dir(), reason="../shared/data/ini-cartpole not present")


@pytest.fixture(scope="module")
def swing(tmp_path_factory):
    """A simulated hanging-pole swing on the ideal rig: the ground truth for signs."""
    d = tmp_path_factory.mktemp("swing")
    path = run_rig(RigConfig(out=d / "swing.mcap", preset="ideal", experiment="swing", duration=10.0, seed=1))
    return read_log(path).episodes[0]


def write_csv(path: Path, ep, *, x_sign=1.0, theta_sign=1.0, theta_offset=0.0, comment=True) -> Path:
    """The episode as a CSV in other units: time s, position mm, angle deg, Q."""
    lines = ["# recorded by a test rig", "# Saving: 0.02 s"] if comment else []
    lines.append("time,position_mm,angle_deg,Q,extra")
    theta = theta_sign * (ep.theta + theta_offset)
    for t, x, th, u in zip(ep.t_meas.tolist(), ep.x.tolist(), theta.tolist(), ep.u.tolist()):
        lines.append(f"{100 + t!r},{x_sign * x * 1000!r},{math.degrees(math.remainder(th, 2 * math.pi))!r},{u!r},7")
    path.write_text("\n".join(lines) + "\n")
    return path


MAP = {"time": "time", "x": "position_mm", "theta": "angle_deg", "u": "Q", "temperature": "extra"}
SCALE = {"x": 0.001, "theta": math.pi / 180}


def test_import_with_map_sign_scale(tmp_path, swing):
    csv = write_csv(tmp_path / "run1.csv", swing, theta_sign=-1.0)
    cfg = ImportConfig(csvs=(csv,), out=tmp_path / "out", mapping=MAP, scales=SCALE,
                       signs={"theta": -1.0}, rig={"pole_length_m": "0.5", "who": "me"})
    (res,) = run_import(cfg)
    assert res.out == tmp_path / "out" / "run1.mcap" and res.rows == swing.t_meas.size
    assert [c.verdict for c in res.checks] == [OK, OK, OK] and res.warnings == ()
    log = read_log(res.out)
    assert not log.recovered and len(log.episodes) == 1
    ep = log.episodes[0]
    assert ep.start_reason == "import" and ep.end_reason == "end_of_recording"
    np.testing.assert_allclose(ep.x, swing.x, atol=1e-12)
    np.testing.assert_allclose(np.cos(ep.theta), np.cos(swing.theta), atol=1e-9)
    np.testing.assert_allclose(np.sin(ep.theta), np.sin(swing.theta), atol=1e-9)
    np.testing.assert_allclose(ep.u, swing.u)
    np.testing.assert_allclose(ep.t_meas, swing.t_meas, atol=1e-9)
    np.testing.assert_allclose(ep.t_cmd, ep.t_meas)
    np.testing.assert_allclose(ep.fields["temperature"], 7.0)
    assert ep.t0_ns == round(100e9)
    assert log.rig["pole_length_m"] == "0.5" and log.rig["who"] == "me"
    assert log.rig["source_file"] == "run1.csv" and "theta=-1" in log.rig["import_sign"]


COUPLING = ("theta", "theta_ddot ~ -x_ddot cos(theta)")
CART = ("x", "cart acceleration ~ u")
GRAVITY = ("theta", "theta_ddot ~ +g sin(theta)")


@pytest.mark.parametrize("kind,expected,hint", [
    ("theta_flipped", [COUPLING], "--sign theta=-1"),
    ("x_flipped", [CART, COUPLING], "--sign x=-1"),  # theta's sign is relative to +x
    ("zero_hanging", [COUPLING, GRAVITY], "--offset theta="),  # both terms flip sign
])
def test_sign_check_reports_contradictions(tmp_path, swing, kind, expected, hint):
    if kind == "theta_flipped":
        csv = write_csv(tmp_path / "a.csv", swing, theta_sign=-1.0)  # but no --sign theta=-1
    elif kind == "x_flipped":
        csv = write_csv(tmp_path / "a.csv", swing, x_sign=-1.0)
    else:
        csv = write_csv(tmp_path / "a.csv", swing, theta_offset=-math.pi)  # 0 = hanging
    (res,) = run_import(ImportConfig(csvs=(csv,), out=tmp_path / "o", mapping=MAP, scales=SCALE))
    bad = [c for c in res.checks if c.verdict == CONTRADICTS]
    assert [(c.quantity, c.test) for c in bad] == expected
    assert any("sign check" in w and hint in w for w in res.warnings)
    assert read_log(res.out).rig["import_sign_check"].count("contradicts") == len(expected)


def test_check_signs_directly(swing):
    checks = check_signs(swing.t_meas, swing.x, swing.theta, swing.u)
    assert [c.verdict for c in checks] == [OK, OK, OK]
    # the gravity coefficient gives the pole length back: 3 g / (2 L), L = 0.5 m
    assert checks[2].coefficient == pytest.approx(3 * 9.81 / (2 * 0.5), rel=0.1)


@pytest.mark.parametrize("body,words", [
    ("time,position_mm,angle_deg,Q,extra\n1,2,3,abc,0\n", ["column 'Q'", "row 1", "'abc'", "line 2"]),
    ("time,position_mm,angle_deg,Q,extra\n1,2,3\n", ["row 1", "no column 'Q'"]),
    ("time,pos,angle_deg,Q,extra\n1,2,3,4,5\n", ["'position_mm'", "not in the header", "pos"]),
    ("# only comments\n", ["no header"]),
    ("time,position_mm,angle_deg,Q,extra\n", ["no data rows"]),
    ("time,position_mm,angle_deg,Q,extra\n-1,2,3,0,5\n", ["negative", "--offset time"]),
    ("time,position_mm,angle_deg,Q,extra\n1,nan,3,0,5\n", ["column 'position_mm'", "not finite"]),
])
def test_bad_csv_gives_one_line_error(tmp_path, body, words):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(S2RError) as exc:
        run_import(ImportConfig(csvs=(p,), out=tmp_path / "o", mapping=MAP))
    msg = str(exc.value)
    assert "\n" not in msg and str(p) in msg
    for w in words:
        assert w in msg


@pytest.mark.parametrize("kw,word", [
    ({"mapping": {"time": "t", "x": "x"}}, "theta=COLUMN"),
    ({"signs": {"theta": 2.0}}, "must be 1 or -1"),
    ({"signs": {"speed": -1.0}}, "not mapped"),
    ({"scales": {"x": 0.0}}, "--scale"),
    ({"rig": {"mass_cart_kg": "heavy"}}, "mass_cart_kg"),
])
def test_bad_options(tmp_path, swing, kw, word):
    csv = write_csv(tmp_path / "a.csv", swing)
    args = {"mapping": MAP}
    args.update(kw)
    with pytest.raises(S2RError, match=word):
        run_import(ImportConfig(csvs=(csv,), out=tmp_path / "o", **args))


def test_duplicate_names_rejected(tmp_path, swing):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write_csv(tmp_path / "a" / "run.csv", swing)
    b = write_csv(tmp_path / "b" / "run.csv", swing)
    with pytest.raises(S2RError, match="same name"):
        run_import(ImportConfig(csvs=(a, b), out=tmp_path / "o", mapping=MAP))


def test_cli_import_writes_config(tmp_path, swing, capsys):
    csv = write_csv(tmp_path / "c.csv", swing)
    out = tmp_path / "out"
    rc = main(["log", "import", str(csv), "--map", "time=time,x=position_mm,theta=angle_deg,u=Q",
               "--scale", "x=0.001", "--scale", f"theta={math.pi / 180!r}", "--rig", "track_half_length_m=0.4",
               "--out", str(out)])
    assert rc == 0
    cfg = json.loads((out / "import.config.json").read_text())
    assert cfg["command"] == "log import" and cfg["config"]["scales"]["x"] == 0.001
    assert "x ok" in capsys.readouterr().out
    assert read_log(out / "c.mcap").rig["track_half_length_m"] == "0.4"
    assert main(["log", "import", str(csv), "--out", str(out)]) == 2  # neither --map nor --preset
    assert "--map" in capsys.readouterr().err


INI_HEADER = "time,angle,angleD,angle_cos,angle_sin,position,positionD,Q,target_position"


def write_ini_csv(path: Path, log) -> Path:
    """A bundled INI recording written back in the layout of the original CSVs (a comment
    line, then INI_HEADER; angle = -theta, as the recordings count it)."""
    ep = log.episodes[0]
    t = (ep.t0_ns + np.round(ep.t_meas * 1e9)) / 1e9
    angle, angle_d = -ep.theta, -ep.fields["theta_dot"]
    cols = (t, angle, angle_d, np.cos(angle), np.sin(angle), ep.x, ep.fields["x_dot"], ep.u,
            ep.fields["target_position"])
    lines = ["# Saving: 0.02 s", INI_HEADER]
    lines += [",".join(repr(float(c[k])) for c in cols) for k in range(t.size)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_ini_preset_on_real_recordings(tmp_path):
    """``--preset ini`` on real INI recordings (the bundled logs/ini/ data, written back as
    INI CSVs): the physics checks pass with theta = -angle, and the import reproduces the
    bundled log, samples and metadata alike."""
    sources = sorted((BUNDLED / "test").glob("*.mcap"))[:3] + sorted((BUNDLED / "validate").glob("*.mcap"))[-1:]
    bundled = [read_log(p) for p in sources]
    csvs = tuple(write_ini_csv(tmp_path / "csv" / f"{p.stem}.csv", log) for p, log in zip(sources, bundled))
    results = run_import(ImportConfig(csvs=csvs, out=tmp_path / "ini", preset="ini"))
    assert len(results) == len(sources)
    for res, ref in zip(results, bundled):
        assert res.checks[0].verdict == OK and res.checks[2].verdict == OK
        assert res.checks[1].verdict != CONTRADICTS
        log = read_log(res.out)
        rig = log.rig
        assert rig["track_half_length_m"] == "0.22" and rig["control_period_s"] == "0.02"
        assert rig["ini_hand_tuned_mass_pole_kg"] == "0.087"
        assert not {"mass_cart_kg", "mass_pole_kg", "pole_length_m", "force_max_n"} & set(rig)
        assert rig == ref.rig
        ep, ref_ep = log.episodes[0], ref.episodes[0]
        raw = np.genfromtxt(res.source, delimiter=",", skip_header=2)  # comment, header
        np.testing.assert_allclose(ep.theta, -raw[:, 1])  # theta = -angle
        np.testing.assert_allclose(ep.x, raw[:, 5])  # x = position
        np.testing.assert_allclose(ep.u, raw[:, 7])  # u = Q
        np.testing.assert_allclose(ep.fields["theta_dot"], -raw[:, 2])
        assert ep.t_meas.size == raw.shape[0] == ref_ep.t_meas.size
        assert ep.t0_ns == ref_ep.t0_ns
        np.testing.assert_allclose(ep.t_meas, ref_ep.t_meas, rtol=0, atol=2e-9)
        for name in ("x", "theta", "u"):
            np.testing.assert_array_equal(getattr(ep, name), getattr(ref_ep, name))
        for name in ("x_dot", "theta_dot", "target_position"):
            np.testing.assert_array_equal(ep.fields[name], ref_ep.fields[name])


@needs_ini
def test_written_back_csv_matches_the_original(tmp_path):
    """Where the original CSVs are at hand (the project's shared data), ``write_ini_csv``
    gives them back: the test above runs on the real recordings."""
    src = BUNDLED / "test" / "Experiment-2500.mcap"
    mine = np.genfromtxt(write_ini_csv(tmp_path / "a.csv", read_log(src)), delimiter=",", skip_header=2)
    orig_path = INI / "Test" / "Experiment-2500.csv"
    assert orig_path.read_text().splitlines()[1] == INI_HEADER
    orig = np.genfromtxt(orig_path, delimiter=",", skip_header=2)
    np.testing.assert_allclose(mine, orig, rtol=0, atol=1e-9)


def test_bundled_ini_logs():
    test = sorted((BUNDLED / "test").glob("*.mcap"))
    validate = sorted((BUNDLED / "validate").glob("*.mcap"))
    assert len(test) == 50 and len(validate) == 20
    assert (BUNDLED / "LICENSE").is_file() and "MIT License" in (BUNDLED / "LICENSE").read_text()
    readme = (BUNDLED / "README.md").read_text()
    assert "theta = -angle" in readme and "s2r-sysid log import --preset ini" in readme
    total = sum(p.stat().st_size for p in test + validate)
    assert total < 5 * 2**20
    frames = 0
    for p in test + validate:
        log = read_log(p)
        assert not log.recovered and log.warnings == ()
        assert len(log.episodes) == 1 and log.rig["import_preset"] == "ini"
        assert "theta=-1" in log.rig["import_sign"]
        assert "contradicts" not in log.rig["import_sign_check"]
        frames += log.messages[C.TOPIC_MEASUREMENT]
    assert frames == 16524
