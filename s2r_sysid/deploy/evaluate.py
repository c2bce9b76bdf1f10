"""``s2r-sysid evaluate``: how long a policy balances a rig, driven through its runner.

Harnesses (both call only ``runner.reset()`` and ``runner.act(t, x, theta)``):

* ``--rig PRESET [--set P=V]``: the virtual rig (``s2r_sysid.rig.run.run_controller``),
  its frame clock, sensor chain, effects and limit switch. An episode ends with ``fall``
  when the measured angle leaves +-``fall_angle`` (12 deg, the training threshold),
  ``track_limit`` at the limit switch, or ``survived`` after ``duration`` s.
* ``--params identified.json``: the identified MuJoCo model (``CartPoleMuJoCoEnv``) at the
  policy's control period; ``fall`` is the true angle beyond 12 deg, ``track_limit`` the
  end stop.

Reports the balance-time distribution, the survival rate at ``duration`` and the causes of
episode ends.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from s2r_sysid.errors import S2RError

FORMAT = "s2r-evaluation/1"
FALL_ANGLE = 12 * math.pi / 180
#: A rig frame period may differ from the policy's by this fraction.
PERIOD_TOLERANCE = 0.1
END_REASONS = ("survived", "fall", "track_limit")


class EpisodeEnd(NamedTuple):
    reason: str
    seconds: float


@dataclass(frozen=True)
class EvaluateConfig:
    policy: Path
    rig: str | None = None
    overrides: Mapping[str, float] = field(default_factory=dict)
    params: Path | None = None
    episodes: int = 20
    duration: float = 10.0
    seed: int = 0
    json: Path | None = None

    def __post_init__(self):
        if (self.rig is None) == (self.params is None):
            raise S2RError("evaluate needs exactly one of --rig PRESET and --params identified.json")
        if self.overrides and self.rig is None:
            raise S2RError("--set needs --rig")
        if self.rig is not None:
            from s2r_sysid.rig.presets import PRESET_NAMES

            if self.rig not in PRESET_NAMES:
                raise S2RError(f"--rig {self.rig!r}: unknown rig preset; known: {', '.join(PRESET_NAMES)}")
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or not 1 <= self.episodes <= 100_000:
            raise S2RError(f"--episodes {self.episodes!r} must be an integer in [1, 100000]")
        if not (math.isfinite(self.duration) and 0 < self.duration <= 3600):
            raise S2RError(f"--duration {self.duration!r} s must be in (0, 3600] s")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise S2RError(f"--seed {self.seed!r} must be an integer >= 0")


@dataclass(frozen=True)
class Evaluation:
    harness: str
    duration: float
    ends: tuple[EpisodeEnd, ...]

    @property
    def survival(self) -> float:
        return sum(e.reason == "survived" for e in self.ends) / len(self.ends)

    def to_json(self) -> dict:
        secs = np.array([e.seconds for e in self.ends])
        counts = Counter(e.reason for e in self.ends)
        return {"format": FORMAT, "harness": self.harness, "duration_s": self.duration,
                "episodes": len(self.ends), "survival_rate": self.survival,
                "balance_s": {"mean": float(secs.mean()), "median": float(np.median(secs)),
                              "p10": float(np.percentile(secs, 10)), "p90": float(np.percentile(secs, 90)),
                              "min": float(secs.min()), "max": float(secs.max())},
                "ends": {r: int(counts.get(r, 0)) for r in END_REASONS},
                "episode_s": [round(float(s), 4) for s in secs]}

    def format(self) -> str:
        d = self.to_json()
        b = d["balance_s"]
        ends = ", ".join(f"{k} {v}" for k, v in d["ends"].items())
        return (f"{self.harness}: survived {d['survival_rate'] * 100:.0f}% of {d['episodes']} episodes of "
                f"{self.duration:g} s; balance time median {b['median']:.2f} s (p10 {b['p10']:.2f}, "
                f"p90 {b['p90']:.2f}); ends: {ends}")


def _check_period(runner, period: float, where: str) -> None:
    cp = runner.control_period
    if abs(period - cp) > PERIOD_TOLERANCE * cp:
        raise S2RError(f"{where}: frame period {period:g} s differs from the policy's control period {cp:g} s "
                       f"by more than {PERIOD_TOLERANCE:.0%}")


def evaluate_on_rig(runner, preset: str, *, episodes: int, duration: float, seed: int,
                    overrides: Mapping[str, float] | None = None, out_log: Path | None = None) -> Evaluation:
    from s2r_sysid.rig.presets import get_preset
    from s2r_sysid.rig.run import run_controller

    _check_period(runner, get_preset(preset).clock.period, f"--rig {preset}")

    def factory():
        runner.reset()
        return lambda t, x, x_dot, theta, theta_dot: runner.act(t, x, theta)

    res = run_controller(preset, factory, episodes=episodes, duration=duration, seed=seed, overrides=overrides,
                         fall_angle=FALL_ANGLE, out=out_log)
    ends = tuple(EpisodeEnd("survived" if r == "end_of_run" else r, min(s, duration)) for r, s in res)
    name = f"rig {preset}" + ("".join(f" {k}={v:g}" for k, v in (overrides or {}).items()))
    return Evaluation(name, duration, ends)


def evaluate_on_model(runner, params_path, *, episodes: int, duration: float, seed: int) -> Evaluation:
    from s2r_sysid.identify.model import identified_model
    from s2r_sysid.identify.result import read_fit

    fit = read_fit(params_path)
    spec = identified_model(fit)
    env = model_env(params=dict(spec.values), effects=spec.effects, control_period=runner.control_period,
                    track_half_length=fit.track_half_length)
    return evaluate_in_env(runner, env, episodes=episodes, duration=duration, seed=seed,
                           harness=f"model {Path(params_path).name}")


def model_env(*, params, effects, control_period: float, track_half_length: float | None,
              sensor_noise: tuple[float, float] = (0.0, 0.0)):
    """The MuJoCo cart-pole a runner is scored in: continuous commands at ``control_period``
    (rounded to whole physics steps), a fall at 12 deg, Gaussian noise ``(x m, theta rad)``."""
    from s2r_sysid.sim.env import CartPoleMuJoCoEnv, physics_period

    return CartPoleMuJoCoEnv(control_period=physics_period(control_period), params=dict(params),
                             effects=tuple(effects), action_type="continuous", track_half_length=track_half_length,
                             sensor_noise=(sensor_noise[0], 0.0, sensor_noise[1], 0.0), theta_threshold=FALL_ANGLE)


def evaluate_in_env(runner, env, *, episodes: int, duration: float, seed: int, harness: str) -> Evaluation:
    """``episodes`` episodes of ``duration`` s of ``runner`` (``reset``, ``act(t, x, theta)``) in
    a ``CartPoleMuJoCoEnv`` with continuous actions; episode seeds drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    ends = []
    n_max = int(round(duration / env.control_period))
    for _ in range(episodes):
        obs, info = env.reset(seed=int(rng.integers(2**63 - 1)))
        runner.reset()
        reason, t = "survived", duration
        for _k in range(n_max):
            u = runner.act(info["time"], float(obs[0]), float(obs[2]))
            obs, _, term, _, info = env.step(np.array([u]))
            if term:
                s = info["state"]
                reason = "fall" if abs(s[2]) > env.theta_threshold else "track_limit"
                t = info["time"]
                break
        ends.append(EpisodeEnd(reason, float(t)))
    return Evaluation(harness, duration, tuple(ends))


def run_evaluate(config: EvaluateConfig, *, stdout=None) -> Evaluation:
    import sys

    from s2r_sysid.deploy.runner import LQR_PREFIX, load_policy, sidecar_path
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import check_output_file, sidecar

    lqr = str(config.policy).startswith(LQR_PREFIX)
    inputs = ((Path(str(config.policy)[len(LQR_PREFIX):]),) if lqr else (config.policy, sidecar_path(config.policy))) \
        + ((config.params,) if config.params else ())
    if config.json is not None:  # checked before any work
        check_output_file(config.json, option="--json", inputs=inputs)
        check_output_file(sidecar(config.json), option="--json", inputs=inputs)
    period = None
    if lqr and config.rig is not None:  # the LQR is designed for the rig's frame period
        from s2r_sysid.rig.presets import get_preset

        period = get_preset(config.rig).clock.period
    runner = load_policy(config.policy, control_period=period)
    if config.rig is not None:
        ev = evaluate_on_rig(runner, config.rig, episodes=config.episodes, duration=config.duration,
                             seed=config.seed, overrides=config.overrides)
    else:
        ev = evaluate_on_model(runner, config.params, episodes=config.episodes, duration=config.duration,
                               seed=config.seed)
    out = stdout or sys.stdout
    print(ev.format(), file=out)
    if config.json is not None:
        doc = ev.to_json()
        doc["policy"] = str(config.policy)
        write_json(config.json, doc)
        write_config(sidecar(config.json), config, command="evaluate")
    return ev
