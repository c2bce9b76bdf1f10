"""The extended effects (issue 14): pole_inertia, theta_offset, motor_asymmetry, back_emf,
angle_nonlinearity; stribeck (issue 25).

Each at its off value is exactly the model without it; each does what its equation says;
numpy and casadi evaluate the same expressions. MuJoCo against the analytic model:
tests/test_consistency.py; MJCF round trip: tests/test_params.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from s2r_sysid.effects import EXTENDED_EFFECTS, REQUIRED_EFFECTS, builtin_catalogue
from s2r_sysid.identify.problem import measured_to_true
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY, casadi_ops

CAT = builtin_catalogue()
BASE = CAT.nominal().with_effects(()).replace(cart_viscous=0.0)
STATES = [(0.1, 0.3, 0.4, -1.2), (-0.2, -0.7, 2.5, 3.0), (0.0, 0.05, -1.6, 0.4), (0.05, 0.9, np.pi, 0.0)]
FORCES = [-5.0, -1.3, 0.0, 2.2, 5.0]


def _acc(p, names, state, force):
    return analytic.accelerations(NUMPY, state, force, p, CAT.active(names))


def test_catalogue_names_and_off_values():
    assert EXTENDED_EFFECTS == ("pole_inertia", "theta_offset", "motor_asymmetry", "back_emf",
                                "angle_nonlinearity", "stribeck")
    assert CAT.names == REQUIRED_EFFECTS + EXTENDED_EFFECTS
    off = {d.name: d.off_value for d in CAT.parameters if d.effect in EXTENDED_EFFECTS}
    assert off == {"pole_com_ratio": 1.0, "pole_gyration_ratio": 1.0, "theta_offset": 0.0,
                   "motor_asymmetry": 0.0, "back_emf": 0.0, "angle_bow": 0.0,
                   "cart_static_excess": 0.0, "stribeck_velocity": 0.05}


def test_off_values_are_exactly_the_current_model():
    """Active at their off values, the four effects change no bit of the dynamics, the
    command map or the measurement."""
    p = CAT.nominal().with_effects(REQUIRED_EFFECTS)
    with_new, without = REQUIRED_EFFECTS + EXTENDED_EFFECTS, REQUIRED_EFFECTS
    for s in STATES:
        for f in FORCES:
            assert _acc(p, with_new, s, f) == _acc(p, without, s, f)
    u = np.linspace(-1, 1, 41)
    assert np.array_equal(analytic.command_map(NUMPY, u, p, CAT.active(with_new)),
                          analytic.command_map(NUMPY, u, p, CAT.active(without)))
    assert analytic.measure(NUMPY, 0.1, 0.2, 3.0, p, CAT.active(with_new)) == \
        analytic.measure(NUMPY, 0.1, 0.2, 3.0, p, CAT.active(without))


def test_non_uniform_pole_equations():
    """Point masses: m1 at the pivot's distance a, m2 at b. Then the pole's com and
    inertia follow, and the analytic model must match the Lagrangian of that body."""
    m1, m2, a, b, length, mc = 0.03, 0.05, 0.1, 0.4, 0.4, 0.5
    m = m1 + m2
    com = (m1 * a + m2 * b) / m
    i_com = m1 * (a - com) ** 2 + m2 * (b - com) ** 2
    p = BASE.replace(mass_pole=m, mass_cart=mc, pole_length=length, pole_com_ratio=com / (length / 2),
                     pole_gyration_ratio=i_com / (m * length**2 / 12))
    j = m * com**2 + i_com
    g = analytic.GRAVITY
    for s in STATES:
        th, thd = s[2], s[3]
        for f in FORCES:
            xdd, thdd = _acc(p, ("pole_inertia",), s, f)
            # (M + m) x'' + m l cos th'' - m l sin th'^2 = F ;  m l cos x'' + J th'' - m g l sin = 0
            mass = np.array([[mc + m, m * com * np.cos(th)], [m * com * np.cos(th), j]])
            rhs = np.array([f + m * com * np.sin(th) * thd**2, m * g * com * np.sin(th)])
            assert np.allclose((xdd, thdd), np.linalg.solve(mass, rhs), rtol=1e-12, atol=1e-12)


def test_pole_inertia_is_a_uniform_rod_of_another_length_and_mass():
    """Why the data cannot select pole_inertia while pole_length and mass_pole are free:
    the equations see the pole only through m l and J_pivot; the uniform rod of
    L' = 3 J / (2 m l), m' = 2 m l / L' (cart M + m - m') has the same ones."""
    p = BASE.replace(pole_com_ratio=1.4, pole_gyration_ratio=2.5)
    m, length, mc = p["mass_pole"], p["pole_length"], p["mass_cart"]
    com = 1.4 * length / 2
    j = m * com**2 + 2.5 * m * length**2 / 12
    length_eq = 3 * j / (2 * m * com)
    m_eq = 2 * m * com / length_eq
    rod = BASE.replace(pole_length=length_eq, mass_pole=m_eq, mass_cart=mc + m - m_eq)
    for s in STATES:
        for f in FORCES:
            assert np.allclose(_acc(p, ("pole_inertia",), s, f), _acc(rod, (), s, f), rtol=1e-12, atol=1e-12)


def test_theta_offset_is_constant_and_inverted_at_window_start():
    p = BASE.replace(theta_offset=0.046, gyro_bias=0.003)
    eff = CAT.active(("theta_offset", "gyro_bias"))
    for t in (0.0, 1.0, 4.0):
        _, th = analytic.measure(NUMPY, 0.0, 0.3, t, p, eff)
        assert th == pytest.approx(0.3 + 0.046 + 0.003 * t, abs=1e-15)
        true = measured_to_true(NUMPY, (0.0, 0.0, 0.3, 1.0), t, p, eff)
        assert true[2] == pytest.approx(0.3 - 0.046 - 0.003 * t, abs=1e-12)
        assert true[3] == pytest.approx(1.0 - 0.003, abs=1e-9)


def test_angle_bow_is_exact_upright_and_hanging_and_bowed_between():
    a = -0.14
    p = BASE.replace(angle_bow=a)
    eff = CAT.active(("angle_nonlinearity",))
    for th in (0.0, np.pi, -np.pi, 2 * np.pi):
        assert analytic.measure(NUMPY, 0.1, th, 0.0, p, eff)[1] == pytest.approx(th, abs=1e-12)
    th = np.linspace(-7.0, 7.0, 141)
    x, thm = analytic.measure(NUMPY, 0.1, th, 2.0, p, eff)
    assert x == 0.1
    assert np.allclose(thm, th + a * np.sin(th), rtol=0, atol=1e-15)
    assert analytic.measure(NUMPY, 0.0, np.pi / 2, 0.0, p, eff)[1] == pytest.approx(np.pi / 2 - 0.14)  # reads short
    assert np.all(np.diff(thm) > 0)  # monotonic: |angle_bow| < 1
    # the window-start inversion is first order: off by at most about angle_bow^2
    true = measured_to_true(NUMPY, (0.0, 0.0, thm, np.zeros_like(thm)), 0.0, p, eff)
    assert np.max(np.abs(true[2] - th)) < 1.5 * a**2


def test_motor_asymmetry_gain_per_direction():
    a = 0.2
    p = BASE.replace(motor_asymmetry=a, deadband=0.1)
    eff = CAT.active(("deadband", "motor_asymmetry"))
    u = np.array([-1.0, -0.5, 0.0, 0.05, 0.5, 1.0])
    ue = analytic.command_map(NUMPY, u, p, eff)
    db = analytic.command_map(NUMPY, u, p, CAT.active(("deadband",)))
    assert np.allclose(ue, db * np.where(db > 0, 1 + a, 1 - a))
    assert ue[-1] == pytest.approx(1.2) and ue[0] == pytest.approx(-0.8) and ue[3] == 0.0


def test_back_emf_envelope():
    """The delivered force is the commanded one inside the drive's limit and falls
    linearly with speed to 0 at the no-load speed v_max = 1 / back_emf; unlike viscous
    friction it leaves unsaturated commands alone."""
    v_max, fmax = 0.8, 5.0
    p = BASE.replace(back_emf=1 / v_max, force_max=fmax)
    eff = CAT.active(("back_emf",))

    def delivered(force, v):
        return analytic.motor_output(NUMPY, (0.0, v, 0.0, 0.0), force, p, eff)

    assert delivered(fmax, 0.0) == fmax
    assert delivered(fmax, v_max / 2) == pytest.approx(fmax / 2)
    assert delivered(fmax, v_max) == pytest.approx(0.0, abs=1e-12)
    assert delivered(-fmax, v_max / 2) == -fmax  # braking against the motion: full force
    assert delivered(0.3 * fmax, 0.5 * v_max) == 0.3 * fmax  # inside the envelope
    assert delivered(-fmax, -v_max) == pytest.approx(0.0, abs=1e-12)
    # with the asymmetry, each direction's stall force and no-load speed scale by 1 +- a
    pa = p.replace(motor_asymmetry=0.25)
    effa = CAT.active(("motor_asymmetry", "back_emf"))
    up = analytic.motor_output(NUMPY, (0.0, 0.0, 0.0, 0.0), 2 * fmax, pa, effa)
    down = analytic.motor_output(NUMPY, (0.0, 0.0, 0.0, 0.0), -2 * fmax, pa, effa)
    assert up == pytest.approx(1.25 * fmax) and down == pytest.approx(-0.75 * fmax)


def test_stribeck_law():
    """Friction ``F_c + (F_s - F_c) exp(-(v/v_st)^2)`` against the motion once past the
    regularisation: F_s near rest, F_c at speed, on top of cart_coulomb's term."""
    p = BASE.replace(cart_coulomb=0.4, cart_static_excess=0.3, stribeck_velocity=0.05)
    eff = CAT.active(("cart_coulomb", "stribeck"))
    for v, level in ((0.05, 0.4 + 0.3 * np.exp(-1.0)), (0.5, 0.4), (-0.05, 0.4 + 0.3 * np.exp(-1.0))):
        f, _ = analytic.generalized_forces(NUMPY, (0.0, v, 0.0, 0.0), p, eff)
        assert f == pytest.approx(-level * np.tanh(v / 0.01), rel=1e-12, abs=1e-6)
    f0, _ = analytic.generalized_forces(NUMPY, (0.0, 0.03, 0.0, 0.0), p, eff)
    assert -f0 > 0.4 + 0.3 * 0.6  # near rest the static level, not the Coulomb one


def test_numpy_and_casadi_agree():
    import casadi as ca

    names = REQUIRED_EFFECTS + EXTENDED_EFFECTS
    p = CAT.nominal().replace(pole_com_ratio=1.3, pole_gyration_ratio=1.8, theta_offset=0.04,
                              motor_asymmetry=0.1, back_emf=1.2, cart_coulomb=0.0, cart_static_excess=0.3,
                              stribeck_velocity=0.3)
    eff = CAT.active(names)
    cops = casadi_ops()
    sym = {k: ca.SX.sym(k) for k in p}
    st = ca.SX.sym("s", 4)
    f = ca.SX.sym("f")
    out = analytic.accelerations(cops, tuple(st[i] for i in range(4)), f, sym, eff)
    fun = ca.Function("acc", [st, f, *sym.values()], [ca.vertcat(*out)])
    for s in STATES:
        for force in FORCES:
            got = np.ravel(np.array(fun(s, force, *p.values()), dtype=float))
            assert np.allclose(got, _acc(p, names, s, force), rtol=1e-12, atol=1e-12)
