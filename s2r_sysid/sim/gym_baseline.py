"""The Gymnasium baseline: the analytic CartPole-v1 model the reference study trained on.

Gymnasium's ``CartPoleEnv`` integrates the frictionless cart-pole with explicit Euler,
``tau = 0.02`` s per action, gravity 9.8 m/s^2, cart 1.0 kg, pole 0.1 kg with half-length
0.5 m (here ``pole_length = 1.0`` m, the full rod) and force ``10 N * u`` with u = +-1.
``GymnasiumModel`` runs exactly those equations (``s2r_sysid.sim.analytic.euler_step``,
which reproduces Gymnasium bit for bit), vectorised in numpy over a batch of states and
parameter sets; any rigid parameters of a ``ParameterSet`` can replace Gymnasium's
constants. Effects are not part of this model: it is the frictionless, delay-free
reference that every later result is compared against.

Commands are normalised ``u`` in [-1, 1] (clipped), force ``force_max * u`` N; a Gymnasium
action ``a`` in {0, 1} is ``u = 2 a - 1`` (``action_to_command``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.params import RIGID_PARAMETERS, ParameterSet
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY

if TYPE_CHECKING:
    from s2r_sysid.sim.rollout import RolloutResult

#: Gymnasium CartPole-v1 constants: Euler step (s) and gravity (m/s^2).
GYMNASIUM_TAU = 0.02
GYMNASIUM_GRAVITY = 9.8

#: Gymnasium CartPole-v1 as a ParameterSet: cart 1.0 kg, pole 0.1 kg, full length 1.0 m
#: (half-length 0.5 m), force 10 N at |u| = 1, every effect at its off value.
GYMNASIUM_PARAMS: ParameterSet = ParameterSet.from_mapping(
    {"mass_cart": 1.0, "mass_pole": 0.1, "pole_length": 1.0, "force_max": 10.0},
    source="GYMNASIUM_PARAMS",
).with_effects(())

#: Names of the parameters the baseline uses (the rigid body).
RIGID_NAMES: tuple[str, ...] = tuple(p.name for p in RIGID_PARAMETERS)


def action_to_command(action) -> np.ndarray:
    """Gymnasium's discrete action ``a`` (0 push left, 1 push right) as ``u = 2 a - 1``."""
    a = np.asarray(action)
    if a.size and not np.all((a == 0) | (a == 1)):
        raise S2RError(f"discrete actions must be 0 or 1, got {np.unique(a)[:5].tolist()}")
    return 2.0 * a.astype(float) - 1.0


def _rigid_arrays(params) -> dict[str, np.ndarray]:
    """Rigid parameters as ``(B,)`` arrays (B = 1 for a single set)."""
    if isinstance(params, ParameterSet):
        return {n: np.array([float(params[n])]) for n in RIGID_NAMES}
    if isinstance(params, Mapping):
        return _rigid_arrays(GYMNASIUM_PARAMS.replace({k: v for k, v in params.items()}, source="params"))
    items = list(params)
    if not items:
        raise S2RError("params is an empty sequence; give at least one ParameterSet")
    sets = [p if isinstance(p, ParameterSet) else GYMNASIUM_PARAMS.replace(dict(p), source="params")
            for p in items]
    from s2r_sysid.sim.rollout import stack_params  # MuJoCo: only when a batch is stacked

    stacked = stack_params(sets)
    missing = [n for n in RIGID_NAMES if n not in stacked]
    if missing:
        raise S2RError(f"params lack rigid parameter(s) {', '.join(missing)}")
    return {n: stacked[n] for n in RIGID_NAMES}


@dataclass(frozen=True)
class GymnasiumModel:
    """Gymnasium's CartPole-v1 equations, vectorised over a batch.

    ``params``: a ParameterSet (only its rigid parameters are used), a sequence of them
    (one per batch element), or a mapping of rigid values; Gymnasium's constants by
    default. ``tau`` s: Euler step; ``gravity`` m/s^2.
    """

    params: ParameterSet | Sequence[ParameterSet] | Mapping[str, float] = GYMNASIUM_PARAMS
    tau: float = GYMNASIUM_TAU
    gravity: float = GYMNASIUM_GRAVITY
    _p: Mapping[str, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (isinstance(self.tau, (int, float)) and math.isfinite(self.tau) and 0 < self.tau <= 1.0):
            raise S2RError(f"tau = {self.tau!r} s is outside (0, 1] s")
        if not (isinstance(self.gravity, (int, float)) and math.isfinite(self.gravity) and 0 < self.gravity < 100):
            raise S2RError(f"gravity = {self.gravity!r} m/s^2 is outside (0, 100) m/s^2")
        object.__setattr__(self, "_p", _rigid_arrays(self.params))

    @property
    def batch_size(self) -> int:
        """Number of parameter sets (1: one set shared by any batch of states)."""
        return int(self._p["mass_cart"].shape[0])

    def _p_for(self, batch: int) -> dict[str, np.ndarray]:
        n = self.batch_size
        if n == 1:
            return {k: v[0] for k, v in self._p.items()}  # scalars broadcast against any batch
        if n == batch:
            return dict(self._p)
        raise S2RError(f"the model has {n} parameter sets but the states have batch size {batch}")

    def step(self, states, u) -> np.ndarray:
        """One Euler step of ``tau`` s. ``states`` ``(B, 4)`` or ``(4,)`` (x m, x_dot m/s,
        theta rad, theta_dot rad/s); ``u`` ``(B,)`` or scalar, normalised in [-1, 1]
        (force ``force_max * u`` N). Returns the new states, same shape."""
        s = np.asarray(states, dtype=float)
        if s.shape[-1:] != (4,) or s.ndim > 2:
            raise S2RError(f"states must have shape (4,) or (B, 4), got {s.shape}")
        single = s.ndim == 1
        s2 = s[None] if single else s
        new = self.step_components(s2[:, 0], s2[:, 1], s2[:, 2], s2[:, 3], u)
        out = np.empty(s2.shape)
        for i in range(4):
            out[:, i] = new[i]
        return out[0] if single else out

    def step_components(self, x, x_dot, theta, theta_dot, u) -> tuple[np.ndarray, ...]:
        """``step`` on the state components as separate ``(B,)`` arrays (structure of
        arrays: the fast path for large batches, no packing). Returns the new
        ``(x, x_dot, theta, theta_dot)``."""
        batch = int(np.shape(x)[0]) if np.ndim(x) else 1
        p = self._p_for(batch)
        force = p["force_max"] * np.clip(u, -1.0, 1.0)
        return analytic.euler_step(NUMPY, (x, x_dot, theta, theta_dot), force, self.tau, p, (), self.gravity)

    def rollout(self, x0, controls) -> np.ndarray:
        """States ``(B, T+1, 4)`` under ``controls`` ``(B, T)`` (or ``(T,)``), one command per
        Euler step of ``tau`` s, from ``x0`` ``(B, 4)`` (or ``(4,)``)."""
        x = np.asarray(x0, dtype=float)
        x = x[None] if x.ndim == 1 else x
        u = np.asarray(controls, dtype=float)
        u = u[None] if u.ndim == 1 else u
        if x.ndim != 2 or x.shape[1] != 4:
            raise S2RError(f"x0 must have shape (4,) or (B, 4), got {x.shape}")
        if u.ndim != 2:
            raise S2RError(f"controls must have shape (T,) or (B, T), got {u.shape}")
        batch = max(x.shape[0], u.shape[0], self.batch_size)
        for name, n in (("x0", x.shape[0]), ("controls", u.shape[0]), ("params", self.batch_size)):
            if n not in (1, batch):
                raise S2RError(f"batch sizes do not match: {name} has {n}, expected 1 or {batch}")
        p = self._p_for(batch)
        u = np.clip(np.broadcast_to(u, (batch, u.shape[1])), -1.0, 1.0)
        force = p["force_max"] * np.ascontiguousarray(u.T)  # (T, B): one contiguous row per step
        out = np.empty((u.shape[1] + 1, 4, batch))  # time-major while stepping
        out[0] = np.broadcast_to(x, (batch, 4)).T
        state = tuple(out[0, i] for i in range(4))
        for k in range(u.shape[1]):
            state = analytic.euler_step(NUMPY, state, force[k], self.tau, p, (), self.gravity)
            for i in range(4):
                out[k + 1, i] = state[i]
        return np.ascontiguousarray(out.transpose(2, 0, 1))

    def simulate(self, x0, controls, *, control_period: float | None = None) -> RolloutResult:
        """``rollout`` as a ``RolloutResult`` (as the MuJoCo and analytic rollouts give).

        ``control_period`` s (default ``tau``): commands held for that long; the model
        takes ``round(control_period / tau)`` Euler steps of ``tau`` per command (it must
        be a whole number: the baseline's step is part of its definition)."""
        cp = self.tau if control_period is None else float(control_period)
        n = int(round(cp / self.tau))
        if n < 1 or abs(n * self.tau - cp) > 1e-9 * max(1.0, cp):
            raise S2RError(f"control_period = {cp:g} s is not a whole number of Gymnasium steps "
                           f"(tau {self.tau:g} s)")
        u = np.asarray(controls, dtype=float)
        u = u[None] if u.ndim == 1 else u
        fine = self.rollout(x0, np.repeat(u, n, axis=1))
        states = np.ascontiguousarray(fine[:, ::n])
        measured = {ch: states[:, :, k].copy() for k, ch in enumerate(("x", "x_dot", "theta", "theta_dot"))}
        from s2r_sysid.sim.rollout import RolloutResult

        return RolloutResult(t=np.arange(states.shape[1]) * cp, states=states,
                             measured=measured,
                             commands=np.clip(np.broadcast_to(u, (states.shape[0], u.shape[1])), -1.0, 1.0),
                             control_period=cp, effects=(), model="gymnasium")


def gym_step(states, u, *, params=GYMNASIUM_PARAMS, tau: float = GYMNASIUM_TAU,
             gravity: float = GYMNASIUM_GRAVITY) -> np.ndarray:
    """One vectorised Gymnasium CartPole step (see ``GymnasiumModel.step``)."""
    return GymnasiumModel(params, tau, gravity).step(states, u)


def gym_rollout(x0, controls, *, params=GYMNASIUM_PARAMS, tau: float = GYMNASIUM_TAU,
                gravity: float = GYMNASIUM_GRAVITY) -> np.ndarray:
    """Vectorised Gymnasium CartPole states ``(B, T+1, 4)`` (see ``GymnasiumModel.rollout``)."""
    return GymnasiumModel(params, tau, gravity).rollout(x0, controls)
