"""Issue 21 §6 / issue 25 §4: the diagnosis' fits made faster without changing a figure.

* the finite-difference Jacobians (the scoring's initial-state fit, the fit's uncertainty)
  simulate all their columns as one batch: the same numbers, bit for bit, as one
  simulation per column;
* the CasADi window function is built from SX functions of one substep (inlined): the
  same residuals as the numpy model;
* ``bench diagnose --preset slow`` (the slow, noisy rig of issue 25) is an option with
  one-line errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from s2r_sysid.effects import default_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify import scipy_fit
from s2r_sysid.identify.problem import build_problem, noise_sigma
from s2r_sysid.identify.windows import make_windows, predict, predict_batch, simulate, simulate_batch
from tests.conftest import TRUTH, simulate_episode

EFFECT_SETS = [(), ("latency", "motor_lag", "deadband"), ("cart_coulomb", "gyro_bias", "back_emf")]


@pytest.fixture(scope="module")
def windows():
    eps = [simulate_episode(seed=s, index=s, duration=3.0, noise=(1e-4, 1e-3)) for s in range(2)]
    return make_windows(eps, window_s=0.2, h_max=0.01)


def _values(effects, **changes):
    cat = default_catalogue()
    v = cat.nominal().with_effects(effects).to_dict()
    v.update(TRUTH)
    v.update({"latency": 0.03, "motor_tau": 0.04, "deadband": 0.05, "cart_coulomb": 0.4, "gyro_bias": 0.01,
              "back_emf": 0.2})
    v.update(changes)
    return v


@pytest.mark.parametrize("effects", EFFECT_SETS)
def test_a_batch_is_bit_for_bit_the_simulations_one_by_one(windows, effects):
    cat = default_catalogue()
    active = cat.active(effects)
    rng = np.random.default_rng(0)
    ps = [_values(effects), _values(effects, mass_cart=0.7, latency=0.045), _values(effects)]
    states = np.stack([windows.initial_guess() + 0.01 * rng.standard_normal((windows.n, 4)) for _ in ps])
    batch = simulate_batch(windows, ps, active, states)
    pred = predict_batch(windows, ps, active, states)
    for k, p in enumerate(ps):
        assert np.array_equal(batch[k], simulate(windows, p, active, states[k]))
        assert np.array_equal(pred[k], predict(windows, p, active, states[k]))
    # one parameter set for every batch
    one = predict_batch(windows, [ps[0]], active, states)
    assert np.array_equal(one[2], predict(windows, ps[0], active, states[2]))
    with pytest.raises(ValueError, match="2 parameter sets for 3"):
        simulate_batch(windows, ps[:2], active, states)


@pytest.mark.parametrize("effects", EFFECT_SETS)
def test_the_batched_jacobian_is_the_column_by_column_one(windows, effects):
    cat = default_catalogue()
    vals = _values(effects)
    free = tuple(d.name for d in cat.parameters if d.effect is None or d.effect in effects)
    free = tuple(n for n in free if n != "mass_pole")
    pr = build_problem(cat, windows, effects=effects, start=cat.params(vals), free=free,
                       guess=windows.initial_guess(), sigma=noise_sigma(windows), latency_bracket=(0.0, 0.1))
    xi = pr.xi_of(vals) + 0.01
    zeta = np.full((windows.n, 4), 0.05)
    r0, jp, jz = scipy_fit.jacobian_blocks(pr, xi, zeta)
    step = 1e-6
    assert np.array_equal(r0, scipy_fit.residuals(pr, xi, zeta))
    for j in range(len(xi)):
        e = np.zeros(len(xi))
        e[j] = step
        col = (scipy_fit.residuals(pr, xi + e, zeta) - scipy_fit.residuals(pr, xi - e, zeta)) / (2 * step)
        assert np.array_equal(jp[..., j], col), free[j]
    for i in range(4):
        dz = np.zeros((1, 4))
        dz[0, i] = step
        col = (scipy_fit.residuals(pr, xi, zeta + dz) - scipy_fit.residuals(pr, xi, zeta - dz)) / (2 * step)
        assert np.array_equal(jz[..., i], col)


@pytest.mark.parametrize("effects", EFFECT_SETS)
def test_the_casadi_window_function_is_the_numpy_model(windows, effects):
    from s2r_sysid.identify import casadi_fit

    cat = default_catalogue()
    vals = _values(effects)
    free = ("mass_cart", "force_max") + (("latency",) if "latency" in effects else ())
    pr = build_problem(cat, windows, effects=effects, start=cat.params(vals), free=free,
                       guess=windows.initial_guess(), sigma=noise_sigma(windows), latency_bracket=(0.0, 0.1))
    xi = pr.xi_of(vals) + 0.02
    zeta = np.full((windows.n, 4), 0.05)
    nlp = casadi_fit.build_nlp(pr, threads=1)
    r, jp, jz = casadi_fit.jacobian_blocks(pr, nlp, xi, zeta, threads=1)
    ref = scipy_fit.residuals(pr, xi, zeta)
    assert np.max(np.abs(r - ref)) < 1e-8 * max(1.0, np.max(np.abs(ref)))
    _, jp_fd, jz_fd = scipy_fit.jacobian_blocks(pr, xi, zeta)
    assert np.allclose(jp, jp_fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(jp_fd)))
    assert np.allclose(jz, jz_fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(jz_fd)))


def test_bench_diagnose_presets_are_checked_in_one_line(capsys):
    from s2r_sysid.cli import main
    from s2r_sysid.diagnose.bench import BenchDiagnoseConfig

    with pytest.raises(S2RError, match="--preset 'fast'"):
        BenchDiagnoseConfig(preset="fast")
    with pytest.raises(S2RError, match="--duration"):
        BenchDiagnoseConfig(preset="slow", duration=1.0)
    assert BenchDiagnoseConfig(preset="slow").total_duration == 540.0
    assert BenchDiagnoseConfig(preset="slow", quick=True).total_duration == 120.0
    assert BenchDiagnoseConfig().total_duration == 300.0
    assert BenchDiagnoseConfig(preset="study").total_duration == 150.0
    assert main(["bench", "diagnose", "--preset", "fast"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--preset 'fast'" in err


def test_bench_diagnose_slow_preset_builds_the_issue_case(monkeypatch, tmp_path, capsys):
    """The slow preset's data: 6 logs of swings on the slow rig with the 80 ms dead time,
    one rig measured once (every log carries the same metadata, so ``check_same_rig``
    accepts them). The diagnosis is replaced here by a recorder: its time and answer are
    the benchmark's to measure, not a unit test's."""
    from types import SimpleNamespace

    from s2r_sysid.diagnose import bench
    from s2r_sysid.diagnose import diagnose as diagnose_module
    from s2r_sysid.diagnose.compare import check_same_rig

    seen = {}

    def fake_diagnose(episodes, **kw):
        seen["episodes"], seen["kw"] = list(episodes), kw
        rank = SimpleNamespace(selected=True, params={"latency": 0.081})
        sel = SimpleNamespace(evaluations={}, steps=())
        return SimpleNamespace(selection=sel, ranking=(rank,), selected=("latency",), baseline_error=0.2,
                               final_error=0.1)

    monkeypatch.setattr(diagnose_module, "diagnose_episodes", fake_diagnose)
    out = tmp_path / "b.json"
    res = bench.run_bench_diagnose(bench.BenchDiagnoseConfig(preset="slow", duration=12.0, json=out, workers=1))
    eps = seen["episodes"]
    assert res.logs == 6 and len({ep.source for ep in eps}) == 6 and res.episodes == len(eps)
    assert len({tuple(sorted(ep.rig.items())) for ep in eps}) == 1
    check_same_rig(eps)
    assert abs(float(eps[0].rig["truth_latency"]) - bench.SLOW_LATENCY) < 1e-12
    assert res.truth == {"latency": bench.SLOW_LATENCY} and set(res.truth_effects) >= {"latency", "cart_coulomb"}
    assert seen["kw"]["workers"] == 1
    table = res.table()
    assert "slow preset; 6 log(s)" in table and "goal < 180 s" in table and "latency: found 81.0 ms" in table
    assert out.is_file()
