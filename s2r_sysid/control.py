"""Reference controllers: the analytic model linearised at upright rest (``linearise``), its
zero-order-hold discretisation (``zoh``), and the model-based reference controller of the
frame-period frontier study, used by the virtual rig, the deploy runner and the study.

``ReferenceController`` is an upper bound for the DQN policies: a discrete-time LQR with a
steady-state Kalman filter, both designed on the TRUE model (the analytic linearisation of
``linearise`` at upright rest, with a motor-force lag state when
``motor_lag`` is on) and with the actuator dead time in the model.

The continuous model ``ds/dt = A s + B u`` (``u`` normalised, force ``force_max u``) is
discretised with a zero-order hold at the frame period ``T``. The dead time ``L = d T + f``
(``0 <= f < T``) makes the command of frame ``k`` act from ``t_k + L``; splitting the ZOH
integral at ``f`` gives ``s_{k+1} = Phi s_k + Gamma1 u_{k-d-1} + Gamma0 u_{k-d}`` with
``Gamma0 = int_0^{T-f} e^{As} ds B`` and ``Gamma1 = e^{A(T-f)} int_0^f e^{As} ds B``. The
past commands become extra states of an augmented model ``z = (s, u_{k-1}, ..., u_{k-m})``
(``m = d + (f > 0)``), on which a DARE gives the LQR gain (the weights of ``lqr_gain`` on the
physical states, a small weight on the buffered commands).

The filter estimates only the physical state: the buffered commands are known exactly
(what was sent, after clipping to [-1, 1]) and enter its prediction as inputs. Its
steady-state gain comes from the dual DARE with measurement noise ``(noise_x,
noise_theta)`` on ``y = (x, theta)`` and process noise from a small force disturbance on
the input channel plus a small diagonal. Each frame: update with the measurement,
command ``u = clip(-K z)``, predict the next frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY

#: Frame periods the design accepts, s.
PERIOD_RANGE = (0.002, 2.0)
#: Dead times the design accepts, s.
LATENCY_RANGE = (0.0, 5.0)
#: LQR weights: physical states as ``rig.experiments.lqr_gain`` (x, x_dot, theta, theta_dot).
STATE_WEIGHTS = (1 / 0.2**2, 1 / 1.0**2, 1 / 0.05**2, 1 / 1.0**2)
#: LQR weight on the motor force state (N^-2) and on each buffered command.
FORCE_WEIGHT = 1e-4
BUFFER_WEIGHT = 1e-3
#: LQR weight on the normalised command.
COMMAND_WEIGHT = 1 / 0.5**2
#: Kalman process noise: force disturbance std on the input channel (N, held over a frame)
#: and the small diagonal added on every physical state (variance per frame).
FORCE_NOISE_N = 0.2
STATE_NOISE_VAR = 1e-8
#: Fractions of the frame period below which a fractional dead time counts as whole.
_FRACTION_TOL = 1e-9

_REQUIRED_PARAMS = ("mass_cart", "mass_pole", "pole_length", "force_max")


def _number(name: str, value, *, low: float, high: float | None, unit: str = "") -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise S2RError(f"{name} = {value!r} is not a number") from None
    if isinstance(value, bool) or not math.isfinite(v) or v < low or (high is not None and v > high):
        span = f"in [{low:g}, {high:g}]" if high is not None else f">= {low:g}"
        raise S2RError(f"{name} = {value!r}{' ' + unit if unit else ''} must be a finite number {span}"
                       f"{' ' + unit if unit else ''}")
    return v


def linearise(params: Mapping[str, float], effects: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A, B)`` of the analytic model at upright rest; input: force N."""
    p = dict(params)
    # dry friction (cart_coulomb, and the Stribeck excess on its tanh) has no useful
    # linearisation at rest: leave it out; every other effect stays, the pole's geometry
    # (pole_inertia) included (rk4_step passes over the non-dynamic kinds)
    dyn = tuple(e for e in effects if e.name not in ("cart_coulomb", "stribeck"))

    def f(s, force):
        return np.array(analytic.derivative(NUMPY, tuple(s), force, p, dyn), dtype=float)

    s0 = np.zeros(4)
    eps = 1e-6
    a = np.zeros((4, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        a[:, j] = (f(s0 + d, 0.0) - f(s0 - d, 0.0)) / (2 * eps)
    b = ((f(s0, eps) - f(s0, -eps)) / (2 * eps)).reshape(4, 1)
    return a, b


def zoh(a: np.ndarray, b: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation over ``tau`` s: ``(e^{A tau}, int_0^tau e^{As} ds B)``."""
    from scipy.linalg import expm

    n, m = a.shape[0], b.shape[1]
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = a
    blk[:n, n:] = b
    e = expm(blk * tau)
    return e[:n, :n], e[:n, n:]


def continuous_model(params: Mapping[str, float], effects: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A, B)`` at upright rest, input the normalised command ``u``; state
    ``(x, x_dot, theta, theta_dot)`` plus the motor force ``F`` N when ``motor_lag`` is
    among ``effects`` (``Effect`` objects)."""
    a, b = linearise(params, effects)
    fmax = float(params["force_max"])
    if not any(e.name == "motor_lag" for e in effects):
        return a, b * fmax
    tau = float(params["motor_tau"])
    if not (math.isfinite(tau) and tau > 0):
        raise S2RError(f"params motor_tau = {tau!r} s must be > 0 with motor_lag")
    n = a.shape[0]
    aa = np.zeros((n + 1, n + 1))
    aa[:n, :n] = a
    aa[:n, n:] = b
    aa[n, n] = -1.0 / tau
    bb = np.zeros((n + 1, 1))
    bb[n, 0] = fmax / tau
    return aa, bb


def split_delay(latency: float, period: float) -> tuple[int, float]:
    """``(d, f)`` with ``latency = d * period + f`` and ``0 <= f < period`` (a fraction
    within ``1e-9 period`` of 0 or of a whole frame rounds to it)."""
    q = latency / period
    d = int(math.floor(q + _FRACTION_TOL))
    f = latency - d * period
    if f < _FRACTION_TOL * period:
        f = 0.0
    return d, f


def delayed_discretisation(a: np.ndarray, b: np.ndarray, period: float, latency: float):
    """``(Phi, Gamma0, Gamma1, d, f)`` of the ZOH model with dead time ``latency``:
    ``s_{k+1} = Phi s_k + Gamma1 u_{k-d-1} + Gamma0 u_{k-d}``."""
    d, f = split_delay(latency, period)
    phi, _ = zoh(a, b, period)
    e_rest, gamma0 = zoh(a, b, period - f)
    if f > 0.0:
        _, g_f = zoh(a, b, f)
        gamma1 = e_rest @ g_f
    else:
        gamma1 = np.zeros_like(gamma0)
    return phi, gamma0, gamma1, d, f


def augmented_model(phi: np.ndarray, gamma0: np.ndarray, gamma1: np.ndarray, d: int, f: float):
    """``(Az, Bz, m)``: ``z_{k+1} = Az z_k + Bz u_k`` for ``z_k = (s_k, u_{k-1}, ..., u_{k-m})``,
    ``m = d + (f > 0)`` buffered commands."""
    n = phi.shape[0]
    m = d + (1 if f > 0.0 else 0)
    az = np.zeros((n + m, n + m))
    bz = np.zeros((n + m, 1))
    az[:n, :n] = phi
    # u_{k-d}: the new command itself if d == 0, else buffer slot d (state n + d - 1)
    if d == 0:
        bz[:n] += gamma0
    else:
        az[:n, n + d - 1:n + d] += gamma0
    if f > 0.0:  # u_{k-d-1}: buffer slot d + 1
        az[:n, n + d:n + d + 1] += gamma1
    if m:
        bz[n, 0] = 1.0
        for j in range(1, m):
            az[n + j, n + j - 1] = 1.0
    return az, bz, m


class ReferenceController:
    """LQR plus steady-state Kalman filter on the true model with its dead time (see the
    module docstring). Runner API: ``reset()``, ``control_period``, ``act(t, x, theta) -> u``
    with ``u`` in [-1, 1].

    With ``gyro_bias`` in ``effects`` the model's integrated-gyro drift is removed from each
    ``theta`` first, as a trained policy's ``Estimator`` does: ``theta - gyro_bias * t``, ``t``
    from the angle's zero (the episode start in simulation, the device's ``ZERO`` on a rig;
    ``theta_measured = theta + gyro_bias * t``)."""

    def __init__(self, *, params: Mapping[str, float], effects: Sequence[str], control_period: float,
                 latency: float | None = None, noise_x: float = 1e-3, noise_theta: float = 2e-3,
                 catalogue=None):
        from scipy.linalg import solve_discrete_are

        from s2r_sysid.effects import default_catalogue

        period = _number("control_period", control_period, low=PERIOD_RANGE[0], high=PERIOD_RANGE[1], unit="s")
        nx = _number("noise_x", noise_x, low=0.0, high=None, unit="m")
        nth = _number("noise_theta", noise_theta, low=0.0, high=None, unit="rad")
        cat = catalogue or default_catalogue()
        if isinstance(effects, str):
            raise S2RError(f"effects = {effects!r} must be a sequence of effect names, not one string")
        names = tuple(str(e) for e in effects)
        active = cat.active(names)
        p = {str(k): v for k, v in dict(params).items()}
        for k in _REQUIRED_PARAMS + ("cart_viscous", "pivot_damping", "latency", "motor_tau"):
            if k not in p and (k in _REQUIRED_PARAMS or any(k in e.parameter_names for e in active)):
                raise S2RError(f"params: missing {k!r}")
        for k, v in p.items():
            try:
                ok = math.isfinite(float(v))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise S2RError(f"params {k} = {v!r} is not a finite number")
        p = {k: float(v) for k, v in p.items()}
        if p["force_max"] <= 0:
            raise S2RError(f"params force_max = {p['force_max']!r} N must be > 0")
        if latency is None:
            latency = p.get("latency", 0.0) if "latency" in names else 0.0
        lat = _number("latency", latency, low=LATENCY_RANGE[0], high=LATENCY_RANGE[1], unit="s")

        a, b = continuous_model(p, active)
        phi, g0, g1, d, f = delayed_discretisation(a, b, period, lat)
        az, bz, m = augmented_model(phi, g0, g1, d, f)
        n = phi.shape[0]
        q = np.diag(list(STATE_WEIGHTS) + [FORCE_WEIGHT] * (n - 4) + [BUFFER_WEIGHT] * m)
        r = np.array([[COMMAND_WEIGHT]])
        what = (f"control_period {period:g} s, latency {lat:g} s, noise_x {nx:g} m, noise_theta {nth:g} rad")
        try:
            pz = solve_discrete_are(az, bz, q, r)
            k = np.linalg.solve(r + bz.T @ pz @ bz, bz.T @ pz @ az)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise S2RError(f"cannot design the reference controller for {what}: {exc}") from None

        # Kalman filter on the physical state; the commands are known inputs.
        c = np.zeros((2, n))
        c[0, 0] = 1.0
        c[1, 2] = 1.0
        # a force disturbance (N, held over a frame) on the cart, beside any motor-force state
        b_w = np.zeros((n, 1))
        b_w[:4] = b[:4] / float(p["force_max"]) if n == 4 else a[:4, 4:5]
        _, g_w = zoh(a, b_w, period)
        qn = FORCE_NOISE_N**2 * (g_w @ g_w.T) + STATE_NOISE_VAR * np.eye(n)
        rn = np.diag([max(nx, 1e-6) ** 2, max(nth, 1e-6) ** 2])
        try:
            pk = solve_discrete_are(phi.T, c.T, qn, rn)
            lk = pk @ c.T @ np.linalg.inv(c @ pk @ c.T + rn)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise S2RError(f"cannot design the reference controller for {what}: {exc}") from None
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(lk))):
            raise S2RError(f"cannot design the reference controller for {what}: the gains are not finite")

        self._period = period
        self.latency = lat
        #: the drift rate removed from theta, rad/s (0 without the ``gyro_bias`` effect)
        self.gyro_bias = float(p.get("gyro_bias", 0.0)) if "gyro_bias" in names else 0.0
        self.delay_frames, self.delay_fraction = d, f
        self.phi, self.gamma0, self.gamma1 = phi, g0, g1
        self.a_aug, self.b_aug = az, bz
        self.gain = k.ravel()
        self.kalman_gain = lk
        self._n, self._m, self._c = n, m, c
        # u_{k-1} ... u_{k-d-1} as needed by the prediction (at least d + 1 slots)
        self._hist_len = d + 1
        self.reset()

    @property
    def control_period(self) -> float:
        return self._period

    def reset(self) -> None:
        """Forget the estimate and the command history (the next ``act`` starts afresh)."""
        self._s = np.zeros(self._n)
        self._hist = np.zeros(self._hist_len)  # _hist[j] = u_{k-1-j}
        self._started = False

    def command(self, z: np.ndarray) -> float:
        """The LQR's command ``clip(-K z, -1, 1)`` (0 if not finite) for the augmented state
        ``z`` = (physical state, ``u_{k-1}`` .. ``u_{k-m}``)."""
        u = float(-self.gain @ z)
        u = 1.0 if u > 1.0 else -1.0 if u < -1.0 else u
        return u if math.isfinite(u) else 0.0

    def act(self, t: float, x: float, theta: float) -> float:
        """The command ``u`` in [-1, 1] for this frame's measured ``x`` m and ``theta`` rad at
        ``t`` s from the angle's zero."""
        y = np.array([float(x), float(theta) - self.gyro_bias * float(t)])
        if not self._started:
            self._s = np.zeros(self._n)
            self._s[0], self._s[2] = y
            self._started = True
        else:
            self._s = self._s + self.kalman_gain @ (y - self._c @ self._s)
        u = self.command(np.concatenate([self._s, self._hist[:self._m]]))
        # predict the next frame with the exact commands: u_{k-d} and u_{k-d-1}
        d = self.delay_frames
        hist = np.concatenate([[u], self._hist])  # hist[j] = u_{k-j}
        self._s = self.phi @ self._s + self.gamma0[:, 0] * hist[d] + self.gamma1[:, 0] * hist[d + 1]
        self._hist = hist[:self._hist_len]
        return u
