"""Physics engines of the virtual rig: MuJoCo (default) and the analytic model.

Both step in fixed steps of ``dt`` s (the MJCF timestep, 0.002 s) from an episode start
at time 0, and take the command the rig *sends* at a step boundary (already through the
command-side effects such as the deadband, see ``command_map``); the motor sees it
``latency`` s later.

* ``MujocoEngine``: ``models/cartpole.xml`` with the truth written in through
  ``build_model``: latency is the actuator's native delay, motor lag ``filterexact``,
  friction joint damping and ``frictionloss``; ``mujoco.mj_step``.
* ``AnalyticEngine``: ``s2r_sysid.sim.analytic.rk4_step`` with the active effects, the
  exact first-order ``motor_step``, and the mean of the delayed zero-order-hold command
  over each step (the semantics of ``CommandSignal.mean_delayed``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np

from s2r_sysid.effects import Catalogue, builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.params import ParameterSet
from s2r_sysid.sim import analytic
from s2r_sysid.sim.commands import zoh_mean
from s2r_sysid.sim.mujoco_model import build_model, joint_addresses
from s2r_sysid.sim.ops import SCALAR

ENGINES = ("mujoco", "analytic")
DEFAULT_DT = 0.002
#: MuJoCo steps per rig step (see ``MujocoEngine``).
SUBSTEPS = 8


#: Scalar math namespace for the analytic model (faster than numpy on Python floats).
MATH = SCALAR


def command_map(u: float, params: Mapping[str, float], effects: Sequence) -> float:
    """Command-side effects (e.g. deadband) applied to a sent command ``u``."""
    return float(analytic.command_map(MATH, float(u), params, effects))


class MujocoEngine:
    """The MJCF cart-pole stepped with ``mujoco.mj_step``.

    A rig stands in for continuous physics, so each rig step of ``dt`` s (the MJCF
    timestep) is integrated as ``substeps`` MuJoCo steps (first-order semi-implicit
    Euler: the integration error falls with the substep; at 8 (0.25 ms) it is well below the
    sensor noise of the presets)."""

    name = "mujoco"

    def __init__(self, params: ParameterSet, active: Sequence[str], *, track_half_length: float,
                 catalogue: Catalogue | None = None, substeps: int = SUBSTEPS):
        if not (isinstance(substeps, int) and 1 <= substeps <= 100):
            raise S2RError(f"MuJoCo engine substeps = {substeps!r} must be an integer in [1, 100]")
        dt = float(build_model(params, track_half_length=track_half_length).opt.timestep)
        # the truth stays semi-implicit Euler at the fine substep (its error, first order,
        # is below the presets' noise there; RK4 would cost 4x per substep)
        self.model = build_model(params, track_half_length=track_half_length, timestep=dt / substeps,
                                 integrator="Euler")
        self.data = mujoco.MjData(self.model)
        self.dt = dt
        self.substeps = substeps
        cat = catalogue or builtin_catalogue()
        self.effects = cat.active(active)
        self.params = dict(params)
        self._adr = joint_addresses(self.model)
        # plug-in effects (not built in) have no MJCF realisation: their cart force and pivot
        # torque are applied through qfrc_applied at every substep, from the analytic terms
        builtin = set(builtin_catalogue().names)
        self._plugins = tuple(e for e in self.effects if e.name not in builtin
                              and (e.cart_force is not None or e.pivot_torque is not None))

    def reset(self, x: float, theta: float, x_dot: float = 0.0, theta_dot: float = 0.0) -> None:
        """New episode at time 0: state set, motor at rest, command history 0."""
        mujoco.mj_resetData(self.model, self.data)
        self._adr.set(self.data, x, x_dot, theta, theta_dot)
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.k = 0

    @property
    def time(self) -> float:
        return self.k * self.dt

    def state(self) -> tuple[float, float, float, float]:
        return self._adr.get(self.data)

    def send(self, u_motor: float) -> None:
        """Command (after ``command_map``) sent now; the actuator delay adds the latency."""
        self.data.ctrl[0] = u_motor

    def step(self) -> None:
        if not self._plugins:
            mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        else:
            d, adr = self.data, self._adr
            for _ in range(self.substeps):
                f_cart, tau = analytic.generalized_forces(MATH, adr.get(d), self.params, self._plugins)
                d.qfrc_applied[adr.x_dot] = 0.0 if f_cart is None else float(f_cart)
                d.qfrc_applied[adr.theta_dot] = 0.0 if tau is None else float(tau)
                mujoco.mj_step(self.model, d)
        self.k += 1


class AnalyticEngine:
    """The analytic model: RK4 steps of ``dt`` s with the active effects."""

    name = "analytic"

    def __init__(self, params: ParameterSet, active: Sequence[str], *, track_half_length: float,
                 catalogue: Catalogue | None = None, dt: float = DEFAULT_DT):
        if not (0 < dt <= 0.005):
            raise S2RError(f"analytic engine step dt = {dt!r} s must be in (0, 0.005]")
        cat = catalogue or builtin_catalogue()
        self.effects = cat.active(active)
        # every active effect: rk4_step reads the force and motor hooks and the pole's
        # geometry (pole_inertia) of the list, and passes over the other kinds
        self.dyn_effects = self.effects
        self.params = dict(params)
        self.dt = float(dt)
        self.latency = float(params["latency"])
        self.lag = analytic.has_motor_state(self.effects)
        self.tau = float(params["motor_tau"])
        self.force_max = float(params["force_max"])
        self.track_half_length = float(track_half_length)

    def reset(self, x: float, theta: float, x_dot: float = 0.0, theta_dot: float = 0.0) -> None:
        self.s = (float(x), float(x_dot), float(theta), float(theta_dot))
        self.force = 0.0
        self.k = 0
        self.u_now = 0.0  # delayed command the motor sees now
        self.pending: deque = deque()  # (time the motor sees it, value)

    @property
    def time(self) -> float:
        return self.k * self.dt

    def state(self) -> tuple[float, float, float, float]:
        return self.s

    def send(self, u_motor: float) -> None:
        self.pending.append((self.time + self.latency, float(u_motor)))

    def _mean_command(self, a: float, b: float) -> float:
        """Mean over ``[a, b]`` of the delayed zero-order-hold command."""
        pend = self.pending
        while pend and pend[0][0] <= a + 1e-12:
            self.u_now = pend.popleft()[1]
        if not pend or pend[0][0] >= b - 1e-12:
            return self.u_now
        # commands that take effect within the step: the one mean (sim.commands.zoh_mean)
        inside = [(t_eff, v) for t_eff, v in pend if t_eff < b]
        t = np.array([a] + [t_eff for t_eff, _ in inside])
        u = np.array([self.u_now] + [v for _, v in inside])
        return float(zoh_mean(t, u, a, b))

    def step(self) -> None:
        a = self.time
        b = a + self.dt
        u = self._mean_command(a, b)
        target = self.force_max * u
        if self.lag:
            applied, self.force = analytic.motor_step(MATH, self.force, target, self.dt, self.tau)
        else:
            applied = target
        self.s = analytic.rk4_step(MATH, self.s, applied, self.dt, self.params, self.dyn_effects,
                                   analytic.GRAVITY)
        self.k += 1


def make_engine(name: str, params: ParameterSet, active: Sequence[str], *, track_half_length: float,
                catalogue: Catalogue | None = None):
    """``MujocoEngine`` or ``AnalyticEngine`` by name (``--engine``)."""
    if name == "mujoco":
        return MujocoEngine(params, active, track_half_length=track_half_length, catalogue=catalogue)
    if name == "analytic":
        return AnalyticEngine(params, active, track_half_length=track_half_length, catalogue=catalogue)
    raise S2RError(f"--engine {name!r}: unknown engine; known: {', '.join(ENGINES)}")
