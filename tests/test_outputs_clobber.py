"""Issue 21, sections 2 and 4: no output clobbers another's (sidecars included), two
outputs of one command never share a path, and bad input is one line, before the work,
leaving nothing behind: names too long, a misspelt MUJOCO_GL, a negative seed, folders and
FIFOs given as files, a NaN prior, a render size out of range, a Ray address that does
not answer, a resume with other options. Every refusal here happens before any work, so
each test takes a fraction of a second (the MUJOCO_GL ones start a Python process)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from s2r_sysid.cli import main, mujoco_gl_error
from s2r_sysid.errors import S2RError
from s2r_sysid.outputs import check_distinct_outputs, check_input_file, no_leftovers, sidecar

ROOT = Path(__file__).resolve().parents[1]
LONG = "n" * 300  # one path component over the 255 bytes a file system takes


def _one_line_error(argv, capsys) -> str:
    """Run the CLI in this process: exit 2 with exactly one error line and no traceback."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    errors = [ln for ln in err.splitlines() if ln.startswith("s2r-sysid: error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


def _argparse_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """``rig run --out b.mcap``: a log with its own sidecar, in a folder of its own."""
    d = tmp_path_factory.mktemp("clobber")
    assert main(["rig", "run", "--preset", "ideal", "--experiment", "balance", "--duration", "2",
                 "--out", str(d / "b.mcap")]) == 0
    return d / "b.mcap"


# --- section 2: sidecars ---------------------------------------------------------------
def test_a_sidecar_keeps_the_whole_output_name():
    assert sidecar("runs/b.gif") == Path("runs/b.gif.config.json")
    assert sidecar("b.mcap") != sidecar("b.json") != sidecar("b.gif")


def test_rig_run_writes_its_sidecar_beside_the_log_under_the_logs_full_name(log):
    doc = json.loads(sidecar(log).read_text())
    assert sidecar(log).name == "b.mcap.config.json" and doc["command"] == "rig run"
    assert not (log.parent / "b.config.json").exists()


def test_log_info_json_of_the_same_stem_leaves_the_logs_sidecar_alone(log, capsys):
    before = sidecar(log).read_bytes()
    out = log.with_suffix(".json")  # b.json beside b.mcap: its sidecar used to be b.config.json too
    assert main(["log", "info", str(log), "--json", str(out)]) == 0
    assert sidecar(log).read_bytes() == before
    assert json.loads(sidecar(out).read_text())["command"] == "log info"


@pytest.mark.parametrize("argv", [
    lambda d, log: ["log", "info", log, "--json", d / "x.json"],
    lambda d, log: ["evaluate", "--policy", f"lqr:{d / 'fit.json'}", "--rig", "bench", "--json", d / "x.json"],
    lambda d, log: ["render", log, "--out", d / "x.gif"],
    lambda d, log: ["compare", log, "--json", d / "x.json"],
    lambda d, log: ["diagnose", log, "--json", d / "x.json"],
], ids=["log-info", "evaluate", "render", "compare", "diagnose"])
def test_a_sidecar_is_checked_as_an_output_before_the_work(argv, log, tmp_path, capsys):
    (tmp_path / "fit.json").write_text("{}")
    argv = [str(a) for a in argv(tmp_path, log)]
    out = Path(argv[-1])
    sidecar(out).mkdir()  # the sidecar's place is taken by a folder
    line = _one_line_error(argv, capsys)
    assert sidecar(out).name in line and "folder" in line
    assert not out.exists()


# --- section 2: two outputs of one command at one path -----------------------------------
def test_distinct_outputs_helper(tmp_path):
    with pytest.raises(S2RError, match="same file"):
        check_distinct_outputs(files=[("--json", tmp_path / "a"), ("--plots", tmp_path / "x" / ".." / "a")])
    with pytest.raises(S2RError, match="output folder"):
        check_distinct_outputs(files=[("--json", tmp_path / "r")], folders=[("--report", tmp_path / "r" / "sub")])
    check_distinct_outputs(files=[("--json", tmp_path / "r" / "j.json")], folders=[("--report", tmp_path / "r")])


def test_compare_json_and_plots_at_one_path_are_refused_first(log, tmp_path, capsys):
    x = tmp_path / "X"
    line = _one_line_error(["compare", log, "--json", x, "--plots", x], capsys)
    assert "--json" in line and "--plots" in line
    assert not x.exists()


def test_diagnose_json_and_report_at_one_path_are_refused_before_the_diagnosis(log, tmp_path, capsys):
    x = tmp_path / "X"
    line = _one_line_error(["diagnose", log, "--json", x, "--report", x], capsys)
    assert "--json" in line and "--report" in line
    assert not x.exists()


def test_study_json_over_its_own_trial_log_is_refused(tmp_path, capsys):
    d = tmp_path / "study"
    line = _one_line_error(["study", "delay", "--quick", "--out", d, "--json", d / "trials.jsonl"], capsys)
    assert "trials.jsonl" in line and "--json" in line
    assert not d.exists()


# --- section 2: train --resume ---------------------------------------------------------
@pytest.fixture()
def trained(tmp_path):
    """A run folder as train leaves it at 1000 steps (the checkpoint is never loaded:
    every refusal comes first)."""
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.jsonio import write_config
    from s2r_sysid.randomize.train import CHECKPOINT_CONFIG, TrainConfig

    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "step-000001000.zip").write_bytes(b"not loaded")
    (out / "policy.zip").write_bytes(b"the 1000-step policy")
    config = TrainConfig(out=out, model="nominal", timesteps=1000, control_period=0.02)
    write_config(out / "checkpoints" / CHECKPOINT_CONFIG, config, command="train")
    return out


def test_resume_to_fewer_steps_than_trained_is_refused(trained, capsys):
    line = _one_line_error(["train", "--resume", "--out", trained, "--timesteps", "500", "--no-progress"], capsys)
    assert "--timesteps 500" in line and "1000" in line
    assert (trained / "policy.zip").read_bytes() == b"the 1000-step policy"


@pytest.mark.parametrize("extra, field", [(["--model", "gymnasium"], "--model"), (["--actions", "3"], "--actions"),
                                          (["--seed", "4"], "--seed")])
def test_resume_with_another_option_is_refused_naming_it(trained, extra, field, capsys):
    line = _one_line_error(["train", "--resume", "--out", trained, "--timesteps", "2000", "--no-progress"] + extra,
                           capsys)
    assert f"--resume: {field}" in line and " is " in line
    assert (trained / "policy.zip").read_bytes() == b"the 1000-step policy"


# --- section 4: tracebacks -------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    lambda d, log: ["fit", log, "--out", d / LONG],
    lambda d, log: ["fit", d / f"{LONG}.mcap"],
    lambda d, log: ["train", "--out", d / LONG, "--timesteps", "10"],
    lambda d, log: ["evaluate", "--policy", d / f"{LONG}.zip", "--rig", "bench"],
    lambda d, log: ["evaluate", "--policy", f"lqr:{log}", "--rig", "bench", "--json", d / f"{LONG}.json"],
    lambda d, log: ["render", log, "--out", d / f"{LONG}.gif"],
    lambda d, log: ["rig", "run", "--preset", "ideal", "--duration", "1", "--out", d / f"{LONG}.mcap"],
    lambda d, log: ["log", "info", d / f"{LONG}.mcap"],
    lambda d, log: ["log", "info", log, "--json", d / f"{LONG}.json"],
], ids=["fit-out", "fit-log", "train", "evaluate-policy", "evaluate-json", "render", "rig-run", "log-info",
        "log-info-json"])
def test_a_name_too_long_for_the_file_system_is_one_line(argv, log, tmp_path, capsys):
    if argv(tmp_path, log)[0] == "train":
        pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    line = _one_line_error(argv(tmp_path, log), capsys)
    assert "too long" in line
    assert sorted(os.listdir(tmp_path)) == []


def _cli(env_extra, *args):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_extra)
    return subprocess.run([sys.executable, "-m", "s2r_sysid", *args], capture_output=True, text=True, env=env,
                          timeout=120)


@pytest.mark.parametrize("args", [("--help",), ("log", "info", "none.mcap")])
def test_a_misspelt_mujoco_gl_is_one_line_naming_the_valid_values(args):
    proc = _cli({"MUJOCO_GL": "osmesaa"}, *args)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    line = proc.stderr.strip()
    assert len(line.splitlines()) == 1 and "MUJOCO_GL" in line and "osmesaa" in line
    assert "glfw, glx, egl, osmesa" in line


def test_mujoco_gl_check_takes_what_mujoco_takes():
    for ok in ("egl", " OSMesa ", "glfw", "", "disable"):
        assert mujoco_gl_error({"MUJOCO_GL": ok}) is None, ok
    assert mujoco_gl_error({}) is None
    assert "osmesaa" in mujoco_gl_error({"MUJOCO_GL": "osmesaa"})


@pytest.mark.parametrize("argv", [
    ["record", "--port", "/dev/null", "--experiment", "swing", "--log", "x.mcap", "--seed", "-1"],
    ["render", "--policy", "p.zip", "--rig", "bench", "--out", "x.gif", "--seed", "-1"],
    ["validate", "--seed", "-1"],
    ["fit", "x.mcap", "--seed", "4294967296"],
], ids=["record", "render", "validate", "fit-too-big"])
def test_a_negative_seed_is_refused_at_the_option(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = _argparse_error(argv, capsys)
    assert "--seed" in err and "[0, 4294967295]" in err
    assert os.listdir(tmp_path) == []


def test_library_configs_refuse_a_negative_seed():
    from s2r_sysid.diagnose.validate import ValidateConfig
    from s2r_sysid.render.replay import RenderConfig

    with pytest.raises(S2RError, match="--seed -1"):
        ValidateConfig(seed=-1)
    with pytest.raises(S2RError, match="--seed -1"):
        RenderConfig(out="x.gif", policy="p.zip", rig="bench", seed=-1)


# --- section 4: unclear errors ---------------------------------------------------------
@pytest.mark.parametrize("size", ["0x0", "15x15", "100000x100000"])
def test_render_size_out_of_range_says_the_range(size):
    from s2r_sysid.sim.view import parse_size

    with pytest.raises(S2RError, match=r"outside 16x16 \.\. 1920x1080"):
        parse_size(size)
    with pytest.raises(S2RError, match="expected WIDTHxHEIGHT"):
        parse_size("640by480")


def test_a_folder_or_fifo_given_as_an_input_file_is_named_as_such(log, tmp_path, capsys):
    folder = tmp_path / "logs"
    folder.mkdir()
    assert "is a folder" in _one_line_error(["log", "info", folder], capsys)
    assert "is a folder" in _one_line_error(["compare", log, "--params", folder], capsys)
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    assert "not a regular file" in _one_line_error(["fit", fifo, "--out", tmp_path / "fit"], capsys)
    with pytest.raises(S2RError, match="not found"):
        check_input_file(tmp_path / "none.json", what="fit result")


def test_a_nan_prior_blames_the_value_not_the_std(log, capsys):
    line = _one_line_error(["fit", log, "--prior", "mass_cart=nan+-1"], capsys)
    assert "value nan" in line and "std" not in line


def test_a_ray_address_that_does_not_resolve_is_one_line_before_anything_is_written(tmp_path, capsys):
    d = tmp_path / "study"
    line = _one_line_error(["study", "delay", "--quick", "--ray", "nowhere.invalid:1234", "--out", d], capsys)
    assert "--ray nowhere.invalid:1234" in line and "resolve" in line
    assert not d.exists()


def test_a_ray_address_where_nothing_listens_is_one_line():
    from s2r_sysid.study.trials import check_ray_address

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(S2RError, match=f"cannot connect to 127.0.0.1 port {port}"):
        check_ray_address(f"127.0.0.1:{port}", timeout=2.0)
    with pytest.raises(S2RError, match="expected local, auto or HOST:PORT"):
        check_ray_address("nowhere")
    check_ray_address("local")


# --- section 4: leftovers ----------------------------------------------------------------
def test_no_leftovers_removes_only_what_the_failed_block_made(tmp_path):
    keep = tmp_path / "kept"
    keep.mkdir()
    with pytest.raises(S2RError):
        with no_leftovers(tmp_path / "a" / "b", keep, files=[tmp_path / "x.partial"]):
            (tmp_path / "a" / "b" / "c").mkdir(parents=True)
            (tmp_path / "x.partial").write_text("half")
            raise S2RError("refused")
    assert sorted(os.listdir(tmp_path)) == ["kept"]
    with pytest.raises(KeyboardInterrupt):
        with no_leftovers(tmp_path / "study"):
            (tmp_path / "study").mkdir()
            (tmp_path / "study" / "trials.jsonl").write_text("{}\n")  # a result: kept
            raise KeyboardInterrupt
    assert (tmp_path / "study" / "trials.jsonl").is_file()


def test_train_that_refuses_its_input_leaves_no_folder(tmp_path, monkeypatch):
    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from s2r_sysid.randomize import train as train_mod

    def refuse(*a, **k):
        raise S2RError("the environment refuses these options")

    monkeypatch.setattr(train_mod, "make_env", refuse)
    out = tmp_path / "new" / "run"
    with pytest.raises(S2RError, match="refuses"):
        train_mod.run_train(train_mod.TrainConfig(out=out, model="nominal", timesteps=10, progress=False),
                            stream=None)
    assert os.listdir(tmp_path) == []


def test_study_that_fails_before_a_trial_leaves_no_folder(tmp_path, monkeypatch):
    from s2r_sysid.study import sweeps, trials

    def refuse(*a, **k):
        raise S2RError("no trial could start")

    monkeypatch.setattr(trials, "run_trials", refuse)
    out = tmp_path / "study"
    with pytest.raises(S2RError, match="no trial"):
        sweeps.run_study(sweeps.StudyConfig(study="delay", out=out, quick=True, workers=1), stream=None)
    assert os.listdir(tmp_path) == []


def test_a_failed_log_import_leaves_no_partial_and_no_folder(tmp_path, monkeypatch, capsys):
    from s2r_sysid.logio.writer import LogWriter

    csv = tmp_path / "run.csv"
    csv.write_text("time,x,theta,u\n" + "".join(f"{k * 0.02:.2f},0.0,3.1,0.1\n" for k in range(50)))
    calls = {"n": 0}
    real = LogWriter.measurement

    def fail_late(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 10:
            raise S2RError("the disk is full (simulated)")
        return real(self, *a, **k)

    monkeypatch.setattr(LogWriter, "measurement", fail_late)
    out = tmp_path / "imported"
    _one_line_error(["log", "import", csv, "--map", "time=time,x=x,theta=theta,u=u", "--no-sign-check",
                     "--out", out], capsys)
    assert os.listdir(tmp_path) == ["run.csv"]


def test_log_import_refuses_a_time_beyond_int64_nanoseconds(tmp_path, capsys):
    csv = tmp_path / "run.csv"
    csv.write_text("time,x,theta,u\n0.02,0,3.1,0\n0.04,0,3.1,0\n0.06,0,3.1,0\n1e11,0,3.1,0\n")
    line = _one_line_error(["log", "import", csv, "--map", "time=time,x=x,theta=theta,u=u", "--no-sign-check",
                            "--no-unit-check", "--out", tmp_path / "imported"], capsys)
    assert "row 4" in line and "1e+11" in line
    assert os.listdir(tmp_path) == ["run.csv"]


# --- Done when: every --help shows its defaults -----------------------------------------
def test_every_option_with_a_default_shows_it_in_help():
    import argparse

    from s2r_sysid.cli import build_parser
    from s2r_sysid.cli.common import _has_default

    missing = []
    stack = [("s2r-sysid", build_parser())]
    while stack:
        name, p = stack.pop()
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                stack.extend((f"{name} {k}", v) for k, v in a.choices.items())
            elif _has_default(a) and a.help is not argparse.SUPPRESS and "default" not in (a.help or "").lower():
                missing.append(f"{name} {a.option_strings or a.dest}")
        if not any(isinstance(a, argparse._SubParsersAction) for a in p._actions):
            text = p.format_help()
            for a in p._actions:
                if _has_default(a) and a.option_strings and "%(default)s" in (a.help or ""):
                    assert f"default: {a.default}" in " ".join(text.split()), (name, a.option_strings)
    assert not missing, missing


def test_bench_transfer_json_inside_its_work_folder_path_is_refused_first(tmp_path, capsys):
    x = tmp_path / "X"
    line = _one_line_error(["bench", "transfer", "--quick", "--json", x, "--work", x / "sub"], capsys)
    assert "--json" in line and "--work" in line
    assert os.listdir(tmp_path) == []
