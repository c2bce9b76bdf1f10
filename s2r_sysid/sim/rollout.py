"""Batched open-loop simulation of command sequences: MuJoCo (``mujoco.rollout``) and the
analytic model, for many parameter sets and initial states at once.

Both realisations take the same inputs and return the same ``RolloutResult``:

* ``params``: one ``ParameterSet``, or one per batch element (batch size ``B``); a set
  that lacks some catalogue effect's parameters has that effect off;
* ``x0``: initial states ``(B, 4)`` (or ``(4,)``): ``(x m, x_dot m/s, theta rad,
  theta_dot rad/s)`` at the window start ``t = 0``;
* ``controls``: normalised commands ``(B, T)`` (or ``(T,)``): ``controls[:, k]`` is sent
  at ``t = k * control_period`` s and held until the next one (zero-order hold);
* ``u_prior``: optional commands ``(B, P)`` (or ``(P,)``) sent before the window, the last
  one at ``t = -control_period``; before them the first one is taken to have held for
  ever. A window that starts mid-log passes the preceding commands here, so the latency
  buffer and the motor force start right. Without it the motor saw 0 before ``t = 0``.
* ``force0``: optional motor force (N) at ``t = 0`` when ``motor_lag`` is active; by
  default the exact first-order response to ``u_prior`` (0 without it).

How the catalogue effects are realised in MuJoCo: ``deadband``, ``motor_asymmetry`` and
any user effect's ``command`` hook map the commands before they become ``ctrl`` (then clipped to
[-1, 1]; with ``motor_asymmetry`` to +-1.5, the actuator's ``ctrlrange``; the analytic
model clips the same way);
``latency`` is the actuator's native ``delay``: its history buffer is part of the
``mjSTATE_FULLPHYSICS`` initial state (``mjSTATE_HISTORY``), and is filled from
``u_prior`` with ``mujoco.mj_initCtrlHistory``; ``motor_lag`` is
``dyntype=filter`` in the shipped RK4 model (``filterexact`` in an Euler one; ``act``,
set from ``force0``, else MuJoCo's own recursion over the prior ctrl); the frictions and damping are
joint ``damping``/``frictionloss``; ``back_emf`` is the actuator's affine velocity bias,
``forcerange`` and slider-tendon damping (``s2r_sysid.sim.mujoco_model._write_motor``); ``stribeck``
the slider's frictionloss at the static level and a bias-only actuator (ctrl 0) for the
dip (``_write_stribeck``); ``pole_inertia`` the
pole's ``inertial``; ``theta_offset`` and ``angle_nonlinearity`` their ``measure`` hooks; ``gyro_bias`` is the sensor model ``GyroDrift``
(``s2r_sysid.effects.sensors.chain_from_effects``) on the ``theta`` channel. User
``measure`` hooks, then user sensor models (``sensors``), follow.

Parameter sets with different latencies would compile to different history sizes: a
batch uses one common ``nsample`` (the largest needed). Sets whose models still differ
in size (``motor_tau = 0`` has no ``act``) are rolled out as separate groups.

Sensor readings at node ``k`` are those MuJoCo computes at the start of the physics step
from node ``k`` (the state at ``t_k``), as ``mj_step`` leaves them; the reading at the last
node takes one more physics step with the last command held.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.effects.base import Effect
from s2r_sysid.effects.sensors import GyroDrift, SensorChain, chain_from_effects
from s2r_sysid.errors import S2RError
from s2r_sysid.params import ParameterSet
from s2r_sysid.sim import analytic
from s2r_sysid.sim import mujoco_model as mjm
from s2r_sysid.sim.commands import zoh_mean
from s2r_sysid.sim.ops import NUMPY

#: Sensor-side effects that ``chain_from_effects`` realises on MuJoCo readings (their
#: analytic ``measure`` hook is not applied a second time).
CHAIN_EFFECTS = frozenset({"gyro_bias"})


def measure_hooks(active: Sequence[Effect]) -> tuple[Effect, ...]:
    """The active effects whose analytic ``measure`` hook a MuJoCo-based simulator (the
    rollouts, the environment, the virtual rig) applies to the true x and theta: every
    sensor-side effect but the ``CHAIN_EFFECTS``."""
    return tuple(e for e in active if e.measure is not None and e.name not in CHAIN_EFFECTS)


#: Upper bound on the output arrays of one ``mujoco.rollout`` call, bytes; longer
#: rollouts are done in chunks of whole control periods.
CHUNK_BYTES = 32 * 2**20

#: Default substep of the analytic RK4 integration, s.
ANALYTIC_SUBSTEP = 0.001

#: ``measured`` channels taken from MuJoCo sensors: (channel, sensor name, component).
MUJOCO_CHANNELS: tuple[tuple[str, str, int], ...] = (
    ("x", "cart_x", 0),
    ("theta", "pole_theta", 0),
    ("x_dot", "cart_x_dot", 0),
    ("theta_dot", "pole_theta_dot", 0),
    ("gyro", "imu_gyro", 1),        # rad/s about the hinge axis (site y)
    ("accel_x", "imu_accel", 0),    # m/s^2 along the pole's x (site frame)
    ("accel_z", "imu_accel", 2),    # m/s^2 along the pole
    ("range_neg", "range_neg", 0),  # m, cart face to the -x end stop
    ("range_pos", "range_pos", 0),  # m, cart face to the +x end stop
    ("motor_force", "motor_force", 0),  # N on the cart
)

#: Tolerance when checking that the control period is a whole number of physics steps.
_PERIOD_TOL = 1e-9


@dataclass(frozen=True)
class RolloutResult:
    """Simulated trajectories at the control-period nodes ``t = k * control_period``.

    ``states`` ``(B, T+1, 4)``: true ``(x m, x_dot m/s, theta rad, theta_dot rad/s)``.
    ``measured``: channel name -> ``(B, T+1)``, what the sensors report after the sensor
    effects and sensor models (``x``, ``theta``, ``x_dot``, ``theta_dot`` always; MuJoCo
    adds ``gyro`` rad/s, ``accel_x``/``accel_z`` m/s^2, ``range_neg``/``range_pos`` m and
    ``motor_force`` N). ``commands`` ``(B, T)``: the commands after the command effects
    (deadband, user hooks) and clipping, as they enter the motor model (before latency).
    ``sensordata`` ``(B, T+1, nsensordata)``: raw MuJoCo sensor readings (``None`` for
    the analytic models), laid out as ``sensor_slices``.
    """

    t: np.ndarray
    states: np.ndarray
    measured: Mapping[str, np.ndarray]
    commands: np.ndarray
    control_period: float
    effects: tuple[str, ...]
    model: str
    sensordata: np.ndarray | None = None
    sensor_slices: Mapping[str, slice] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_steps(self) -> int:
        """Number of control periods ``T``."""
        return int(self.states.shape[1] - 1)


@dataclass(frozen=True)
class ModelBatch:
    """Compiled MuJoCo models for a batch of parameter sets, reusable across rollouts.

    ``params`` are the effective sets (effects not in ``effects`` at their off value);
    ``models[b]`` realises ``params[b]`` (equal sets share one model). ``nsample`` is the
    common length of the actuator's ctrl history (0: no latency in the batch);
    ``sensordata``: whether MuJoCo's sensors are computed.
    """

    params: tuple[ParameterSet, ...]
    models: tuple[mujoco.MjModel, ...] = field(repr=False)
    effects: tuple[str, ...]
    catalogue: Catalogue = field(repr=False)
    timestep: float
    nsample: int
    sensordata: bool = True

    def __len__(self) -> int:
        return len(self.params)


# --- input normalisation ------------------------------------------------------------


def complete_params(params: ParameterSet | Mapping[str, float], catalogue: Catalogue) -> ParameterSet:
    """``params`` over all of ``catalogue``'s parameters; missing effect parameters take
    their off value (that effect is off), missing rigid ones their nominal value."""
    given = dict(params)
    names = {d.name for d in catalogue.parameters}
    if isinstance(params, ParameterSet) and set(given) == names:
        return params
    values = {d.name: d.off_value for d in catalogue.parameters
              if d.name not in given and d.off_value is not None}
    values.update(given)
    return catalogue.params(values, source="params")


def _params_list(params, catalogue: Catalogue) -> list[ParameterSet]:
    if isinstance(params, (ParameterSet, Mapping)):
        return [complete_params(params, catalogue)]
    try:
        items = list(params)
    except TypeError:
        raise S2RError(f"params must be a ParameterSet or a sequence of them, got {type(params).__name__}") from None
    if not items:
        raise S2RError("params is an empty sequence; give at least one ParameterSet")
    out = []
    for i, p in enumerate(items):
        if not isinstance(p, (ParameterSet, Mapping)):
            raise S2RError(f"params[{i}] must be a ParameterSet or a mapping, got {type(p).__name__}")
        out.append(complete_params(p, catalogue))
    return out


def stack_params(params: Sequence[ParameterSet]) -> dict[str, np.ndarray]:
    """``{name: (B,) array}`` over a batch of parameter sets with the same names."""
    names = list(params[0])
    return {n: np.array([float(p[n]) for p in params]) for n in names}


def _batch_size(what: Mapping[str, int]) -> int:
    sizes = {n for n in what.values() if n != 1}
    if len(sizes) > 1:
        desc = ", ".join(f"{k} {v}" for k, v in what.items())
        raise S2RError(f"batch sizes do not match ({desc}); each must be 1 or the same B")
    return sizes.pop() if sizes else 1


def _tile(a: np.ndarray, batch: int) -> np.ndarray:
    return np.broadcast_to(a, (batch,) + a.shape[1:]).copy() if a.shape[0] == 1 else a


def _float_array(name: str, value, ndim: int, *, trailing: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise S2RError(f"{name} must be numeric") from None
    if a.ndim == ndim - 1:
        a = a[None]
    if a.ndim != ndim:
        raise S2RError(f"{name} must have {ndim - 1} or {ndim} dimensions, got shape {a.shape}")
    if trailing is not None and a.shape[-1] != trailing:
        raise S2RError(f"{name} must have {trailing} columns (x, x_dot, theta, theta_dot), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise S2RError(f"{name} contains NaN or infinite values")
    return a


def _check_period(control_period: float) -> float:
    try:
        cp = float(control_period)
    except (TypeError, ValueError):
        raise S2RError(f"control_period = {control_period!r} is not a number") from None
    if not (math.isfinite(cp) and 1e-4 <= cp <= 10.0):
        raise S2RError(f"control_period = {control_period!r} s is outside [0.0001, 10] s")
    return cp


@dataclass(frozen=True)
class _Batch:
    params: tuple[ParameterSet, ...]
    p: Mapping[str, np.ndarray]  # name -> (B,)
    x0: np.ndarray  # (B, 4)
    u_eff: np.ndarray  # (B, T)
    u_ext: np.ndarray  # (B, P + T): prior then window commands, effective
    n_prior: int
    has_prior: bool
    force0: np.ndarray | None  # (B,) N
    effects: tuple[str, ...]
    active: tuple[Effect, ...]
    control_period: float

    @property
    def size(self) -> int:
        return int(self.x0.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.u_eff.shape[1])

    def column(self) -> dict[str, np.ndarray]:
        """Parameters as ``(B, 1)`` columns, to broadcast against ``(B, T)`` arrays."""
        return {k: v[:, None] for k, v in self.p.items()}


#: The actuator's ``ctrlrange`` (models/cartpole.xml): +-1.5, room for ``motor_asymmetry``'s
#: stronger direction (gain up to 1.5 at |u| = 1).
CTRL_LIMIT = 1.5


def effective_commands(u: np.ndarray, p_col: Mapping[str, np.ndarray], active: Sequence[Effect]) -> np.ndarray:
    """Commands after the active effects' ``command`` hooks (deadband ...), clipped to
    [-1, 1] (the driver's input range). With ``motor_asymmetry`` active the command is
    clipped to [-1, 1] first and the mapped one to +-``CTRL_LIMIT`` (the actuator's
    ``ctrlrange``), so the stronger direction keeps its gain at |u| = 1."""
    if not any(e.name == "motor_asymmetry" for e in active):
        return np.clip(np.asarray(analytic.command_map(NUMPY, u, p_col, active), dtype=float), -1.0, 1.0)
    u = np.clip(np.asarray(u, dtype=float), -1.0, 1.0)
    return np.clip(np.asarray(analytic.command_map(NUMPY, u, p_col, active), dtype=float), -CTRL_LIMIT, CTRL_LIMIT)


def _prepare(plist: Sequence[ParameterSet], *, x0, controls, control_period, effects: tuple[str, ...],
             catalogue: Catalogue, u_prior, force0, mapped_commands: bool = False) -> _Batch:
    cp = _check_period(control_period)
    x0a = _float_array("x0", x0, 2, trailing=4)
    ua = _float_array("controls", controls, 2)
    if ua.shape[1] < 1:
        raise S2RError("controls must hold at least one command per batch element")
    prior = None if u_prior is None else _float_array("u_prior", u_prior, 2)
    if prior is not None and prior.shape[1] < 1:
        prior = None
    f0 = None
    if force0 is not None:
        f0 = np.atleast_1d(np.asarray(force0, dtype=float))
        if f0.ndim != 1 or not np.all(np.isfinite(f0)):
            raise S2RError(f"force0 must be a finite scalar or a (B,) array, got shape {f0.shape}")
    sizes = {"params": len(plist), "x0": x0a.shape[0], "controls": ua.shape[0]}
    if prior is not None:
        sizes["u_prior"] = prior.shape[0]
    if f0 is not None:
        sizes["force0"] = f0.shape[0]
    batch = _batch_size(sizes)
    plist = tuple(plist) * batch if len(plist) == 1 else tuple(plist)
    p = stack_params(plist)
    x0a, ua = _tile(x0a, batch), _tile(ua, batch)
    active = catalogue.active(effects)
    p_col = {k: v[:, None] for k, v in p.items()}
    if mapped_commands:  # already through the command hooks: only the actuator's ctrlrange
        def effective(u):
            return np.clip(u, -CTRL_LIMIT, CTRL_LIMIT)
    else:
        def effective(u):
            return effective_commands(u, p_col, active)
    u_eff = effective(ua)
    if prior is None:
        prior_eff = np.zeros((batch, 1))
    else:
        prior_eff = effective(_tile(prior, batch))
    if f0 is not None:
        f0 = np.broadcast_to(f0, (batch,)).copy()
    return _Batch(params=plist, p=p, x0=x0a, u_eff=u_eff,
                  u_ext=np.concatenate([prior_eff, u_eff], axis=1), n_prior=prior_eff.shape[1],
                  has_prior=prior is not None, force0=f0, effects=effects, active=active,
                  control_period=cp)


# --- command signal on the node grid ------------------------------------------------


def _zoh(u_ext: np.ndarray, n_prior: int, period: float, times: np.ndarray) -> np.ndarray:
    """Zero-order-hold values of ``u_ext`` (``u_ext[:, j]`` sent at ``(j - n_prior) period``,
    the first held before and the last after) at ``times`` ``(B, S)`` s."""
    k = np.floor(times / period + n_prior + 1e-9).astype(np.int64)
    k = np.clip(k, 0, u_ext.shape[1] - 1)
    return np.take_along_axis(u_ext, k, axis=1)


def _mean_delayed(u_ext: np.ndarray, n_prior: int, period: float, a: np.ndarray, b: np.ndarray,
                  delay: np.ndarray) -> np.ndarray:
    """Mean of ``u_zoh(t - delay[b])`` over each ``[a[s], b[s]]`` s: ``(B, S)``
    (``commands.zoh_mean`` on the command grid; the first command held before it)."""
    t = (np.arange(u_ext.shape[1]) - n_prior) * period
    d = np.asarray(delay, dtype=float)[:, None]
    return zoh_mean(t, u_ext, np.asarray(a, dtype=float)[None, :], np.asarray(b, dtype=float)[None, :], d,
                    hold_first=True)


def _warmup_force(batch: _Batch, h: float) -> np.ndarray:
    """Motor force (N) at ``t = 0``: ``force0`` if given; else the exact first-order
    response to the delayed prior commands over ``h``-s steps, settled at the first
    (0 without prior commands)."""
    if batch.force0 is not None:
        return batch.force0
    if not batch.has_prior:
        return np.zeros(batch.size)
    n = max(1, int(round(batch.n_prior * batch.control_period / h)))
    edges = np.linspace(-batch.n_prior * batch.control_period, 0.0, n + 1)
    means = _mean_delayed(batch.u_ext, batch.n_prior, batch.control_period, edges[:-1], edges[1:],
                          batch.p["latency"])
    with np.errstate(divide="ignore", invalid="ignore"):
        force = analytic.warmup_force(NUMPY, batch.p, [means[:, i] for i in range(n)], h)
    return np.asarray(force, dtype=float)


# --- sensor side --------------------------------------------------------------------


def _apply_sensor_side(t: np.ndarray, measured: dict[str, np.ndarray], batch: _Batch,
                       hooks: Sequence[Effect], chains: Sequence[SensorChain | None],
                       rng: np.random.Generator) -> dict[str, np.ndarray]:
    if hooks:
        x, theta = analytic.measure(NUMPY, measured["x"], measured["theta"], t[None, :], batch.column(), hooks)
        measured["x"] = np.broadcast_to(x, measured["x"].shape).astype(float)
        measured["theta"] = np.broadcast_to(theta, measured["theta"].shape).astype(float)
    if any(c is not None and c.models for c in chains):
        out = {k: v.copy() for k, v in measured.items()}
        for b, chain in enumerate(chains):
            if chain is None or not chain.models:
                continue
            row = chain.realise(t, rng).corrupt({k: v[b] for k, v in measured.items()})
            for k, v in row.items():
                out[k][b] = v
        measured = out
    return measured


def sensor_chain_for(params: Mapping[str, float], effects: Sequence[str], extra: Sequence = ()) -> SensorChain:
    """``chain_from_effects(params, effects, extra)`` without the models that do nothing
    (a ``GyroDrift`` of rate 0)."""
    chain = chain_from_effects(params, effects, extra)
    return SensorChain(tuple(m for m in chain.models if not (isinstance(m, GyroDrift) and m.rate == 0)))


def _sensor_models(sensors) -> tuple:
    if sensors is None:
        return ()
    if isinstance(sensors, SensorChain):
        return tuple(sensors.models)
    return tuple(sensors)


def _rng(seed) -> np.random.Generator:
    try:
        return np.random.default_rng(seed)
    except (TypeError, ValueError):
        raise S2RError(f"seed = {seed!r} must be an integer, None or a numpy Generator") from None


# --- MuJoCo ---------------------------------------------------------------------------


def _check_mujoco_realisable(active: Sequence[Effect]) -> None:
    for e in active:
        if (e.cart_force is not None or e.pivot_torque is not None or e.motor_force is not None) and not any(
                mjm.mjcf_writer(p) is not None for p in e.parameters):
            raise S2RError(
                f"effect {e.name!r} adds a force but none of its parameters has an MJCF writer; "
                "the MuJoCo rollout cannot realise it (give a parameter an mjcf writer)"
            )


def can_collide(m: mujoco.MjModel) -> bool:
    """Whether any geom pair of ``m`` can make a contact (else collision detection is
    skipped: physics-neutral, and about 10% of a step of the cart-pole)."""
    if m.npair:
        return True
    ct, ca = m.geom_contype, m.geom_conaffinity
    return bool(np.any((ct[:, None] & ca[None, :]) != 0))


def compile_models(params, *, effects: str | Sequence[str] | None = "all", catalogue: Catalogue | None = None,
                   timestep: float | None = None, track_half_length: float | None = None,
                   model_path=None, sensordata: bool = True) -> ModelBatch:
    """Compile one MuJoCo model per distinct parameter set of ``params`` (a ParameterSet
    or a sequence of them), with a common ctrl-history length. ``effects``: ``"all"``
    (default; each effect as strong as its parameter), ``"none"``, or names; effects left
    out are switched off. ``timestep`` s overrides the MJCF's 0.002 s;
    ``track_half_length`` m its travel limit; ``model_path`` its file. ``sensordata=False``
    skips MuJoCo's sensors (about 20% faster): rollouts then report only
    ``x, x_dot, theta, theta_dot`` (from the state), with the same sensor side."""
    cat = catalogue or default_catalogue()
    names = cat.resolve("all" if effects is None else effects, what="effects")
    plist = [p.with_effects(names) for p in _params_list(params, cat)]
    _check_mujoco_realisable(cat.active(names))
    base = mjm.load_spec(model_path)
    dt = float(timestep) if timestep is not None else float(base.option.timestep)
    timing = mjm.actuator_timing_continuous if mjm.continuous_integrator(base.option.integrator) \
        else mjm.actuator_timing
    delay_max = max(timing(p["latency"], p["motor_tau"], dt)[0] for p in plist)
    nsample = mjm.history_samples(delay_max, dt)
    cache: dict[ParameterSet, mujoco.MjModel] = {}
    models = []
    for p in plist:
        if p not in cache:
            spec = mjm.build_spec(p, path=model_path, track_half_length=track_half_length, timestep=timestep)
            if nsample:
                spec.actuator("motor").nsample = nsample
            try:
                m = spec.compile()
            except Exception as exc:
                raise S2RError(f"model does not compile: {str(exc).strip().splitlines()[0]}") from None
            if not can_collide(m):
                m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            if not sensordata:
                m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
            cache[p] = m
        models.append(cache[p])
    return ModelBatch(params=tuple(plist), models=tuple(models), effects=names, catalogue=cat,
                      timestep=dt, nsample=nsample, sensordata=bool(sensordata))


def _signature(m: mujoco.MjModel) -> tuple[int, ...]:
    return (mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS), m.nu, m.nv, m.nsensordata, m.na,
            m.nhistory)


def _prior_ctrl(batch: _Batch, dt: float) -> np.ndarray:
    """``(B, P)`` ctrl of the physics steps before ``t = 0`` (``P = n_prior`` control
    periods of steps), earliest first: the effective prior commands, zero-order hold."""
    n = int(round(batch.control_period / dt))
    return np.repeat(batch.u_ext[:, :batch.n_prior], n, axis=1)


def _actuator_act0(m: mujoco.MjModel, prior: np.ndarray, dt: float) -> float:
    """The motor filter's ``act`` at ``t = 0`` after the ctrl ``prior`` (one per physics
    step, earliest first, settled at the first): MuJoCo's own recursion (native delay
    with linear interpolation of the history, ``filterexact``) run over the prior."""
    a = m.actuator("motor").id
    tau, delay = float(m.actuator_dynprm[a, 0]), float(m.actuator_delay[a])
    p_len = prior.size
    if mjm.continuous_integrator(m.opt.integrator):
        return _actuator_act0_rk4(prior, tau, delay / dt, dt)
    if delay > 0:
        steps = np.arange(p_len, dtype=float)
        c = np.interp(steps - delay / dt, steps, prior)  # clamped at the first sample
    else:
        c = prior
    decay = math.exp(-dt / tau)
    act = float(prior[0])
    for v in c:
        act = v + (act - v) * decay
    return act


def _actuator_act0_rk4(prior: np.ndarray, tau: float, delay_steps: float, dt: float) -> float:
    """``_actuator_act0`` of a continuous ``filter`` under RK4: MuJoCo's stages (at 0,
    h/2, h/2, h into each step) reading the ctrl history by linear interpolation
    ``delay_steps`` steps back; during step ``j`` the newest sample is step ``j - 1``'s
    (a reading past it is clamped to it; ``delay_steps`` 0: the step's own ctrl)."""
    steps = np.arange(prior.size, dtype=float)
    act = float(prior[0])
    for j in range(prior.size):
        if delay_steps > 0:
            c0, c1, c2 = (float(np.interp(j + s - delay_steps, steps[:max(j, 1)], prior[:max(j, 1)]))
                          for s in (0.0, 0.5, 1.0))
        else:
            c0 = c1 = c2 = float(prior[j])
        k1 = (c0 - act) / tau
        k2 = (c1 - (act + 0.5 * dt * k1)) / tau
        k3 = (c1 - (act + 0.5 * dt * k2)) / tau
        k4 = (c2 - (act + dt * k3)) / tau
        act += dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return act


def _initial_state(m: mujoco.MjModel, d: mujoco.MjData, x0: np.ndarray, act0: float | None,
                   force_half: float | None, hist_times: np.ndarray | None,
                   hist_values: np.ndarray | None) -> np.ndarray:
    """Full-physics state at ``t = 0`` for the state ``x0``: ``qpos`` = positions; ``qvel``
    = its velocities, or with ``force_half`` N (leapfrog, see ``rollout_batch``) the
    velocities half a step earlier, ``v0 - h/2 a`` with ``a`` the acceleration under that
    motor force (the mean over ``[-h/2, 0]``); ``act``; ctrl history."""
    mujoco.mj_resetData(m, d)
    adr = mjm.joint_addresses(m)
    adr.set(d, x0[0], x0[1], x0[2], x0[3])
    if force_half is not None:
        _half_step_back(m, d, x0, force_half, adr.x_dot, adr.theta_dot)
    act = m.actuator("motor")
    if act0 is not None and m.na and m.actuator_dyntype[act.id] != mujoco.mjtDyn.mjDYN_NONE:
        d.act[m.actuator_actadr[act.id]] = act0
    if hist_times is not None and m.actuator_historyadr[act.id] >= 0:
        mujoco.mj_initCtrlHistory(m, d, act.id, hist_times, hist_values)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    out = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, out, spec)
    return out


def _half_step_back(m: mujoco.MjModel, d: mujoco.MjData, x0: np.ndarray, force: float, vs: int, vh: int) -> None:
    """``qvel`` = ``v0 - h/2 a``, ``a`` from ``mj_forward`` at ``qpos``/``v0`` with the
    motor force ``force`` N applied directly (actuation off for that call)."""
    flags = m.opt.disableflags
    m.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    try:
        d.qfrc_applied[vs] = force
        mujoco.mj_forward(m, d)
        qacc = d.qacc.copy()
    finally:
        m.opt.disableflags = flags
        d.qfrc_applied[:] = 0.0
    h = float(m.opt.timestep)
    d.qvel[vs] = x0[1] - 0.5 * h * qacc[vs]
    d.qvel[vh] = x0[3] - 0.5 * h * qacc[vh]


def _run_group(models: Sequence[mujoco.MjModel], states0: np.ndarray, ctrl: np.ndarray, n: int,
               nthread: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll out ``ctrl`` ``(G, T)`` (one value per control period of ``n`` physics steps);
    return full-physics node states ``(G, T+1, nstate)``, the states one physics step
    after each node (same shape) and node sensordata."""
    m0 = models[0]
    g, t_len = ctrl.shape
    nstate, nsd = states0.shape[1], m0.nsensordata
    k_chunk = max(1, min(t_len, CHUNK_BYTES // max(1, 8 * g * n * (nstate + nsd))))
    node_states = np.empty((g, t_len + 1, nstate))
    next_states = np.empty((g, t_len + 1, nstate))
    node_sd = np.empty((g, t_len + 1, nsd))
    node_states[:, 0] = states0
    datas = [mujoco.MjData(m0) for _ in range(max(1, nthread))]
    mlist = list(models)
    cur = np.ascontiguousarray(states0)

    def controls(c2):  # (G, S) motor ctrl -> (G, S, nu): the bias-only actuators get 0
        c3 = c2[:, :, None]
        if m0.nu > 1:
            c3 = np.concatenate([c3, np.zeros(c2.shape + (m0.nu - 1,))], axis=2)
        return np.ascontiguousarray(c3)

    with mj_rollout.Rollout(nthread=nthread if nthread > 1 else 0) as runner:
        for k0 in range(0, t_len, k_chunk):
            k1 = min(t_len, k0 + k_chunk)
            c = controls(np.repeat(ctrl[:, k0:k1], n, axis=1))
            st, sd = runner.rollout(mlist, datas, cur, c)
            node_states[:, k0 + 1:k1 + 1] = st[:, n - 1::n]
            next_states[:, k0:k1] = st[:, ::n]
            node_sd[:, k0:k1] = sd[:, ::n]
            cur = np.ascontiguousarray(st[:, -1])
        st, sd = runner.rollout(mlist, datas, cur, controls(ctrl[:, -1:]))
        next_states[:, t_len] = st[:, 0]
        node_sd[:, t_len] = sd[:, 0]
    return node_states, next_states, node_sd


def rollout_batch(params, *, x0, controls, control_period: float,
                  effects: str | Sequence[str] | None = None, catalogue: Catalogue | None = None,
                  u_prior=None, force0=None, sensors=(), seed: int | np.random.Generator | None = 0,
                  nthread: int = 2, timestep: float | None = None, track_half_length: float | None = None,
                  model_path=None, sensordata: bool | None = None, leapfrog: bool = False,
                  mapped_commands: bool = False) -> RolloutResult:
    """MuJoCo rollouts of ``controls`` for a batch of parameter sets and initial states.

    ``params``: a ParameterSet, a sequence of them (one per batch element) or a
    ``ModelBatch`` from ``compile_models`` (then ``effects``, ``catalogue``, ``timestep``,
    ``track_half_length`` and ``model_path`` come from it). ``effects`` ``"all"``
    (default), ``"none"`` or names; ``sensors``: extra sensor models (or a
    ``SensorChain``) applied after the sensor effects, with random numbers from ``seed``.
    ``control_period`` s must be a whole number of physics steps. ``nthread``: rollout
    threads (0 or 1: the calling thread). ``sensordata=False``: see ``compile_models``.
    See the module docstring for ``u_prior`` and ``force0``. ``mapped_commands=True``:
    ``controls`` and ``u_prior`` are already the commands after the effects' ``command``
    hooks (e.g. means over physics steps of mapped commands), clipped only to the
    actuator's ``ctrlrange`` +-``CTRL_LIMIT``; the hooks are not applied again.

    ``leapfrog``: how the velocities of MuJoCo's semi-implicit Euler are read (a model at
    ``integrator="RK4"``, the shipped one, is continuous already: no reading to choose,
    ``leapfrog`` does nothing). ``False`` (default, as ``mj_step``
    and the gymnasium env use the model): ``x0`` velocities are ``qvel`` at ``t = 0`` and
    ``states`` report ``qvel``. ``True``: the second-order reading of MuJoCo's
    semi-implicit Euler (see ``mujoco_model.actuator_timing``), for comparisons with the
    continuous model: ``qvel`` stands for the velocity half a step earlier, so ``x0``'s
    velocities (at ``t = 0``) start as ``v0 - h/2 a`` (``a`` under the mean motor force
    over ``[-h/2, 0]``) and ``states`` report the mean of ``qvel`` at each node and one
    step later (``states[:, 0]`` is ``x0``); ``measured`` ``x_dot``/``theta_dot`` follow
    ``states``. Positions are the same reading either way. At the shipped 2 ms it makes
    the MuJoCo model agree with the analytic one about 30x more closely in theta.
    """
    if isinstance(params, ModelBatch):
        if any(v is not None for v in (catalogue, timestep, track_half_length, model_path, sensordata)):
            raise S2RError("with a ModelBatch, give catalogue/timestep/track_half_length/model_path/"
                           "sensordata to compile_models instead")
        mb = params
        if effects is not None and mb.catalogue.resolve(effects, what="effects") != mb.effects:
            raise S2RError(f"effects {effects!r} differ from the ModelBatch's {','.join(mb.effects) or 'none'}")
    else:
        mb = compile_models(params, effects=effects, catalogue=catalogue, timestep=timestep,
                            track_half_length=track_half_length, model_path=model_path,
                            sensordata=True if sensordata is None else sensordata)
    if isinstance(nthread, bool) or not isinstance(nthread, (int, np.integer)) or nthread < 0:
        raise S2RError(f"nthread = {nthread!r} must be an integer >= 0")
    batch = _prepare(mb.params, x0=x0, controls=controls, control_period=control_period,
                     effects=mb.effects, catalogue=mb.catalogue, u_prior=u_prior, force0=force0,
                     mapped_commands=mapped_commands)
    models = list(mb.models) * batch.size if len(mb.models) == 1 else list(mb.models)
    dt = mb.timestep
    n = int(round(batch.control_period / dt))
    if n < 1 or abs(n * dt - batch.control_period) > _PERIOD_TOL * max(1.0, batch.control_period) + 1e-12:
        raise S2RError(f"control_period = {batch.control_period:g} s is not a whole number of "
                       f"physics steps (timestep {dt:g} s)")
    force = _warmup_force(batch, dt)
    fmax = batch.p["force_max"]
    continuous = mjm.continuous_integrator(models[0].opt.integrator)
    leapfrog = leapfrog and not continuous  # RK4's states are the continuous ones already
    if not leapfrog:
        force_half = None
    elif analytic.has_motor_state(batch.active):
        force_half = force  # continuous: its value at t = 0 is the mean over [-h/2, 0] to O(h^2)
    else:
        force_half = fmax * _mean_delayed(batch.u_ext, batch.n_prior, batch.control_period, np.array([-0.5 * dt]),
                                          np.array([0.0]), batch.p["latency"])[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        act_given = None if batch.force0 is None else np.where(fmax > 0, batch.force0 / fmax, 0.0)
    prior_ctrl = _prior_ctrl(batch, dt) if act_given is None else None
    if mb.nsample:
        hist_times = -dt * np.arange(mb.nsample, 0, -1, dtype=float)
        hist_values = _zoh(batch.u_ext, batch.n_prior, batch.control_period,
                           np.broadcast_to(hist_times, (batch.size, mb.nsample)))
    else:
        hist_times = hist_values = None
    datas: dict[int, mujoco.MjData] = {}
    states0 = []
    for b, m in enumerate(models):
        d = datas.get(id(m))
        if d is None:
            d = datas[id(m)] = mujoco.MjData(m)
        hv = None if hist_values is None else np.ascontiguousarray(hist_values[b][:, None])
        if act_given is not None:
            act0 = float(act_given[b])
        elif m.na:
            act0 = _actuator_act0(m, prior_ctrl[b], dt)
        else:
            act0 = None
        fh = None if force_half is None else float(force_half[b])
        states0.append(_initial_state(m, d, batch.x0[b], act0, fh, hist_times, hv))
    groups: dict[tuple, list[int]] = {}
    for b, m in enumerate(models):
        groups.setdefault(_signature(m), []).append(b)
    t_len = batch.n_steps
    m_ref = models[0]
    nsd = m_ref.nsensordata
    states = np.empty((batch.size, t_len + 1, 4))
    sensordata = np.empty((batch.size, t_len + 1, nsd))
    for idx in groups.values():
        gm = [models[b] for b in idx]
        node_states, next_states, node_sd = _run_group(gm, np.stack([states0[b] for b in idx]), batch.u_eff[idx], n,
                                                       int(nthread))
        m0 = gm[0]
        qpos0, qvel0 = 1, 1 + m0.nq  # mjSTATE_FULLPHYSICS: time, qpos, qvel, act, history, ...
        adr = mjm.joint_addresses(m0)
        states[idx, :, 0] = node_states[:, :, qpos0 + adr.x]
        states[idx, :, 2] = node_states[:, :, qpos0 + adr.theta]
        for col, dof in ((1, adr.x_dot), (3, adr.theta_dot)):
            v = node_states[:, :, qvel0 + dof]
            if leapfrog:  # v(t_k): the mean of qvel at t_k (v(t_k - h/2)) and one step later
                v = 0.5 * (v + next_states[:, :, qvel0 + dof])
            states[idx, :, col] = v
        if leapfrog:
            states[idx, 0] = batch.x0[idx]
        sensordata[idx] = node_sd
    slices = mjm.sensor_slices(m_ref) if mb.sensordata else {}
    measured: dict[str, np.ndarray] = {}
    for channel, sensor, comp in MUJOCO_CHANNELS:
        s = slices.get(sensor)
        if s is not None and comp < s.stop - s.start:
            measured[channel] = sensordata[:, :, s.start + comp].copy()
    for ch, k in (("x", 0), ("x_dot", 1), ("theta", 2), ("theta_dot", 3)):
        if leapfrog and k in (1, 3):  # the rates at t_k, not MuJoCo's half-step qvel
            measured[ch] = states[:, :, k].copy()
        else:
            measured.setdefault(ch, states[:, :, k].copy())
    t = np.arange(t_len + 1) * batch.control_period
    hooks = measure_hooks(batch.active)
    extra = _sensor_models(sensors)
    built: dict = {}  # one chain per distinct parameter set (a batch repeats a few)
    chains = [built[p] if p in built else built.setdefault(p, sensor_chain_for(p, batch.effects, extra))
              for p in batch.params]
    measured = _apply_sensor_side(t, measured, batch, hooks, chains, _rng(seed))
    return RolloutResult(t=t, states=states, measured=measured, commands=batch.u_eff,
                         control_period=batch.control_period, effects=batch.effects, model="mujoco",
                         sensordata=sensordata if mb.sensordata else None, sensor_slices=dict(slices))


# --- analytic ---------------------------------------------------------------------------


def rollout_analytic(params, *, x0, controls, control_period: float,
                     effects: str | Sequence[str] | None = "all", catalogue: Catalogue | None = None,
                     u_prior=None, force0=None, sensors=(), seed: int | np.random.Generator | None = 0,
                     substep: float = ANALYTIC_SUBSTEP, gravity: float = analytic.GRAVITY) -> RolloutResult:
    """The analytic model (rigid body + active effects, RK4 with substeps of at most
    ``substep`` s, exact first-order motor) under the same inputs as ``rollout_batch``.
    Latency is exact for a zero-order hold (mean delayed command over each substep)."""
    cat = catalogue or default_catalogue()
    names = cat.resolve("all" if effects is None else effects, what="effects")
    plist = [p.with_effects(names) for p in _params_list(params, cat)]
    batch = _prepare(plist, x0=x0, controls=controls, control_period=control_period, effects=names,
                     catalogue=cat, u_prior=u_prior, force0=force0)
    try:
        hmax = float(substep)
    except (TypeError, ValueError):
        raise S2RError(f"substep = {substep!r} is not a number") from None
    if not (math.isfinite(hmax) and 1e-6 <= hmax <= batch.control_period):
        raise S2RError(f"substep = {substep!r} s is outside [1e-06, control_period {batch.control_period:g}] s")
    n_sub = max(1, int(math.ceil(batch.control_period / hmax - 1e-9)))
    h = batch.control_period / n_sub
    t_len = batch.n_steps
    edges = np.arange(t_len * n_sub + 1) * h
    means = _mean_delayed(batch.u_ext, batch.n_prior, batch.control_period, edges[:-1], edges[1:],
                          batch.p["latency"]).reshape(batch.size, t_len, n_sub)
    force0_arr = _warmup_force(batch, h)
    state0 = tuple(batch.x0[:, i] for i in range(4))
    with np.errstate(divide="ignore", invalid="ignore"):
        nodes = analytic.integrate(NUMPY, batch.p, batch.active, state0, n_intervals=t_len, n_sub=n_sub,
                                   h=lambda i: h, u_sub=lambda i, j: means[:, i, j], force0=force0_arr,
                                   gravity=gravity)
    states = np.stack([np.stack(s, axis=-1) for s in nodes], axis=1)
    t = np.arange(t_len + 1) * batch.control_period
    measured = {ch: states[:, :, k].copy() for k, ch in enumerate(("x", "x_dot", "theta", "theta_dot"))}
    hooks = tuple(e for e in batch.active if e.measure is not None)
    extra = _sensor_models(sensors)
    chains = [SensorChain(extra) if extra else None] * batch.size
    measured = _apply_sensor_side(t, measured, batch, hooks, chains, _rng(seed))
    return RolloutResult(t=t, states=states, measured=measured, commands=batch.u_eff,
                         control_period=batch.control_period, effects=batch.effects, model="analytic")
