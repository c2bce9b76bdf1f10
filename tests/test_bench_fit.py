"""``s2r-sysid bench fit --solver ...``: the solver list, and the side-by-side report of
several solvers on the same logs (wall time as a ratio to CasADi's, errors vs truth).
No timing thresholds: the figures are reported, not asserted."""

from __future__ import annotations

import json

import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.bench import (ALL_SOLVERS, BenchFitComparison, BenchFitConfig, BenchFitResult,
                                      parse_solvers, run_bench_fit)


def test_parse_solvers_puts_casadi_first():
    assert parse_solvers("all") == ALL_SOLVERS == ("casadi", "scipy", "mujoco")
    assert parse_solvers("mujoco, casadi") == ("casadi", "mujoco")
    assert parse_solvers("scipy") == ("scipy",)


@pytest.mark.parametrize("spec,match", [
    ("ipopt", "unknown solver 'ipopt'"),
    ("casadi,casadi", "named twice"),
    (" , ", "expected all"),
])
def test_bad_solver_lists_give_one_line_errors(spec, match):
    with pytest.raises(S2RError, match=match) as exc:
        parse_solvers(spec)
    assert "\n" not in str(exc.value) and "--solver" in str(exc.value)


def _run(solver, wall, fit):
    errors = {"force_max": {"truth": 6.0, "fit": fit, "error": fit - 6.0, "relative": (fit - 6.0) / 6.0},
              "gyro_bias": {"truth": 0.0, "fit": 1e-4, "error": 1e-4, "relative": None}}
    return BenchFitResult(40.0, 69, wall, 0.5, 10, "converged", errors, solver)


def test_comparison_reports_ratios_and_errors_side_by_side():
    cmp = BenchFitComparison((_run("casadi", 2.0, 6.06), _run("scipy", 6.0, 5.94), _run("mujoco", 10.0, 6.0)))
    assert cmp.wall_ratios() == {"casadi": 1.0, "scipy": 3.0, "mujoco": 5.0}
    table = cmp.table()
    assert "x casadi" in table and "5.00" in table
    row = next(line for line in table.splitlines() if line.strip().startswith("force_max"))
    assert row.split()[2:] == ["+1.00%", "-1.00%", "+0.00%"]
    doc = cmp.to_json()
    assert doc["solvers"] == ["casadi", "scipy", "mujoco"] and doc["wall_ratio_vs_casadi"]["scipy"] == 3.0
    assert doc["runs"]["mujoco"]["errors"]["force_max"]["fit"] == 6.0
    # without a CasADi run there is no ratio
    assert BenchFitComparison((_run("scipy", 1.0, 6.0), _run("mujoco", 2.0, 6.0))).wall_ratios() == \
        {"scipy": None, "mujoco": None}


def test_bad_duration_is_refused():
    with pytest.raises(S2RError, match="--duration 1.0"):
        run_bench_fit(BenchFitConfig(duration=1.0))


def test_cli_bench_fit_compares_solvers_on_the_same_logs(tmp_path, capsys):
    """Two solvers, 5 s of data (the least --duration takes): one table, one JSON with both runs on the
    same windows."""
    out = tmp_path / "fit.json"
    assert main(["bench", "fit", "--duration", "5", "--solver", "scipy,casadi", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "every solver on the same logs" in text and "x casadi" in text
    doc = json.loads(out.read_text())
    assert doc["solvers"] == ["casadi", "scipy"] and doc["wall_ratio_vs_casadi"]["casadi"] == 1.0
    runs = doc["runs"]
    assert runs["casadi"]["windows"] == runs["scipy"]["windows"] == doc["windows"] > 0
    assert set(runs["casadi"]["errors"]) == set(runs["scipy"]["errors"])
    for run in runs.values():
        assert run["wall_s"] > 0 and run["status"] in ("converged", "acceptable")
