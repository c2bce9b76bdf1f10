"""Issue 22: where the identified MJCF loses against the analytic model on rigs whose truth
is not the MJCF writers' own.

Truth here is the analytic engine (RK4 at a fine substep) with an exact continuous dead
time; the MJCF is rolled out as the fit's MuJoCo check does it (``mujoco_check``: one
command mean per physics step, the commands before the window in the ctrl history,
leapfrog reading). Dead times 7.3, 31.7, 50.75 and 93.1 ms are not multiples of the 2 ms
step.

Findings pinned below:

* the fractional part of the dead time costs nothing: the native ``delay`` with linear
  interpolation of the ctrl history delivers the exact per-step mean of the delayed
  zero-order hold, and the MJCF's error on a non-grid dead time is the error on the
  nearest grid dead time;
* the loss was MuJoCo's semi-implicit Euler step (the shipped MJCF is now RK4; the
  Euler model is built here from it with ``build_spec(integrator="Euler")``), first order in the velocity-dependent
  (centripetal) force ``m l sin(theta) theta_dot^2``, which it evaluates at the step's
  start velocity, half a step early in the leapfrog reading. It appears with no command
  and no effect at all, grows with the pole's rate, halves with the timestep, and
  vanishes with a heavy cart. Logs with long dead times hold the pole less well and so
  swing faster: that is why the loss was seen on them.
"""

from __future__ import annotations

import numpy as np
import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.sim.commands import zoh_mean
from s2r_sysid.sim.rollout import rollout_analytic, rollout_batch

CAT = builtin_catalogue()
#: The bench preset's rigid body (s2r_sysid.rig.presets.BENCH), no effect.
RIGID = CAT.nominal().with_effects(()).replace(mass_cart=0.8, mass_pole=0.12, pole_length=0.5, force_max=6.0)
DT = 0.002
NON_GRID = (0.0073, 0.0317, 0.05075, 0.0931)
#: The bench preset's encoder noise (x m, theta rad): the analytic model's RMSE against
#: bench data is about this, so a MuJoCo error of half of it keeps the ratio near 1.12.
NOISE = (0.0002, 0.001)


def _inputs(*, seed=0, batch=8, n=250, n_prior=60, rate=12.0, swing=1.0):
    """0.5 s windows as ``mujoco_check`` builds them: ``x0`` within ``swing`` rad of
    hanging with pole rates up to ``rate`` rad/s, and the per-physics-step means of 50 Hz
    commands with 1 ms jitter (the commands before the window fill the ctrl history)."""
    rng = np.random.default_rng(seed)
    x0 = np.column_stack([rng.uniform(-0.1, 0.1, batch), rng.uniform(-0.5, 0.5, batch),
                          np.pi + rng.uniform(-swing, swing, batch), rng.uniform(-rate, rate, batch)])
    t = np.arange(-n_prior, n) * DT
    sent = np.cumsum(rng.uniform(0.019, 0.021, (batch, 30)), axis=1) - (n_prior * DT + 0.02)
    levels = rng.uniform(-0.8, 0.8, (batch, 30))
    u = np.stack([zoh_mean(sent[b], levels[b], t, t + DT, hold_first=True) for b in range(batch)])
    return x0, u[:, n_prior:], u[:, :n_prior]


@pytest.fixture(scope="module")
def euler_model(tmp_path_factory):
    """The shipped MJCF at ``integrator="Euler"`` (the model before issue 22's fix; the
    writers realise every effect for the leapfrog reading of its step)."""
    from s2r_sysid.sim.mujoco_model import default_model_path

    text = default_model_path().read_text()
    assert text.count('integrator="RK4"') == 1
    path = tmp_path_factory.mktemp("euler") / "cartpole_euler.xml"
    path.write_text(text.replace('integrator="RK4"', 'integrator="Euler"'))
    return path


def _error(p, effects, *, timestep=None, zero=False, model_path=None, **kw):
    """RMSE (x m, theta rad) of the MJCF (leapfrog reading for an Euler model, as the
    check) against the analytic model at a 0.25 ms RK4 substep (exact continuous dead
    time). ``model_path``: default the shipped (RK4) model."""
    x0, u, prior = _inputs(**kw)
    if zero:
        u, prior = 0.0 * u, 0.0 * prior
    args = dict(x0=x0, controls=u, control_period=DT, u_prior=prior, effects=effects)
    mj = rollout_batch(p, track_half_length=5, leapfrog=True, mapped_commands=True, timestep=timestep,
                       model_path=model_path, **args)
    an = rollout_analytic(p, substep=2.5e-4, **args)
    e = mj.states - an.states
    return float(np.sqrt(np.mean(e[..., 0] ** 2))), float(np.sqrt(np.mean(e[..., 2] ** 2)))


@pytest.mark.parametrize("latency", NON_GRID[::2])  # the goal test below covers all four on RK4
def test_fractional_dead_time_costs_nothing(latency, euler_model):
    """In the Euler model (where the loss was seen), a non-grid dead time is realised no
    worse than the nearest grid one, to within 10 um and 25 urad (5% and 2.5% of the bench
    noise), on slow and fast swings alike; on slow ones both stay within 50 um / 75 urad
    of the truth (measured 7-38 um, 16-54 urad)."""
    grid = round(latency / DT) * DT
    for slow in (True, False):
        kw = dict(rate=0.5, swing=0.1, model_path=euler_model) if slow else dict(model_path=euler_model)
        ex, eth = _error(RIGID.replace(latency=latency), ["latency"], **kw)
        gx, gth = _error(RIGID.replace(latency=grid), ["latency"], **kw)
        assert ex < gx + 1e-5 and eth < gth + 2.5e-5, (slow, ex, eth, gx, gth)
        if slow:
            assert ex < 5e-5 and eth < 7.5e-5, (ex, eth)


def test_loss_is_the_euler_step_on_the_centripetal_force(euler_model):
    """With no command and no effect, fast swings (12 rad/s) cost the 2 ms Euler MJCF as
    much as a dead time does (0.26 mm); the error halves at 1 ms (first order in the
    step) and nearly vanishes with a heavy cart (no centripetal coupling to the pole)."""
    at2 = _error(RIGID, "none", zero=True, model_path=euler_model)
    at1 = _error(RIGID, "none", zero=True, timestep=0.001, model_path=euler_model)
    heavy = _error(RIGID.replace(mass_cart=20.0), "none", zero=True, model_path=euler_model)
    dead = _error(RIGID.replace(latency=0.0931), ["latency"], model_path=euler_model)
    assert at2[0] > 1e-4, at2  # far above the slow-swing error of a dead time
    assert 1.6 < at2[0] / at1[0] < 2.4 and 1.6 < at2[1] / at1[1] < 2.4, (at2, at1)
    assert heavy[0] < 0.3 * at2[0] and heavy[1] < 0.3 * at2[1], (heavy, at2)
    assert dead[0] < 1.5 * at2[0] and dead[1] < 1.5 * at2[1], (dead, at2)


@pytest.mark.parametrize("latency", NON_GRID)
def test_non_grid_dead_time_within_half_the_noise_on_fast_swings(latency, euler_model):
    """The goal: on fast swings (12 rad/s), every non-grid dead time within half the bench
    noise of the truth in the shipped (RK4) MJCF, so the check's ratio stays near 1.12
    (measured 1 um / 3 urad); the Euler model misses it (0.23-0.27 mm)."""
    ex, eth = _error(RIGID.replace(latency=latency), ["latency"])
    assert ex < 0.5 * NOISE[0] and eth < 0.5 * NOISE[1], (ex, eth)
    if latency == NON_GRID[0]:  # the test fails on the model before the fix
        ex, _ = _error(RIGID.replace(latency=latency), ["latency"], model_path=euler_model)
        assert ex > NOISE[0], ex


@pytest.mark.parametrize("case", ["motor_lag", "back_emf", "combined"])
def test_long_lag_saturated_back_emf_and_combined_within_half_the_noise(case):
    """The shipped MJCF on fast swings: a 94 ms motor lag, the back-EMF envelope (1.8 s/m,
    commands up to 0.8 saturate at speed) and 31.7 ms + 40 ms lag + 0.6 N dry friction
    within half the bench noise of the truth (measured 0 / 0, 0 / 0, 20 um / 43 urad;
    Euler: 0.26 / 0.29, 1.9 / 4.3, 0.24 / 0.27 mm / mrad)."""
    p, eff = {"motor_lag": (RIGID.replace(motor_tau=0.094), ["motor_lag"]),
              "back_emf": (RIGID.replace(back_emf=1.8), ["back_emf"]),
              "combined": (RIGID.replace(latency=0.0317, motor_tau=0.04, cart_coulomb=0.6),
                           ["latency", "motor_lag", "cart_coulomb"])}[case]
    ex, eth = _error(p, eff)
    assert ex < 0.5 * NOISE[0] and eth < 0.5 * NOISE[1], (ex, eth)


def test_validate_plans_independent_trials_off_the_grid():
    """``validate``'s independent trials: dead times of 5-100 ms at least a fifth of a step
    from the 2 ms grid, every other one with a 40 ms motor lag and 0.6 N of dry friction."""
    from s2r_sysid.diagnose.validate import INDEPENDENT_COMBINED, MJCF_STEP, plan

    trials = plan(CAT, (), trials=0, pairs=0, clean=0, rng=np.random.default_rng(3), independent=40)
    assert len(trials) == 40 and {k for k, _, _ in trials} == {"independent"}
    for i, (_, names, values) in enumerate(trials):
        frac = values["latency"] / MJCF_STEP % 1.0
        assert 0.005 <= values["latency"] <= 0.1 and 0.19 < frac < 0.81, values
        combined = bool(i % 2)
        assert (names == ("latency", "motor_lag", "cart_coulomb")) == combined, names
        assert all(values.get(k) == v for k, v in INDEPENDENT_COMBINED.items()) == combined, values


def test_validate_independent_trial_reports_the_mujoco_ratio():
    """An independent trial fits its effects on the analytic engine's log and reports the
    MuJoCo/analytic ratio per trial (right only within 1.25x in x and theta)."""
    from s2r_sysid.diagnose.validate import ValidateResult, run_trial

    t = run_trial("independent", ("latency",), {"latency": 0.0317}, seed=1, duration=12.0, experiment="mixed",
                  workers=1, cat=CAT, metadata_error=0.0)
    r = t.mujoco_ratio
    assert set(r) == {"x", "theta"} and all(np.isfinite(v) and v > 0.5 for v in r.values()), r
    assert t.correct == (r["x"] <= 1.25 and r["theta"] <= 1.25)
    assert abs(t.recovery["latency"]) < 0.05, t.recovery
    text = ValidateResult((t,), tuple(CAT.names), 0.0).table()
    row = [line for line in text.splitlines() if line.startswith("independent:latency")][-1]  # the trial table
    assert f"{r['x']:.2f}" in row and f"{r['theta']:.2f}" in row, row
    assert "independent rigs (analytic-engine truth" in text
