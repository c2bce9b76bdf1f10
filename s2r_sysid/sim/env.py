"""Gymnasium environment ``s2r_sysid/CartPoleMuJoCo-v0``: the MuJoCo cart-pole with the
reference study's knobs (control period, latency, sensor noise, track length, discrete or
continuous actions) and any identified parameters and effects.

``register_envs()`` (from ``s2r_sysid.sim.registration``) registers it; ``import
s2r_sysid`` has it run when Gymnasium is imported. This module imports only
gymnasium and numpy at import time (MuJoCo is loaded when an environment is made).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from s2r_sysid.errors import S2RError
from s2r_sysid.sim.gl_backend import has_display
from s2r_sysid.sim.registration import ENTRY_POINT, ENV_ID, MAX_EPISODE_STEPS, register_envs  # noqa: F401

#: The MJCF's physics step, s: environment frame periods are whole numbers of it.
PHYSICS_STEP = 0.002


def physics_period(period: float, timestep: float = PHYSICS_STEP) -> float:
    """``period`` rounded to a whole number (>= 1) of physics steps."""
    return max(1, int(round(period / timestep))) * timestep


#: Pole angle beyond which an episode terminates, rad (12 degrees, as CartPole-v1).
THETA_THRESHOLD = 12 * 2 * math.pi / 360
#: The cart counts as at its end stop within this distance of the travel limit, m.
TRACK_TOLERANCE = 1e-3
#: Observation bounds beyond the track (x: twice the travel limit): cart speed m/s,
#: pole angle rad, pole rate rad/s. Readings saturate there, as a real sensor's range.
X_DOT_RANGE = 10.0
THETA_RANGE = math.pi
THETA_DOT_RANGE = 50.0
#: Sensor-model random numbers are drawn for this many frames at a time.
_FRAME_BLOCK = 1024

OBS_CHANNELS = ("x", "x_dot", "theta", "theta_dot")
RENDER_MODES = ("rgb_array", "human")


def _noise_stds(sensor_noise) -> tuple[float, float, float, float]:
    vals = np.broadcast_to(np.asarray(sensor_noise, dtype=float), (4,)) if np.ndim(sensor_noise) == 0 \
        else np.asarray(sensor_noise, dtype=float)
    if vals.shape != (4,) or not np.all(np.isfinite(vals)) or np.any(vals < 0):
        raise S2RError(f"sensor_noise = {sensor_noise!r} must be one std >= 0 or four "
                       "(x m, x_dot m/s, theta rad, theta_dot rad/s)")
    return tuple(float(v) for v in vals)


class CartPoleMuJoCoEnv(gym.Env):
    """
    ## Description

    The cart-pole of ``models/cartpole.xml`` simulated in MuJoCo: a cart on a slide joint
    with end stops, a uniform pole on a hinge, a motor with force gain ``force_max`` that
    takes a normalised command. Unlike Gymnasium's ``CartPole-v1`` it can carry the
    effects a real rig has (cart viscous and dry friction, pivot damping, motor lag,
    actuator dead time, deadband, integrated-gyro drift) at identified strengths, and the
    knobs of the reference study: control period, latency, sensor noise, track length and
    bang-bang or continuous actions. The goal is the same: keep the pole upright.

    ## Action Space

    ``action_type="discrete"`` (default): ``Discrete(2)``, bang-bang as in the study.

    - 0: command u = -1 (push the cart toward -x with ``force_max`` N)
    - 1: command u = +1 (push toward +x)

    ``action_type="continuous"``: ``Box(-1, 1, (1,), float32)``, the normalised command u
    (clipped to [-1, 1]); the force is ``force_max * u_eff`` N after the deadband.

    ## Observation Space

    A ``float32`` array of shape ``(4,)``: what the sensor models report (noise, drift,
    any user models), ``latency_steps`` control periods late.

    | Num | Observation           | Unit  | Min                      | Max                     |
    |-----|-----------------------|-------|--------------------------|-------------------------|
    | 0   | Cart position x       | m     | -2 * track_half_length   | 2 * track_half_length   |
    | 1   | Cart velocity x_dot   | m/s   | -10                      | 10                      |
    | 2   | Pole angle theta      | rad   | -pi                      | pi                      |
    | 3   | Pole angular velocity | rad/s | -50                      | 50                      |

    x = 0 at the track centre, positive where u > 0 pushes the cart; theta = 0 upright,
    positive when the tip leans toward +x. Readings saturate at the bounds (a sensor's
    range); an unterminated episode keeps |x| < track_half_length and |theta| < 12 deg.

    ## Rewards

    +1 for every step taken, including the termination step (0 for steps after it).

    ## Starting State

    Every state variable uniformly random in (-0.05, 0.05) (m, m/s, rad, rad/s); the motor
    at rest with no command history. ``reset(options={"low": ..., "high": ...})`` changes
    the bounds.

    ## Episode End

    1. Termination: the true pole angle leaves (-12 deg, 12 deg) (``theta_threshold``).
    2. Termination: the cart reaches its end stop, |x| >= track_half_length - 1 mm.
    3. Truncation: 500 steps (``max_episode_steps`` of ``gymnasium.make``).

    ## Arguments

    ```python
    >>> import gymnasium as gym, s2r_sysid
    >>> env = gym.make("s2r_sysid/CartPoleMuJoCo-v0", latency_steps=1, sensor_noise=0.002)
    ```

    | Parameter           | Type                     | Default     | Description                                               |
    |---------------------|--------------------------|-------------|-----------------------------------------------------------|
    | `control_period`    | float (s)                | 0.02        | time between actions, a whole number of 0.002 s steps     |
    | `latency_steps`     | int                      | 0           | observation delay, control periods                        |
    | `latency_s`         | float (s) or None        | None        | actuator dead time (MuJoCo actuator delay); None: params' |
    | `sensor_noise`      | float or 4 floats        | 0.0         | Gaussian noise std per channel (m, m/s, rad, rad/s)       |
    | `track_half_length` | float (m) or None        | None (0.3)  | travel limit of the cart centre each way                  |
    | `action_type`       | "discrete"/"continuous"  | "discrete"  | bang-bang u = +-1 or u in [-1, 1]                         |
    | `params`            | ParameterSet, dict, None | None        | physical and effect parameters (None: nominal, no effects)|
    | `effects`           | str or names             | "all"       | effects switched on (as strong as their parameters)       |
    | `catalogue`         | Catalogue or None        | None        | effect catalogue (default: built-in plus plug-ins)        |
    | `sensors`           | sensor models            | ()          | extra sensor models on the four channels                  |
    | `theta_threshold`   | float (rad)              | 12 deg      | termination angle                                         |
    | `frame_jitter`      | float (s)                | 0.0         | each frame lasts control_period +- U(jitter), whole steps |
    | `model_path`        | path or None             | None        | MJCF file (default models/cartpole.xml)                   |
    | `render_width`      | int (px)                 | 640         | picture width of render_mode "rgb_array"                  |
    | `render_height`     | int (px)                 | 480         | picture height of render_mode "rgb_array"                 |

    ``render_mode`` follows Gymnasium: ``None`` (default), ``"rgb_array"`` (``render()``
    returns a ``(render_height, render_width, 3)`` uint8 picture of the true state, drawn
    offscreen by ``mujoco.Renderer``: OSMesa or EGL without a display, see
    ``s2r_sysid.sim.gl_backend``; at most the model's ``offwidth`` x ``offheight``, 1280 x 720
    in ``models/cartpole.xml``) or ``"human"`` (the MuJoCo viewer; needs a display).
    ``s2r-sysid render`` makes videos of logs and policies.

    ## Version History

    * v0: Initial version.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 50}

    def __init__(self, *, control_period: float = 0.02, latency_steps: int = 0, latency_s: float | None = None,
                 sensor_noise: float | Sequence[float] = 0.0, track_half_length: float | None = None,
                 action_type: str = "discrete", params=None, effects: str | Sequence[str] = "all",
                 catalogue=None, sensors: Sequence = (), theta_threshold: float = THETA_THRESHOLD,
                 model_path=None, frame_jitter: float = 0.0, render_mode: str | None = None,
                 render_width: int = 640, render_height: int = 480):
        import mujoco

        from s2r_sysid.effects import default_catalogue
        from s2r_sysid.effects.sensors import GaussianNoise
        from s2r_sysid.sim import analytic
        from s2r_sysid.sim import mujoco_model as mjm
        from s2r_sysid.sim.ops import NUMPY
        from s2r_sysid.sim.rollout import can_collide, complete_params, measure_hooks, sensor_chain_for

        if render_mode not in (None, *RENDER_MODES):
            raise S2RError(f"render_mode = {render_mode!r}; expected None, {', '.join(map(repr, RENDER_MODES))}")
        if render_mode == "human" and not has_display():
            raise S2RError("render_mode = 'human' needs a display (DISPLAY and WAYLAND_DISPLAY are not set); "
                           "use render_mode='rgb_array' or s2r-sysid render for videos")
        if render_mode is not None:
            from s2r_sysid.sim.view import check_size

            check_size(render_width, render_height, option="render_width x render_height")
        self.render_mode = render_mode
        self.render_width, self.render_height = int(render_width), int(render_height)
        self._view = None
        self._viewer = None
        if action_type not in ("discrete", "continuous"):
            raise S2RError(f"action_type = {action_type!r}; expected 'discrete' or 'continuous'")
        if isinstance(latency_steps, bool) or not isinstance(latency_steps, (int, np.integer)) \
                or not 0 <= latency_steps <= 1000:
            raise S2RError(f"latency_steps = {latency_steps!r} must be an integer in [0, 1000]")
        if not (isinstance(theta_threshold, (int, float)) and 0 < theta_threshold < math.pi):
            raise S2RError(f"theta_threshold = {theta_threshold!r} rad is outside (0, pi) rad")
        cat = catalogue or default_catalogue()
        names = cat.resolve(effects, what="effects")
        p = complete_params({} if params is None else params, cat)
        if latency_s is not None:
            p = p.replace(latency=latency_s, source="latency_s")
            if "latency" not in names:
                names = cat.resolve(names + ("latency",), what="effects")
        p = p.with_effects(names)
        model = mjm.build_model(p, path=model_path, track_half_length=track_half_length)
        if not can_collide(model):  # no geom pair can touch: skip collision detection
            model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        dt = float(model.opt.timestep)
        try:
            cp = float(control_period)
        except (TypeError, ValueError):
            raise S2RError(f"control_period = {control_period!r} is not a number") from None
        n = int(round(cp / dt)) if math.isfinite(cp) else 0
        if not (1 <= n <= 100_000) or abs(n * dt - cp) > 1e-9 * max(1.0, cp):
            raise S2RError(f"control_period = {control_period!r} s must be a positive whole number of "
                           f"physics steps ({dt:g} s)")
        try:
            jit = float(frame_jitter)
        except (TypeError, ValueError):
            raise S2RError(f"frame_jitter = {frame_jitter!r} is not a number") from None
        n_jit = int(round(jit / dt)) if math.isfinite(jit) and jit >= 0 else -1
        if not 0 <= n_jit < n:
            raise S2RError(f"frame_jitter = {frame_jitter!r} s must be >= 0 and below control_period ({cp:g} s)")
        self.frame_jitter_steps = n_jit
        self._mj_step, self._mj_reset, self._mj_forward = mujoco.mj_step, mujoco.mj_resetData, mujoco.mj_forward
        self._ops = NUMPY
        self._command_map = analytic.command_map
        self._measure_map = analytic.measure
        self.params = p
        self.effects = names
        self.model = model
        self.data = mujoco.MjData(model)
        self.control_period = cp
        self.n_substeps = n
        self.latency_steps = int(latency_steps)
        self.track_half_length = mjm.read_track_half_length(model)
        self.theta_threshold = float(theta_threshold)
        self.action_type = action_type
        # the modes this machine can show: "human" only where a display exists
        modes = [m for m in RENDER_MODES if m != "human" or has_display()]
        self.metadata = {"render_modes": modes, "render_fps": 1.0 / cp}
        noise = tuple(GaussianNoise(ch, s) for ch, s in zip(OBS_CHANNELS, _noise_stds(sensor_noise)) if s > 0)
        self.sensor_chain = sensor_chain_for(p, names, noise + tuple(sensors))
        # effects at their off value vanish: skip their hooks
        active = tuple(e for e in cat.active(names)
                       if any(p[d.name] != d.off_value for d in e.parameters))
        self._command_hooks = tuple(e for e in active if e.command is not None)
        self._measure_hooks = measure_hooks(active)
        self._p = dict(p)
        self._adr = mjm.joint_addresses(model)
        high = np.array([2 * self.track_half_length, X_DOT_RANGE, THETA_RANGE, THETA_DOT_RANGE], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        if action_type == "discrete":
            self.action_space = spaces.Discrete(2)
        else:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._step_count = 0
        self._time = 0.0
        self._terminated_steps: int | None = None
        self._realisation = None
        self._block_start = 0
        self._obs_buffer: deque = deque(maxlen=self.latency_steps + 1)

    # --- helpers -------------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """True ``(x m, x_dot m/s, theta rad, theta_dot rad/s)`` (float64 copy)."""
        return np.array(self._adr.get(self.data))

    @property
    def time(self) -> float:
        """Time of the current frame since the episode start, s."""
        return self._time

    def _command(self, action) -> float:
        if self.action_type == "discrete":
            try:
                a = int(action)
                ok = a == action and a in (0, 1)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise S2RError(f"action {action!r} is not in Discrete(2): expected 0 or 1")
            u = 1.0 if a == 1 else -1.0
        else:
            arr = np.asarray(action, dtype=float).reshape(-1)
            if arr.size != 1 or not math.isfinite(arr[0]):
                raise S2RError(f"action {action!r} must be one finite number in [-1, 1]")
            u = min(1.0, max(-1.0, float(arr[0])))
        if self._command_hooks:
            u = min(1.0, max(-1.0, float(self._command_map(self._ops, u, self._p, self._command_hooks))))
        return u

    def _draw_block(self, start: int) -> None:
        t = (start + np.arange(_FRAME_BLOCK)) * self.control_period
        self._block_start = start
        self._realisation = self.sensor_chain.realise(t, self.np_random) if self.sensor_chain.models else None

    def _measure(self, s: np.ndarray) -> np.ndarray:
        values = dict(zip(OBS_CHANNELS, s))
        if self._measure_hooks:
            values["x"], values["theta"] = self._measure_map(self._ops, values["x"], values["theta"], self.time,
                                                             self._p, self._measure_hooks)
        if self.sensor_chain.models:
            k = self._step_count - self._block_start
            if k >= _FRAME_BLOCK:
                self._draw_block(self._step_count)
                k = 0
            values = self._realisation.corrupt(values, k)
        obs = np.array([values[c] for c in OBS_CHANNELS], dtype=np.float32)
        np.maximum(obs, self.observation_space.low, out=obs)
        return np.minimum(obs, self.observation_space.high, out=obs)

    # --- Gymnasium API ---------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: Mapping | None = None):
        super().reset(seed=seed)
        from gymnasium.envs.classic_control import utils

        low, high = utils.maybe_parse_reset_bounds(options, -0.05, 0.05)
        s = self.np_random.uniform(low=low, high=high, size=(4,))
        m, d = self.model, self.data
        self._mj_reset(m, d)
        self._adr.set(d, s[0], s[1], s[2], s[3])
        self._mj_forward(m, d)
        self._step_count = 0
        self._time = 0.0
        self._terminated_steps = None
        self._draw_block(0)
        first = self._measure(self.state)
        self._obs_buffer.clear()
        for _ in range(self.latency_steps + 1):
            self._obs_buffer.append(first)
        return first.copy(), {"state": self.state, "time": 0.0}

    def step(self, action):
        if not self._obs_buffer:
            raise S2RError("call reset() before step()")
        self.data.ctrl[0] = self._command(action)
        n = self.n_substeps
        if self.frame_jitter_steps:
            n += int(self.np_random.integers(-self.frame_jitter_steps, self.frame_jitter_steps + 1))
        self._mj_step(self.model, self.data, nstep=n)
        self._step_count += 1
        self._time += n * float(self.model.opt.timestep)
        s = self.state
        self._obs_buffer.append(self._measure(s))
        obs = self._obs_buffer[0].copy()
        terminated = bool(abs(s[2]) > self.theta_threshold
                          or abs(s[0]) >= self.track_half_length - TRACK_TOLERANCE)
        if not terminated:
            reward = 1.0
        elif self._terminated_steps is None:
            self._terminated_steps = 0
            reward = 1.0
        else:
            if self._terminated_steps == 0:
                gym.logger.warn("step() called after the episode terminated; call reset() first")
            self._terminated_steps += 1
            reward = 0.0
        return obs, reward, terminated, False, {"state": s, "time": self.time}

    def render(self):
        """``"rgb_array"``: a ``(render_height, render_width, 3)`` uint8 picture of the true
        state (``s2r_sysid.render.CartPoleView``); ``"human"``: the MuJoCo viewer shows it;
        ``None``: a warning, as in Gymnasium."""
        if self.render_mode is None:
            gym.logger.warn("You are calling render method without specifying any render mode. You can specify "
                            'the render_mode at initialization, e.g. gym.make("s2r_sysid/CartPoleMuJoCo-v0", '
                            'render_mode="rgb_array")')
            return None
        if self.render_mode == "human":
            if self._viewer is None:
                import mujoco.viewer

                self._viewer = mujoco.viewer.launch_passive(self.model, self.data)
            self._viewer.sync()
            return None
        if self._view is None:
            from s2r_sysid.sim.view import CartPoleView

            self._view = CartPoleView(self.model, width=self.render_width, height=self.render_height)
        return self._view.picture(self.data)

    def close(self):
        if self._view is not None:
            self._view.close()
            self._view = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        super().close()
