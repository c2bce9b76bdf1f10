"""The MuJoCo realisation: ``models/cartpole.xml`` with any ParameterSet written in.

``build_spec`` loads the MJCF into a ``mujoco.MjSpec`` and writes parameters through each
``Parameter.mjcf`` writer; ``build_model`` compiles it; ``save_model`` writes an MJCF file
(``cartpole.identified.xml``); ``load_params`` reads a model file back into a
ParameterSet (from its ``s2r_<name>`` custom numerics, which every written model has).

Effects are switched on and off through their parameters (an effect that is off has its
parameters at their off value); deadband, motor asymmetry, gyro bias and theta offset have
no MJCF field and are applied around the simulation (``s2r_sysid.sim.rollout``).
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from s2r_sysid.effects import Catalogue, builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.params import PARAMS_TEXT, ParameterSet

#: Geometry of models/cartpole.xml (m): cart half width; end-stop inner face beyond the
#: travel limit; the rangefinders sit on the cart faces.
CART_HALF_WIDTH = 0.05
STOP_CLEARANCE = 0.06
STOP_HALF_THICKNESS = 0.01
DEFAULT_TRACK_HALF_LENGTH = 0.3


def filter_group_delay(tau: float, timestep: float) -> float:
    """Low-frequency group delay (s) of the MJCF motor's discrete first-order filter.

    The actuator is ``dyntype="filterexact"`` with ``actearly``: over a step of ``h`` s
    its force is ``gain * act'`` with ``act' = c + (act - c) exp(-h / tau)`` (the
    activation at the *end* of the step). As a filter of the per-step ctrl sequence
    ``c_k`` its group delay at low frequency is ``h / (exp(h / tau) - 1)`` (0 for
    ``tau = 0``: no dynamics), which rises from 0 (``tau << h``) to ``tau - h/2``."""
    if tau <= 0.0:
        return 0.0
    x = timestep / tau
    return 0.0 if x > 700.0 else timestep / math.expm1(x)


def _filter_tau(group_delay: float, timestep: float) -> float:
    """Time constant (s) of the filter of ``filter_group_delay`` ``group_delay`` s (0: none)."""
    if group_delay <= 1e-9 * timestep:
        return 0.0
    return timestep / math.log1p(timestep / group_delay)


def actuator_timing(latency: float, motor_tau: float, timestep: float) -> tuple[float, float]:
    """``(delay s, filter tau s)`` of the MJCF motor realising dead time ``latency`` s and
    a first-order lag ``motor_tau`` s at physics step ``timestep`` = ``h`` s.

    Spec. MuJoCo's Euler (semi-implicit) integrator is leapfrog: ``qpos`` at step ``k``
    is ``x(t_k)`` to second order when ``qvel`` stands for ``v(t_k - h/2)`` and the force
    of step ``k`` is the continuous model's mean force over ``[t_k - h/2, t_k + h/2]``.
    For ctrl ``c_k`` held over ``[t_k, t_k + h)`` that mean lags ``c`` by
    ``latency + motor_tau + h/2`` (low-frequency group delay) whatever the effects; the
    first-order reading (mean over ``[t_k, t_k + h]``) misses the ``h/2`` and makes the
    bare model's theta error about 30x larger at ``h`` = 2 ms.

    Two native means realise that delay: the actuator ``delay`` (linear interpolation of
    the ctrl history: exact for a zero-order hold at 0 or from one step up; inside
    ``(0, h]`` MuJoCo uses the previous step's ctrl, a whole step) and an ``actearly``
    ``filterexact`` filter (group delay ``filter_group_delay``).

    * No motor lag: ``delay = latency`` (0, or at least ``h``; a fraction of a step
      becomes 0 or ``h``, whichever leaves a non-negative remainder nearest the target)
      and a filter taking the remaining ``h/2`` (``tau = h / ln 3`` for the remainder
      ``h/2``): the filter then stands for the half-step average.
    * Motor lag: the filter keeps ``tau = motor_tau`` (its impulse response then has the
      lag's shape, to ``O(h^2)``) and ``delay = latency + h/2 + motor_tau -
      filter_group_delay(motor_tau, h)`` (the latency plus less than one step); if that
      falls inside ``(0, h)``, ``delay`` is 0 or ``h`` and the filter takes the rest.

    A remainder of 0 means no dynamics (``tau`` 0). ``read_field`` inverts the map
    exactly except where a fraction of a step was moved between delay and filter."""
    h = float(timestep)
    lat, tau = max(0.0, float(latency)), max(0.0, float(motor_tau))
    total = lat + tau + 0.5 * h
    if tau > 0.0:
        want = total - filter_group_delay(tau, h)
        if want >= h:
            return want, tau
    else:
        want = lat
        if want == 0.0 or want >= h:
            return want, _filter_tau(0.5 * h, h)
    delay = h if (want >= 0.5 * h and total >= h) else 0.0
    return delay, _filter_tau(total - delay, h)


def timing_from_actuator(delay: float, filter_tau: float, timestep: float) -> tuple[float, float]:
    """``(latency s, motor_tau s)`` that ``actuator_timing`` maps to ``(delay, filter_tau)``
    (exact unless a fraction of a step was moved between the two)."""
    h = float(timestep)
    g = filter_group_delay(filter_tau, h)
    if filter_tau > 0.0 and abs(g - 0.5 * h) <= 1e-9 * h and (delay == 0.0 or delay >= h):
        return float(delay), 0.0  # the half-step filter alone: no motor lag
    if filter_tau <= 0.0:
        return max(0.0, delay - 0.5 * h), 0.0
    lat = delay - 0.5 * h - (filter_tau - g)
    return (lat if lat > 1e-12 * h else 0.0), float(filter_tau)


def default_model_path() -> Path:
    """The shipped model: the package data ``s2r_sysid/data/cartpole.xml`` (found with
    ``importlib.resources``, so an installed wheel has it; ``models/cartpole.xml`` of a
    checkout is the user-facing copy, held identical by a test); override with
    ``S2R_MODEL``."""
    env = os.environ.get("S2R_MODEL")
    if env:
        return Path(env)
    return _packaged_model()


@functools.cache
def _packaged_model() -> Path:
    """A file-system path of the packaged MJCF (extracted once, for the life of the
    process, if the package is imported from a zip)."""
    res = resources.files("s2r_sysid") / "data" / "cartpole.xml"
    if isinstance(res, Path):
        return res
    stack = contextlib.ExitStack()
    atexit.register(stack.close)
    return Path(stack.enter_context(resources.as_file(res)))


def _one_line(exc: Exception) -> str:
    """MuJoCo's multi-line error message (parse error, line number, element) on one line."""
    parts = [" ".join(line.split()) for line in str(exc).splitlines() if line.strip()]
    out = ""
    for part in parts:
        out += part if not out else (" " if out.endswith(":") else "; ") + part
    return out or type(exc).__name__


def load_spec(path: str | os.PathLike | None = None) -> mujoco.MjSpec:
    """Parse an MJCF file, with a one-line error naming it if it is malformed."""
    p = Path(path) if path is not None else default_model_path()
    from s2r_sysid.outputs import check_input_file

    check_input_file(p, what="MJCF model")
    if p.suffix.lower() != ".xml":
        raise S2RError(f"{p}: not an MJCF model (expected a .xml file)")
    try:
        spec = mujoco.MjSpec.from_file(str(p))
    except Exception as exc:  # mujoco raises ValueError with a multi-line message
        raise S2RError(f"{p}: malformed MJCF: {_one_line(exc)}") from None
    for kind, getter, name in (("body", spec.body, "cart"), ("body", spec.body, "pole"),
                               ("joint", spec.joint, "slider"), ("joint", spec.joint, "hinge"),
                               ("actuator", spec.actuator, "motor")):
        if getter(name) is None:
            raise S2RError(f"{p}: MJCF model has no {kind} named {name!r} (see models/cartpole.xml)")
    return spec


def set_track_half_length(spec: mujoco.MjSpec, half_length: float) -> None:
    """Travel limit of the cart centre (m each way); moves the end stops and the rail."""
    if not (0.02 <= half_length <= 10.0):
        raise S2RError(f"track_half_length = {half_length:g} m is outside [0.02, 10] m")
    spec.joint("slider").range = [-half_length, half_length]
    face = half_length + STOP_CLEARANCE
    for name, sign in (("stop_neg", -1.0), ("stop_pos", 1.0)):
        g = spec.geom(name)
        if g is not None:
            g.pos = [sign * (face + STOP_HALF_THICKNESS), 0.0, 0.0]
    rail = spec.geom("rail")
    if rail is not None:
        size = list(rail.size)
        size[0] = face + 2 * STOP_HALF_THICKNESS
        rail.size = size
    num = spec.numeric("s2r_track_half_length")
    if num is None:
        num = spec.add_numeric()
        num.name = "s2r_track_half_length"
        num.size = 1
    num.data = [float(half_length)]


def build_spec(params: ParameterSet | None = None, *, path=None,
               track_half_length: float | None = None, timestep: float | None = None) -> mujoco.MjSpec:
    """MjSpec of the model with ``params`` written in (nominal if ``None``)."""
    spec = load_spec(path)
    if timestep is not None:
        if not (1e-5 <= timestep <= 0.05):
            raise S2RError(f"timestep = {timestep:g} s is outside [1e-05, 0.05] s")
        spec.option.timestep = timestep
    if params is None:
        params = builtin_catalogue().nominal()
    params.write_spec(spec)
    if track_half_length is not None:
        set_track_half_length(spec, track_half_length)
    return spec


def build_model(params: ParameterSet | None = None, *, path=None,
                track_half_length: float | None = None, timestep: float | None = None) -> mujoco.MjModel:
    """Compiled ``MjModel`` with ``params`` written in."""
    spec = build_spec(params, path=path, track_half_length=track_half_length, timestep=timestep)
    try:
        return spec.compile()
    except Exception as exc:
        raise S2RError(f"model does not compile: {str(exc).strip().splitlines()[0]}") from None


def save_model(path: str | os.PathLike, params: ParameterSet, *, track_half_length: float | None = None,
               source=None) -> Path:
    """Write the MJCF with ``params`` (e.g. ``cartpole.identified.xml``)."""
    spec = build_spec(params, path=source, track_half_length=track_half_length)
    spec.compile()
    from s2r_sysid.outputs import write_text

    return write_text(path, spec.to_xml())


def read_numeric(model: mujoco.MjModel, name: str) -> float | None:
    try:
        num = model.numeric(f"s2r_{name}")
    except KeyError:
        return None
    return float(num.data[0])


def load_params(path: str | os.PathLike | None = None, *,
                catalogue: Catalogue | None = None) -> ParameterSet:
    """ParameterSet stored in an MJCF file (its ``s2r_<name>`` numerics; parameters a
    file lacks are read from the model fields they are written to, else nominal)."""
    cat = catalogue or builtin_catalogue()
    p = Path(path) if path is not None else default_model_path()
    spec = load_spec(p)
    model = _compile(spec, p)
    exact = {}
    text = spec.text(PARAMS_TEXT)
    if text is not None:
        try:
            exact = {k: float(v) for k, v in json.loads(text.data).items()}
        except (ValueError, TypeError, AttributeError):
            raise S2RError(f"{p}: custom text {PARAMS_TEXT!r} is not a JSON object of numbers") from None
    values = {}
    for d in cat.parameters:
        v = exact.get(d.name)
        if v is None:
            v = read_numeric(model, d.name)
        if v is None:
            v = read_field(model, d.name)
        if v is not None:
            values[d.name] = v
    return cat.params(values, source=str(p))


def read_track_half_length(model: mujoco.MjModel) -> float:
    v = read_numeric(model, "track_half_length")
    if v is not None:
        return v
    return float(model.jnt_range[model.joint("slider").id][1])


def read_field(model: mujoco.MjModel, name: str) -> float | None:
    """A parameter read from the compiled model's own fields (round-trip check)."""
    cart, pole = model.body("cart").id, model.body("pole").id
    adr = joint_addresses(model)
    slider, hinge = adr.x_dot, adr.theta_dot
    act = model.actuator("motor").id
    if name == "mass_cart":
        return float(model.body_mass[cart])
    if name == "mass_pole":
        return float(model.body_mass[pole])
    tip = _site_z(model, "pole_tip")
    if name == "pole_length":
        return float(2.0 * model.body_ipos[pole][2]) if tip is None else tip
    if name == "pole_com_ratio" and tip is not None:
        return float(2.0 * model.body_ipos[pole][2] / tip)
    if name == "pole_gyration_ratio" and tip is not None:
        return float(model.body_inertia[pole][1] / (model.body_mass[pole] * tip**2 / 12.0))
    if name == "force_max":
        return float(model.actuator_gainprm[act, 0])
    emf = float(model.actuator_biasprm[act, 2]) if model.actuator_biastype[act] == mujoco.mjtBias.mjBIAS_AFFINE else 0.0
    if name == "back_emf":
        return emf / float(model.actuator_gainprm[act, 0])
    if name == "cart_viscous":  # less the back-EMF's share of the slider damping (params._write_motor)
        return float(model.dof_damping[slider]) + _tendon_field(model, "slider", model.tendon_damping) - emf
    if name == "cart_coulomb":
        return float(model.dof_frictionloss[slider]) + _tendon_field(model, "slider", model.tendon_frictionloss)
    if name == "pivot_damping":
        return float(model.dof_damping[hinge]) + _tendon_field(model, "hinge", model.tendon_damping)
    if name in ("latency", "motor_tau"):
        delay = float(model.actuator_delay[act])
        tau = 0.0 if model.actuator_dyntype[act] == mujoco.mjtDyn.mjDYN_NONE else float(model.actuator_dynprm[act, 0])
        if model.actuator_actearly[act]:  # written by actuator_timing
            delay, tau = timing_from_actuator(delay, tau, float(model.opt.timestep))
        return delay if name == "latency" else tau
    return None


def _site_z(model: mujoco.MjModel, name: str) -> float | None:
    try:
        return float(model.site(name).pos[2])
    except KeyError:
        return None


def _tendon_field(model: mujoco.MjModel, joint: str, field) -> float:
    """``field`` (e.g. ``model.tendon_damping``) of ``joint``'s passive tendon (0 if none)."""
    from s2r_sysid.params import DAMPER_TENDONS

    try:
        tid = model.tendon(DAMPER_TENDONS[joint]).id
    except KeyError:
        return 0.0
    return float(np.ravel(field[tid])[0])


def _compile(spec, path) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as exc:
        raise S2RError(f"{path}: model does not compile: {_one_line(exc)}") from None


def pole_inertia_about_pivot(model: mujoco.MjModel) -> float:
    """J = I_com + m (L/2)^2 of the compiled pole (kg m^2), for consistency checks."""
    pole = model.body("pole").id
    m = model.body_mass[pole]
    return float(model.body_inertia[pole][1] + m * model.body_ipos[pole][2] ** 2)


def sensor_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """``{sensor name: slice into sensordata}``."""
    out = {}
    for i in range(model.nsensor):
        s = model.sensor(i)
        adr, dim = int(model.sensor_adr[i]), int(model.sensor_dim[i])
        out[s.name] = slice(adr, adr + dim)
    return out


class JointAddress(NamedTuple):
    """Where the cart-pole state lives in ``qpos``/``qvel``: the joints ``slider`` (x) and
    ``hinge`` (theta) addressed by name, never by index (the one helper for it)."""

    x: int  # qpos address of the slider
    x_dot: int  # dof (qvel) address of the slider
    theta: int  # qpos address of the hinge
    theta_dot: int  # dof (qvel) address of the hinge

    def get(self, data: mujoco.MjData) -> tuple[float, float, float, float]:
        """``(x, x_dot, theta, theta_dot)`` of ``data``."""
        q, v = data.qpos, data.qvel
        return float(q[self.x]), float(v[self.x_dot]), float(q[self.theta]), float(v[self.theta_dot])

    def set(self, data: mujoco.MjData, x: float, x_dot: float, theta: float, theta_dot: float) -> None:
        data.qpos[self.x], data.qvel[self.x_dot] = x, x_dot
        data.qpos[self.theta], data.qvel[self.theta_dot] = theta, theta_dot


def joint_addresses(model: mujoco.MjModel) -> JointAddress:
    """The ``JointAddress`` of a compiled cart-pole model (joints ``slider``, ``hinge``)."""
    sl, hi = model.joint("slider"), model.joint("hinge")
    return JointAddress(int(sl.qposadr[0]), int(sl.dofadr[0]), int(hi.qposadr[0]), int(hi.dofadr[0]))


def nominal_state(model: mujoco.MjModel, *, x: float = 0.0, theta: float = 0.0,
                  x_dot: float = 0.0, theta_dot: float = 0.0) -> np.ndarray:
    """A full-physics state vector for ``mujoco.rollout`` from cart-pole coordinates."""
    data = mujoco.MjData(model)
    joint_addresses(model).set(data, x, x_dot, theta, theta_dot)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state
