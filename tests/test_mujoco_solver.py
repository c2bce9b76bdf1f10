"""``--solver mujoco``: the MJCF fitted through ``mujoco.rollout`` with ``mujoco.sysid``.

On a short virtual-rig log (bench preset, viscous cart friction, 10 s) the MuJoCo solver
must reach the CasADi answer and the truth. Tolerances: the identifiable rigid-body
combinations (force_max / total mass, mass_pole / total mass, pole_length) within 1% of
CasADi's and of the truth, the viscous friction within 2% of both (measured on 10 s: 0.4% at
most). The parameters the MJCF does not hold (deadband on the command side, gyro bias on
the measurement side) and the native latency: deadband within 0.005, gyro bias within
2e-4 rad/s, latency within 2 ms of the truth (measured on 10 s: 5e-4, 4e-5, 8e-5). The solver
is deterministic (same answer bit for bit on a rerun of a small problem), and an effect the MJCF cannot
realise is refused with a one-line S2RError.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.effects.base import Effect, EffectKind
from s2r_sysid.errors import S2RError
from s2r_sysid.identify import mujoco_fit
from s2r_sysid.identify.fit import SOLVERS, fit_episodes
from s2r_sysid.identify.problem import build_problem, noise_sigma, soft_l1
from s2r_sysid.identify.windows import make_windows
from s2r_sysid.logio.reader import read_log
from s2r_sysid.params import Parameter
from s2r_sysid.rig.run import RigConfig, simulate


@pytest.fixture(scope="module")
def viscous_log(tmp_path_factory):
    """10 s of the bench preset with viscous cart friction: the log and its truth."""
    path = tmp_path_factory.mktemp("rig") / "viscous.mcap"
    res = simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=10.0, seed=1,
                             effects="cart_viscous"))
    return read_log(path), res.truth


def combos(v):
    total = v["mass_cart"] + v["mass_pole"]
    return {"force_max/total": v["force_max"] / total, "mass_pole/total": v["mass_pole"] / total,
            "pole_length": v["pole_length"], "cart_viscous/total": v["cart_viscous"] / total}


def test_mujoco_is_a_solver():
    assert "mujoco" in SOLVERS


def test_mujoco_reaches_casadi_and_the_truth(viscous_log):
    log, truth = viscous_log
    kw = dict(effects="cart_viscous", progress=None, analyse_fit=False)
    ca, mj = (fit_episodes(log.episodes, solver=s, **kw) for s in ("casadi", "mujoco"))
    assert mj.result.solver == "mujoco" and mj.result.status.value in ("converged", "acceptable")
    got, ref, want = combos(mj.values), combos(ca.values), combos(truth)
    for name, tol in (("force_max/total", 0.01), ("mass_pole/total", 0.01), ("pole_length", 0.01),
                      ("cart_viscous/total", 0.02)):
        assert abs(got[name] / ref[name] - 1) < tol, (name, got[name], ref[name])
        assert abs(got[name] / want[name] - 1) < tol, (name, got[name], want[name])
    # the window states were estimated, not left at the local-fit guesses
    assert np.abs(mj.states - mj.problem.guess).max() > 0


def test_command_and_sensor_side_parameters(tmp_path_factory):
    """Deadband and gyro bias (no MJCF field) and the native latency are recovered."""
    path = tmp_path_factory.mktemp("rig") / "side.mcap"
    eff = "deadband,gyro_bias,latency"
    res = simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=10.0, seed=3, effects=eff,
                             overrides={"deadband": 0.1, "gyro_bias": 0.015}))
    log = read_log(path)
    # 12 of the log's 19 windows (an even subsample); errors measured: deadband 2e-5, gyro
    # bias 4e-5 rad/s, latency 0.13 ms, force_max 0.1% (all 19: 5e-4, 4e-5, 0.08 ms, 0.2%),
    # at 55% of the CPU
    v = fit_episodes(log.episodes, effects=eff, solver="mujoco", progress=None, analyse_fit=False,
                     max_windows=12).values
    t = res.truth
    assert abs(v["deadband"] - t["deadband"]) < 0.005, (v["deadband"], t["deadband"])
    assert abs(v["gyro_bias"] - t["gyro_bias"]) < 2e-4, (v["gyro_bias"], t["gyro_bias"])
    assert abs(v["latency"] - t["latency"]) < 0.002, (v["latency"], t["latency"])
    assert abs(v["force_max"] / t["force_max"] - 1) < 0.01


@pytest.fixture(scope="module")
def small_problem(viscous_log):
    """Three 0.25 s windows of the viscous log, force_max and cart_viscous free from 5%
    off the truth, the soft-L1 loss and a prior on force_max (so the objective has prior
    rows): a problem the solver's own checks run on in about a second."""
    log, truth = viscous_log
    cat = builtin_catalogue()
    windows = make_windows(log.episodes, window_s=0.25).subset(np.arange(3))
    free = ("force_max", "cart_viscous")
    start = cat.params({k: v * (1.05 if k in free else 1.0) for k, v in truth.items()}).with_effects(("cart_viscous",))
    return build_problem(cat, windows, effects=("cart_viscous",), start=start, free=free,
                         guess=windows.initial_guess(), sigma=noise_sigma(windows), loss_scale=3.0,
                         priors={"force_max": (1.1 * truth["force_max"], 0.05 * truth["force_max"])})


def test_mujoco_solver_is_deterministic(small_problem):
    """Two solves of the same problem give the same numbers bit for bit."""
    problem = small_problem
    assert problem.prior_rows()[0].size and problem.loss_scale is not None
    outs = [mujoco_fit.solve(problem, max_iter=3, progress=None, threads=2) for _ in range(2)]
    assert np.array_equal(outs[0].xi, outs[1].xi) and np.array_equal(outs[0].zeta, outs[1].zeta)
    assert outs[0].objective == outs[1].objective and outs[0].iterations == outs[1].iterations
    assert outs[0].iterations >= 1
    # the reported objective is the MJCF's residuals at the answer under the problem's loss
    r = mujoco_fit.residuals(problem, outs[0].xi, outs[0].zeta)
    assert r.shape == (problem.windows.n, 2 * (problem.windows.n_intervals + 1))
    prior = np.sum(problem.prior_residuals(outs[0].xi) ** 2)
    assert prior > 0
    total = soft_l1(r, problem.loss_scale).sum() + prior
    assert total == pytest.approx(outs[0].objective, rel=1e-12)


def test_progress_lines_name_the_backend(small_problem):
    buf = io.StringIO()
    mujoco_fit.solve(small_problem, max_iter=1, progress=buf, label="t")
    assert "t: mujoco.sysid iteration" in buf.getvalue() and "window rollouts" in buf.getvalue()


def _problem(windows, catalogue, effects):
    start = catalogue.nominal().with_effects(effects)
    free = tuple(p.name for p in catalogue.parameters if p.effect is None or p.effect in effects)
    return build_problem(catalogue, windows, effects=effects, start=start, free=free,
                         guess=windows.initial_guess(), sigma=noise_sigma(windows))


def test_unrealisable_effect_is_refused_in_one_line(viscous_log):
    log = viscous_log[0]
    drag = Effect("air_drag", EffectKind.DYNAMICS, "quadratic drag with no MJCF writer",
                  (Parameter("drag_coeff", "N s^2/m^2", 0.1, 0.0, 10.0, "drag", effect="air_drag",
                             off_value=0.0),),
                  cart_force=lambda ops, s, p: -p["drag_coeff"] * s[1] * ops.fabs(s[1]))
    cat = builtin_catalogue().with_effect(drag)
    windows = make_windows(log.episodes, window_s=0.5).subset(np.arange(4))
    problem = _problem(windows, cat, ("cart_viscous", "air_drag"))
    with pytest.raises(S2RError, match=r"--solver mujoco: effect 'air_drag' adds a force") as exc:
        mujoco_fit.solve(problem, progress=None)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("kwargs,match", [
    ({"threads": -1}, "threads = -1"),
    ({"max_iter": 0}, "max_iter = 0"),
    ({"tol": 0.0}, "tol = 0.0"),
])
def test_bad_options_give_one_line_errors(viscous_log, kwargs, match):
    log = viscous_log[0]
    windows = make_windows(log.episodes, window_s=0.5).subset(np.arange(4))
    problem = _problem(windows, builtin_catalogue(), ("cart_viscous",))
    with pytest.raises(S2RError, match=match) as exc:
        mujoco_fit.solve(problem, progress=None, **kwargs)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("c", [None, 3.0])
def test_soft_l1_norm_derivatives(c):
    """The norm handed to mujoco.minimize: gradient and Hessian of its value, by
    central differences; the prior rows (after n_data) stay quadratic."""
    from mujoco import minimize

    norm = mujoco_fit._mujoco_norm(5, c)
    assert isinstance(norm, minimize.Norm)
    r = np.array([0.3, -7.0, 2.0, 11.0, -0.1, 4.0, -2.0])[:, None]
    grad, hess = norm.grad_hess(r, np.eye(r.size))
    h = 1e-6
    for i in range(r.size):
        e = np.zeros_like(r)
        e[i] = h
        assert grad[i, 0] == pytest.approx((norm.value(r + e) - norm.value(r - e)) / (2 * h), rel=1e-6)
        g_p, _ = norm.grad_hess(r + e, np.eye(r.size))
        g_m, _ = norm.grad_hess(r - e, np.eye(r.size))
        assert hess[i, i] == pytest.approx((g_p[i, 0] - g_m[i, 0]) / (2 * h), rel=1e-5)
    assert norm.objective(r) == pytest.approx(2 * norm.value(r))
    # prior rows: quadratic whatever c
    assert hess[5, 5] == pytest.approx(1.0) and grad[6, 0] == pytest.approx(-2.0)
