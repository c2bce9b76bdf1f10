"""MuJoCo and the analytic model are one model: differences between them are effects.

The analytic reference is RK4 with 0.5 ms substeps (its own error, against 0.25 ms, is
below 1e-10 here). The former Euler MJCF (semi-implicit Euler, first order: global error
C * dt) measured over these scenarios (max over the trajectory):

=====================  ==========================  ==========================
scenario               dt = 0.002 s (shipped)      dt = 0.0002 s
=====================  ==========================  ==========================
hanging, free, 2 s     x 0.35 mm, theta 2.9 mrad   x 0.035 mm, theta 0.29 mrad
hanging, driven, 2 s   x 0.58 mm, theta 2.7 mrad   x 0.058 mm, theta 0.27 mrad
upright, driven, 0.5 s x 0.42 mm, theta 1.0 mrad   x 0.042 mm, theta 0.10 mrad
=====================  ==========================  ==========================

(The table is of the former Euler MJCF at 2 and 0.2 ms.) The shipped MJCF is RK4 since
issue 22: at 2 ms within 1 um / 10 urad of the analytic model, and half the step is at
least 8x closer (fourth order), which a modelling mismatch (a wrong inertia, a sign, a
missing term) would not be; the finer step is 1 ms. Tolerances: at the fine step, 0.2 mm
and 1 mrad.

Each effect alone, at a typical strength, moves both realisations the same way: the
change it makes to x(t) and theta(t) agrees within 1% of its size at the fine step (0.1-0.2%
observed with Euler at 0.2 ms) and within 5% at 2 ms (up to 2.2% observed) for viscous friction, pivot damping,
motor lag, latency (also a fraction of a MuJoCo step: MuJoCo interpolates its ctrl history
linearly, the analytic model averages the delayed zero-order hold), deadband, a non-uniform
pole (``pole_inertia``) and the motor asymmetry; gyro drift and the angle offset are the same
sensor transform in both (exact). The back-EMF envelope agrees within 1% / 5% on saturated
commands (0.2% / 2% observed), alone and with motor lag, latency, asymmetry and viscous
friction. Dry
friction agrees within 15% (4-7% observed, at any dt): the analytic one is regularised
with tanh(v / 0.01 m/s), MuJoCo's frictionloss is near-ideal stiction. The Stribeck dip
(frictionloss at the static level, less a clipped-linear anti-dissipative actuator bias)
agrees within 15%, alone (2-12% observed) and on top of a Coulomb level (4-6%).
"""

from __future__ import annotations

import numpy as np
import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.sim.rollout import rollout_analytic, rollout_batch

#: every catalogue effect switched on, the opt-in ones (not in "all") too
EVERY = builtin_catalogue().names

PERIOD = 0.02
#: the finer step: 1 ms (the shipped MJCF is RK4, already converged at 2 ms; at 1 ms it
#: costs less than the former Euler check's 0.2 ms)
FINE_DT = 0.001
SHIPPED_DT = 0.002
RK4_H = 0.0005
TRACK = 5.0  # m: the end stops are out of reach in these checks

CAT = builtin_catalogue()
RIGID = CAT.nominal().with_effects(())


def _scenarios():
    t = np.arange(100) * PERIOD
    return {
        "hanging_free": (np.array([0.0, 0.0, np.pi - 0.5, 0.0]), np.zeros(100)),
        "hanging_driven": (np.array([0.0, 0.0, np.pi - 0.2, 0.0]), 0.5 * np.cos(2 * np.pi * 1.5 * t)),
        "upright_driven": (np.array([0.0, 0.0, 0.1, 0.0]), 0.3 * np.sin(2 * np.pi * 2.0 * t[:25])),
    }


@pytest.fixture(scope="module")
def rigid_analytic():
    """The analytic reference of each scenario (shared by the agreement and convergence checks)."""
    return {name: rollout_analytic(RIGID, x0=x0, controls=u, control_period=PERIOD, effects="none", substep=RK4_H)
            for name, (x0, u) in _scenarios().items()}


@pytest.fixture(scope="module")
def rigid_runs(rigid_analytic):
    out = {}
    for name, (x0, u) in _scenarios().items():
        an = rigid_analytic[name]
        errs = {}
        for dt in (SHIPPED_DT, FINE_DT):
            mj = rollout_batch(RIGID, x0=x0, controls=u, control_period=PERIOD, effects="none", timestep=dt,
                               track_half_length=TRACK, nthread=0)
            errs[dt] = np.abs(mj.states[0] - an.states[0]).max(axis=0)  # (x, x_dot, theta, theta_dot)
        out[name] = errs
    return out


@pytest.mark.parametrize("name", list(_scenarios()))
def test_rigid_models_agree(rigid_runs, name):
    fine, shipped = rigid_runs[name][FINE_DT], rigid_runs[name][SHIPPED_DT]
    assert fine[0] < 2e-4 and fine[2] < 1e-3, f"dt=1 ms: x err {fine[0]:.2e} m, theta err {fine[2]:.2e} rad"
    # the shipped MJCF is RK4 (issue 22): at 2 ms already within 1 um / 10 urad, and half
    # the step is at least 8x closer (fourth order: 16x) unless both are near rounding
    assert shipped[0] < 1e-6 and shipped[2] < 1e-5, f"dt=2 ms: x err {shipped[0]:.2e}, theta {shipped[2]:.2e}"
    for k in (0, 2):
        assert shipped[k] / fine[k] > 8.0 or shipped[k] < 1e-10, f"component {k}: ratio {shipped[k] / fine[k]:.2f}"


def test_analytic_reference_is_converged(rigid_analytic):
    x0, u = _scenarios()["hanging_driven"]
    a = rigid_analytic["hanging_driven"]
    b = rollout_analytic(RIGID, x0=x0, controls=u, control_period=PERIOD, effects="none", substep=RK4_H / 2)
    assert np.abs(a.states - b.states).max() < 1e-8


#: One effect at a time, typical strength: label -> (parameter, value, relative tolerance
#: at the fine and at the shipped timestep).
EFFECTS = {
    "cart_viscous": ("cart_viscous", 2.0, 0.01, 0.05),
    "pivot_damping": ("pivot_damping", 0.005, 0.01, 0.05),
    "motor_lag": ("motor_tau", 0.05, 0.01, 0.05),
    "latency": ("latency", 0.04, 0.01, 0.05),
    "latency_fractional": ("latency", 0.0473, 0.01, 0.05),  # not a whole number of MuJoCo steps
    "deadband": ("deadband", 0.2, 0.01, 0.05),
    "cart_coulomb": ("cart_coulomb", 0.5, 0.15, 0.15),
    "gyro_bias": ("gyro_bias", 0.02, 1e-9, 1e-9),
    # extended effects: the pole's inertial (0.07%/0.7% observed), the command map on ctrl
    # (0.01%/0.05%), the same sensor transform (exact); back_emf acts only at the drive's
    # limit and is checked on saturated commands below
    "pole_inertia": ({"pole_com_ratio": 1.3, "pole_gyration_ratio": 2.0}, None, 0.01, 0.05),
    "theta_offset": ("theta_offset", 0.04, 1e-9, 1e-9),
    "motor_asymmetry": ("motor_asymmetry", 0.15, 0.01, 0.05),
    # the same sensor transform, of each model's own true angle (0.04% at 0.2 ms observed)
    "angle_nonlinearity": ("angle_bow", -0.12, 0.01, 0.05),
    # the static excess alone (no Coulomb level): the slider's frictionloss at it, less the
    # clipped-linear dip actuator (x 6% / 2%, theta 6% / 12% observed at 0.2 / 2 ms)
    "stribeck": ({"cart_static_excess": 0.4, "stribeck_velocity": 0.08}, None, 0.15, 0.15),
}


#: cart_coulomb alone, then with the Stribeck dip on it (appended to the fixture's batch).
STRIBECK_ON_COULOMB = (RIGID.replace(cart_coulomb=0.5),
                       RIGID.replace(cart_coulomb=0.5, cart_static_excess=0.4, stribeck_velocity=0.08))


def _with(base, param, value):
    return base.replace(**(param if isinstance(param, dict) else {param: value}))


@pytest.fixture(scope="module")
def effect_sets():
    """Element 0: no effect; element i: effect i alone (the rest at their off values); then
    the two of ``STRIBECK_ON_COULOMB``; with their analytic reference (the same at every
    MuJoCo timestep, so computed once)."""
    x0, u = _scenarios()["hanging_driven"]
    sets = [RIGID] + [_with(RIGID, p, v) for p, v, _, _ in EFFECTS.values()] + list(STRIBECK_ON_COULOMB)
    an = rollout_analytic(sets, x0=x0, controls=u, control_period=PERIOD, effects=EVERY, substep=RK4_H)
    return sets, an


@pytest.fixture(scope="module", params=[FINE_DT, SHIPPED_DT], ids=["dt1ms", "dt2ms"])
def effect_runs(request, effect_sets):
    """``effect_sets`` in MuJoCo at the fixture's timestep, and their analytic reference."""
    x0, u = _scenarios()["hanging_driven"]
    sets, an = effect_sets
    mj = rollout_batch(sets, x0=x0, controls=u, control_period=PERIOD, effects=EVERY, timestep=request.param,
                       track_half_length=TRACK, nthread=2)
    return request.param, mj, an


@pytest.mark.parametrize("index, label", list(enumerate(EFFECTS, start=1)))
def test_each_effect_moves_both_models_the_same_way(effect_runs, index, label):
    dt, mj, an = effect_runs
    effect = label
    _, _, tol_fine, tol_shipped = EFFECTS[label]
    tol = tol_fine if dt == FINE_DT else tol_shipped
    moved = 0.0
    for ch in ("x", "theta"):
        d_an = an.measured[ch][index] - an.measured[ch][0]
        d_mj = mj.measured[ch][index] - mj.measured[ch][0]
        size = np.abs(d_an).max()
        moved = max(moved, size)
        if size == 0:
            assert np.abs(d_mj).max() == 0, f"{effect} moves MuJoCo's {ch} but not the analytic one"
            continue
        rel = np.abs(d_mj - d_an).max() / size
        assert rel <= tol, f"{effect}: {ch} change differs by {rel:.3f} of its size {size:.3g} (tol {tol})"
    assert moved > 0.01, f"{effect} hardly moves the model ({moved:.3g}); test scenario too weak"


#: back_emf, alone and with the effects it combines with (the envelope bounds the lagged
#: force; the asymmetry sets each direction's stall force): params -> relative tolerance
#: at the fine and the shipped timestep (observed 0.18-0.2% and 1.8-2.0%).
BACK_EMF = {
    "back_emf": {"back_emf": 1.5},
    "back_emf+motor_asymmetry": {"back_emf": 1.5, "motor_asymmetry": 0.15},
    "back_emf+motor_lag": {"back_emf": 1.5, "motor_tau": 0.05},
    "back_emf+cart_viscous": {"back_emf": 1.5, "cart_viscous": 2.0},
    "back_emf+latency": {"back_emf": 1.5, "latency": 0.04},
}


def _back_emf_scenario():
    t = np.arange(100) * PERIOD
    return np.array([0.0, 0.0, np.pi - 0.2, 0.0]), np.sign(np.cos(2 * np.pi * t))


@pytest.fixture(scope="module")
def back_emf_sets():
    """``BACK_EMF``'s sets, each without and with back_emf, and their analytic reference
    (the same at every MuJoCo timestep, so computed once)."""
    x0, u = _back_emf_scenario()
    sets = []
    for values in BACK_EMF.values():
        on = RIGID.replace(**values)
        sets += [on.replace(back_emf=0.0), on]
    an = rollout_analytic(sets, x0=x0, controls=u, control_period=PERIOD, effects=EVERY, substep=RK4_H)
    return sets, an


@pytest.mark.parametrize("dt, tol", [(FINE_DT, 0.01), (SHIPPED_DT, 0.05)], ids=["dt1ms", "dt2ms"])
def test_back_emf_moves_both_models_the_same_way(back_emf_sets, dt, tol):
    """Bang-bang commands (|u| = 1) from hanging: the drive is at its speed-dependent
    limit much of the time. Each set against the same set without back_emf."""
    x0, u = _back_emf_scenario()
    sets, an = back_emf_sets
    mj = rollout_batch(sets, x0=x0, controls=u, control_period=PERIOD, effects=EVERY, timestep=dt,
                       track_half_length=TRACK, nthread=2)
    for k, label in enumerate(BACK_EMF):
        off, on = 2 * k, 2 * k + 1
        for ch in ("x", "theta"):
            d_an = an.measured[ch][on] - an.measured[ch][off]
            d_mj = mj.measured[ch][on] - mj.measured[ch][off]
            size = np.abs(d_an).max()
            assert size > 0.1, f"{label}: back_emf hardly moves {ch} ({size:.3g}); scenario too weak"
            rel = np.abs(d_mj - d_an).max() / size
            assert rel <= tol, f"{label}: {ch} change differs by {rel:.4f} of its size {size:.3g} (tol {tol})"


@pytest.mark.parametrize("dt", [FINE_DT, SHIPPED_DT], ids=["dt1ms", "dt2ms"])
def test_back_emf_changes_nothing_inside_the_drive_limit(dt):
    """Below the envelope the back-EMF bias and its compensating slider damping cancel
    exactly in MuJoCo (both act at the step's start velocity), so small commands give the
    model without back_emf, step for step, at any timestep."""
    t = np.arange(100) * PERIOD
    x0, u = np.array([0.0, 0.0, np.pi - 0.2, 0.0]), 0.3 * np.sign(np.cos(2 * np.pi * t))
    on = RIGID.replace(back_emf=0.5, cart_viscous=2.0)
    mj = rollout_batch([on.replace(back_emf=0.0), on], x0=x0, controls=u, control_period=PERIOD, effects=EVERY,
                       timestep=dt, track_half_length=TRACK, nthread=2)
    v = np.abs(mj.states[0, :, 1]).max()
    fmax = on["force_max"]
    assert 0.3 * fmax < fmax * (1 - on["back_emf"] * v), "the scenario reaches the drive's limit"
    assert np.ptp(mj.states[0, :, 0]) > 0.05  # the cart moves
    for k in (0, 2):
        assert np.max(np.abs(mj.states[1, :, k] - mj.states[0, :, k])) < 1e-9


def test_stribeck_on_coulomb_moves_both_models_the_same_way(effect_runs):
    """The Stribeck dip on top of a Coulomb level (the way it is used): the change from
    cart_coulomb alone to cart_coulomb + stribeck agrees like the dry friction does (4-6%
    observed at either dt), and the MJCF carries the dip as the ``stribeck`` actuator."""
    from s2r_sysid.sim import mujoco_model as mjm

    _, mj, an = effect_runs
    off, on = len(EFFECTS) + 1, len(EFFECTS) + 2  # STRIBECK_ON_COULOMB, appended by the fixture
    for ch in ("x", "theta"):
        d_an = an.measured[ch][on] - an.measured[ch][off]
        d_mj = mj.measured[ch][on] - mj.measured[ch][off]
        size = np.abs(d_an).max()
        assert size > 0.005, f"stribeck hardly moves {ch} ({size:.3g}); scenario too weak"
        rel = np.abs(d_mj - d_an).max() / size
        assert rel <= 0.15, f"stribeck on coulomb: {ch} change differs by {rel:.3f} of its size {size:.3g}"
    m_off, m_on = (mjm.build_model(p) for p in STRIBECK_ON_COULOMB)
    assert m_on.nu == 2 and m_off.nu == 1  # off: the model as it was
    assert mjm.read_field(m_on, "cart_coulomb") == pytest.approx(0.5)
    assert mjm.read_field(m_on, "cart_static_excess") == pytest.approx(0.4)
