"""Uncertainty from the Jacobian: the Schur-complement standard deviations equal those of
``mujoco.sysid.calculate_intervals`` on the full Jacobian (parameters and window states),
and directions the data cannot see are found."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.special

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.identify import scipy_fit
from s2r_sysid.identify.fit import fit_episodes
from s2r_sysid.identify.identifiability import analyse
from s2r_sysid.identify.problem import build_problem
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate

CAT = builtin_catalogue()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("ident") / "clean.mcap"
    simulate(RigConfig(out=path, preset="ideal", experiment="swing", duration=12.0, seed=11,
                       overrides={"cart_viscous": 1.5}))
    return read_log(path)


def test_std_matches_mujoco_sysid_intervals(log):
    sysid = pytest.importorskip("mujoco.sysid")
    out = fit_episodes(log.episodes, effects="cart_viscous", progress=None, robust=False, max_windows=20)
    w = out.problem.windows
    free = ("pole_length", "force_max", "cart_viscous")
    prob = build_problem(CAT, w, effects=("cart_viscous",), start=CAT.params(out.values), free=free,
                         guess=out.problem.guess, sigma=out.problem.sigma, loss_scale=None)
    xi = prob.xi_of(out.values)
    zeta = prob.zeta_of(out.states, out.values)
    r, jp, jz = scipy_fit.jacobian_blocks(prob, xi, zeta)
    ours = analyse(prob, r, jp, jz, out.values, method="white")
    n, rr = r.shape
    full = np.zeros((n * rr, len(free) + 4 * n))
    for k in range(n):
        full[k * rr:(k + 1) * rr, :len(free)] = jp[k]
        full[k * rr:(k + 1) * rr, len(free) + 4 * k:len(free) + 4 * k + 4] = jz[k]
    _, intervals = sysid.calculate_intervals([r.reshape(-1)], full, alpha=0.05)
    quantile = scipy.special.stdtrit(r.size - full.shape[1], 0.975)
    for j, name in enumerate(free):
        theirs = intervals[j] / quantile * prob.scales[name]
        assert ours.std[name] == pytest.approx(theirs, rel=1e-6), name


def test_unknown_scale_is_a_null_direction(log):
    out = fit_episodes(log.episodes, effects="cart_viscous", use_metadata=False, progress=None, max_windows=40)
    ident = out.identifiability
    assert len(ident.null_directions) == 1
    loads = ident.null_directions[0]
    # the masses, the force and the viscous coefficient scale together
    assert {"mass_cart", "mass_pole", "force_max", "cart_viscous"} <= set(loads)
    assert "pole_length" not in loads
    assert ident.identifiable["pole_length"] and not ident.identifiable["force_max"]
