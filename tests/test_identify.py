"""Identification: simulate from known parameters, fit, assert recovery.

The data come from the virtual rig (MuJoCo engine unless a test says otherwise) and the
fit uses the analytic CasADi model, so these tests also hold the two realisations
together. Tolerances (issue 4): identifiable ratios within 5%, friction within 10%,
latency within 5 ms.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify import casadi_fit, scipy_fit
from s2r_sysid.identify.fit import FunctionCache, fit_episodes
from s2r_sysid.identify.problem import build_problem, noise_sigma
from s2r_sysid.identify.result import read_fit
from s2r_sysid.identify.windows import make_windows, predict
from s2r_sysid.logio.episode import Episode
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate
from s2r_sysid.sim.mujoco_model import load_params

CAT = builtin_catalogue()


def rig_log(tmp_path_factory, name, *, preset="ideal", duration=40.0, seed=1, overrides=None, engine="mujoco",
            experiment="mixed"):
    path = tmp_path_factory.mktemp("rig") / f"{name}.mcap"
    res = simulate(RigConfig(out=path, preset=preset, experiment=experiment, duration=duration, seed=seed,
                             overrides=overrides or {}, engine=engine))
    return path, read_log(path), res.truth


def ratio(values, num):
    return values[num] / (values["mass_cart"] + values["mass_pole"])


def assert_ratios(values, truth, tol=0.05):
    for num in ("force_max", "mass_pole"):
        got, want = ratio(values, num), ratio(truth, num)
        assert abs(got / want - 1) < tol, (num, got, want)
    assert abs(values["pole_length"] / truth["pole_length"] - 1) < tol


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return rig_log(tmp_path_factory, "clean")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    return rig_log(tmp_path_factory, "bench", preset="bench", duration=30.0, seed=2)


def test_clean_rig_recovers_ratios_without_masses(clean):
    _, log, truth = clean
    out = fit_episodes(log.episodes, effects="none", use_metadata=False, progress=None)
    assert_ratios(out.values, truth)
    res = out.result
    # no mass known: the scale direction is reported, not printed as a number
    for name in ("mass_cart", "mass_pole", "force_max"):
        p = res.param(name)
        assert not p.identifiable and p.std is None
    assert res.param("pole_length").identifiable and res.param("pole_length").std > 0
    ratios = {r.name: r for r in res.ratios}
    assert abs(ratios["force_max/mass_total"].value / ratio(truth, "force_max") - 1) < 0.05
    assert ratios["force_max/mass_total"].std is not None
    assert any("ratios" in n for n in res.notes)
    # the Fisher information has a null direction spanning the masses and the force
    assert out.identifiability.null_directions
    assert {"mass_cart", "force_max"} <= set(out.identifiability.null_directions[0])


def test_metadata_masses_are_priors_that_set_the_scale(clean):
    _, log, truth = clean
    out = fit_episodes(log.episodes, effects="none", progress=None)
    res = out.result
    cart = res.param("mass_cart")
    assert not cart.fixed and cart.source.startswith("fit with prior (rig metadata")
    assert cart.prior.mean == truth["mass_cart"] and cart.prior.std == pytest.approx(0.05 * truth["mass_cart"])
    # the scale comes from the priors: no null direction is left, every mass has a std
    assert not out.identifiability.null_directions
    assert cart.identifiable and 0 < cart.std <= cart.prior.std
    assert res.param("force_max").identifiable
    assert abs(res.param("force_max").value / truth["force_max"] - 1) < 0.02


@pytest.mark.parametrize("effect,overrides,check", [
    ("cart_coulomb", {"cart_coulomb": 0.5}, lambda v, t: abs(v["cart_coulomb"] / t["cart_coulomb"] - 1) < 0.10),
    ("latency", {"latency": 0.06}, lambda v, t: abs(v["latency"] - t["latency"]) < 0.005),
    ("motor_lag", {"motor_tau": 0.06}, lambda v, t: abs(v["motor_tau"] / t["motor_tau"] - 1) < 0.10),
])
def test_single_effect_recovery(tmp_path_factory, effect, overrides, check):
    _, log, truth = rig_log(tmp_path_factory, effect, overrides=overrides, seed=4, duration=20.0)
    out = fit_episodes(log.episodes, effects=effect, progress=None)
    assert check(out.values, truth), (effect, out.values, truth)
    assert_ratios(out.values, truth)


@pytest.fixture(scope="module")
def bench_fit(bench):
    """The bench log fitted with every effect on (shared: one fit, several checks)."""
    return fit_episodes(bench[1].episodes, effects="all", progress=None)


def test_combination_recovery_mujoco_data_analytic_fit(bench, bench_fit):
    """The bench preset: viscous + dry friction, pivot damping, motor lag, latency."""
    _, log, truth = bench
    out = bench_fit
    v = out.values
    assert_ratios(v, truth)
    for name in ("cart_viscous", "cart_coulomb", "pivot_damping"):
        assert abs(v[name] / truth[name] - 1) < 0.10, (name, v[name], truth[name])
    assert abs(v["latency"] - truth["latency"]) < 0.005
    assert abs(v["motor_tau"] / truth["motor_tau"] - 1) < 0.10
    # effects the rig does not have come out near zero
    assert v["deadband"] < 0.02 and abs(v["gyro_bias"]) < 1e-3
    assert out.result.train_rmse.x < 2e-3


def test_analytic_engine_data(tmp_path_factory):
    """Data from the analytic engine (the fit's own realisation) recover exactly too."""
    _, log, truth = rig_log(tmp_path_factory, "analytic", preset="bench", engine="analytic", duration=40.0,
                            seed=5, overrides={"deadband": 0.12})
    out = fit_episodes(log.episodes, effects="cart_viscous,cart_coulomb,pivot_damping,motor_lag,latency,deadband",
                       progress=None)
    v = out.values
    for name in ("cart_viscous", "cart_coulomb"):
        assert abs(v[name] / truth[name] - 1) < 0.05
    assert abs(v["deadband"] - truth["deadband"]) < 0.01
    assert abs(v["latency"] - truth["latency"]) < 0.003


def test_scipy_reaches_the_casadi_answer(tmp_path_factory):
    _, log, truth = rig_log(tmp_path_factory, "solvers", overrides={"cart_viscous": 1.5, "latency": 0.04},
                            duration=30.0, seed=6)
    kw = dict(effects="cart_viscous,latency", progress=None)
    a = fit_episodes(log.episodes, solver="casadi", **kw)
    b = fit_episodes(log.episodes, solver="scipy", **kw)
    for name in ("pole_length", "force_max", "cart_viscous", "latency"):
        assert abs(a.values[name] - b.values[name]) <= 1e-3 * max(abs(a.values[name]), 1e-2), name
    assert b.result.solver == "scipy"


def test_casadi_and_numpy_residuals_agree(bench):
    """The CasADi window function and the numpy realisation compute the same residuals."""
    _, log, _ = bench
    w = make_windows(log.episodes[:3], window_s=0.4)
    eff = CAT.names
    start = CAT.nominal().replace(latency=0.03, deadband=0.1, gyro_bias=0.01)
    prob = build_problem(CAT, w, effects=eff, start=start, free=("force_max", "latency", "deadband"),
                         guess=w.initial_guess(), sigma=noise_sigma(w), latency_bracket=(0.0, 0.08))
    nlp = casadi_fit.build_nlp(prob, threads=1)
    rng = np.random.default_rng(0)
    xi = rng.normal(0, 0.2, prob.n_free)
    zeta = rng.normal(0, 0.5, (w.n, 4))
    r_ca = casadi_fit.jacobian_blocks(prob, nlp, xi, zeta, threads=1)[0]
    r_np = scipy_fit.residuals(prob, xi, zeta)
    np.testing.assert_allclose(r_ca, r_np, rtol=1e-8, atol=1e-8)


def test_same_input_same_result(clean):
    _, log, _ = clean
    a = fit_episodes(log.episodes, effects="cart_viscous", progress=None, seed=3)
    b = fit_episodes(log.episodes, effects="cart_viscous", progress=None, seed=3)
    assert a.values == b.values


def test_function_cache_is_reused_by_the_same_structure_and_changes_nothing(clean):
    """fit_episodes(cache=FunctionCache()): a second fit of the same structure (other
    windows) builds no CasADi window function, another structure builds its own, and
    every answer is the one of a fit without the cache, bit for bit."""
    _, log, _ = clean
    kw = dict(progress=None, max_windows=4, analyse_fit=False, robust=False)
    cache = FunctionCache()
    runs = [("cart_viscous", 0), ("cart_viscous", 1), ("none", 0)]
    with_cache = [fit_episodes(log.episodes, effects=e, seed=s, cache=cache, **kw) for e, s in runs]
    assert (cache.misses, cache.hits, len(cache)) == (2, 1, 2)
    for (e, s), got in list(zip(runs, with_cache))[1:]:  # the fit that found its structure, and another
        want = fit_episodes(log.episodes, effects=e, seed=s, **kw)
        assert got.values == want.values and np.array_equal(got.states, want.states), (e, s)
    assert with_cache[0].values != with_cache[1].values  # other windows: another fit
    with pytest.raises(ValueError, match="max_entries = 0"):
        FunctionCache(max_entries=0)


def _episode(u, x, *, duration=5.0, period=0.02):
    t = np.arange(0, duration, period)
    return Episode("bad.mcap", 0, 0, t, np.broadcast_to(u, t.shape).astype(float), t.copy(),
                   np.broadcast_to(x, t.shape).astype(float) + 0 * t, np.full(t.shape, np.pi))


@pytest.mark.parametrize("episode,message", [
    (Episode("bad.mcap", 0, 0, np.array([]), np.array([]), np.arange(0, 5, 0.02), np.zeros(250),
             np.full(250, np.pi)), "no /cartpole/command"),
    (_episode(0.5, 0.0, duration=1.0), "at least 2 s"),
    (_episode(0.0, 0.0), "every logged command is 0"),
    (_episode(0.5, 0.01), "never moves"),
])
def test_bad_input_explains_what_cannot_be_identified(episode, message):
    with pytest.raises(S2RError, match=message) as exc:
        fit_episodes([episode], progress=None)
    assert "\n" not in str(exc.value)


def test_fix_errors_name_the_parameter(clean):
    _, log, _ = clean
    with pytest.raises(S2RError, match="unknown parameter 'mass_kart'"):
        fit_episodes(log.episodes, fixed={"mass_kart": 1.0}, progress=None)
    with pytest.raises(S2RError, match=r"mass_pole = -1 is outside its bounds \[0.005, 5\] kg"):
        fit_episodes(log.episodes, fixed={"mass_pole": -1.0}, progress=None)
    with pytest.raises(S2RError, match="not in --effects"):
        fit_episodes(log.episodes, effects="none", fixed={"latency": 0.02}, progress=None)


def test_cli_fit_writes_contract_outputs(clean, tmp_path, capsys):
    path, log, truth = clean
    out = tmp_path / "fit"
    held = simulate(RigConfig(out=tmp_path / "held.mcap", preset="ideal", experiment="mixed", duration=10.0,
                              seed=7)).path  # --heldout must not be a training log
    rc = main(["fit", str(path), "--effects", "cart_viscous", "--out", str(out), "--heldout", str(held)])
    assert rc == 0
    doc = json.loads((out / "identified.json").read_text())
    assert doc["format"] == "s2r-fit/1"
    assert set(doc) >= {"format", "params", "effects", "metrics", "logs", "solver", "seconds"}
    assert set(doc["params"]) == {p.name for p in CAT.parameters}
    for v in doc["params"].values():
        assert set(v) >= {"value", "std", "identifiable", "fixed", "at_bound"}
    assert doc["effects"] == ["cart_viscous"]
    assert doc["metrics"]["heldout_rmse"] is not None and doc["metrics"]["train_rmse"]["x"] > 0
    # the identified model loads back with the fitted values
    params = load_params(out / "cartpole.identified.xml")
    assert params["pole_length"] == pytest.approx(doc["params"]["pole_length"]["value"])
    assert read_fit(out / "identified.json").effects == ("cart_viscous",)
    assert (out / "fit.config.json").is_file()
    text = capsys.readouterr().out
    assert "pole_length" in text and "+-" in text


def test_cli_fit_bad_fix_is_one_line(clean, capsys):
    path, _, _ = clean
    rc = main(["fit", str(path), "--fix", "latency=5"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "latency" in err and "[0, 1]" in err


def test_fitted_model_reproduces_windows(bench_fit):
    """Open-loop predictions of the identified model stay within a few mm / mrad."""
    out = bench_fit
    w = out.problem.windows
    pred = predict(w, out.values, CAT.active(out.result.effects), out.states)
    err = np.where(w.mask[..., None], pred - w.y, np.nan)
    assert np.sqrt(np.nanmean(err[..., 0] ** 2)) < 2e-3
    assert np.sqrt(np.nanmean(err[..., 1] ** 2)) < 1e-2


def test_mujoco_check_reproduces_the_fit(tmp_path_factory):
    """The identified MJCF, rolled out with mujoco.rollout, reproduces the fitted windows
    (gyro drift included: it runs on time since episode start)."""
    from s2r_sysid.identify.mujoco_check import mujoco_check

    _, log, _ = rig_log(tmp_path_factory, "check", preset="bench", duration=20.0, seed=9,
                        overrides={"gyro_bias": 0.02})
    out = fit_episodes(log.episodes, effects="all", progress=None, max_windows=30)
    c = mujoco_check(out.problem.windows, out.values, out.result.effects, out.states, track_half_length=0.4)
    assert c.windows > 10
    assert c.rmse_mujoco_vs_analytic.x < 3e-3 and c.rmse_mujoco_vs_analytic.theta < 1e-2
    assert c.rmse_mujoco_vs_data.theta < 1.5e-2
