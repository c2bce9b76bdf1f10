"""The training environment: ``s2r_sysid/CartPoleMuJoCo-v0`` seen through the rig's eyes.

``RigObservationEnv`` wraps the MuJoCo cart-pole so that a policy sees what a rig gives it
and nothing else.

## Action Space

``Discrete(N)``: command level ``k`` sends ``u = levels[k]``, N levels evenly spaced in
[-1, 1] (``action_levels``; 2 is the reference study's bang-bang).

## Observation Space

``Box(float32, (4 + history,))``: the ``s2r_sysid.deploy.estimator.Estimator``'s output
from the frame time and the *measured* x and theta of the inner environment (its sensor
noise, drift and frame jitter included), never MuJoCo's velocities: the estimated, and by
default model-predicted, ``(x, x_dot, theta, theta_dot)`` and the last commands sent.

## Rewards

+1 for every step, as CartPole-v1.

## Starting State

As the inner environment: uniform in (``init_low``, ``init_high``) for each variable.

## Episode End

Termination as the inner environment (|theta| > 12 deg, or the cart at its end stop);
truncation after ``episode_s`` s of frames.

## Randomisation

With a ``sampler`` (``s2r_sysid.randomize.distribution.Sampler``) every ``reset`` draws the
episode's parameters, frame period, jitter, sensor noise and initial-state range, and
rebuilds the inner MuJoCo model with them. The estimator keeps predicting with the
model the policy is trained for (``estimator.params``), not with the episode's sample, so
randomisation teaches robustness to the predictor's own errors, as on a rig.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig
from s2r_sysid.errors import S2RError
from s2r_sysid.sim.env import PHYSICS_STEP, physics_period


def action_levels(n: int) -> tuple[float, ...]:
    """``n`` command levels evenly spaced in [-1, 1]."""
    if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 101:
        raise S2RError(f"--actions {n!r} must be an integer in [2, 101]")
    return tuple(float(v) for v in np.linspace(-1.0, 1.0, n))


class RigObservationEnv(gym.Env):
    """The MuJoCo cart-pole with estimator observations and discrete command levels."""

    metadata = {"render_modes": []}

    def __init__(self, *, params, effects, estimator: EstimatorConfig, control_period: float = 0.02,
                 levels: int = 2, track_half_length: float | None = None, sensor_noise: tuple[float, float] = (0.0, 0.0),
                 frame_jitter: float = 0.0, episode_s: float = 10.0, sampler=None,
                 init_range: tuple[float, float] = (-0.05, 0.05), catalogue=None):
        from s2r_sysid.effects import default_catalogue

        # resolved once: every reset rebuilds the inner env, and the plug-in scan
        # (importlib.metadata) cost more than the MuJoCo build (issue 21: 18 ms a reset)
        self._catalogue = catalogue or default_catalogue()
        self._base = dict(params=dict(params), effects=tuple(effects), control_period=float(control_period),
                          sensor_noise=tuple(sensor_noise), frame_jitter=float(frame_jitter))
        self.track_half_length = track_half_length
        self.levels = action_levels(levels)
        self.sampler = sampler
        if not (math.isfinite(episode_s) and episode_s > 0):
            raise S2RError(f"episode_s = {episode_s!r} s must be positive")
        self.episode_s = float(episode_s)
        self.estimator = Estimator(estimator, catalogue=self._catalogue)
        self.action_space = spaces.Discrete(len(self.levels))
        big = np.full(estimator.size, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(-big, big, dtype=np.float32)
        self.control_period = float(control_period)
        self._init = tuple(init_range)
        self._inner = None
        self._build(**self._base)

    def _build(self, *, params, effects, control_period, sensor_noise, frame_jitter):
        from s2r_sysid.sim.env import CartPoleMuJoCoEnv

        period = physics_period(control_period)
        jitter = min(frame_jitter, period - PHYSICS_STEP)
        self._inner = CartPoleMuJoCoEnv(control_period=period, params=params, effects=effects,
                                        action_type="continuous", track_half_length=self.track_half_length,
                                        sensor_noise=(sensor_noise[0], 0.0, sensor_noise[1], 0.0),
                                        frame_jitter=max(0.0, jitter), catalogue=self._catalogue)
        self.track_half_length = self._inner.track_half_length

    @property
    def inner(self):
        """The wrapped ``CartPoleMuJoCoEnv`` of the current episode."""
        return self._inner

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        init = self._init
        if self.sampler is not None:
            d = self.sampler.sample(self.np_random)
            self._build(params=d.params, effects=self.sampler.effects, control_period=d.control_period,
                        sensor_noise=(d.noise_x, d.noise_theta), frame_jitter=d.jitter_s)
            init = (d.init_low, d.init_high)
        inner_seed = int(self.np_random.integers(2**63 - 1))
        obs, info = self._inner.reset(seed=inner_seed, options={"low": init[0], "high": init[1]})
        self.estimator.reset()
        return self.estimator.observe(info["time"], float(obs[0]), float(obs[2])), info

    def step(self, action):
        a = int(action)
        if not 0 <= a < len(self.levels):
            raise S2RError(f"action {action!r} is not in Discrete({len(self.levels)})")
        u = self.levels[a]
        self.estimator.record(u)
        obs, reward, terminated, _, info = self._inner.step(np.array([u], dtype=np.float32))
        out = self.estimator.observe(info["time"], float(obs[0]), float(obs[2]))
        truncated = (not terminated) and info["time"] >= self.episode_s - 1e-9
        return out, reward, terminated, truncated, info
