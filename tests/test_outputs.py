"""Outputs: never an input, never an existing recording without ``--force``, checked
before the work (one line, nothing computed), written atomically."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, run_rig

#: What each command prints once it has started computing (stderr or stdout).
WORK_MARKERS = ("IPOPT iteration", "scipy iteration", "stage 1", "diagnose: fitting", "model ", "wrote ",
                "fit: ", "duration")


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("outputs")
    return run_rig(RigConfig(out=d / "swing.mcap", preset="ideal", experiment="swing", duration=6.0, seed=1))


def refused(capfd, argv, *words) -> str:
    """Run the CLI: exit 2 with a one-line error naming ``words``, and no sign of work."""
    assert main([str(a) for a in argv]) == 2
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("s2r-sysid: error: "), err
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    for m in WORK_MARKERS:
        assert m not in out and m not in err.replace(lines[0], ""), (m, out, err)
    return lines[0]


# --- an output that is an input ---------------------------------------------------------


def test_log_info_json_onto_its_input_is_refused(log, tmp_path, capfd):
    before = digest(log)
    msg = refused(capfd, ["log", "info", log, "--json", log], "--json", log, "input")
    assert "overwrite" in msg
    link = tmp_path / "link.json"
    link.symlink_to(log)
    refused(capfd, ["log", "info", log, "--json", link], "--json", link, "input")
    assert digest(log) == before and read_log(log).complete


def test_compare_json_onto_its_input_is_refused(log, tmp_path, capfd):
    before = digest(log)
    refused(capfd, ["compare", log, "--json", log], "--json", log, "input")
    assert digest(log) == before
    # another recording is not an input, but it is a log: no command overwrites it with JSON
    other = tmp_path / "other.mcap"
    other.write_bytes(log.read_bytes())
    refused(capfd, ["log", "info", log, "--json", other], "--json", "existing recording")
    assert digest(other) == before


# --- existing recordings: --force ---------------------------------------------------------


def test_rig_run_keeps_an_existing_log_unless_forced(tmp_path, capfd):
    out = tmp_path / "rig.mcap"
    args = ["rig", "run", "--preset", "ideal", "--experiment", "swing", "--duration", "2", "--out", out]
    assert main([str(a) for a in args + ["--seed", "1"]]) == 0
    capfd.readouterr()
    before = digest(out)
    refused(capfd, args + ["--seed", "2"], "--out", out, "existing recording", "--force")
    assert digest(out) == before
    assert main([str(a) for a in args + ["--seed", "2", "--force"]]) == 0
    assert digest(out) != before and read_log(out).complete
    assert not (tmp_path / "rig.mcap.partial").exists()


def test_log_import_keeps_existing_logs_unless_forced(log, tmp_path, capfd):
    ep = read_log(log).episodes[0]
    csv = tmp_path / "rec.csv"
    csv.write_text("time,x,theta,u\n" + "".join(f"{t!r},{x!r},{th!r},{u!r}\n" for t, x, th, u in
                                               zip(ep.t_meas.tolist(), ep.x.tolist(), ep.theta.tolist(),
                                                   ep.u.tolist())))
    args = ["log", "import", csv, "--map", "time=time,x=x,theta=theta,u=u", "--no-sign-check", "--out", tmp_path]
    assert main([str(a) for a in args]) == 0
    capfd.readouterr()
    made = tmp_path / "rec.mcap"
    before = digest(made)
    refused(capfd, args + ["--rig", "who=me"], "--out", made, "existing recording", "--force")
    assert digest(made) == before
    assert main([str(a) for a in args + ["--rig", "who=me", "--force"]]) == 0
    assert read_log(made).rig.get("who") == "me"


# --- output paths checked before the work -----------------------------------------------


def test_fit_out_that_cannot_be_a_folder_is_refused_before_the_fit(log, tmp_path, capfd):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    refused(capfd, ["fit", log, "--out", a_file], "--out", a_file, "not a folder")
    refused(capfd, ["fit", log, "--out", a_file / "sub"], "--out", a_file, "not a folder")
    refused(capfd, ["fit", log, "--out", "/proc/s2r-fit"], "--out", "/proc")
    refused(capfd, ["fit", log, "--out", "/proc/self/fit"], "--out", "/proc")
    d = tmp_path / "fit"
    (d / "identified.json").mkdir(parents=True)
    refused(capfd, ["fit", log, "--out", d], "--out", "identified.json", "folder")
    assert a_file.read_text() == "x"


def test_log_info_json_bad_paths(log, tmp_path, capfd):
    refused(capfd, ["log", "info", log, "--json", tmp_path], "--json", tmp_path, "folder")
    refused(capfd, ["log", "info", log, "--json", "/proc/s2r.json"], "--json", "/proc")
    a_file = tmp_path / "f"
    a_file.write_text("")
    refused(capfd, ["log", "info", log, "--json", a_file / "x.json"], "--json", "not a folder")
    refused(capfd, ["log", "info", log, "--json", "/dev/null"], "--json", "not a regular file")


def test_compare_bad_json_and_plots_paths(log, tmp_path, capfd):
    a_file = tmp_path / "f"
    a_file.write_text("keep")
    refused(capfd, ["compare", log, "--json", tmp_path], "--json", "folder")
    refused(capfd, ["compare", log, "--json", "/proc/c.json"], "--json", "/proc")
    refused(capfd, ["compare", log, "--json", a_file / "c.json"], "--json", "not a folder")
    refused(capfd, ["compare", log, "--plots", a_file], "--plots", a_file, "not a folder")
    refused(capfd, ["compare", log, "--plots", "/proc/plots"], "--plots", "/proc")
    refused(capfd, ["compare", log, "--plots", tmp_path / "p", "--json", tmp_path], "--json", "folder")
    assert a_file.read_text() == "keep" and not (tmp_path / "p").exists()


def test_diagnose_bad_json_and_report_paths(log, tmp_path, capfd):
    a_file = tmp_path / "f"
    a_file.write_text("keep")
    refused(capfd, ["diagnose", log, "--json", tmp_path], "--json", "folder")
    refused(capfd, ["diagnose", log, "--json", log], "--json", "input")
    refused(capfd, ["diagnose", log, "--json", "/proc/d.json"], "--json", "/proc")
    refused(capfd, ["diagnose", log, "--report", a_file], "--report", "not a folder")
    refused(capfd, ["diagnose", log, "--report", a_file / "r"], "--report", "not a folder")
    refused(capfd, ["diagnose", log, "--report", "/sys/r"], "--report", "/sys")
    assert a_file.read_text() == "keep"


def test_validate_and_bench_json_checked_first(tmp_path, capfd):
    refused(capfd, ["validate", "--json", tmp_path], "--json", "folder")
    refused(capfd, ["bench", "sim", "--quick", "--json", "/proc/b.json"], "--json", "/proc")
    refused(capfd, ["bench", "fit", "--quick", "--json", tmp_path], "--json", "folder")


# --- the library helpers ---------------------------------------------------------------------


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    from s2r_sysid.jsonio import write_json
    from s2r_sysid.outputs import atomic_write

    p = tmp_path / "result.json"
    p.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as f:
            f.write("half a resu")
            raise RuntimeError("crash midway")
    assert p.read_text() == "old\n"
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(p, "wb") as f:
            f.write(b"\x89PNG...")
            raise KeyboardInterrupt
    assert p.read_text() == "old\n"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["result.json"]  # no temporary file left

    write_json(p, {"a": float("nan")})
    assert p.read_text() == '{\n  "a": null\n}\n'
    assert (p.stat().st_mode & 0o777) == 0o666 & ~_umask()
    target = tmp_path / "target.json"
    target.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_json(link, [1])
    assert link.is_symlink() and target.read_text() == "[\n  1\n]\n"


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_check_output_paths_directly(log, tmp_path):
    from s2r_sysid.outputs import check_output_dir, check_output_file, same_path

    assert same_path(log, Path(os.path.relpath(log)))
    assert check_output_file(tmp_path / "new" / "deeper" / "x.json", option="--json") == \
        tmp_path / "new" / "deeper" / "x.json"
    assert not (tmp_path / "new").exists()  # the check creates nothing
    with pytest.raises(S2RError, match="--out .*input"):
        check_output_dir(log.parent, option="--out", inputs=[log], files=[log.name])
    existing = tmp_path / "x.txt"
    existing.write_text("")
    with pytest.raises(S2RError, match="x.txt: exists; refusing to overwrite it"):
        check_output_file(existing, option="--out", keep_existing=True)
    assert check_output_file(existing, option="--out", keep_existing=True, force=True) == existing


def test_an_unfinished_log_is_kept_beside_the_old_one(log, tmp_path):
    from s2r_sysid.logio.writer import LogWriter
    from s2r_sysid.outputs import existing_files

    out = tmp_path / "run.mcap"
    out.write_bytes(log.read_bytes())
    before = digest(out)
    t0 = 10**18
    with pytest.raises(KeyboardInterrupt) as exc:
        with LogWriter(out) as w:
            w.start_episode(t0, "balance")
            for k in range(100):
                w.measurement(t0 + k * 20_000_000, x=0.0, theta=0.1)
            raise KeyboardInterrupt
    assert digest(out) == before  # the good log is untouched
    partial = tmp_path / "run.mcap.partial"
    assert any(str(partial) in n for n in exc.value.__notes__)
    kept = read_log(partial)
    assert kept.complete and kept.messages["/cartpole/measurement"] == 100
    # a second writer does not overwrite the first one's unfinished data; its close()
    # replaces the old log only then
    kept_digest = digest(partial)
    with LogWriter(out) as w2:
        assert w2.partial_path == tmp_path / "run.mcap.2.partial"
        w2.start_episode(t0, "balance")
        w2.measurement(t0, x=0.0, theta=0.2)
        assert digest(out) == before
    assert not w2.partial_path.exists() and digest(partial) == kept_digest
    assert read_log(out).complete and read_log(out).messages["/cartpole/measurement"] == 1
    # a missing log whose unfinished recording exists: the message says where it is
    (tmp_path / "gone.mcap.partial").write_bytes(partial.read_bytes())
    with pytest.raises(S2RError, match=r"gone.mcap: log file not found \(gone.mcap.partial is an unfinished"):
        existing_files([tmp_path / "gone.mcap"])


def test_the_library_never_imports_the_cli():
    import ast

    root = Path(__file__).resolve().parents[1] / "s2r_sysid"
    bad = []
    for path in root.rglob("*.py"):
        if (root / "cli") in path.parents or path == root / "__main__.py":  # the entry points
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [f"{node.module}.{a.name}" for a in node.names] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.relative_to(root)}: {n}" for n in names if n == "s2r_sysid.cli" or
                    n.startswith("s2r_sysid.cli.")]
    assert not bad, bad
