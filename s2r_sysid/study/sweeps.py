"""``s2r-sysid study hyper|delay|noise|track|final``: the reference study's sweeps, one command each.

The study trained DQN on Gymnasium's CartPole and changed one thing at a time. Every
setting here is a ``train`` run (``TrainConfig``) on ``--model gymnasium`` (CartPole-v1's
constants: 1.0 kg cart, 0.1 kg pole of 1.0 m, 10 N, 20 ms frames, 10 s = 500-frame
episodes), seen through the rig's estimator from measured x and theta, and scored on
``episodes`` fresh 10 s episodes of the same model without exploration:

=======  ===================================================================================
sweep    settings (the rest as the base)
=======  ===================================================================================
hyper    learning rate 1e-1 ... 1e-5; gamma 0.05, 0.5, 0.99; epsilon start/end (1.0, 0.05),
         (0.9, 0.05), (0.5, 0.01); around the ``study`` preset (lr 1e-4, gamma 0.5,
         epsilon 0.9 -> 0.05)
delay    0-6 steps of delay (the command acts k frames late: the same loop delay as an
         observation k frames old), with each observation of ``OBSERVATIONS``: the study's
         plain one (the estimated state), the same with the last 3 commands, and
         ``train``'s model-based predictor (``--predictor model``)
noise    Gaussian noise std 0, 0.01, 0.02, 0.05 on both measurements (m and rad)
track    track half-length 2.4, 1.2, 0.6, 0.3 m
final    the study's final policy: 1 step of delay, 0.05 noise, a 0.6 m track; with each
         observation
=======  ===================================================================================

The base: 2 command levels (bang-bang), the study's plain observation (the state estimated
from measured x and theta: differenced velocities, no command history, no prediction), the
``tuned`` preset (``--preset``; ``hyper`` sweeps around ``study``).
Outputs in ``--out``: ``study.json`` (``s2r-study/1``), ``<sweep>.png`` (steps balanced per
training episode over training steps, mean and 95% confidence band over seeds; the delay
sweep also ``delay-survival.png``, the headline), ``trials.jsonl`` (each trial as it
finishes) and ``study.config.json``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from s2r_sysid.errors import S2RError

STUDIES = ("frontier", "hyper", "delay", "noise", "track", "final")
FORMAT = "s2r-study/1"
STUDY_FILES = ("study.json", "trials.jsonl", "study.config.json", "frontier.json", "frontier.png",
               "delay-survival.png") + tuple(f"{s}.png" for s in STUDIES)
#: Training-step bins of the learning-curve plots.
CURVE_BINS = 20


class Setting(NamedTuple):
    """One point of a sweep: its plot panel, label, coordinates and ``TrainConfig`` values."""

    panel: str
    label: str
    coords: Mapping
    train: Mapping


#: The options' defaults, and ``--quick``'s: a tiny sweep (each only where the option is not given).
DEFAULTS = MappingProxyType(dict(seeds=3, timesteps=50_000, episodes=20, episode_s=10.0,
                                 periods=(0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5)))
#: ``--episodes`` default per study where it is not ``DEFAULTS``'.
DEFAULT_EPISODES = MappingProxyType({"frontier": 10})
QUICK = MappingProxyType(dict(seeds=1, timesteps=1000, episodes=2, episode_s=2.0, periods=(0.02, 0.4)))


@dataclass(frozen=True)
class StudyConfig:
    """The resolved options of one ``study`` run."""

    study: str
    out: Path
    #: ``None``: the default (``DEFAULTS``), or ``--quick``'s (``QUICK``); a value given wins over both.
    seeds: int | None = None
    seed: int = 0
    timesteps: int | None = None
    episodes: int | None = None
    episode_s: float | None = None
    preset: str | None = None
    workers: int = 2
    ray: str | None = None
    quick: bool = False
    json: Path | None = None
    #: ``trials.jsonl`` of an earlier run: identical trials are taken from it, not run again.
    reuse: Path | None = None
    #: A progress bar on a terminal (``--no-progress``: none).
    progress: bool = True
    #: frontier only: the truth (``identified.json``; default the nominal MJCF), frame
    #: periods (s), theta noise levels (rad), command levels, track half-length (m).
    params: Path | None = None
    periods: tuple[float, ...] | None = None
    theta_noise: tuple[float, ...] = (0.002, 0.02)
    actions: int | None = None
    track_half_length: float | None = None

    def __post_init__(self):
        from s2r_sysid.randomize.train import PRESETS
        from s2r_sysid.study.trials import check_workers

        if self.study not in STUDIES:
            raise S2RError(f"study {self.study!r}: unknown; known: {', '.join(STUDIES)}")
        presets = dict(DEFAULTS, episodes=DEFAULT_EPISODES.get(self.study, DEFAULTS["episodes"]))
        if self.quick:
            presets.update(QUICK)
        for name, value in presets.items():  # explicit options win over the (quick) presets
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        object.__setattr__(self, "periods", tuple(self.periods))
        for name, v, lo, hi in (("--seeds", self.seeds, 1, 1000), ("--seed", self.seed, 0, 2**31),
                                ("--timesteps", self.timesteps, 1, 100_000_000),
                                ("--episodes", self.episodes, 1, 100_000)):
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise S2RError(f"{name} {v!r} must be an integer in [{lo}, {hi}]")
        check_workers(self.workers)
        if self.ray is not None:
            import importlib.util

            if not self.ray.strip():
                raise S2RError("--ray '': give a Ray cluster address, or local")
            if importlib.util.find_spec("ray") is None:  # before any work, not after it
                raise S2RError("--ray needs Ray Tune: pip install 's2r-sysid[ray]'")
        if not (math.isfinite(self.episode_s) and 0 < self.episode_s <= 600):
            raise S2RError(f"--episode-s {self.episode_s!r} must be in (0, 600] s")
        if self.preset is not None and self.preset not in PRESETS:
            raise S2RError(f"--preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        if self.study != "frontier":
            for name, v in (("--params", self.params), ("--actions", self.actions),
                            ("--track-half-length", self.track_half_length)):
                if v is not None:
                    raise S2RError(f"{name} is an option of study frontier, not of study {self.study}")
        for p in self.periods:
            if not (math.isfinite(p) and 0.002 <= p <= 2.0):
                raise S2RError(f"--periods {p!r} s must be in [0.002, 2] s")
        for v in self.theta_noise:
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise S2RError(f"--theta-noise {v!r} rad must be in [0, 1] rad")
        if self.actions is not None:
            from s2r_sysid.randomize.envs import action_levels

            action_levels(self.actions)

    @property
    def resolved_preset(self) -> str:
        return self.preset or ("study" if self.study == "hyper" else "tuned")


#: The study's base: CartPole-v1's constants at 20 ms frames, bang-bang, plain observation.
BASE = MappingProxyType(dict(model="gymnasium", control_period=0.02, actions=2, history=0, predictor="none"))
LEARNING_RATES = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5)
GAMMAS = (0.05, 0.5, 0.99)
EPSILONS = ((1.0, 0.05), (0.9, 0.05), (0.5, 0.01))
DELAYS = tuple(range(7))
NOISES = (0.0, 0.01, 0.02, 0.05)
TRACKS = (2.4, 1.2, 0.6, 0.3)
#: What the policy sees: ``plain`` the study's (the estimated state, no command history, no
#: prediction); ``plain+commands`` also the last 3 commands sent; ``predictor`` ``train``'s
#: default (the state predicted over the dead time by the model, and the last 3 commands).
OBSERVATIONS = MappingProxyType({"plain": {"predictor": "none", "history": 0},
                                 "plain+commands": {"predictor": "none", "history": 3},
                                 "predictor": {"predictor": "model", "history": 3}})


def settings(config: StudyConfig) -> list[Setting]:
    """The settings of a sweep (``--quick``: its first and last values)."""
    q = config.quick

    def ends(values):
        return (values[0], values[-1]) if q and len(values) > 2 else tuple(values)

    period = BASE["control_period"]
    out: list[Setting] = []
    if config.study == "hyper":
        for lr in ends(LEARNING_RATES):
            out.append(Setting("learning rate", f"lr {lr:g}", {"learning_rate": lr}, {"hyperparameters": {
                "learning_rate": lr}}))
        for g in ends(GAMMAS):
            out.append(Setting("gamma", f"gamma {g:g}", {"gamma": g}, {"hyperparameters": {"gamma": g}}))
        for a, b in ends(EPSILONS):
            out.append(Setting("epsilon", f"eps {a:g} -> {b:g}", {"exploration_initial_eps": a,
                                                                  "exploration_final_eps": b},
                               {"hyperparameters": {"exploration_initial_eps": a, "exploration_final_eps": b}}))
    elif config.study == "delay":
        for name, obs in OBSERVATIONS.items():
            for k in ends(DELAYS):
                out.append(Setting(name, f"delay {k}", {"delay_steps": k, "observation": name},
                                   dict(obs, latency=k * period)))
    elif config.study == "noise":
        for s in ends(NOISES):
            out.append(Setting("noise", f"noise {s:g}", {"noise": s}, {"sensor_noise": (s, s)}))
    elif config.study == "track":
        for h in ends(TRACKS):
            out.append(Setting("track", f"track {h:g} m", {"track_half_length_m": h}, {"track_half_length": h}))
    elif config.study == "final":
        for name, obs in OBSERVATIONS.items():
            out.append(Setting("final", f"final, {name}", {"observation": name},
                               dict(obs, latency=period, sensor_noise=(0.05, 0.05), track_half_length=0.6)))
    else:
        raise S2RError(f"study {config.study!r} has no sweep settings")
    return out


def trials_for(config: StudyConfig, sets: list[Setting]):
    """``(trials, members)``: one ``Trial`` per distinct (setting, seed); ``members[i]``: the
    trial indices of setting ``i`` (settings equal to the base share trials)."""
    from s2r_sysid.randomize.train import PRESETS
    from s2r_sysid.study.trials import Trial

    preset = config.resolved_preset
    trials: list[Trial] = []
    by_key: dict[str, int] = {}
    members = []
    for st in sets:
        train = dict(BASE, **st.train)
        # overrides equal to the preset are dropped: settings equal to the base share trials
        hp = {k: v for k, v in dict(train.get("hyperparameters", {})).items() if PRESETS[preset].get(k) != v}
        train = dict(train, hyperparameters=hp, preset=preset, timesteps=config.timesteps,
                     episode_s=config.episode_s, checkpoint_every=max(config.timesteps, 1),
                     eval_every=0 if config.quick else 10_000)
        idx = []
        for s in range(config.seeds):
            seed = config.seed + s
            key = repr((sorted((k, repr(v)) for k, v in train.items()), seed))
            if key not in by_key:
                by_key[key] = len(trials)
                trials.append(Trial(len(trials), f"{st.panel}: {st.label}", dict(st.coords), seed, "dqn", train,
                                    config.episodes,
                                    config.episode_s, 900_000 + seed))
            idx.append(by_key[key])
        members.append(idx)
    return trials, members


def curve_bins(curves: list[list], *, timesteps: int, bins: int = CURVE_BINS) -> dict:
    """Episode length per training-step bin: per seed the mean of the episodes ending in the
    bin, then mean and 95% CI half-width over seeds (``null`` where no seed has an episode)."""
    from s2r_sysid.study.trials import mean_ci

    edges = np.linspace(0, max(timesteps, 1), bins + 1)
    per_seed = []
    for c in curves:
        a = np.asarray(c, dtype=float).reshape(-1, 2)
        row = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = a[(a[:, 0] > lo) & (a[:, 0] <= hi), 1] if a.size else np.array([])
            row.append(float(sel.mean()) if sel.size else math.nan)
        per_seed.append(row)
    mean, half = [], []
    for j in range(bins):
        vals = [r[j] for r in per_seed if math.isfinite(r[j])]
        m, h = mean_ci(vals) if vals else (math.nan, math.nan)
        mean.append(m)
        half.append(h)
    return {"step": [float(v) for v in (edges[:-1] + edges[1:]) / 2], "mean": mean, "ci95": half}


def summarise(config: StudyConfig, sets: list[Setting], trials, members, results) -> dict:
    """The ``s2r-study/1`` document."""
    from s2r_sysid.jsonio import finite, to_jsonable
    from s2r_sysid.study.trials import mean_ci

    groups = []
    for st, idx in zip(sets, members):
        rs = [results[i] for i in idx]
        m, h = mean_ci([r.survival for r in rs])
        steps = mean_ci([float(np.mean(r.balance_s)) for r in rs])
        groups.append({"panel": st.panel, "label": st.label, "coords": to_jsonable(dict(st.coords)),
                       "seeds": [trials[i].seed for i in idx], "trials": list(idx),
                       "survival": {"mean": m, "ci95": h, "per_seed": [r.survival for r in rs]},
                       "balance_s": {"mean": steps[0], "ci95": steps[1]},
                       "curve": curve_bins([r.curve for r in rs], timesteps=config.timesteps)})
    return finite({"format": FORMAT, "study": config.study, "config": to_jsonable(config),
                   "preset": config.resolved_preset, "base": dict(BASE), "groups": groups,
                   "trials": [dict(t._asdict(), result=r._asdict()) for t, r in zip(trials, results)]})


def run_study(config: StudyConfig, *, stream=None) -> dict:
    """``s2r-sysid study ...``: checks the outputs, runs the trials, writes the results;
    progress and the table go to ``stream`` (default ``sys.stderr``). A study refused or
    failed before its first trial finished leaves no output folder behind."""
    from s2r_sysid.outputs import no_leftovers

    with no_leftovers(config.out):
        return _run_study(config, stream=stream)


def _run_study(config: StudyConfig, *, stream=None) -> dict:
    import time

    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import check_distinct_outputs, check_output_dir, check_output_file
    from s2r_sysid.study import plots
    from s2r_sysid.study.frontier import frontier_trials, summarise_frontier
    from s2r_sysid.study.trials import read_progress, run_trials

    stream = sys.stderr if stream is None else stream
    out = Path(config.out)
    inputs = tuple(p for p in (config.params, config.reuse) if p is not None)
    for name in ("study.json", "frontier.json", "trials.jsonl"):  # hours of trials: never overwritten
        if (out / name).exists():
            raise S2RError(f"--out {out}: {name} of an earlier study exists there; choose another --out")
    check_distinct_outputs(files=[("--json", config.json)] + [("--out", out / f) for f in dict.fromkeys(STUDY_FILES)],
                           folders=[("--out", out)])
    check_output_dir(out, option="--out", inputs=inputs, files=STUDY_FILES)
    if config.json is not None:
        check_output_file(config.json, option="--json", inputs=inputs)
    reuse = read_progress(config.reuse) if config.reuse is not None else None  # before anything is written
    if config.ray is not None:
        from s2r_sysid.study.trials import check_ray_address

        check_ray_address(config.ray)  # before anything is written
    if config.study == "frontier":
        trials, layout = frontier_trials(config, out)
    else:
        sets = settings(config)
        trials, members = trials_for(config, sets)
    out.mkdir(parents=True, exist_ok=True)
    where = f"Ray ({config.ray})" if config.ray else ("this process" if config.workers == 1 else
                                                      f"a pool of {config.workers} processes")
    print(f"study {config.study}: {len(trials)} trials on {where}", file=stream, flush=True)
    t0 = time.perf_counter()
    results = run_trials(trials, workers=config.workers, ray=config.ray, progress=out / "trials.jsonl",
                         reuse=reuse, stream=stream, show_progress=config.progress)
    wall = time.perf_counter() - t0
    if config.study == "frontier":
        doc = dict(summarise_frontier(config, trials, layout, results), wall_s=wall)
        write_json(out / "frontier.json", doc)
        plots.plot_frontier(out / "frontier.png", doc)
    else:
        doc = dict(summarise(config, sets, trials, members, results), wall_s=wall)
        write_json(out / "study.json", doc)
        plots.plot_sweep(out / f"{config.study}.png", doc)
        if config.study == "delay":
            plots.plot_delay_survival(out / "delay-survival.png", doc)
    if config.json is not None:
        write_json(config.json, doc)
    write_config(out / "study.config.json", config, command=f"study {config.study}")
    print(format_summary(doc), file=stream)
    print(f"study {config.study}: {len(trials)} trials in {wall:.0f} s; results in {out}", file=stream)
    return doc


def format_summary(doc: Mapping) -> str:
    """A text table of a study document."""
    if doc.get("format") == "s2r-frontier/1":
        lines = [f"{'frame s':>8} {'latency s':>9} {'theta noise':>11} {'policy':>7} {'reference':>9}"]
        for p in doc["points"]:
            lines.append(f"{p['frame_period_s']:8.3f} {p['latency_s']:9.3f} {p['theta_noise_rad']:11.3f} "
                         f"{p['survival_policy'] * 100:6.0f}% {p['survival_reference'] * 100:8.0f}%")
        return "\n".join(lines)
    lines = [f"{'setting':<24} {'survival (mean +- 95% CI over seeds)':<38} {'balance s':>9}"]
    for g in doc["groups"]:
        s = g["survival"]
        ci = s["ci95"] if s["ci95"] is not None else float("nan")
        lines.append(f"{g['panel'] + ': ' + g['label']:<24} {s['mean'] * 100:5.0f}% +- {ci * 100:3.0f}% "
                     f"{'(' + ' '.join(f'{v * 100:.0f}' for v in s['per_seed']) + ')':<24} "
                     f"{g['balance_s']['mean']:9.2f}")
    return "\n".join(lines)


def default_study_dir(study: str) -> Path:
    """``runs/study-<name>-<UTC timestamp>/``."""
    from datetime import datetime, timezone

    return Path("runs") / f"study-{study}-{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}"
