"""The analytic cart-pole: rigid body plus catalogue effects, written once over ``ops``.

Equations (pole of mass m, length L, pivot at the cart; the uniform rod has its centre of
mass at l = L/2 and J = m L^2/3 about the pivot; with ``pole_inertia`` active
l = pole_com_ratio L/2 and J = m l^2 + pole_gyration_ratio m L^2/12):

    (M + m) x'' + m l cos(th) th'' - m l sin(th) th'^2 = F + f_cart(x', ...)
    m l cos(th) x'' + J th''       - m g l sin(th)     = tau_pivot(th', ...)

solved in the operation order of Gymnasium's ``CartPoleEnv`` (so the frictionless case
reproduces it bit for bit). ``F`` N is the motor force after the active effects'
``motor_force`` hooks (``back_emf``); ``f_cart`` and ``tau_pivot`` are the sums of the
active effects' ``cart_force`` and ``pivot_torque`` terms.

State: ``(x m, x_dot m/s, theta rad, theta_dot rad/s)``; with ``motor_lag`` active the
simulators carry the motor force ``F`` N as a fifth state.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from s2r_sysid.effects.base import Effect

#: Standard gravity for physical rigs, m/s^2. Gymnasium's CartPole uses 9.8.
GRAVITY = 9.81


def generalized_forces(ops, state, p, effects: Sequence[Effect]):
    """Sum of the effects' cart force (N) and pivot torque (N m) at ``state``; ``None``
    for a sum with no term (so the rigid model does no extra arithmetic)."""
    f_cart = None
    tau = None
    for e in effects:
        if e.cart_force is not None:
            term = e.cart_force(ops, state, p)
            f_cart = term if f_cart is None else f_cart + term
        if e.pivot_torque is not None:
            term = e.pivot_torque(ops, state, p)
            tau = term if tau is None else tau + term
    return f_cart, tau


def has_pole_inertia(effects: Sequence[Effect]) -> bool:
    return any(e.name == "pole_inertia" for e in effects)


def pole_geometry(p, effects: Sequence[Effect] = ()):
    """``(com distance l m, J_pivot / (m l^2))`` of the pole: the uniform rod's ``L/2`` and
    ``4/3`` unless ``pole_inertia`` is active, then ``l = pole_com_ratio L/2`` and
    ``J_pivot / (m l^2) = 1 + I_com / (m l^2) = (3 r^2 + g) / (3 r^2)`` with
    ``I_com = pole_gyration_ratio m L^2/12`` (``r``, ``g`` the two ratios; at 1, 1 both
    are bit for bit the uniform rod's)."""
    length = p["pole_length"] / 2.0
    if not has_pole_inertia(effects):
        return length, 4.0 / 3.0
    r = p["pole_com_ratio"]
    r2 = 3.0 * r * r
    return length * r, (r2 + p["pole_gyration_ratio"]) / r2


def motor_output(ops, state, force, p, effects: Sequence[Effect]):
    """The force (N) the motor delivers to the cart at ``state`` from its (lagged) command
    force ``force`` N: the active effects' ``motor_force`` hooks in catalogue order."""
    for e in effects:
        if e.motor_force is not None:
            force = e.motor_force(ops, force, state, p)
    return force


class Terms(NamedTuple):
    """What ``accelerations`` needs of a parameter set and its effects, apart from the
    state: the effects' hooks by kind (catalogue order) and the pole's mass geometry.
    ``terms(p, effects)`` builds it once for many steps (``integrate``, ``rk4_step``);
    the arithmetic is then the same as without it, operation for operation."""

    cart: tuple  # effects with a cart_force hook
    pivot: tuple  # effects with a pivot_torque hook
    motor: tuple  # effects with a motor_force hook
    masspole: object
    total_mass: object
    length: object  # com distance l, m
    inertia_ratio: object  # J_pivot / (m l^2)
    polemass_length: object


def terms(p, effects: Sequence[Effect] = ()) -> Terms:
    """The ``Terms`` of parameter values ``p`` (floats, arrays or CasADi symbols)."""
    masspole = p["mass_pole"]
    length, inertia_ratio = pole_geometry(p, effects)
    return Terms(tuple(e for e in effects if e.cart_force is not None),
                 tuple(e for e in effects if e.pivot_torque is not None),
                 tuple(e for e in effects if e.motor_force is not None),
                 masspole, masspole + p["mass_cart"], length, inertia_ratio, masspole * length)


def accelerations(ops, state, force, p, effects: Sequence[Effect] = (), gravity: float = GRAVITY, *,
                  prepared: Terms | None = None):
    """``(x_ddot m/s^2, theta_ddot rad/s^2)`` for motor force ``force`` N (``prepared``:
    ``terms(p, effects)``, when the caller has it)."""
    tm = terms(p, effects) if prepared is None else prepared
    _, _, theta, theta_dot = state
    f_cart = tau = None
    for e in tm.cart:
        term = e.cart_force(ops, state, p)
        f_cart = term if f_cart is None else f_cart + term
    for e in tm.pivot:
        term = e.pivot_torque(ops, state, p)
        tau = term if tau is None else tau + term
    for e in tm.motor:
        force = e.motor_force(ops, force, state, p)
    total_mass = tm.total_mass
    length = tm.length
    polemass_length = tm.polemass_length
    sintheta = ops.sin(theta)
    costheta = ops.cos(theta)
    if f_cart is not None:
        force = force + f_cart
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    num = gravity * sintheta - costheta * temp
    if tau is not None:
        num = num + tau / polemass_length
    thetaacc = num / (length * (tm.inertia_ratio - tm.masspole * costheta**2 / total_mass))
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return xacc, thetaacc


def derivative(ops, state, force, p, effects: Sequence[Effect] = (), gravity: float = GRAVITY, *,
               prepared: Terms | None = None):
    """Time derivative of ``(x, x_dot, theta, theta_dot)``."""
    xacc, thetaacc = accelerations(ops, state, force, p, effects, gravity, prepared=prepared)
    return (state[1], xacc, state[3], thetaacc)


def rk4_step(ops, state, force, h, p, effects: Sequence[Effect] = (), gravity: float = GRAVITY, *,
             prepared: Terms | None = None):
    """One classical Runge-Kutta step of ``h`` s with constant motor force ``force`` N
    (``prepared``: ``terms(p, effects)``, built here when not given)."""
    tm = terms(p, effects) if prepared is None else prepared
    x, xd, th, thd = state
    h2 = h / 2
    k1 = derivative(ops, state, force, p, effects, gravity, prepared=tm)
    k2 = derivative(ops, (x + h2 * k1[0], xd + h2 * k1[1], th + h2 * k1[2], thd + h2 * k1[3]),
                    force, p, effects, gravity, prepared=tm)
    k3 = derivative(ops, (x + h2 * k2[0], xd + h2 * k2[1], th + h2 * k2[2], thd + h2 * k2[3]),
                    force, p, effects, gravity, prepared=tm)
    k4 = derivative(ops, (x + h * k3[0], xd + h * k3[1], th + h * k3[2], thd + h * k3[3]),
                    force, p, effects, gravity, prepared=tm)
    h6 = h / 6.0
    return tuple(
        s + h6 * (a + 2.0 * b + 2.0 * c + d)
        for s, a, b, c, d in zip(state, k1, k2, k3, k4)
    )


def scalar_rk4(p, effects: Sequence[Effect] = (), gravity: float = GRAVITY):
    """``rk4_step(SCALAR, state, force, h, p, effects, gravity)`` for one fixed ``p`` and
    ``effects``, as a function ``step(state, force, h) -> state`` on Python floats: what does
    not change between calls (``terms``: the effects' hooks, the masses, the pole's
    geometry) is looked up once, and the stages are written out. The arithmetic is ``accelerations``'
    and ``rk4_step``'s, operation for operation in the same order, so the result is bit for
    bit theirs (``tests/test_env.py`` checks it); about 4x faster (the estimator's predictor
    runs it every frame of training). ``p`` is read now: build a new one when it changes."""
    from s2r_sysid.sim.ops import SCALAR as ops

    tm = terms(p, effects)
    cart = tuple(e.cart_force for e in tm.cart)
    pivot = tuple(e.pivot_torque for e in tm.pivot)
    motor = tuple(e.motor_force for e in tm.motor)
    masspole, total_mass, length = tm.masspole, tm.total_mass, tm.length
    inertia_ratio, polemass_length = tm.inertia_ratio, tm.polemass_length
    sin, cos = ops.sin, ops.cos
    hooks = bool(cart or pivot or motor)

    def acc(s, force):
        # accelerations(): the same operations in the same order
        theta_dot = s[3]
        sintheta = sin(s[2])
        costheta = cos(s[2])
        if hooks:
            f_cart = tau = None
            for f in cart:
                term = f(ops, s, p)
                f_cart = term if f_cart is None else f_cart + term
            for f in pivot:
                term = f(ops, s, p)
                tau = term if tau is None else tau + term
            for f in motor:
                force = f(ops, force, s, p)
            if f_cart is not None:
                force = force + f_cart
        temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
        num = gravity * sintheta - costheta * temp
        if hooks and tau is not None:
            num = num + tau / polemass_length
        thetaacc = num / (length * (inertia_ratio - masspole * costheta**2 / total_mass))
        return temp - polemass_length * thetaacc * costheta / total_mass, thetaacc

    def step(state, force, h):
        x, v, th, w = state
        h2 = h / 2
        a1, b1 = acc(state, force)
        s2 = (x + h2 * v, v + h2 * a1, th + h2 * w, w + h2 * b1)
        a2, b2 = acc(s2, force)
        v2, w2 = s2[1], s2[3]
        s3 = (x + h2 * v2, v + h2 * a2, th + h2 * w2, w + h2 * b2)
        a3, b3 = acc(s3, force)
        v3, w3 = s3[1], s3[3]
        s4 = (x + h * v3, v + h * a3, th + h * w3, w + h * b3)
        a4, b4 = acc(s4, force)
        v4, w4 = s4[1], s4[3]
        h6 = h / 6.0
        return (x + h6 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
                th + h6 * (w + 2.0 * w2 + 2.0 * w3 + w4), w + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4))

    return step


def euler_step(ops, state, force, h, p, effects: Sequence[Effect] = (), gravity: float = GRAVITY):
    """Explicit Euler, as Gymnasium's ``kinematics_integrator="euler"``."""
    x, x_dot, theta, theta_dot = state
    xacc, thetaacc = accelerations(ops, state, force, p, effects, gravity)
    return (x + h * x_dot, x_dot + h * xacc, theta + h * theta_dot, theta_dot + h * thetaacc)


def command_map(ops, u, p, effects: Sequence[Effect]):
    """Apply the active effects' command transforms (e.g. deadband) to ``u``."""
    for e in effects:
        if e.command is not None:
            u = e.command(ops, u, p)
    return u


def measure(ops, x, theta, t, p, effects: Sequence[Effect]):
    """What the sensors report for true ``x``, ``theta`` at ``t`` s since episode start."""
    for e in effects:
        if e.measure is not None:
            x, theta = e.measure(ops, x, theta, t, p)
    return x, theta


def motor_step(ops, force, target, h, tau):
    """Exact first-order lag over ``h`` s toward constant ``target`` N.

    Returns ``(mean force over the step, force at its end)``; stable for any ``tau > 0``.
    """
    mean_frac, decay = motor_factors(ops, h, tau)
    return target + (force - target) * mean_frac, target + (force - target) * decay


def motor_factors(ops, h, tau):
    """``(mean_frac, decay)`` of ``motor_step`` over ``h`` s: the share of the force's gap
    to its target left on average over the step, and at its end (the same for every step
    of one length: a caller stepping many may compute them once)."""
    return -ops.expm1(-h / tau) * (tau / h), ops.exp(-h / tau)


def has_motor_state(effects: Sequence[Effect]) -> bool:
    return any(e.name == "motor_lag" for e in effects)


def has_latency(effects: Sequence[Effect]) -> bool:
    return any(e.name == "latency" for e in effects)


def integrate(ops, p, effects: Sequence[Effect], state0, *, n_intervals: int, n_sub: int,
              h, u_sub, force0=None, gravity: float = GRAVITY, disturb=None):
    """Integrate one window (casadi) or a batch of windows (numpy arrays over the batch).

    ``h(i)`` is the RK4 substep length (s) in measurement interval ``i``; ``u_sub(i, j)``
    the mean effective command over substep ``j`` of it (already delayed and mapped);
    ``force0`` the motor force (N) at the start, used when ``motor_lag`` is active.
    ``disturb(i, state)``, if given, returns the state after interval ``i`` with a random
    disturbance added (a stochastic model's process noise, ``diagnose.ensemble``).
    Returns the list of ``n_intervals + 1`` node states (tuples of 4).
    """
    lag = has_motor_state(effects)
    prepared = terms(p, effects)
    state = tuple(state0)
    force = force0
    nodes = [state]
    for i in range(n_intervals):
        hi = h(i)
        for j in range(n_sub):
            target = p["force_max"] * u_sub(i, j)
            if lag:
                applied, force = motor_step(ops, force, target, hi, p["motor_tau"])
            else:
                applied = target
            state = rk4_step(ops, state, applied, hi, p, effects, gravity, prepared=prepared)
        if disturb is not None:
            state = disturb(i, state)
        nodes.append(state)
    return nodes


def warmup_force(ops, p, u_warm, h_warm):
    """Motor force (N) after a warm-up under mean commands ``u_warm[0..W-1]``, step ``w``
    lasting ``h_warm[w]`` s (or ``h_warm`` s each), starting settled at the first one."""
    steps = list(h_warm) if isinstance(h_warm, (list, tuple)) else [h_warm] * len(u_warm)
    force = p["force_max"] * u_warm[0]
    for w in range(len(u_warm)):
        _, force = motor_step(ops, force, p["force_max"] * u_warm[w], steps[w], p["motor_tau"])
    return force
