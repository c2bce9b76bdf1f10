"""``s2r-sysid bench sim``: simulation speed, measured in one run on one machine.

Four figures, each in steps per second (best of ``repeats`` timed runs, after a warm-up):

* ``gymnasium_env_steps_per_s``: Gymnasium ``CartPole-v1`` ``env.step`` (through
  ``gymnasium.make``, random actions, reset on episode end): the reference;
* ``analytic_vec_steps_per_s``: env-steps of our vectorised numpy model of the same
  equations (``GymnasiumModel.step_components``, ``analytic_envs`` envs at once);
* ``mujoco_env_steps_per_s``: ``s2r_sysid/CartPoleMuJoCo-v0`` ``env.step`` (one control
  period of 0.02 s = 10 physics steps each), through ``gymnasium.make``;
* ``mujoco_rollout_steps_per_s``: physics steps of batched ``mujoco.rollout`` rollouts
  (``rollout_batch``, ``nthread`` threads) with every catalogue effect on and the sensor
  chain applied, models compiled beforehand, reading x and theta (and their rates) as a
  fit, a check or a training rollout does: MuJoCo's sensor stage, which nothing then
  reads, is skipped (``sensordata=False``, ``mjDSBL_SENSOR``).

Also reported, not one of the four:

* ``mujoco_rollout_all_sensors_steps_per_s``: the same rollouts with every MuJoCo sensor
  computed (IMU, range finders, motor force: what the headline figure measured before
  issue 9); ``mujoco_rollout_states_only_steps_per_s`` is the headline figure (kept
  for readers of older files);
* ``mj_step_floor_steps_per_s``: ``mujoco.mj_step`` (``nstep`` in C, one thread) on the
  bare rigid model at the MJCF's own integrator (RK4 since issue 22; no effect, no sensor, no contact): this machine's floor for one
  thread, measured in the same run; ``ratios_to_floor`` gives the rollouts against it
  (above 1 with more than one rollout thread).

Ratios are to the Gymnasium figure; goals: rollouts >= 5x, vectorised analytic >= 100x.
Every figure is measured in the same process, so the ratios hold on a loaded machine
better than the absolute figures do.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from s2r_sysid.errors import S2RError

#: Goals of issue 2, as multiples of ``gymnasium_env_steps_per_s``.
GOALS = {"mujoco_rollout_steps_per_s": 5.0, "analytic_vec_steps_per_s": 100.0}
FIGURES = ("gymnasium_env_steps_per_s", "analytic_vec_steps_per_s", "mujoco_env_steps_per_s",
           "mujoco_rollout_steps_per_s")
FORMAT = "s2r-bench-sim/1"
SCHEMA = FORMAT  # the former name of the constant


@dataclass(frozen=True)
class BenchSimConfig:
    """What ``bench sim`` runs (counts of steps; see the module docstring)."""

    gym_steps: int = 100_000
    analytic_envs: int = 1000
    analytic_steps: int = 1000
    mujoco_env_steps: int = 20_000
    rollout_states: int = 1000
    rollout_physics_steps: int = 1000
    nthread: int = 2
    repeats: int = 3
    seed: int = 0
    json: Path | None = None

    def __post_init__(self):
        for name in ("gym_steps", "analytic_envs", "analytic_steps", "mujoco_env_steps", "rollout_states",
                     "rollout_physics_steps", "repeats"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100_000_000:
                raise S2RError(f"bench sim: {name} = {v!r} must be an integer in [1, 1e8]")
        if isinstance(self.nthread, bool) or not isinstance(self.nthread, int) or not 0 <= self.nthread <= 256:
            raise S2RError(f"bench sim: nthread = {self.nthread!r} must be an integer in [0, 256]")

    @classmethod
    def quick(cls, **overrides) -> BenchSimConfig:
        """A tiny configuration (well under a second of timing), for tests."""
        base = dict(gym_steps=500, analytic_envs=64, analytic_steps=50, mujoco_env_steps=100,
                    rollout_states=16, rollout_physics_steps=100, repeats=1)
        base.update(overrides)
        return cls(**base)


@dataclass(frozen=True)
class BenchSimResult:
    """Measured figures (steps/s), their ratios to Gymnasium's, and the context."""

    gymnasium_env_steps_per_s: float
    analytic_vec_steps_per_s: float
    mujoco_env_steps_per_s: float
    mujoco_rollout_steps_per_s: float
    mujoco_rollout_states_only_steps_per_s: float
    rollout_compile_s: float
    config: BenchSimConfig
    machine: dict
    #: every MuJoCo sensor computed (the former headline rollout)
    mujoco_rollout_all_sensors_steps_per_s: float = float("nan")
    #: ``mj_step`` on the bare rigid model, one thread: the floor
    mj_step_floor_steps_per_s: float = float("nan")

    @property
    def ratios(self) -> dict[str, float]:
        ref = self.gymnasium_env_steps_per_s
        return {k: getattr(self, k) / ref for k in FIGURES}

    @property
    def ratios_to_floor(self) -> dict[str, float]:
        """The rollouts (and Gymnasium) against ``mj_step`` on the bare rigid model."""
        f = self.mj_step_floor_steps_per_s
        keys = ("mujoco_rollout_steps_per_s", "mujoco_rollout_all_sensors_steps_per_s", "gymnasium_env_steps_per_s")
        return {k: getattr(self, k) / f for k in keys}

    @property
    def goals_met(self) -> dict[str, bool]:
        return {k: self.ratios[k] >= g for k, g in GOALS.items()}

    def to_dict(self) -> dict:
        cfg = asdict(self.config)
        cfg["json"] = None if self.config.json is None else str(self.config.json)
        doc = {"format": FORMAT}
        doc.update({k: float(getattr(self, k)) for k in FIGURES})
        doc["us_per_step"] = {k: 1e6 / getattr(self, k) for k in FIGURES}
        doc["ratios_to_gymnasium"] = self.ratios
        doc["goals"] = {k: {"ratio_at_least": g, "met": self.goals_met[k]} for k, g in GOALS.items()}
        doc["mujoco_rollout_states_only_steps_per_s"] = float(self.mujoco_rollout_states_only_steps_per_s)
        doc["mujoco_rollout_states_only_ratio"] = self.mujoco_rollout_states_only_steps_per_s / \
            self.gymnasium_env_steps_per_s
        doc["mujoco_rollout_all_sensors_steps_per_s"] = float(self.mujoco_rollout_all_sensors_steps_per_s)
        doc["mujoco_rollout_all_sensors_ratio"] = self.mujoco_rollout_all_sensors_steps_per_s / \
            self.gymnasium_env_steps_per_s
        doc["mj_step_floor_steps_per_s"] = float(self.mj_step_floor_steps_per_s)
        doc["ratios_to_floor"] = self.ratios_to_floor
        doc["rollout_compile_s"] = float(self.rollout_compile_s)
        doc["config"] = cfg
        doc["machine"] = dict(self.machine)
        return doc

    def table(self) -> str:
        rows = [("figure", "steps/s", "us/step", "x gymnasium", "goal")]
        for k in FIGURES:
            v = getattr(self, k)
            goal = f">= {GOALS[k]:g}x {'met' if self.goals_met[k] else 'NOT met'}" if k in GOALS else ""
            rows.append((k, f"{v:,.0f}", f"{1e6 / v:.3f}", f"{self.ratios[k]:.2f}", goal))
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
                 for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        v = self.mujoco_rollout_all_sensors_steps_per_s
        lines.append(f"(rollouts with every MuJoCo sensor: {v:,.0f} steps/s, {1e6 / v:.3f} us/step, "
                     f"{v / self.gymnasium_env_steps_per_s:.2f} x gymnasium)")
        f = self.mj_step_floor_steps_per_s
        r = self.ratios_to_floor
        lines.append(f"(floor: mj_step on the bare rigid model, 1 thread: {f:,.0f} steps/s, {1e6 / f:.3f} us/step; "
                     f"rollouts {r['mujoco_rollout_steps_per_s']:.2f} x floor, with every sensor "
                     f"{r['mujoco_rollout_all_sensors_steps_per_s']:.2f} x floor)")
        c = self.config
        lines.append(f"({self.machine.get('cpu_count')} CPUs; rollouts: {c.rollout_states} states x "
                     f"{c.rollout_physics_steps} physics steps, {c.nthread} threads, all effects on, x and theta read; "
                     f"analytic: {c.analytic_envs} envs x {c.analytic_steps} steps; best of {c.repeats})")
        return "\n".join(lines)


def _best(fn: Callable[[], int], repeats: int) -> float:
    """Best steps/s of ``repeats`` runs of ``fn`` (which returns the steps it took)."""
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        dt = time.perf_counter() - t0
        best = max(best, n / max(dt, 1e-12))
    return best


def _env_loop(env, actions: np.ndarray, seed: int) -> Callable[[], int]:
    def run() -> int:
        env.reset(seed=seed)
        step = env.step
        for a in actions:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                env.reset()
        return len(actions)

    return run


def bench_gymnasium(config: BenchSimConfig) -> float:
    import gymnasium as gym

    rng = np.random.default_rng(config.seed)
    env = gym.make("CartPole-v1")
    actions = [int(a) for a in rng.integers(0, 2, config.gym_steps)]
    run = _env_loop(env, actions, config.seed)
    _env_loop(env, actions[: min(1000, len(actions))], config.seed)()
    out = _best(run, config.repeats)
    env.close()
    return out


def bench_analytic(config: BenchSimConfig) -> float:
    from s2r_sysid.sim.gym_baseline import GymnasiumModel

    rng = np.random.default_rng(config.seed)
    model = GymnasiumModel()
    b, t = config.analytic_envs, config.analytic_steps
    x0 = rng.uniform(-0.05, 0.05, size=(4, b))
    u = np.ascontiguousarray(2.0 * rng.integers(0, 2, size=(t, b)) - 1.0)

    def run() -> int:
        s = tuple(x0[i].copy() for i in range(4))
        step = model.step_components
        for k in range(t):
            s = step(*s, u[k])
        return b * t

    return _best(run, config.repeats)


def bench_mujoco_env(config: BenchSimConfig) -> float:
    import gymnasium as gym

    from s2r_sysid.sim.env import ENV_ID, register_envs

    register_envs()
    rng = np.random.default_rng(config.seed)
    env = gym.make(ENV_ID)
    actions = [int(a) for a in rng.integers(0, 2, config.mujoco_env_steps)]
    _env_loop(env, actions[: min(200, len(actions))], config.seed)()
    out = _best(_env_loop(env, actions, config.seed), config.repeats)
    env.close()
    return out


def bench_rollout(config: BenchSimConfig, *, sensordata: bool = False) -> tuple[float, float]:
    """(physics steps/s, model compile time s) of batched rollouts, all effects on;
    ``sensordata``: MuJoCo's sensors computed too (default: x and theta only)."""
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.sim.rollout import compile_models, rollout_batch

    cat = builtin_catalogue()
    rng = np.random.default_rng(config.seed)
    base = cat.nominal().replace(gyro_bias=0.02)
    b = config.rollout_states
    # a handful of distinct parameter sets (as a randomised batch has), all effects on
    n_sets = min(b, 8)
    sets = [base.replace(mass_cart=base["mass_cart"] * (1 + 0.05 * i), latency=0.02 + 0.002 * i)
            for i in range(n_sets)]
    t0 = time.perf_counter()
    mb = compile_models([sets[i % n_sets] for i in range(b)], effects="all", catalogue=cat, sensordata=sensordata)
    compile_s = time.perf_counter() - t0
    period = 0.02
    n_sub = int(round(period / mb.timestep))
    t_len = max(1, config.rollout_physics_steps // n_sub)
    x0 = rng.uniform(-0.05, 0.05, size=(b, 4))
    u = rng.uniform(-1, 1, size=(b, t_len))

    def run() -> int:
        rollout_batch(mb, x0=x0, controls=u, control_period=period, nthread=config.nthread, seed=config.seed)
        return b * t_len * n_sub

    return _best(run, config.repeats), compile_s


def bench_floor(config: BenchSimConfig) -> float:
    """Steps/s of ``mj_step`` (``nstep`` in C, one thread) on the bare rigid model: no
    effect, no sensor, no contact; as many steps as one rollout run."""
    import mujoco

    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.sim import mujoco_model as mjm

    m = mjm.build_model(builtin_catalogue().nominal().with_effects(()))
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR) | int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    d = mujoco.MjData(m)
    d.ctrl[:] = 0.3
    n = max(1000, config.rollout_states * config.rollout_physics_steps // max(1, config.nthread))

    def run() -> int:
        mujoco.mj_resetData(m, d)
        d.qpos[:] = 0.0
        mujoco.mj_step(m, d, nstep=n)
        return n

    mujoco.mj_step(m, d, nstep=min(n, 1000))
    return _best(run, config.repeats)


def machine_info() -> dict:
    import gymnasium
    import mujoco

    return {"cpu_count": os.cpu_count(), "machine": platform.machine(), "processor": platform.processor(),
            "python": platform.python_version(), "numpy": np.__version__, "mujoco": mujoco.__version__,
            "gymnasium": gymnasium.__version__}


def run_bench_sim(config: BenchSimConfig) -> BenchSimResult:
    """Measure the four figures; write them as JSON to ``config.json`` if given."""
    if config.json is not None:
        from s2r_sysid.outputs import check_output_file

        check_output_file(config.json, option="--json")
    gym_sps = bench_gymnasium(config)
    analytic_sps = bench_analytic(config)
    env_sps = bench_mujoco_env(config)
    rollout_sps, compile_s = bench_rollout(config, sensordata=False)
    sensors_sps, _ = bench_rollout(config, sensordata=True)
    floor_sps = bench_floor(config)
    result = BenchSimResult(gymnasium_env_steps_per_s=gym_sps, analytic_vec_steps_per_s=analytic_sps,
                            mujoco_env_steps_per_s=env_sps, mujoco_rollout_steps_per_s=rollout_sps,
                            mujoco_rollout_states_only_steps_per_s=rollout_sps, rollout_compile_s=compile_s,
                            config=config, machine=machine_info(),
                            mujoco_rollout_all_sensors_steps_per_s=sensors_sps, mj_step_floor_steps_per_s=floor_sps)
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, result.to_dict())
    return result
