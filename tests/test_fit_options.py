"""``FitOptions``: one frozen record of every fit option, passed on by diagnose/select/
validate; the keyword call of ``fit_episodes`` still works and means the same fit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from s2r_sysid.identify import FitOptions
from s2r_sysid.identify.fit import fit_episodes
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate

QUICK = dict(effects="cart_viscous", robust=False, analyse_fit=False, max_windows=12, max_iter=30, seed=4)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    path = tmp_path_factory.mktemp("fitopt") / "clean.mcap"
    simulate(RigConfig(out=path, preset="ideal", experiment="swing", duration=8.0, seed=5,
                       overrides={"cart_viscous": 1.5}))
    return read_log(path).episodes


def test_options_is_frozen_and_exported():
    from s2r_sysid.identify import fit as fit_mod

    opt = FitOptions(**QUICK)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opt.solver = "scipy"
    assert fit_mod.FitOptions is FitOptions and "FitOptions" in fit_mod.__all__


def test_options_and_keywords_give_the_same_fit(episodes):
    a = fit_episodes(episodes, options=FitOptions(**QUICK), progress=None)
    b = fit_episodes(episodes, progress=None, **QUICK)
    assert a.problem.windows.n == b.problem.windows.n == 12
    assert a.values == b.values
    # a keyword replaces that field of ``options``
    c = fit_episodes(episodes, options=FitOptions(**{**QUICK, "max_windows": 40}), max_windows=12, progress=None)
    assert c.values == a.values
    assert a.result.effects == ("cart_viscous",)
    assert np.isfinite(a.values["cart_viscous"])


def test_unanalysed_fit_without_a_known_mass_reports_the_anchor(episodes):
    """analyse_fit=False with no mass or force known (the scale anchor, mass_pole, is not
    moved by the solver): the result holds every parameter (was a KeyError)."""
    out = fit_episodes(episodes, progress=None, use_metadata=False, **{**QUICK, "max_windows": 4})
    anchor = out.result.param("mass_pole")
    assert "mass_pole" not in out.problem.free and anchor.value == out.values["mass_pole"]
    assert (anchor.lower, anchor.upper) == (out.problem.catalogue.parameter("mass_pole").lower,
                                            out.problem.catalogue.parameter("mass_pole").upper)


def test_unknown_keyword_is_a_type_error(episodes):
    with pytest.raises(TypeError, match="max_iters"):
        fit_episodes(episodes, max_iters=3, progress=None)


def test_selection_passes_its_options_to_every_fit(monkeypatch):
    """forward_selection hands one FitOptions to each fold's fit (effects/start per fit)."""
    from s2r_sysid.diagnose import select

    seen = []

    def fake_fit(train, *, options, progress, cache=None):
        seen.append(options)
        raise RuntimeError("stop")

    monkeypatch.setattr("s2r_sysid.identify.fit.fit_episodes", fake_fit)
    opt = select.selection_fit_options(solver="scipy", max_windows=7, seed=9)
    assert (opt.threads, opt.max_iter, opt.solver, opt.max_windows, opt.seed) == (1, 60, "scipy", 7, 9)
    task = select._Task(0, (), None, ("latency",), {"latency": 0.01}, opt)
    with pytest.raises(RuntimeError, match="stop"):
        select._run_task(task)
    assert seen[0].effects == ("latency",) and seen[0].start == {"latency": 0.01}
    assert seen[0].solver == "scipy" and seen[0].max_windows == 7 and seen[0].seed == 9
    # a model's folds run as one job and share one FunctionCache (same window structure)
    from s2r_sysid.identify.casadi_fit import FunctionCache

    runs = []
    monkeypatch.setattr(select, "_run_task", lambda t, *, cache=None: runs.append((t.fold, cache)) or t.fold)
    assert select._run_job((task, dataclasses.replace(task, fold=1))) == [0, 1]
    assert isinstance(runs[0][1], FunctionCache) and runs[1][1] is runs[0][1]


# --- FitStatus from the solver's status code ------------------------------------------


def test_status_maps_the_solver_codes():
    from s2r_sysid.identify.result import FitStatus, scipy_status, solver_status

    assert solver_status("Solve_Succeeded") is FitStatus.CONVERGED
    assert solver_status("Solved_To_Acceptable_Level") is FitStatus.ACCEPTABLE
    assert solver_status("Maximum_Iterations_Exceeded") is FitStatus.MAX_ITERATIONS
    assert solver_status("Restoration_Failed") is FitStatus.FAILED
    assert solver_status("Objective_Stalled") is FitStatus.CONVERGED
    assert [scipy_status(c) for c in (-1, 0, 1, 4)] == [FitStatus.FAILED, FitStatus.MAX_ITERATIONS,
                                                         FitStatus.CONVERGED, FitStatus.CONVERGED]


@pytest.mark.parametrize("solver", ["casadi", "scipy"])
def test_iteration_cap_is_reported_as_such(episodes, solver):
    """One iteration: the solver's own code says max_iterations (with or without analysis)."""
    from s2r_sysid.identify.result import FitStatus

    for analyse_fit in (False, True):
        out = fit_episodes(episodes, progress=None, **{**QUICK, "max_iter": 1, "solver": solver,
                                                       "analyse_fit": analyse_fit})
        assert out.result.status is FitStatus.MAX_ITERATIONS, (solver, analyse_fit)


def test_status_is_the_solvers_not_its_message(episodes, monkeypatch):
    """A message that mentions a maximum does not make a failed solve "max_iterations"."""
    from s2r_sysid.identify import casadi_fit
    from s2r_sysid.identify.result import FitStatus

    real = casadi_fit.solve

    def failing(*args, **kw):
        out = real(*args, **kw)
        return dataclasses.replace(out, converged=False, message="step size below the maximum precision",
                                   status=FitStatus.FAILED)

    monkeypatch.setattr(casadi_fit, "solve", failing)
    out = fit_episodes(episodes, progress=None, **{**QUICK, "analyse_fit": True})
    assert out.result.status is FitStatus.FAILED


def test_x_weight_divides_the_x_residual_scale(episodes):
    """``x_weight``: the solver's x scale is the noise level divided by it (theta's
    unchanged), the reported noise levels are not, and the fit moves; out of range: one
    line naming the option."""
    from s2r_sysid.errors import S2RError

    quick = {**QUICK, "max_windows": 6, "max_iter": 15}
    a = fit_episodes(episodes, progress=None, **quick)
    b = fit_episodes(episodes, progress=None, x_weight=4.0, **quick)
    assert b.problem.sigma[0] == pytest.approx(a.problem.sigma[0] / 4.0, rel=1e-12)
    assert b.problem.sigma[1] == a.problem.sigma[1] and b.result.noise == a.result.noise
    assert b.values["cart_viscous"] != a.values["cart_viscous"]
    with pytest.raises(S2RError, match=r"--x-weight 0: must be in \[0.01, 100\]"):
        fit_episodes(episodes, progress=None, x_weight=0, **quick)
