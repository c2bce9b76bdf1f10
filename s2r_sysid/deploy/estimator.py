"""The state estimator a policy sees the rig through, in training and on the rig.

A rig gives a policy frame times and measured ``x`` and ``theta``, nothing else. The
``Estimator`` turns these into the policy's observation, with the same code in the
training environment (``s2r_sysid.randomize.envs``) and in the runner
(``s2r_sysid.deploy.runner``), so a policy never sees in training what a rig cannot give.

Per frame (``observe(t, x, theta)``, then ``record(u)`` for the command sent):

1. ``theta`` is unwrapped against the previous frame, and an identified gyro drift
   (``gyro_bias`` rad/s, when that effect is in the model) is subtracted:
   ``theta - gyro_bias * t``. The drift's time origin is the angle's zero, ``t = 0``: the
   episode start in simulation (``theta_measured = theta + gyro_bias * t``), the device's
   ``ZERO`` on the rig (the deploy runtime's ``t`` is the device clock since ``ZERO``), not
   the first frame, which comes a frame period or more later.
2. Velocities are backward differences over the real frame interval, optionally smoothed:
   ``v = velocity_smoothing * v_prev + (1 - velocity_smoothing) * dx/dt`` (0 on the first frame).
3. Predictor (``predictor="model"``, a Smith predictor): the estimated state is integrated
   with the model the policy was trained for (RK4, ``substep`` s) over ``horizon`` s, by
   default the model's ``latency + motor_tau``, the time until a command sent now has
   taken effect. The commands the motor sees in that time are the ones already sent,
   ``latency`` s late, through the model's command effects (deadband), and, with
   ``motor_lag``, the first-order motor force the estimator tracks from them; beyond the
   last sent command it is held. ``predictor="none"`` passes the estimate through.
4. The observation is ``(x, x_dot, theta, theta_dot)`` (predicted or not) followed by the
   last ``history`` commands sent, newest first (0 before the first), ``float32``.

Two methods give step 1-2's state estimate (``EstimatorConfig.method``):

* ``difference`` (the default; a ``policy.json`` without ``method`` is one): the backward
  differences above, the drift subtracted open loop.
* ``kalman``: a time-varying Kalman filter on the model the policy is trained for,
  linearised about upright rest (``control.linearise``; dry friction has no
  linearisation there and is left out, as in the LQR reference). Why not a steady-state
  filter: a rig's frames jitter and come late, and a steady-state gain is right for one
  interval only; why not an EKF: the policy balances within 12 degrees of upright, where the
  linear model is the analytic one to within ``1 - cos 12deg = 2%``, and the EKF's Jacobians
  and RK4 per frame would cost several times more in every training step. So each frame:

  - *predict* from the previous frame over the real interval, in pieces of constant
    command (the commands already sent, ``latency`` s late, through the command effects,
    as the predictor sees them): the ZOH discretisation of each piece
    (``scipy.linalg.expm`` of the augmented ``[[A, B], [0, 0]]``, and Van Loan's block for
    the process noise), cached per piece duration, so a steady frame rate costs no expm;
  - *update* with the measured ``(x, theta)`` (theta unwrapped; ``P - K S K^T``, symmetrised).

  State: ``(x, x_dot, theta, theta_dot)``, the motor force ``F`` N with ``motor_lag``, and
  with ``gyro_bias`` the drift angle ``d`` and its rate ``b`` (``theta_meas = theta + d``,
  ``d' = b``, ``d(0) = 0`` at the angle's zero): the drift is estimated, starting from the
  identified ``gyro_bias`` (prior std ``GYRO_PRIOR_REL |gyro_bias| + GYRO_PRIOR_ABS``, a slow
  random walk ``GYRO_WALK``), not subtracted open loop.

  Measurement noise ``noise = (x m, theta rad)``: the fit's residual scale
  (``identified.json`` ``noise``; ``train`` also takes ``--estimator-noise``), else
  ``DEFAULT_NOISE``. Process noise, a rule rather than a constant per rig: white
  acceleration noise on ``x_dot`` and ``theta_dot`` whose intensity is
  ``(PROCESS_FRACTION * a_c)^2 * PROCESS_TIME`` for the acceleration ``a_c`` that a full
  command gives that channel in the model (the model's uncertainty scales with what the
  motor can do to it): a ``PROCESS_FRACTION`` of full authority, white over
  ``PROCESS_TIME`` s (a rig is never its model: the fraction is chosen for robustness to
  the model's errors, measured, see ``PROCESS_FRACTION``). The first frame updates a broad prior (``PRIOR_STD``).
  ``velocity_smoothing`` belongs to ``difference`` only.

  The predictor (step 3) starts from the filtered state.

``EstimatorConfig`` is recorded in ``policy.json`` (``to_json``/``from_json``), with the
Kalman filter's matrices (``kalman``: states, ``A``, ``B``, ``C``, ``Q`` the process noise
intensity, ``R``, prior mean and covariance); reading checks them against the ones its
model gives.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.sim.analytic import motor_factors, scalar_rk4

PREDICTORS = ("model", "none")
METHODS = ("difference", "kalman")
#: Measurement noise std (x m, theta rad) of the Kalman filter when the fit records none.
DEFAULT_NOISE = (1e-3, 2e-3)
#: Floor of the measurement noise std (m, rad), so the filter's innovation covariance is
#: never singular.
NOISE_FLOOR = 1e-6
#: Process noise rule (see the module docstring). 0.2: on the bench rig of
#: ``scripts/bench_kalman.py`` with the physics off the model (10% less force and more cart
#: mass, or 2.4x the dry friction) it halves the velocity errors of 0.05, and is better on the
#: bench rig itself (whose dry friction the linear model leaves out); only on a rig that is
#: exactly its linear model is 0.05 better (1.6x smaller theta_dot error); 0.5 is worse everywhere.
PROCESS_FRACTION = 0.2
PROCESS_TIME = 0.02
#: Gyro drift rate: prior std (relative to |gyro_bias|, plus rad/s) and random walk, rad/s/sqrt(s).
GYRO_PRIOR_REL = 0.5
GYRO_PRIOR_ABS = 1e-3
GYRO_WALK = 1e-4
#: The first frame's prior std: x m, x_dot m/s, theta rad, theta_dot rad/s.
PRIOR_STD = (1.0, 0.5, 1.0, 1.0)
#: Piece durations the discretisation cache holds per estimator, and their resolution, s
#: (durations are rounded to it: float noise in frame times does not defeat the cache).
_CACHE_SIZE = 256
DISC_RESOLUTION = 1e-6
STATE_CHANNELS = ("x", "x_dot", "theta", "theta_dot")
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class EstimatorConfig:
    """How measurements become observations (see the module docstring)."""

    #: Model the predictor integrates: parameter values (SI) and active effect names.
    params: Mapping[str, float] = field(default_factory=dict)
    effects: tuple[str, ...] = ()
    #: Past commands in the observation.
    history: int = 3
    predictor: str = "model"
    #: Prediction horizon, s; ``None``: the model's latency + motor_tau.
    horizon: float | None = None
    #: RK4 substep of the predictor, s.
    substep: float = 0.005
    #: Weight of the previous velocity estimate, in [0, 1) (``difference`` only).
    velocity_smoothing: float = 0.0
    #: ``difference`` or ``kalman`` (see the module docstring).
    method: str = "difference"
    #: Measurement noise std ``(x m, theta rad)`` of the Kalman filter; ``None``: ``DEFAULT_NOISE``
    #: (``kalman``; ``difference`` ignores it).
    noise: tuple[float, float] | None = None

    def __post_init__(self):
        object.__setattr__(self, "params", MappingProxyType({k: float(v) for k, v in dict(self.params).items()}))
        object.__setattr__(self, "effects", tuple(self.effects))
        if isinstance(self.history, bool) or not isinstance(self.history, int) or not 0 <= self.history <= 64:
            raise S2RError(f"estimator history = {self.history!r} must be an integer in [0, 64]")
        if self.predictor not in PREDICTORS:
            raise S2RError(f"estimator predictor = {self.predictor!r}; expected one of {', '.join(PREDICTORS)}")
        if self.horizon is not None and not (math.isfinite(self.horizon) and 0 <= self.horizon <= 2.0):
            raise S2RError(f"estimator horizon = {self.horizon!r} s must be in [0, 2] s")
        if not (math.isfinite(self.substep) and 1e-4 <= self.substep <= 0.05):
            raise S2RError(f"estimator substep = {self.substep!r} s must be in [0.0001, 0.05] s")
        if not (math.isfinite(self.velocity_smoothing) and 0 <= self.velocity_smoothing < 1):
            raise S2RError(f"estimator velocity_smoothing = {self.velocity_smoothing!r} must be in [0, 1)")
        if self.method not in METHODS:
            raise S2RError(f"estimator method = {self.method!r}; expected one of {', '.join(METHODS)}")
        if self.noise is not None:
            noise = tuple(self.noise)
            if len(noise) != 2:
                raise S2RError(f"estimator noise = {self.noise!r} must be two stds (x m, theta rad)")
            for name, v in zip(("x", "theta"), noise):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                    raise S2RError(f"estimator noise {name} = {v!r} {'m' if name == 'x' else 'rad'} must be a "
                                   "finite number >= 0")
            object.__setattr__(self, "noise", (float(noise[0]), float(noise[1])))
        if self.method == "kalman" and self.noise is None:
            object.__setattr__(self, "noise", DEFAULT_NOISE)
        if self.method == "kalman" and self.velocity_smoothing:
            raise S2RError(f"estimator velocity_smoothing = {self.velocity_smoothing!r}: only the difference "
                           "estimator smooths velocities (the Kalman filter needs 0)")
        if self.predictor == "model" or self.method == "kalman":
            missing = [k for k in ("mass_cart", "mass_pole", "pole_length", "force_max") if k not in self.params]
            if missing:
                what = "predictor 'model'" if self.predictor == "model" else "method 'kalman'"
                raise S2RError(f"estimator {what} needs parameter {missing[0]!r} in its params")

    @property
    def size(self) -> int:
        """Length of the observation vector."""
        return len(STATE_CHANNELS) + self.history

    @property
    def channels(self) -> tuple[str, ...]:
        return STATE_CHANNELS + tuple(f"u[-{i + 1}]" for i in range(self.history))

    def resolved_horizon(self) -> float:
        if self.predictor == "none":
            return 0.0
        if self.horizon is not None:
            return float(self.horizon)
        lat = self.params.get("latency", 0.0) if "latency" in self.effects else 0.0
        tau = self.params.get("motor_tau", 0.0) if "motor_lag" in self.effects else 0.0
        return float(lat + tau)

    def resolved_noise(self) -> tuple[float, float]:
        """The Kalman filter's measurement noise std (x m, theta rad)."""
        return self.noise if self.noise is not None else DEFAULT_NOISE

    def to_json(self) -> dict:
        doc = {"channels": list(self.channels), "history": self.history, "predictor": self.predictor,
               "horizon": self.horizon, "resolved_horizon_s": self.resolved_horizon(),
               "substep": self.substep, "velocity_smoothing": self.velocity_smoothing,
               "params": dict(self.params), "effects": list(self.effects), "method": self.method}
        if self.method == "kalman":
            nx, nth = self.resolved_noise()
            doc["noise"] = {"x": nx, "theta": nth}
            doc["kalman"] = kalman_design(self).to_json()
        return doc

    @classmethod
    def from_json(cls, doc: Mapping, *, where: str = "estimator") -> EstimatorConfig:
        if not isinstance(doc, Mapping):
            raise S2RError(f"{where} must be an object, got {doc!r}")
        noise = doc.get("noise")
        if noise is not None:
            if not isinstance(noise, Mapping):
                raise S2RError(f"{where}: field 'noise' must be {{x, theta}}, got {noise!r}")
            noise = (noise.get("x"), noise.get("theta"))
        try:
            config = cls(params=dict(doc.get("params") or {}), effects=tuple(doc.get("effects") or ()),
                         history=doc.get("history", 3), predictor=doc.get("predictor", "model"),
                         horizon=doc.get("horizon"), substep=float(doc.get("substep", 0.005)),
                         velocity_smoothing=float(doc.get("velocity_smoothing", 0.0)),
                         method=doc.get("method", "difference"), noise=noise)
        except (TypeError, ValueError) as exc:
            raise S2RError(f"{where}: {exc}") from None
        except S2RError as exc:
            raise S2RError(f"{where}: {exc}") from None
        if config.method == "kalman" and doc.get("kalman") is not None:
            kalman_design(config).check(doc["kalman"], where=_field(where, "kalman"))
        return config


@dataclass(frozen=True)
class KalmanDesign:
    """The Kalman filter's continuous model (see the module docstring):
    ``ds/dt = A s + B u + w`` (``u`` the mapped command, ``w`` white with intensity ``Q``),
    ``y = C s + v`` (``v`` white with covariance ``R`` per frame), prior ``(m0, P0)`` at
    the first frame with the drift terms at ``t = 0``."""

    states: tuple[str, ...]
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    q: np.ndarray
    r: np.ndarray
    m0: np.ndarray
    p0: np.ndarray

    _FIELDS = (("A", "a"), ("B", "b"), ("C", "c"), ("Q", "q"), ("R", "r"), ("m0", "m0"), ("P0", "p0"))

    def to_json(self) -> dict:
        doc = {"states": list(self.states), "measured": ["x", "theta"]}
        for key, attr in self._FIELDS:
            doc[key] = getattr(self, attr).tolist()
        return doc

    def check(self, doc, *, where: str) -> None:
        """One line naming the first field of a recorded design that its model does not give."""
        if not isinstance(doc, Mapping):
            raise S2RError(f"{where} must be an object, got {doc!r}")
        states = doc.get("states")
        if states is not None and list(states) != list(self.states):
            raise S2RError(f"{_field(where, 'states')} is {states!r}, but its model (params, effects) gives "
                           f"{list(self.states)!r}")
        for key, attr in self._FIELDS:
            if key not in doc:
                continue
            want = getattr(self, attr)
            try:
                got = np.asarray(doc[key], dtype=float)
            except (TypeError, ValueError):
                raise S2RError(f"{_field(where, key)} must be a numeric matrix of shape {want.shape}, "
                               f"got {doc[key]!r}") from None
            if got.shape != want.shape:
                raise S2RError(f"{_field(where, key)} has shape {got.shape}, but its model (params, effects, "
                               f"states {', '.join(self.states)}) gives {want.shape}")
            if not np.allclose(got, want, rtol=1e-9, atol=1e-12):
                raise S2RError(f"{_field(where, key)} differs from the one its model (params, effects, noise) "
                               "gives: the sidecar was edited or written by another model")


def _field(where: str, key: str) -> str:
    """``"f.json: field 'a.b'"`` + ``c`` -> ``"f.json: field 'a.b.c'"``."""
    if where.endswith("'") and "field '" in where:
        return f"{where[:-1]}.{key}'"
    return f"{where}: field {key!r}"


def kalman_design(config: EstimatorConfig, *, catalogue=None) -> KalmanDesign:
    """The Kalman filter's matrices for ``config`` (see the module docstring)."""
    from s2r_sysid.control import continuous_model, linearise

    p, active = _model(config, catalogue)
    a4, b4 = linearise(p, active)
    fmax = p["force_max"]
    lag = "motor_lag" in config.effects and p["motor_tau"] > 0
    gyro = "gyro_bias" in config.effects
    a_phys, b_phys = continuous_model(p, active if lag else tuple(e for e in active if e.name != "motor_lag"))
    states = list(STATE_CHANNELS) + (["force"] if lag else []) + (["drift", "drift_rate"] if gyro else [])
    n, n_phys = len(states), a_phys.shape[0]
    a = np.zeros((n, n))
    b = np.zeros((n, 1))
    a[:n_phys, :n_phys] = a_phys
    b[:n_phys] = b_phys
    c = np.zeros((2, n))
    c[0, 0] = c[1, 2] = 1.0
    q = np.zeros((n, n))
    for i in (1, 3):  # x_dot, theta_dot: acceleration of a full command, times the rule
        q[i, i] = (PROCESS_FRACTION * abs(float(b4[i, 0])) * fmax) ** 2 * PROCESS_TIME
    m0 = np.zeros(n)
    p0 = np.zeros((n, n))
    for i, sd in enumerate(PRIOR_STD):
        p0[i, i] = sd**2
    if gyro:
        i = n - 2
        a[i, i + 1] = 1.0
        c[1, i] = 1.0
        bias = float(p["gyro_bias"])
        q[i + 1, i + 1] = GYRO_WALK**2
        m0[i + 1] = bias
        p0[i + 1, i + 1] = (GYRO_PRIOR_REL * abs(bias) + GYRO_PRIOR_ABS) ** 2
    nx, nth = config.resolved_noise()
    r = np.diag([max(nx, NOISE_FLOOR) ** 2, max(nth, NOISE_FLOOR) ** 2])
    if not all(np.all(np.isfinite(v)) for v in (a, b, q, m0, p0)):
        raise S2RError(f"estimator method 'kalman': the model (params {dict(config.params)!r}) linearises to "
                       "non-finite matrices")
    return KalmanDesign(tuple(states), a, b, c, q, r, m0, p0)


def _model(config: EstimatorConfig, catalogue=None):
    """``(params, active effects)`` of the model: every catalogue parameter, the config's values."""
    from s2r_sysid.effects import default_catalogue

    cat = catalogue or default_catalogue()
    unknown = [e for e in config.effects if e not in cat.names]
    if unknown:
        raise S2RError(f"estimator effect {unknown[0]!r} is not in the effect catalogue "
                       f"({', '.join(cat.names)})")
    full = cat.params({k: v for k, v in config.params.items() if k in {p.name for p in cat.parameters}})
    return dict(full.with_effects(config.effects)), cat.active(config.effects)


class Estimator:
    """Observations from raw measurements; one instance per episode stream (``reset``)."""

    def __init__(self, config: EstimatorConfig, *, catalogue=None):
        from s2r_sysid.sim.ops import SCALAR

        self.config = config
        self._ops = SCALAR
        self._horizon = config.resolved_horizon()
        self._predict = config.predictor == "model" and self._horizon > 0
        self._kalman = kalman_design(config, catalogue=catalogue) if config.method == "kalman" else None
        # the commands the motor sees are tracked for the predictor and the Kalman filter
        self._track = self._predict or self._kalman is not None
        self._disc: dict = {}  # piece duration -> (Phi, Gamma, Qd)
        if self._kalman is not None:  # imported now, not on a rig's first frames
            from scipy.linalg import expm

            self._expm = expm
        if config.predictor == "model" or self._kalman is not None:
            self._p, active = _model(config, catalogue)
            # every active effect: the motor's back-EMF envelope and the pole's geometry
            # (pole_inertia) are dynamics too (rk4_step passes over the other kinds)
            self._dyn = tuple(active)
            self._cmd = tuple(e for e in active if e.command is not None)
            self._lag = "motor_lag" in config.effects and self._p["motor_tau"] > 0
            self._latency = self._p["latency"] if "latency" in config.effects else 0.0

            self._rk4 = scalar_rk4(self._p, self._dyn)
        else:
            self._p = dict(config.params)
            self._dyn = self._cmd = ()
            self._lag = False
            self._latency = 0.0
        self._gyro = float(config.params.get("gyro_bias", 0.0)) if "gyro_bias" in config.effects else 0.0
        if self._kalman is not None:
            self._gyro = 0.0  # the filter estimates the drift
        self.reset()

    # --- episode stream ------------------------------------------------------------------

    @property
    def filter_states(self) -> tuple[str, ...]:
        """The names of the Kalman filter's states (``mean``'s entries); () without one."""
        return tuple(self._kalman.states) if self._kalman is not None else ()

    def reset(self) -> None:
        """Forget the past: a new episode."""
        #: the previous frame: (t, x, theta as measured, theta unwrapped, theta drift-corrected)
        self._prev: tuple[float, float, float, float, float] | None = None
        self._v = (0.0, 0.0)
        self._sent: deque = deque(maxlen=self.config.history or 1)  # newest last
        # commands the motor will see: (time it sees it, mapped value), oldest first
        self._pending: deque = deque()
        self._applied = 0.0  # mapped command the motor sees at self._t_force
        self._force = 0.0
        self._t_force: float | None = None
        self.state = np.zeros(4)
        #: the Kalman filter's mean and covariance after the last frame (``kalman`` only)
        self.mean: np.ndarray | None = None
        self.covariance: np.ndarray | None = None

    def observe(self, t: float, x: float, theta: float) -> np.ndarray:
        """The observation for the frame at ``t`` s with measurements ``x`` m, ``theta`` rad."""
        t, x, theta = float(t), float(x), float(theta)
        if not (math.isfinite(t) and math.isfinite(x) and math.isfinite(theta)):
            raise S2RError(f"estimator: non-finite measurement t={t!r}, x={x!r}, theta={theta!r}")
        prev = self._prev
        if prev is None:
            th = theta
            v = (0.0, 0.0)
        else:
            t_p, x_p, raw_p, th_p, th_c_p = prev
            if t <= t_p:
                raise S2RError(f"estimator: frame time {t!r} s is not after the previous one ({t_p!r} s)")
            th = th_p + math.remainder(theta - raw_p, TWO_PI)
        th_c = th - self._gyro * t  # drift since the angle's zero at t = 0
        if prev is not None and self._kalman is not None:
            v = self._v
        elif prev is not None:
            dt = t - t_p
            dx, dth = (x - x_p) / dt, (th_c - th_c_p) / dt
            a = self.config.velocity_smoothing
            v = (a * self._v[0] + (1 - a) * dx, a * self._v[1] + (1 - a) * dth)
        self._prev, self._v = (t, x, theta, th, th_c), v
        pieces = self._advance_motor(t) if self._track else ()
        if self._kalman is not None:
            m = self._filter(t, x, th, pieces)
            s = (float(m[0]), float(m[1]), float(m[2]), float(m[3]))
        else:
            s = (x, v[0], th_c, v[1])
        if self._predict:
            s = self._predict_state(t, s)
        self.state = np.array(s)
        obs = np.zeros(self.config.size, dtype=np.float32)
        obs[:4] = s
        for i, u in enumerate(reversed(self._sent)):
            obs[4 + i] = u
        return obs

    def record(self, u: float) -> None:
        """The command ``u`` in [-1, 1] sent after the last ``observe``."""
        u = float(u)
        if not (math.isfinite(u) and -1.0 <= u <= 1.0):
            raise S2RError(f"estimator: command u = {u!r} is outside [-1, 1]")
        if self._prev is None:
            raise S2RError("estimator: record() before the first observe()")
        if self.config.history:
            self._sent.append(u)
        if self._track:
            mapped = u
            for e in self._cmd:
                mapped = e.command(self._ops, mapped, self._p)
            self._pending.append((self._prev[0] + self._latency, float(mapped)))

    # --- the predictor -------------------------------------------------------------------

    def _pieces(self, t0: float, t1: float, *, consume: bool):
        """``(duration, mapped command)`` pieces the motor sees over ``[t0, t1]``."""
        pend = self._pending
        u = self._applied
        t = t0
        out = []
        i = 0
        items = list(pend)
        while i < len(items) and items[i][0] <= t1:
            ts, val = items[i]
            if ts > t:
                out.append((ts - t, u))
                t = ts
            u = val
            i += 1
        if t1 > t:
            out.append((t1 - t, u))
        if consume:
            for _ in range(i):
                pend.popleft()
            self._applied = u
        return out, u

    def _advance_motor(self, t: float):
        """The pieces ``(duration, mapped command)`` since the previous frame; the motor force."""
        if self._t_force is None:
            self._t_force = t
            return ()
        pieces, _ = self._pieces(self._t_force, t, consume=True)
        if self._lag:
            fmax, tau = self._p["force_max"], self._p["motor_tau"]
            for d, u in pieces:
                self._force = fmax * u + (self._force - fmax * u) * math.exp(-d / tau)
        self._t_force = t
        return pieces

    # --- the Kalman filter ---------------------------------------------------------------

    def _discretise(self, d: float):
        """``(Phi, Gamma, Qd)`` over ``d`` s: ZOH of ``(A, B)`` and Van Loan's process noise."""
        d = round(d / DISC_RESOLUTION) * DISC_RESOLUTION  # depends on the rounded duration only
        hit = self._disc.get(d)
        if hit is not None:
            return hit
        expm = self._expm
        k = self._kalman
        n = k.a.shape[0]
        blk = np.zeros((n + 1, n + 1))
        blk[:n, :n] = k.a
        blk[:n, n:] = k.b
        e = expm(blk * d)
        phi, gam = e[:n, :n], e[:n, n]
        vl = np.zeros((2 * n, 2 * n))
        vl[:n, :n] = -k.a
        vl[:n, n:] = k.q
        vl[n:, n:] = k.a.T
        f = expm(vl * d)
        qd = phi @ f[:n, n:]
        qd = 0.5 * (qd + qd.T)
        if len(self._disc) >= _CACHE_SIZE:
            self._disc.clear()
        self._disc[d] = out = (phi, gam, qd)
        return out

    def _filter(self, t: float, x: float, theta: float, pieces) -> np.ndarray:
        """Predict over ``pieces`` (the previous frame to ``t``), update with ``(x, theta)``."""
        k = self._kalman
        if self.mean is None:
            m, p = k.m0.copy(), k.p0.copy()
            if "drift" in k.states:  # the drift accumulated since the angle's zero at t = 0
                i = k.states.index("drift")
                phi = np.array([[1.0, t], [0.0, 1.0]])
                qd = k.q[i + 1, i + 1] * np.array([[t**3 / 3, t**2 / 2], [t**2 / 2, t]])
                sub = np.ix_([i, i + 1], [i, i + 1])
                m[i:i + 2] = phi @ m[i:i + 2]
                p[sub] = phi @ p[sub] @ phi.T + qd
        else:
            m, p = self.mean, self.covariance
            for d, u in pieces:
                phi, gam, qd = self._discretise(d)
                m = phi @ m + gam * u
                p = phi @ p @ phi.T + qd
        # the innovation covariance is 2 x 2: inverted in closed form
        c = k.c
        pct = p @ c.T
        (s00, s01), (_, s11) = (c @ pct + k.r).tolist()
        det = s00 * s11 - s01 * s01
        gain = pct @ np.array(((s11, -s01), (-s01, s00))) / det
        m = m + gain @ (np.array((x, theta)) - c @ m)
        p = p - gain @ pct.T
        p = 0.5 * (p + p.T)
        self.mean, self.covariance = m, p
        return m

    def _predict_state(self, t: float, s):
        # analytic.rk4_step and motor_step on floats, bit for bit (scalar_rk4; the motor
        # lag's factors computed once per piece, whose substeps are all of one length)
        pieces, _ = self._pieces(t, t + self._horizon, consume=False)
        p, step = self._p, self._rk4
        fmax = p["force_max"]
        tau = p["motor_tau"] if self._lag else 0.0
        force = self._force
        h_max = self.config.substep
        for d, u in pieces:
            n = max(1, int(math.ceil(d / h_max - 1e-9)))
            h = d / n
            target = fmax * u
            if self._lag:  # analytic.motor_step's exact first-order lag over h
                mean_frac, decay = motor_factors(self._ops, h, tau)
                for _ in range(n):
                    applied, force = target + (force - target) * mean_frac, target + (force - target) * decay
                    s = step(s, applied, h)
            else:
                for _ in range(n):
                    s = step(s, target, h)
        return tuple(float(v) for v in s)
