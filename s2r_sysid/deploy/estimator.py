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

``EstimatorConfig`` is recorded in ``policy.json`` (``to_json``/``from_json``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from s2r_sysid.errors import S2RError

PREDICTORS = ("model", "none")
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
    #: Weight of the previous velocity estimate, in [0, 1).
    velocity_smoothing: float = 0.0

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
        if self.predictor == "model":
            missing = [k for k in ("mass_cart", "mass_pole", "pole_length", "force_max") if k not in self.params]
            if missing:
                raise S2RError(f"estimator predictor 'model' needs parameter {missing[0]!r} in its params")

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

    def to_json(self) -> dict:
        return {"channels": list(self.channels), "history": self.history, "predictor": self.predictor,
                "horizon": self.horizon, "resolved_horizon_s": self.resolved_horizon(),
                "substep": self.substep, "velocity_smoothing": self.velocity_smoothing,
                "params": dict(self.params), "effects": list(self.effects)}

    @classmethod
    def from_json(cls, doc: Mapping, *, where: str = "estimator") -> EstimatorConfig:
        if not isinstance(doc, Mapping):
            raise S2RError(f"{where} must be an object, got {doc!r}")
        try:
            return cls(params=dict(doc.get("params") or {}), effects=tuple(doc.get("effects") or ()),
                       history=doc.get("history", 3), predictor=doc.get("predictor", "model"),
                       horizon=doc.get("horizon"), substep=float(doc.get("substep", 0.005)),
                       velocity_smoothing=float(doc.get("velocity_smoothing", 0.0)))
        except (TypeError, ValueError) as exc:
            raise S2RError(f"{where}: {exc}") from None


class Estimator:
    """Observations from raw measurements; one instance per episode stream (``reset``)."""

    def __init__(self, config: EstimatorConfig, *, catalogue=None):
        from s2r_sysid.effects import default_catalogue
        from s2r_sysid.sim.ops import SCALAR

        self.config = config
        self._ops = SCALAR
        self._horizon = config.resolved_horizon()
        self._predict = config.predictor == "model" and self._horizon > 0
        if config.predictor == "model":
            cat = catalogue or default_catalogue()
            unknown = [e for e in config.effects if e not in cat.names]
            if unknown:
                raise S2RError(f"estimator effect {unknown[0]!r} is not in the effect catalogue "
                               f"({', '.join(cat.names)})")
            full = cat.params({k: v for k, v in config.params.items() if k in {p.name for p in cat.parameters}})
            self._p = dict(full.with_effects(config.effects))
            active = cat.active(config.effects)
            self._dyn = tuple(e for e in active if e.cart_force is not None or e.pivot_torque is not None)
            self._cmd = tuple(e for e in active if e.command is not None)
            self._lag = "motor_lag" in config.effects and self._p["motor_tau"] > 0
            self._latency = self._p["latency"] if "latency" in config.effects else 0.0
        else:
            self._p = dict(config.params)
            self._dyn = self._cmd = ()
            self._lag = False
            self._latency = 0.0
        self._gyro = float(config.params.get("gyro_bias", 0.0)) if "gyro_bias" in config.effects else 0.0
        self.reset()

    # --- episode stream ------------------------------------------------------------------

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
        if prev is not None:
            dt = t - t_p
            dx, dth = (x - x_p) / dt, (th_c - th_c_p) / dt
            a = self.config.velocity_smoothing
            v = (a * self._v[0] + (1 - a) * dx, a * self._v[1] + (1 - a) * dth)
        self._prev, self._v = (t, x, theta, th, th_c), v
        s = (x, v[0], th_c, v[1])
        if self._predict:
            self._advance_motor(t)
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
        if self._predict:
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

    def _advance_motor(self, t: float) -> None:
        if self._t_force is None:
            self._t_force = t
            return
        pieces, _ = self._pieces(self._t_force, t, consume=True)
        if self._lag:
            fmax, tau = self._p["force_max"], self._p["motor_tau"]
            for d, u in pieces:
                self._force = fmax * u + (self._force - fmax * u) * math.exp(-d / tau)
        self._t_force = t

    def _predict_state(self, t: float, s):
        from s2r_sysid.sim import analytic

        ops, p, eff = self._ops, self._p, self._dyn
        pieces, _ = self._pieces(t, t + self._horizon, consume=False)
        fmax = p["force_max"]
        tau = p["motor_tau"] if self._lag else 0.0
        force = self._force
        h_max = self.config.substep
        for d, u in pieces:
            n = max(1, int(math.ceil(d / h_max - 1e-9)))
            h = d / n
            target = fmax * u
            for _ in range(n):
                if self._lag:
                    applied, force = analytic.motor_step(ops, force, target, h, tau)
                else:
                    applied = target
                s = analytic.rk4_step(ops, s, applied, h, p, eff)
        return tuple(float(v) for v in s)
