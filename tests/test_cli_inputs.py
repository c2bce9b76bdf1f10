"""Silent surprises (issue 9, section 6): inputs that used to be accepted without a word
now give an error or a warning line."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from s2r_sysid.cli import main
from s2r_sysid.cli.common import existing_files
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.writer import LogWriter

T0 = 1_700_000_000 * 10**9
MS = 1_000_000
RIG = {"track_half_length_m": 0.5, "mass_cart_kg": 0.6, "mass_pole_kg": 0.1, "pole_length_m": 0.5,
       "force_max_n": 5.0}


def _log(path: Path, *, rig=RIG, commands: bool = True, seconds: float = 8.0) -> Path:
    """A small contract log (smooth made-up motion, 50 Hz)."""
    with LogWriter(path, rig=rig) as w:
        w.start_episode(T0, "swing")
        n = int(seconds / 0.02)
        for k in range(n):
            t = T0 + k * 20 * MS
            w.measurement(t, x=0.1 * math.sin(k / 20), theta=math.pi - 0.2 * math.cos(k / 15))
            if commands:
                w.command(t + MS, u=0.5 * math.sin(k / 7))
        w.end_episode(t + MS, "timeout")
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("inputs")
    return {"a": _log(d / "a.mcap"), "b": _log(d / "b.mcap", seconds=9.0), "bare": _log(d / "bare.mcap", rig={}),
            "nocmd": _log(d / "nocmd.mcap", commands=False)}


def _err(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "expected a message on stderr"
    return err


def _one_line_error(argv, capsys) -> str:
    assert main([str(a) for a in argv]) == 2
    err = _err(capsys)
    errors = [ln for ln in err.splitlines() if ln.startswith("s2r-sysid: error:")]
    assert len(errors) == 1 and "Traceback" not in err
    return errors[0]


# --- the same file twice ---------------------------------------------------------------


def test_the_same_file_twice_is_read_once_with_a_warning(logs, capsys, monkeypatch):
    monkeypatch.chdir(logs["a"].parent)
    out = existing_files(["a.mcap", "./a.mcap", str(logs["a"]), "b.mcap"])
    assert [p.name for p in out] == ["a.mcap", "b.mcap"]
    err = capsys.readouterr().err
    assert err.count("given twice") == 2 and "read once" in err
    copy = logs["a"].parent / "copy-of-a.mcap"
    copy.write_bytes(logs["a"].read_bytes())
    assert [p.name for p in existing_files(["a.mcap", copy.name])] == ["a.mcap"]
    assert "same content" in capsys.readouterr().err


def test_compare_reads_a_repeated_log_once(logs, capsys, tmp_path):
    once, twice = tmp_path / "once.json", tmp_path / "twice.json"
    assert main(["compare", str(logs["a"]), "--json", str(once), "--horizons", "0.1,0.5"]) == 0
    capsys.readouterr()
    assert main(["compare", str(logs["a"]), os.path.relpath(logs["a"]), "--json", str(twice),
                 "--horizons", "0.1,0.5"]) == 0
    assert "given twice" in capsys.readouterr().err
    a, b = json.loads(once.read_text()), json.loads(twice.read_text())
    assert a["windows"] == b["windows"] and len(b["logs"]) == 1


# --- held-out logs that are training logs ----------------------------------------------------


@pytest.mark.parametrize("command", ["fit", "diagnose"])
def test_heldout_equal_to_a_training_log_is_refused(logs, capsys, command):
    msg = _one_line_error([command, logs["a"], logs["b"], "--heldout", os.path.relpath(logs["b"])], capsys)
    assert "--heldout" in msg and "also a training log" in msg and "b.mcap" in msg
    copy = logs["b"].parent / f"copy-of-b-{command}.mcap"
    copy.write_bytes(logs["b"].read_bytes())
    msg = _one_line_error([command, logs["a"], logs["b"], "--heldout", copy], capsys)
    assert "also a training log" in msg and "same content" in msg


# --- rig metadata in only some logs --------------------------------------------------------


def test_logs_with_and_without_rig_metadata_are_warned(logs, capsys, tmp_path):
    from s2r_sysid.identify.priors import metadata_priors
    from s2r_sysid.logio.reader import read_log

    eps = read_log(logs["a"]).episodes + read_log(logs["bare"]).episodes
    _, notes = metadata_priors(eps)
    assert any("bare.mcap" in n and "rig metadata" in n and "separately" in n for n in notes), notes
    _, notes = metadata_priors(read_log(logs["a"]).episodes + read_log(logs["b"]).episodes)
    assert not any("separately" in n for n in notes)
    out = tmp_path / "c.json"
    assert main(["compare", str(logs["a"]), str(logs["bare"]), "--json", str(out), "--horizons", "0.1,0.5"]) == 0
    assert any("bare.mcap" in n and "rig metadata" in n for n in json.loads(out.read_text())["notes"])
    # diagnose warns before its (here: impossible) selection starts
    import io

    from s2r_sysid.diagnose.diagnose import diagnose_episodes

    short = _log(tmp_path / "short-bare.mcap", rig={}, seconds=0.3)
    progress = io.StringIO()
    with pytest.raises(S2RError):
        diagnose_episodes(read_log(logs["a"]).episodes, heldout=read_log(short).episodes, progress=progress)
    assert "warning" in progress.getvalue() and "short-bare.mcap has none" in progress.getvalue()


# --- compare without commands -----------------------------------------------------------


def test_compare_on_logs_without_commands_is_refused(logs, capsys):
    msg = _one_line_error(["compare", logs["nocmd"], "--horizons", "0.1,0.5"], capsys)
    assert "/cartpole/command" in msg and "nocmd.mcap" in msg


# --- --params files -------------------------------------------------------------------------


def _fit_file(path: Path, **changes) -> Path:
    from s2r_sysid.effects import default_catalogue
    from s2r_sysid.identify.result import FitResult, FitStatus, ParamEstimate, Rmse

    cat = default_catalogue()
    pset = cat.params({"mass_cart": 0.6, "mass_pole": 0.1, "pole_length": 0.5, "force_max": 5.0})
    params = tuple(ParamEstimate(d.name, d.unit, pset[d.name], None, True, False, False, d.lower, d.upper, "fit")
                   for d in cat.parameters)
    FitResult(FitStatus.CONVERGED, params, ("cart_viscous",), Rmse(0.001, 0.001), None, ("t",), "test", 0.0,
              0).write(path)
    doc = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            doc.pop(key, None)
        else:
            doc[key] = value
    if "drop_param" in doc:
        del doc["params"][doc.pop("drop_param")]
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("changes, words", [
    ({"drop_param": "force_max"}, ("force_max", "missing")),
    ({"drop_param": "cart_viscous"}, ("cart_viscous", "missing")),
    ({"effects": None}, ("'effects'", "missing")),
])
def test_incomplete_params_files_are_refused(logs, capsys, tmp_path, changes, words):
    bad = _fit_file(tmp_path / "identified.json", **changes)
    msg = _one_line_error(["compare", logs["a"], "--params", bad, "--horizons", "0.1,0.5"], capsys)
    assert all(w in msg for w in words) and "identified.json" in msg


def test_a_failed_fit_as_params_is_warned(logs, capsys, tmp_path):
    failed = _fit_file(tmp_path / "identified.json", status="failed")
    assert main(["compare", str(logs["a"]), "--params", str(failed), "--horizons", "0.1,0.5"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "'failed'" in err and "identified.json" in err
    ok = _fit_file(tmp_path / "ok.json")
    assert main(["compare", str(logs["a"]), "--params", str(ok), "--horizons", "0.1,0.5"]) == 0
    assert "did not converge" not in capsys.readouterr().err


# --- --fix twice, empty --effects ------------------------------------------------------------------


def test_fix_given_twice_is_refused(logs, capsys):
    msg = _one_line_error(["fit", logs["a"], "--fix", "mass_cart=0.5", "--fix", "mass_cart=0.6"], capsys)
    assert "--fix mass_cart given twice" in msg
    msg = _one_line_error(["fit", logs["a"], "--fix", "mass_cart=0.5,mass_cart=0.5"], capsys)
    assert "given twice" in msg


@pytest.mark.parametrize("command", ["fit", "diagnose"])
def test_empty_effects_is_refused(logs, capsys, command):
    msg = _one_line_error([command, logs["a"], "--effects", ""], capsys)
    assert "--effects" in msg and "empty" in msg


# --- documented ranges ----------------------------------------------------------------------


@pytest.mark.parametrize("argv, option, allowed", [
    (["fit", "A", "--window", "0.1"], "--window 0.1", "[0.2, 1] s"),
    (["fit", "A", "--window", "5"], "--window 5.0", "[0.2, 1] s"),
    (["fit", "A", "--max-iter", "-3"], "--max-iter -3", ">= 1"),
    (["fit", "A", "--max-iter", "0"], "--max-iter 0", ">= 1"),
    (["diagnose", "A", "--alpha", "2"], "--alpha 2.0", "(0, 1)"),
    (["diagnose", "A", "--workers", "-2"], "--workers -2", ">= 1"),
    (["diagnose", "A", "--horizon", "0"], "--horizon 0.0", "(0, 10] s"),
    (["diagnose", "A", "--folds", "1"], "--folds 1", ">= 2"),
    (["diagnose", "A", "--min-improvement", "-0.1"], "--min-improvement -0.1", "[0, 1)"),
    (["validate", "--workers", "-2"], "--workers -2", ">= 1"),
    (["validate", "--trials", "0"], "--trials 0", ">= 1"),
    (["compare", "A", "--horizons", "0.5,-1"], "--horizons -1.0", "(0, 10] s"),
    (["compare", "A", "--horizons", "0.3", "--stretch", "0.5"], "--stretch 0.5", "(0, 0.3) s"),
    (["compare", "A", "--stretch", "0"], "--stretch 0.0", "(0, 2) s"),
    (["fit", "A", "--x-weight", "0"], "--x-weight 0.0", "[0.01, 100]"),
    (["compare", "A", "--max-gap", "1"], "--max-gap 1.0", "[1.2, 10] frame periods"),
    (["compare", "A", "--stretch-tilt", "-1"], "--stretch-tilt -1.0", "[0, 10]"),
], ids=lambda v: "_".join(a.removeprefix("--") for a in v if a != "A") if isinstance(v, list) else "")
def test_options_outside_their_ranges_are_refused_before_any_work(logs, capsys, argv, option, allowed):
    argv = [str(logs["a"]) if a == "A" else a for a in argv]
    msg = _one_line_error(argv, capsys)
    assert option in msg and allowed in msg


def test_check_range_messages():
    from s2r_sysid.errors import check_range

    assert check_range("--x", 0.5, low=0.0, high=1.0) == 0.5
    with pytest.raises(S2RError, match=r"--x nan: must be >= 0"):
        check_range("--x", float("nan"), low=0.0)
    with pytest.raises(S2RError, match=r"--n 1.5: must be an integer >= 1"):
        check_range("--n", 1.5, low=1, integer=True)


# --- an effect the catalogue does not know, wherever identified.json is read ------------------


def test_an_unknown_effect_in_identified_json_is_refused_by_every_reader(logs, capsys, tmp_path):
    from s2r_sysid.deploy.runner import load_policy
    from s2r_sysid.identify.model import identified_model
    from s2r_sysid.identify.result import read_fit
    from s2r_sysid.randomize.train import TrainConfig, resolve_model

    bad = _fit_file(tmp_path / "identified.json", effects=["cart_viscous", "cart_viscouss"])
    train_model = lambda p: resolve_model(TrainConfig(out=tmp_path / "policy", params=p))  # noqa: E731
    for read in (read_fit, identified_model, lambda p: load_policy(f"lqr:{p}"), train_model):
        with pytest.raises(S2RError) as exc:
            read(bad)
        msg = str(exc.value)
        assert "\n" not in msg and str(bad) in msg and "'effects'" in msg and "'cart_viscouss'" in msg
        assert "did you mean 'cart_viscous'" in msg
    msg = _one_line_error(["compare", logs["a"], "--params", bad, "--horizons", "0.1,0.5"], capsys)
    assert "identified.json" in msg and "'cart_viscouss'" in msg
    # an effect of the catalogue given to the reader is known there
    assert read_fit(_fit_file(tmp_path / "ok.json")).effects == ("cart_viscous",)
