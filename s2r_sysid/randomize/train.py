"""``s2r-sysid train``: stable-baselines3 DQN on the (identified) MuJoCo cart-pole.

The policy sees the rig's view (``RigObservationEnv``: estimator observations from
measured x and theta) and sends one of ``actions`` command levels. Outputs in ``out``:
``policy.zip`` (the SB3 model), ``policy.json`` (``s2r-policy/1``), ``train.config.json``,
``randomize.json`` (with ``--randomize``: the distribution used), ``curve.csv`` and
``curve.png`` (episode length over training steps), ``checkpoints/`` (``--resume``).

Models:

* ``--params identified.json``: the identified values and effects, its track length;
* ``--model nominal``: ``models/cartpole.xml`` as shipped;
* ``--model gymnasium``: CartPole-v1's constants (1.0 kg cart, 0.1 kg pole of 1.0 m,
  10 N, no effects, a 2.4 m half track), what the reference study trained on.

Presets (``--preset``): ``study`` is the reference study's DQN (learning rate 1e-4,
gamma 0.5, epsilon 0.9 -> 0.05); ``tuned`` (default) rl-baselines3-zoo's CartPole DQN
(learning rate 2.3e-3, gamma 0.99, 256x256 network, train every 256 steps with 128
gradient steps), which solves it reliably.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from s2r_sysid.errors import S2RError

#: DQN hyperparameters per preset (stable-baselines3 keyword names).
PRESETS: Mapping[str, Mapping] = MappingProxyType({
    "study": MappingProxyType(dict(learning_rate=1e-4, gamma=0.5, exploration_initial_eps=0.9,
                                   exploration_final_eps=0.05, exploration_fraction=0.5, batch_size=64,
                                   buffer_size=100_000, learning_starts=1000, target_update_interval=500,
                                   train_freq=4, gradient_steps=1, net_arch=(64, 64))),
    "tuned": MappingProxyType(dict(learning_rate=2.3e-3, gamma=0.99, exploration_initial_eps=1.0,
                                   exploration_final_eps=0.04, exploration_fraction=0.16, batch_size=64,
                                   buffer_size=100_000, learning_starts=1000, target_update_interval=10,
                                   train_freq=256, gradient_steps=128, net_arch=(256, 256))),
})
MODELS = ("identified", "nominal", "gymnasium")
#: What ``train`` writes into ``--out`` (besides ``checkpoints/``).
TRAIN_FILES = ("policy.zip", "policy.json", "train.config.json", "train.result.json", "randomize.json", "curve.csv",
               "curve.png")
GYMNASIUM_TRACK_HALF_LENGTH = 2.4
#: What a process that trains imports: a fork server imports them once for all the workers it
#: forks (``processes.ProcessPool(preload=...)``). ``torch._dynamo``: torch imports it at the
#: first optimiser a process builds (about 3 s of CPU, as much as ``torch`` itself), so
#: without it every worker paid for it again.
TRAINING_MODULES = ("torch", "torch._dynamo", "stable_baselines3", "s2r_sysid.randomize.train")


@dataclass(frozen=True)
class TrainConfig:
    """The resolved options of one ``train`` run."""

    out: Path
    params: Path | None = None
    model: str | None = None
    randomize: bool = False
    #: Training steps; ``None``: the budget ``budget_s`` in simulated seconds at the frame
    #: period (``resolve_timesteps``).
    timesteps: int | None = None
    #: Training budget in simulated seconds (steps = budget / frame period); ``None``: the
    #: default ``DEFAULT_BUDGET_S``, within ``DEFAULT_TIMESTEPS_RANGE`` steps.
    budget_s: float | None = None
    envs: int = 1
    seed: int = 0
    preset: str = "tuned"
    dr: Path | None = None
    actions: int = 2
    #: Frame period, s; ``None``: the identified logs' (rig metadata ``control_period_s``, else
    #: their median frame interval), 0.02 s without logs.
    control_period: float | None = None
    history: int = 3
    predictor: str = "model"
    #: The state estimate the policy sees (``deploy.estimator.METHODS``): backward
    #: differences (``difference``, the default) or the Kalman filter on the model (``kalman``).
    estimator: str = "difference"
    #: The Kalman filter's measurement noise std ``(x m, theta rad)`` instead of the fit's
    #: residual scale (``identified.json`` ``noise``); see ``estimator_noise``.
    estimator_noise: tuple[float, float] | None = None
    episode_s: float = 10.0
    checkpoint_every: int = 25_000
    #: Every this many steps the greedy policy is scored on ``eval_episodes`` fixed-seed
    #: episodes of the training environment (randomised as in training); the best scoring
    #: one is the policy written (0: the last one).
    eval_every: int = 10_000
    eval_episodes: int = 10
    #: The evaluation gate: a policy passes when this share of the evaluation episodes lasts
    #: to the end; training stops at the first evaluation that passes (``stop_early``).
    target_survival: float = 0.95
    stop_early: bool = True
    #: ``--seeds N``: N policies, seeds ``seed`` .. ``seed + N - 1``, each in ``out/seed-S/``,
    #: trained on ``workers`` processes (``None``: one per core, at most N); the one that
    #: balances best on ``select_episodes`` held-out episodes (``SELECTION_SEED``) is copied
    #: to ``out`` (``train_seeds``).
    seeds: int = 1
    workers: int | None = None
    select_episodes: int = 20
    #: ``--seeds N --ray ADDRESS|local``: the seeds as Ray Tune trials (``processes.run_ray``)
    #: instead of the process pool.
    ray: str | None = None
    resume: bool = False
    progress: bool = True
    #: Conditions of the study sweeps, over the model's own: actuator dead time, s (0: none);
    #: Gaussian measurement noise std ``(x m, theta rad)`` of the training environment (with
    #: ``--randomize`` it replaces the randomisation file's ranges: every episode has this
    #: noise; without it the file's ranges are drawn); travel each way, m.
    latency: float | None = None
    #: The effects switched on instead of the model's (``all``, ``none`` or names), at the model's values.
    effects: str | tuple[str, ...] | None = None
    sensor_noise: tuple[float, float] | None = None
    track_half_length: float | None = None
    #: Overrides of the preset's DQN hyperparameters (``HYPERPARAMETERS`` names).
    hyperparameters: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self):
        if self.params is not None and self.model not in (None, "identified"):
            raise S2RError(f"--params and --model {self.model} exclude each other")
        if self.params is None and self.model in (None, "identified"):
            if self.model == "identified":
                raise S2RError("--model identified needs --params identified.json")
            object.__setattr__(self, "model", "nominal")
        if self.params is not None:
            object.__setattr__(self, "model", "identified")
        if self.model not in MODELS:
            raise S2RError(f"--model {self.model!r}; expected one of {', '.join(MODELS)}")
        if self.preset not in PRESETS:
            raise S2RError(f"--preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        if self.timesteps is not None and self.budget_s is not None:
            raise S2RError(f"--timesteps {self.timesteps!r} and --budget-s {self.budget_s!r} exclude each other: "
                           "give the budget in steps or in simulated seconds")
        if self.budget_s is not None and (isinstance(self.budget_s, bool) or not isinstance(self.budget_s, (int, float))
                                          or not (math.isfinite(self.budget_s) and 0 < self.budget_s <= 1e7)):
            raise S2RError(f"--budget-s {self.budget_s!r} must be a number of simulated seconds in (0, 1e7]")
        for name, v, lo, hi in (("--timesteps", 1 if self.timesteps is None else self.timesteps, 1, 100_000_000),
                                ("--envs", self.envs, 1, 64),
                                ("--seed", self.seed, 0, 2**32 - 1), ("--history", self.history, 0, 64),
                                ("--checkpoint-every", self.checkpoint_every, 1, 100_000_000),
                                ("--eval-every", self.eval_every, 0, 100_000_000),
                                ("--eval-episodes", self.eval_episodes, 1, 10_000),
                                ("--seeds", self.seeds, 1, 64), ("--select-episodes", self.select_episodes, 1, 10_000),
                                ("--workers", 1 if self.workers is None else self.workers, 1, 64)):
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise S2RError(f"{name} {v!r} must be an integer in [{lo}, {hi}]")
        if (isinstance(self.target_survival, bool) or not isinstance(self.target_survival, (int, float))
                or not (math.isfinite(self.target_survival) and 0 < self.target_survival <= 1)):
            raise S2RError(f"--target-survival {self.target_survival!r} must be a share in (0, 1]")
        if self.control_period is not None and not (
                math.isfinite(self.control_period) and 0.002 <= self.control_period <= 2.0):
            raise S2RError(f"--control-period {self.control_period!r} s must be in [0.002, 2] s")
        if not (math.isfinite(self.episode_s) and 0 < self.episode_s <= 600):
            raise S2RError(f"--episode-s {self.episode_s!r} must be in (0, 600] s")
        if self.ray is not None and self.seeds < 2:
            raise S2RError(f"--ray {self.ray}: Ray runs the seeds of --seeds N; give --seeds 2 or more")
        if self.seeds > 1 and self.resume:
            raise S2RError(f"--resume with --seeds {self.seeds}: resume each seed's run on its own "
                           "(--out DIR/seed-S --seed S --resume)")
        if self.dr is not None and not self.randomize:
            raise S2RError("--dr FILE needs --randomize")
        if self.latency is not None and not (math.isfinite(self.latency) and 0 <= self.latency <= 5.0):
            raise S2RError(f"--latency {self.latency!r} s must be in [0, 5] s")
        if self.track_half_length is not None and not (
                math.isfinite(self.track_half_length) and 0.05 <= self.track_half_length <= 10.0):
            raise S2RError(f"--track-half-length {self.track_half_length!r} m must be in [0.05, 10] m")
        if self.sensor_noise is not None:
            noise = tuple(self.sensor_noise)
            if len(noise) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 1
                                          for v in noise):
                raise S2RError(f"--sensor-noise {self.sensor_noise!r} must be two stds X,THETA in [0, 1] (m, rad)")
            object.__setattr__(self, "sensor_noise", tuple(float(v) for v in noise))
        from s2r_sysid.deploy.estimator import METHODS

        if self.estimator not in METHODS:
            raise S2RError(f"--estimator {self.estimator!r}; expected one of {', '.join(METHODS)}")
        if self.estimator_noise is not None:
            noise = tuple(self.estimator_noise)
            if len(noise) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                          and math.isfinite(v) and 0 <= v <= 1 for v in noise):
                raise S2RError(f"--estimator-noise {self.estimator_noise!r} must be two stds X,THETA in [0, 1] "
                               "(m, rad)")
            if self.estimator != "kalman":
                raise S2RError("--estimator-noise X,THETA needs --estimator kalman")
            object.__setattr__(self, "estimator_noise", tuple(float(v) for v in noise))
        if self.effects is not None:
            object.__setattr__(self, "effects", _names_catalogue(self.effects).resolve(self.effects, what="--effects"))
        object.__setattr__(self, "hyperparameters", MappingProxyType(check_hyperparameters(self.hyperparameters)))
        from s2r_sysid.randomize.envs import action_levels

        action_levels(self.actions)  # a one-line error for a bad --actions, before any work


#: The DQN hyperparameters ``hyperparameters`` may override, with their allowed ranges.
HYPERPARAMETERS: Mapping[str, tuple[float, float]] = MappingProxyType({
    "learning_rate": (1e-8, 1.0), "gamma": (0.0, 1.0), "exploration_initial_eps": (0.0, 1.0),
    "exploration_final_eps": (0.0, 1.0), "exploration_fraction": (0.0, 1.0)})


def check_hyperparameters(overrides: Mapping) -> dict[str, float]:
    """``overrides`` checked against ``HYPERPARAMETERS`` (one-line errors naming the value)."""
    out = {}
    for k, v in dict(overrides).items():
        if k not in HYPERPARAMETERS:
            raise S2RError(f"--hp {k}: unknown hyperparameter; known: {', '.join(HYPERPARAMETERS)}")
        lo, hi = HYPERPARAMETERS[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
            raise S2RError(f"--hp {k}={v!r} must be a number in [{lo:g}, {hi:g}]")
        out[k] = float(v)
    return out


def _names_catalogue(spec):
    """The catalogue that resolves the effect names ``spec``: the built-in one when ``spec``
    is a list of built-in names (the same names in the same order as the default
    catalogue's, which appends the plug-ins after them), without the default catalogue's
    entry-point scan (about 13 ms: every ``dataclasses.replace`` of a config resolves its
    effects again); else the default catalogue, plug-ins included."""
    from s2r_sysid.effects import builtin_catalogue, default_catalogue

    builtin = builtin_catalogue()
    if not isinstance(spec, str) and all(isinstance(n, str) and n in builtin.names for n in spec):
        return builtin
    return default_catalogue()


def resolve_model(config: TrainConfig) -> dict:
    """``{"name", "source", "params", "effects", "track_half_length", "fit"}`` of the config
    (with its ``effects``, ``latency`` and ``track_half_length`` overrides applied)."""
    from s2r_sysid.effects import default_catalogue

    cat = default_catalogue()
    model = _base_model(config, cat)
    params = dict(model["params"])
    effects = list(model["effects"] if config.effects is None else config.effects)
    if config.latency is not None:
        params["latency"] = float(config.latency)
        effects = [e for e in effects if e != "latency"] + (["latency"] if config.latency > 0 else [])
    effects = [n for n in cat.names if n in effects]
    track = config.track_half_length if config.track_half_length is not None else model["track_half_length"]
    return dict(model, params=params, effects=effects, track_half_length=track)


def _base_model(config: TrainConfig, cat) -> dict:
    from s2r_sysid.identify.model import GYMNASIUM_VALUES, nominal_model

    if config.model == "identified":
        from s2r_sysid.identify.result import FitStatus, read_fit

        fit = read_fit(config.params, catalogue=cat)  # also refuses an effect the catalogue does not know
        if fit.status is FitStatus.FAILED:
            raise S2RError(f"{config.params}: field 'status' is 'failed'; train on a fit that converged")
        pset = fit.parameter_set(cat)
        return {"name": "identified", "source": str(config.params), "params": pset.to_dict(),
                "effects": list(fit.effects), "track_half_length": fit.track_half_length, "fit": fit}
    if config.model == "gymnasium":
        p = cat.params(dict(GYMNASIUM_VALUES)).with_effects(())
        return {"name": "gymnasium", "source": "CartPole-v1 constants", "params": p.to_dict(), "effects": [],
                "track_half_length": GYMNASIUM_TRACK_HALF_LENGTH, "fit": None}
    spec = nominal_model(catalogue=cat)
    return {"name": "nominal", "source": "models/cartpole.xml", "params": dict(spec.values),
            "effects": list(spec.effects), "track_half_length": None, "fit": None}


DEFAULT_CONTROL_PERIOD = 0.02
#: The default training budget, simulated seconds: 200 000 steps at 20 ms frames.
DEFAULT_BUDGET_S = 4000.0
#: The default budget's steps stay in this range: at least what DQN needs to learn at all
#: (slow frames), at most what trains in about 10 min on one core (fast frames).
DEFAULT_TIMESTEPS_RANGE = (50_000, 300_000)


def resolve_timesteps(config: TrainConfig, period: float) -> tuple[int, str]:
    """``(training steps, where they came from)``: ``--timesteps``; else ``--budget-s`` at
    ``period``; else ``DEFAULT_BUDGET_S`` at ``period``, within ``DEFAULT_TIMESTEPS_RANGE``."""
    if config.timesteps is not None:
        return int(config.timesteps), "--timesteps"
    if config.budget_s is not None:
        return max(1, int(round(config.budget_s / period))), f"--budget-s {config.budget_s:g} s at {period:g} s frames"
    lo, hi = DEFAULT_TIMESTEPS_RANGE
    steps = min(hi, max(lo, int(round(DEFAULT_BUDGET_S / period))))
    return steps, f"default {DEFAULT_BUDGET_S:g} s at {period:g} s frames, within {lo}-{hi} steps"


def logs_control_period(paths) -> float | None:
    """The frame period of the logs a fit was made from (``None`` if they are not at hand)."""
    from s2r_sysid.logio.reader import read_logs

    paths = [Path(p) for p in paths]
    if not paths or not all(p.is_file() for p in paths):
        return None
    try:
        logs = read_logs(paths)
    except S2RError:
        return None
    for log in logs:
        v = log.rig.get("control_period_s")
        try:
            if v is not None and 0.002 <= float(v) <= 2.0:
                return float(v)
        except ValueError:
            pass
    dts = np.concatenate([np.diff(e.t_meas) for log in logs for e in log.episodes if e.t_meas.size > 1] or [[]])
    return float(np.median(dts)) if dts.size else None


def control_period_and_source(config: TrainConfig, model: dict) -> tuple[float, str]:
    """``(period s, where it came from)``: ``--control-period``, else the fit's logs' (their
    rig metadata ``control_period_s``, else their median frame interval), else 0.02 s."""
    if config.control_period is not None:
        return float(config.control_period), "--control-period"
    fit = model.get("fit")
    if fit is None:
        return DEFAULT_CONTROL_PERIOD, f"default {DEFAULT_CONTROL_PERIOD:g} s ({model['name']} model, no logs)"
    found = logs_control_period(fit.logs)
    if found is not None:
        return float(found), f"the logs of {config.params}"
    logs = ", ".join(str(p) for p in fit.logs[:3]) + (" ..." if len(fit.logs) > 3 else "")
    return DEFAULT_CONTROL_PERIOD, (f"default {DEFAULT_CONTROL_PERIOD:g} s: the logs of {config.params} "
                                    f"({logs or 'none listed'}) are not at hand; give --control-period")


def resolve_control_period(config: TrainConfig, model: dict) -> float:
    """The period to train at (``control_period_and_source``)."""
    return control_period_and_source(config, model)[0]


def make_sampler_for(config: TrainConfig, model: dict):
    """The randomisation sampler of ``config`` (``None`` without ``--randomize``): around the
    model's values (a fit's, with its std), overrides included."""
    from s2r_sysid.randomize.distribution import make_sampler, read_distribution, sampler_from_fit

    if not config.randomize:
        return None
    dist = read_distribution(config.dr)
    if config.sensor_noise is not None:  # the training environment's noise: every episode, not drawn
        import dataclasses

        nx, nt = config.sensor_noise
        dist = dataclasses.replace(dist, noise_x=(nx, nx), noise_theta=(nt, nt), noise_from_fit=None)
    if model["fit"] is not None:
        return sampler_from_fit(model["fit"], control_period=config.control_period, distribution=dist,
                                values=model["params"], effects=model["effects"])
    return make_sampler(model["params"], {}, effects=model["effects"], control_period=config.control_period,
                        distribution=dist)


def estimator_noise(config: TrainConfig, model: dict) -> tuple[float, float] | None:
    """The Kalman filter's measurement noise std ``(x m, theta rad)``: ``--estimator-noise``;
    else the fit's residual scale (``identified.json`` ``noise``); else, without one, the
    training environment's ``--sensor-noise``; else ``None`` (``estimator.DEFAULT_NOISE``)."""
    if config.estimator_noise is not None:
        return config.estimator_noise
    fit = model.get("fit")
    if fit is not None and fit.noise is not None:
        return fit.noise
    return config.sensor_noise


def estimator_for(config: TrainConfig, model: dict):
    from s2r_sysid.deploy.estimator import EstimatorConfig

    noise = estimator_noise(config, model) if config.estimator == "kalman" else None
    return EstimatorConfig(params=model["params"], effects=tuple(model["effects"]), history=config.history,
                           predictor=config.predictor, method=config.estimator, noise=noise)


def make_env(config: TrainConfig, model: dict, *, sampler=None):
    """One training environment (unseeded: SB3 seeds it)."""
    from s2r_sysid.randomize.envs import RigObservationEnv

    return RigObservationEnv(params=model["params"], effects=model["effects"],
                             estimator=estimator_for(config, model), control_period=config.control_period,
                             levels=config.actions, track_half_length=model["track_half_length"],
                             sensor_noise=config.sensor_noise or (0.0, 0.0), episode_s=config.episode_s,
                             sampler=sampler)


def _require_sb3():
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        raise S2RError("train needs stable-baselines3 and torch: pip install -c constraints.txt "
                       "'s2r-sysid[train]' (make setup installs them)") from None


class GreedyScore(NamedTuple):
    """One evaluation of the greedy policy: mean episode length (frames) and the share of
    episodes that lasted to their end (``survival``, in [0, 1])."""

    frames: float
    survival: float


def _as_score(value) -> GreedyScore:
    """A scorer's answer as a ``GreedyScore`` (a bare number: frames, survival unknown)."""
    if isinstance(value, GreedyScore):
        return value
    return GreedyScore(float(value), math.nan)


class _Progress:
    """SB3 callback: the progress bar (``s2r_sysid.progress``: steps, ETA, episodes, the
    running episode length and the last evaluation's survival), the learning curve rows,
    the evaluations (the best weights kept) and checkpoints."""

    def __init__(self, *, total: int, stream, every_s: float = 0.5, checkpoint_dir: Path, checkpoint_every: int,
                 curve: list, start: int, scorer=None, eval_every: int = 0, on_checkpoint=None,
                 stop_at: float | None = None):
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self

        class Callback(BaseCallback):
            def _on_step(self) -> bool:
                return outer.on_step(self)

        self.callback = Callback()
        self.total, self.stream, self.every_s = total, stream, every_s
        self.dir, self.every = checkpoint_dir, checkpoint_every
        self.curve, self.start = curve, start
        self.recent: list[float] = []
        self._next_ckpt = (start // checkpoint_every + 1) * checkpoint_every
        self.scorer, self.eval_every = scorer, eval_every
        self.on_checkpoint = on_checkpoint
        self._next_eval = (start // eval_every + 1) * eval_every if eval_every else None
        self.evals: list[tuple[int, float]] = []  # (step, mean frames)
        self.survivals: list[float] = []  # the survival of each evaluation (nan: not known)
        self.best: tuple[float, int, dict] | None = None  # (score, step, q-network state)
        self.best_survival = math.nan
        #: stop training at the first evaluation whose survival reaches this share (None: never)
        self.stop_at = stop_at
        self.stopped_at: int | None = None  # the step training stopped at, early
        self.bar = None

    def open_bar(self) -> None:
        from s2r_sysid.progress import Progress

        self.bar = Progress(total=self.total, desc="train", unit="step", stream=self.stream, initial=self.start)

    def close_bar(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def postfix(self) -> dict:
        post = {"episodes": len(self.curve)}
        if self.recent:
            post["length"] = f"{np.mean(self.recent):.0f}"
        if self.survivals and math.isfinite(self.survivals[-1]):
            post["eval survival"] = f"{self.survivals[-1] * 100:.0f}%"
        elif self.evals:
            post["eval length"] = f"{self.evals[-1][1]:.0f}"
        return post

    def evaluate(self, model) -> float:
        """Score the greedy policy now; keep its weights if it is the best so far: the
        higher survival, then the longer mean episode (ties: the later). Returns the mean
        episode length (frames)."""
        import copy

        n = int(model.num_timesteps)
        score = _as_score(self.scorer(model))
        self.evals.append((n, score.frames))
        self.survivals.append(score.survival)
        rank = _rank(score.survival, score.frames)
        if self.best is None or rank >= _rank(self.best_survival, self.best[0]):
            self.best = (score.frames, n, copy.deepcopy(model.q_net.state_dict()))
            self.best_survival = score.survival
        return score.frames

    def passes(self) -> bool:
        """The last evaluation reached ``stop_at``."""
        return (self.stop_at is not None and bool(self.survivals) and math.isfinite(self.survivals[-1])
                and self.survivals[-1] >= self.stop_at)

    def on_step(self, cb) -> bool:
        n = cb.model.num_timesteps
        for info in cb.locals.get("infos", ()):
            ep = info.get("episode")
            if ep is not None:
                self.curve.append((n, len(self.curve) + 1, int(ep["l"]), float(ep["r"])))
                self.recent = (self.recent + [float(ep["l"])])[-50:]
        stop = False
        if self._next_eval is not None and n >= self._next_eval:
            self.evaluate(cb.model)
            self._next_eval += self.eval_every
            if self.passes() and n < self.total:
                self.stopped_at, stop = int(n), True
        if n >= self._next_ckpt:
            self.dir.mkdir(parents=True, exist_ok=True)
            cb.model.save(str(self.dir / f"step-{n:09d}.zip"))
            cb.model.save_replay_buffer(str(self.dir / "replay_buffer.pkl"))
            write_curve(self.dir / "curve.csv", self.curve)
            if self.on_checkpoint is not None:
                self.on_checkpoint()
            self._next_ckpt += self.every
        if self.bar is not None:
            self.bar.goto(n, **self.postfix())
        return not stop


def _rank(survival: float, frames: float) -> tuple[float, float]:
    return (survival if math.isfinite(survival) else -1.0, frames)


def greedy_scorer(make_env, *, episodes: int, seed: int):
    """A function scoring a DQN's greedy policy: ``GreedyScore`` (the mean episode length,
    frames, and the share of episodes that lasted to their end) over ``episodes`` episodes
    of a fresh environment from ``make_env``, with fixed seeds (the same episodes at every
    evaluation)."""
    from s2r_sysid.deploy.runner import greedy_policy

    env = make_env()

    def score(model) -> GreedyScore:
        predict = greedy_policy(model)
        lengths, survived = [], 0
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            n, term, trunc = 0, False, False
            while not (term or trunc):
                obs, _, term, trunc, _ = env.step(predict(obs))
                n += 1
            lengths.append(n)
            survived += int(not term)
        model.q_net.train()  # back to training mode for SB3
        return GreedyScore(float(np.mean(lengths)), survived / episodes)

    return score


def write_curve(path: Path, rows) -> Path:
    from s2r_sysid.outputs import write_text

    lines = ["timestep,episode,length,reward"] + [f"{a},{b},{c},{d:g}" for a, b, c, d in rows]
    return write_text(path, "\n".join(lines) + "\n")


def read_curve(path: Path) -> list:
    with open(path, newline="") as f:
        return [(int(r["timestep"]), int(r["episode"]), int(r["length"]), float(r["reward"]))
                for r in csv.DictReader(f)]


def plot_curve(path: Path, rows, *, title: str) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 3.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if rows:
        steps = np.array([r[0] for r in rows])
        lengths = np.array([r[2] for r in rows], dtype=float)
        ax.plot(steps, lengths, ".", ms=2, alpha=0.4, label="episode")
        k = min(50, len(lengths))
        run = np.convolve(lengths, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], run, "-", label=f"mean of {k}")
        ax.legend(loc="upper left")
    ax.set_xlabel("training step")
    ax.set_ylabel("episode length, frames")
    ax.set_title(title)
    fig.tight_layout()
    from s2r_sysid.outputs import atomic_write

    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png")
    return path


def _latest_checkpoint(d: Path) -> Path | None:
    found = sorted(d.glob("step-*.zip")) if d.is_dir() else []
    return found[-1] if found else None


#: What ``--resume`` may change: where and how it shows progress, how often it saves, and
#: how far it trains (only further). Any other field must be the run's own.
RESUME_MAY_CHANGE = ("out", "resume", "progress", "checkpoint_every", "timesteps", "budget_s")
#: The resolved config of a run, saved beside its checkpoints (``--resume`` compares it).
CHECKPOINT_CONFIG = "train.config.json"


def _same_value(name: str, a, b) -> bool:
    from s2r_sysid.outputs import file_identity

    if a == b:
        return True
    if name in ("params", "dr") and a is not None and b is not None:  # one file under two names
        try:
            return file_identity(a) == file_identity(b)
        except OSError:
            return False
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
    return False


def check_resume(config: TrainConfig, out: Path, checkpoint: Path) -> None:
    """Before ``--resume`` trains on from ``checkpoint``: one line when ``--timesteps`` is
    not beyond the steps the run has trained (it would replace the policy with a shorter
    run's), or when an option differs from the run's own (``RESUME_MAY_CHANGE`` aside),
    naming the field and both values. The run's config is its ``train.config.json``
    (finished), else the one saved with its checkpoints; a run folder of an earlier version
    without either is checked by the checkpoint's spaces when it is loaded."""
    from s2r_sysid.jsonio import read_json, to_jsonable

    done = int(checkpoint.stem.split("-")[-1]) if checkpoint.stem.split("-")[-1].isdigit() else 0
    result = out / "train.result.json"
    if result.is_file():
        doc = read_json(result, what="training result")
        if isinstance(doc, dict) and isinstance(doc.get("timesteps"), int):
            done = max(done, int(doc["timesteps"]))
    if config.timesteps <= done:
        raise S2RError(f"--timesteps {config.timesteps}: the run in {out} has trained {done} steps already; "
                       f"--resume trains it further, so give --timesteps above {done} (or another --out)")
    for path in (out / "train.config.json", checkpoint.parent / CHECKPOINT_CONFIG):
        if path.is_file():
            doc = read_json(path, what="training config")
            old = doc.get("config") if isinstance(doc, dict) else None
            if not isinstance(old, dict):
                raise S2RError(f"{path}: field 'config' is missing; cannot check that --resume continues this run")
            new = to_jsonable(config)
            for name, value in new.items():
                if name in RESUME_MAY_CHANGE or name not in old:
                    continue
                if not _same_value(name, value, old[name]):
                    flag = {"hyperparameters": "--hp"}.get(
                        name, "--" + name.replace("_", "-"))
                    raise S2RError(f"--resume: {flag} is {value!r} but the run in {out} was trained with "
                                   f"{old[name]!r}; resume with the run's own options, or train anew in another "
                                   "--out")
            return


#: ``stream`` default of ``train``/``run_train``: ``sys.stderr`` as it is when called.
STDERR = "stderr"


def train(config: TrainConfig, *, stream=STDERR, plot: bool = True) -> dict:
    """Train one policy; returns a summary ``{"policy", "seconds", "timesteps", "episodes", ...}``.
    ``plot=False``: no ``curve.png`` (a study trial, whose folder is thrown away, plots
    nothing; about 0.35 s a run, 1.3 s in a fresh process that has not imported matplotlib)."""
    import dataclasses

    stream = sys.stderr if stream == STDERR else stream
    out = Path(config.out)
    model_info = resolve_model(config)  # the inputs' one-line errors come before torch's import
    period, period_source = control_period_and_source(config, model_info)
    steps, steps_source = resolve_timesteps(config, period)
    config = dataclasses.replace(config, control_period=period, timesteps=steps)
    if stream is not None and period_source != "--control-period":
        stream.write(f"train: {period:g} s frames ({period_source})\n")
    if stream is not None and steps_source != "--timesteps":
        stream.write(f"train: {steps} steps ({steps_source})\n")
    _require_sb3()
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.common.logger import Logger

    from s2r_sysid.deploy.runner import PolicySpec, check_model_matches
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import atomic_write, check_output_dir

    sampler = make_sampler_for(config, model_info)
    est = estimator_for(config, model_info)
    ckpt_dir = out / "checkpoints"
    resume_from = _latest_checkpoint(ckpt_dir) if config.resume else None
    if config.resume and resume_from is None:
        raise S2RError(f"--resume: no checkpoint in {ckpt_dir}")
    if resume_from is not None:
        check_resume(config, out, resume_from)
    if not config.resume and (out / "policy.zip").exists():
        raise S2RError(f"--out {out}: policy.zip exists there; choose another --out, or --resume that run")
    inputs = tuple(p for p in (config.params, config.dr) if p is not None)
    check_output_dir(out, option="--out", inputs=inputs, files=TRAIN_FILES)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    hp = dict(PRESETS[config.preset], **config.hyperparameters)
    net = hp.pop("net_arch")

    def factory(i):
        def make():
            return Monitor(make_env(config, model_info, sampler=sampler))
        return make

    venv = DummyVecEnv([factory(i) for i in range(config.envs)])
    venv.seed(config.seed)
    curve: list = []
    t0 = time.perf_counter()
    if resume_from is not None:
        try:
            model = DQN.load(str(resume_from), env=venv, device="cpu")
        except ValueError as exc:  # a run of an earlier version, without its config: the spaces differ
            raise S2RError(f"--resume {resume_from}: the checkpoint does not fit these options "
                           f"({' '.join(str(exc).split())}); resume with the run's own options") from None
        rb = ckpt_dir / "replay_buffer.pkl"
        if rb.is_file():
            model.load_replay_buffer(str(rb))
        if (ckpt_dir / "curve.csv").is_file():
            curve = read_curve(ckpt_dir / "curve.csv")
        start = int(model.num_timesteps)
    else:
        model = DQN("MlpPolicy", venv, seed=config.seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": list(net)}, **hp)
        start = 0
    # SB3's default logger makes an empty /tmp/SB3-<date> folder on every learn(); training logs
    # nothing through it (the progress bar and curve.csv are ours), so it gets a logger of no outputs.
    model.set_logger(Logger(folder=None, output_formats=[]))
    check_model_matches(PolicySpec(est, tuple(venv.envs[0].unwrapped.levels), config.control_period),
                        model.observation_space.shape, model.action_space.n, where="train")
    scorer = (greedy_scorer(lambda: make_env(config, model_info, sampler=sampler), episodes=config.eval_episodes,
                            seed=config.seed * 1000 + 500_000) if config.eval_every else None)
    prog = _Progress(total=config.timesteps, stream=stream if config.progress else None,
                     checkpoint_dir=ckpt_dir, checkpoint_every=config.checkpoint_every, curve=curve, start=start,
                     scorer=scorer, eval_every=config.eval_every,
                     on_checkpoint=lambda: write_config(ckpt_dir / CHECKPOINT_CONFIG, config, command="train"),
                     stop_at=config.target_survival if config.stop_early else None)
    remaining = max(0, config.timesteps - start)
    prog.open_bar()
    try:
        model.learn(total_timesteps=remaining, callback=prog.callback, reset_num_timesteps=resume_from is None)
    finally:
        prog.close_bar()
    selected = None
    gate = {"passed": None, "survival": None, "target_survival": config.target_survival, "stopped_early_at": None}
    if scorer is not None:
        if not prog.evals or prog.evals[-1][0] != model.num_timesteps:
            prog.evaluate(model)
        last, last_survival = prog.evals[-1][1], prog.survivals[-1]
        best_score, best_step, best_state = prog.best
        keep_best = best_step != int(model.num_timesteps)  # an earlier evaluation ranks above the last weights
        if keep_best:
            model.q_net.load_state_dict(best_state)
            model.q_net_target.load_state_dict(best_state)
        survival = prog.best_survival
        selected = {"step": best_step, "score_frames": best_score, "last_score_frames": last,
                    "survival": survival, "last_survival": last_survival,
                    "evaluations": [list(e) for e in prog.evals], "survivals": list(prog.survivals)}
        gate = dict(gate, passed=bool(survival >= config.target_survival), survival=survival,
                    stopped_early_at=prog.stopped_at)
        if stream is not None:
            stream.write(f"train: passed: {str(gate['passed']).lower()}: evaluation survival {survival * 100:.0f}% "
                         f"of {config.eval_episodes} held-out episodes (target {config.target_survival * 100:.0f}%) "
                         f"at step {best_step}" + (f"; stopped early at step {prog.stopped_at}"
                                                   if prog.stopped_at is not None else "") + "\n")
    seconds = time.perf_counter() - t0
    import stable_baselines3

    levels = venv.envs[0].unwrapped.levels
    training = {"preset": config.preset, "hyperparameters": dict(PRESETS[config.preset], **config.hyperparameters),
                "timesteps": int(model.num_timesteps), "envs": config.envs, "seed": config.seed,
                "episode_s": config.episode_s, "seconds": seconds, "episodes": len(curve),
                "selected": selected, **gate,
                "versions": _versions(stable_baselines3.__version__, torch.__version__)}
    mdl = {k: v for k, v in model_info.items() if k != "fit"}
    spec = PolicySpec(est, levels, config.control_period, mdl,
                      sampler.to_json() if sampler is not None else None, training)
    with atomic_write(out / "policy.zip", "wb") as f:
        model.save(f)
    spec.write(out / "policy.json")
    if sampler is not None:
        write_json(out / "randomize.json", sampler.distribution.to_json())
    write_curve(out / "curve.csv", curve)
    if plot:
        plot_curve(out / "curve.png", curve, title=f"DQN ({config.preset}) on {model_info['name']}"
                   + (" with randomisation" if sampler is not None else "") + f", seed {config.seed}")
    venv.close()
    last = [r[2] for r in curve[-50:]]
    return {"config": config, "control_period_source": period_source, "timesteps_source": steps_source,
            "policy": str(out / "policy.zip"),
            "seconds": seconds, "timesteps": int(model.num_timesteps),
            "episodes": len(curve), "mean_length_last_50": float(np.mean(last)) if last else math.nan, **gate}


def _versions(sb3: str, torch_version: str) -> dict:
    import gymnasium
    import mujoco

    from s2r_sysid import __version__

    return {"s2r_sysid": __version__, "stable_baselines3": sb3, "torch": torch_version,
            "gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__, "python": sys.version.split()[0],
            "numpy": np.__version__}


def default_train_dir() -> Path:
    """``runs/train-<UTC timestamp>/``."""
    from datetime import datetime, timezone

    return Path("runs") / f"train-{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}"


def resolved_config(config: TrainConfig, control_period_source: str) -> dict:
    """``train.config.json``'s ``config``: the resolved options, and where the frame period came from."""
    from s2r_sysid.jsonio import to_jsonable

    return dict(to_jsonable(config), control_period_source=control_period_source)


#: First episode seed of the held-out evaluation that picks the best of ``--seeds N``: beyond
#: every training seed (< 2**32 + 64) and every evaluation-gate seed (``seed * 1000 + 500000``).
SELECTION_SEED = 2**45
#: Files of the chosen seed's run copied to ``--out`` by ``--seeds N``.
CHOSEN_FILES = ("policy.zip", "policy.json", "randomize.json", "curve.csv", "curve.png")


def _config_kwargs(config: TrainConfig) -> dict:
    """``config``'s fields as plain values (a ``TrainConfig(**kw)`` rebuilds it; pickles)."""
    kw = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    kw["hyperparameters"] = dict(kw["hyperparameters"])
    return kw


def _train_seed_json(job: dict) -> dict:
    """``_train_seed`` with JSON values in and out (a Ray job: ``processes.run_ray``)."""
    from s2r_sysid.jsonio import to_jsonable

    return to_jsonable(_train_seed(job))


def seed_jobs(config: TrainConfig) -> list[dict]:
    """The jobs of ``--seeds N``: one ``train`` run per seed in ``out/seed-S/``, quiet, alone."""
    return [{"config": dict(_config_kwargs(config), out=Path(config.out) / f"seed-{s}", seed=s, seeds=1,
                            progress=False, ray=None)} for s in range(config.seed, config.seed + config.seeds)]


def _seed_config(job: dict) -> TrainConfig:
    """The ``TrainConfig`` of a seed's job (its paths as text in a Ray job's JSON)."""
    kw = dict(job["config"])
    for k in ("out", "params", "dr"):
        if kw.get(k) is not None:
            kw[k] = Path(kw[k])
    return TrainConfig(**kw)


def _train_seed(job: dict) -> dict:
    """One seed of ``--seeds N`` (a process-pool job): train it in its folder, then score its
    greedy policy on the held-out selection episodes."""
    from stable_baselines3 import DQN

    from s2r_sysid.jsonio import write_config, write_json

    config = _seed_config(job)
    summary = train(config, stream=None)
    resolved = resolved_config(summary["config"], summary["control_period_source"])
    write_config(Path(config.out) / "train.config.json", resolved, command="train")
    write_json(Path(config.out) / "train.result.json", {k: v for k, v in summary.items() if k != "config"})
    model_info = resolve_model(config)
    config = dataclasses.replace(config, control_period=summary["config"].control_period)
    sampler = make_sampler_for(config, model_info)
    scorer = greedy_scorer(lambda: make_env(config, model_info, sampler=sampler), episodes=config.select_episodes,
                           seed=SELECTION_SEED)
    model = DQN.load(str(Path(config.out) / "policy.zip"), device="cpu")
    held_out = scorer(model)
    return {"seed": config.seed, "out": str(config.out), "policy": summary["policy"],
            "seconds": summary["seconds"], "timesteps": summary["timesteps"], "episodes": summary["episodes"],
            "passed": summary["passed"], "survival": summary["survival"],
            "stopped_early_at": summary["stopped_early_at"],
            "held_out_survival": held_out.survival, "held_out_frames": held_out.frames,
            "summary": {k: v for k, v in summary.items() if k != "config"},
            "resolved": resolved}


def train_seeds(config: TrainConfig, *, stream=STDERR) -> dict:
    """``train --seeds N``: each seed trained in ``out/seed-S/`` (a process pool of
    ``workers``), scored on the same ``select_episodes`` held-out episodes (randomised as in
    training, seeds from ``SELECTION_SEED``: none of the runs trained or was gated on them);
    the best (held-out survival, then mean episode length; ties: the lower seed) is copied
    to ``out`` (``CHOSEN_FILES``). Returns the summary with every seed's figures."""
    import shutil

    from s2r_sysid.jsonio import read_json, write_json
    from s2r_sysid.outputs import check_output_dir
    from s2r_sysid.jsonio import to_jsonable
    from s2r_sysid.processes import ProcessPool, check_ray_address, default_workers, run_ray
    from s2r_sysid.progress import Progress

    stream = sys.stderr if stream == STDERR else stream
    out = Path(config.out)
    model_info = resolve_model(config)  # the inputs' one-line errors before any work
    make_sampler_for(dataclasses.replace(config, control_period=resolve_control_period(config, model_info)),
                     model_info)
    if (out / "policy.zip").exists():
        raise S2RError(f"--out {out}: policy.zip exists there; choose another --out")
    inputs = tuple(p for p in (config.params, config.dr) if p is not None)
    check_output_dir(out, option="--out", inputs=inputs, files=TRAIN_FILES)
    seeds = [config.seed + i for i in range(config.seeds)]
    for s in seeds:
        if (out / f"seed-{s}" / "policy.zip").exists():
            raise S2RError(f"--out {out}: seed-{s}/policy.zip exists there; choose another --out")
    if config.ray is not None:
        check_ray_address(config.ray)  # before anything is written
    _require_sb3()
    workers = min(config.seeds, config.workers if config.workers is not None else default_workers())
    jobs = seed_jobs(config)
    results: dict[int, dict] = {}
    t0 = time.perf_counter()
    if stream is not None:
        where = (f"Ray ({config.ray})" if config.ray is not None else
                 "this process" if workers == 1 else f"a pool of {workers} processes")
        stream.write(f"train: {config.seeds} seeds ({seeds[0]}-{seeds[-1]}) on {where}\n")
    with Progress(total=len(jobs), desc="train", unit="seed", stream=stream, enabled=config.progress) as bar:
        def finished(r: dict) -> None:
            results[r["seed"]] = r
            gate = "not evaluated" if r["passed"] is None else (
                f"passed: {str(r['passed']).lower()} ({r['survival'] * 100:.0f}%)")
            bar.write(f"train: seed {r['seed']}: {r['timesteps']} steps in {r['seconds']:.0f} s, gate {gate}, "
                      f"held-out survival {r['held_out_survival'] * 100:.0f}% of {config.select_episodes}")
            bar.update(1, survival=f"{r['held_out_survival'] * 100:.0f}%")

        if config.ray is not None:
            run_ray("s2r_sysid.randomize.train:_train_seed_json", to_jsonable(jobs), address=config.ray,
                    workers=workers, finished=finished, name="s2r-train-seeds",
                    describe=lambda job: f"seed {job['config']['seed']}")
        elif workers == 1:
            for job in jobs:
                finished(_train_seed(job))
        else:
            # a fork server, not fork: training imports torch, which must not inherit a forked
            # parent's threads; the server (no threads) imports it once for all the workers
            with ProcessPool(workers, context="forkserver",
                             preload=TRAINING_MODULES) as pool:
                for _, r in pool.imap_unordered(_train_seed, jobs):
                    finished(r)
    per_seed = [results[s] for s in seeds]
    best = max(per_seed, key=lambda r: (r["held_out_survival"], r["held_out_frames"], -r["seed"]))
    chosen = Path(best["out"])
    for name in CHOSEN_FILES:
        if name != "policy.json" and (chosen / name).is_file():
            shutil.copyfile(chosen / name, out / name)
    selection = {"chosen_seed": best["seed"], "episodes": config.select_episodes, "episode_seed": SELECTION_SEED,
                 "seeds": [{k: r[k] for k in ("seed", "out", "passed", "survival", "held_out_survival",
                                              "held_out_frames", "timesteps", "seconds")} for r in per_seed]}
    side = read_json(chosen / "policy.json", what="policy sidecar")
    side["training"] = dict(side.get("training") or {}, selection=selection)
    write_json(out / "policy.json", side)
    summary = dict(best["summary"], policy=str(out / "policy.zip"), seconds=time.perf_counter() - t0,
                   chosen_seed=best["seed"], held_out_survival=best["held_out_survival"], selection=selection,
                   workers=workers)
    return {"config": config, "resolved": dict(best["resolved"], seeds=config.seeds, seed=config.seed,
                                               out=str(out), workers=workers),
            "summary": summary, "seeds": per_seed}


def run_train(config: TrainConfig, *, stream=STDERR) -> dict:
    """``s2r-sysid train``: checks, trains, writes the outputs and ``train.config.json``
    (``--seeds N``: ``train_seeds``)."""
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import no_leftovers

    if config.seeds > 1:
        with no_leftovers(config.out):
            done = train_seeds(config, stream=stream)
        summary = done["summary"]
        write_config(Path(config.out) / "train.config.json", done["resolved"], command="train")
        write_json(Path(config.out) / "train.result.json", summary)
        print(f"{'seed':>6} {'steps':>8} {'train s':>8} {'gate':>14} {'held-out survival':>18}")
        for r in done["seeds"]:
            gate = "-" if r["passed"] is None else f"{str(r['passed']).lower()} {r['survival'] * 100:.0f}%"
            mark = "  <- chosen" if r["seed"] == summary["chosen_seed"] else ""
            print(f"{r['seed']:>6} {r['timesteps']:>8} {r['seconds']:>8.0f} {gate:>14} "
                  f"{r['held_out_survival'] * 100:>17.0f}%{mark}")
        print(f"policy: {summary['policy']} (seed {summary['chosen_seed']} of {config.seeds} seeds, held-out survival "
              f"{summary['held_out_survival'] * 100:.0f}% of {config.select_episodes}; {summary['seconds']:.0f} s)")
        return summary

    with no_leftovers(config.out):  # a refused or failed run leaves no empty --out behind
        summary = dict(train(config, stream=stream))
    resolved = resolved_config(summary.pop("config"), summary["control_period_source"])
    write_config(Path(config.out) / "train.config.json", resolved, command="train")
    write_json(Path(config.out) / "train.result.json", summary)
    gate = "" if summary["passed"] is None else (
        f"; passed: {str(summary['passed']).lower()}, evaluation survival {summary['survival'] * 100:.0f}%")
    print(f"policy: {summary['policy']} ({summary['timesteps']} steps, {summary['episodes']} episodes, "
          f"{summary['seconds']:.0f} s; mean episode length of the last 50: {summary['mean_length_last_50']:.0f}"
          f"{gate})")
    return summary
