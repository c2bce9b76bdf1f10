"""One study trial, and where trials run: a local process pool or Ray Tune.

A ``Trial`` is plain data (JSON values only, so it travels to a Ray worker as is): the
``train`` options of one DQN policy (``TrainConfig`` keyword values) and how it is scored,
or a ``reference`` controller scored on the same model. ``run_trial`` trains in a
temporary folder, loads the policy through the runner (``load_policy``, as a rig drives
it) and scores it with ``deploy.evaluate.evaluate_in_env`` on the trial's model without
randomisation; it returns a ``TrialResult``. The same trial with the same seed gives the
same result wherever it runs (one torch thread, seeded SB3 and environments); only
``train_s`` differs.

``run_trials`` runs a list of trials:

* ``workers=1``: in this process, one after the other;
* otherwise a ``processes.ProcessPool`` of ``workers`` spawned processes (the default, one
  per core), which Ctrl-C stops at once;
* ``ray="local"``: an in-process Ray instance with ``workers`` CPUs, each trial a Ray Tune
  trial of one CPU; ``ray="ADDRESS"``: the user's cluster (``ray.init(address=...)``),
  whose workers must have ``s2r-sysid`` installed and see the trials' input files. The
  address is checked first (``check_ray_address``: the host must resolve and its port
  answer within ``RAY_CONNECT_TIMEOUT_S``), and Ray's own connection waits are bounded by
  the same time, so a wrong address is one line within seconds, not a minute's hang.
  Ray Tune's own SIGINT handler (which ends the run "gracefully" and lets the trials fail)
  is switched off: Ctrl-C interrupts the study as it does any command (exit 130).

Finished trials are appended to ``progress`` (a JSON-lines file) as they finish, so an
interrupted sweep keeps what it measured; ``study --reuse DIR/trials.jsonl`` takes the
results of identical trials from such a file instead of running them again.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

from s2r_sysid.errors import S2RError
from s2r_sysid.processes import RAY_CONNECT_TIMEOUT_S, check_ray_address  # noqa: F401  (re-exported: study --ray)
from s2r_sysid.randomize.train import TRAINING_MODULES

TRIAL_KINDS = ("dqn", "reference")


class Trial(NamedTuple):
    """One training-and-scoring run (JSON values only)."""

    index: int
    group: str  #: the setting's label, e.g. ``"delay 2, predictor"``
    coords: Mapping  #: the setting's coordinates, e.g. ``{"delay_steps": 2, "observation": "predictor"}``
    seed: int
    kind: str  #: ``dqn`` or ``reference``
    train: Mapping  #: ``TrainConfig`` keyword values (``out`` excluded)
    episodes: int  #: scoring episodes
    episode_s: float  #: scoring episode length, s
    eval_seed: int  #: seed of the scoring episodes
    #: measurement noise std ``(x m, theta rad)`` of the scoring episodes (and of the
    #: reference's filter); ``None``: the training config's ``sensor_noise`` (training draws
    #: its noise from ``train["dr"]`` when randomised)
    sensor_noise: tuple[float, float] | None = None


class TrialResult(NamedTuple):
    """What one trial measured: survival of the scoring episodes, their balance times (s),
    and for ``dqn`` the training curve ``[[timestep, episode length], ...]``."""

    index: int
    survival: float
    balance_s: list
    curve: list
    timesteps: int
    train_s: float

    def comparable(self) -> tuple:
        """Everything but the wall time."""
        return self.index, self.survival, self.balance_s, self.curve, self.timesteps


def _train_config(trial: Trial, out: Path):
    from s2r_sysid.randomize.train import TrainConfig

    kw = dict(trial.train)
    for k in ("params", "dr"):
        if kw.get(k) is not None:
            kw[k] = Path(kw[k])
    if kw.get("sensor_noise") is not None:
        kw["sensor_noise"] = tuple(kw["sensor_noise"])
    return TrainConfig(out=out, seed=trial.seed, progress=False, **kw)


def scoring_env(config, *, sensor_noise=None):
    """The trial's model without randomisation, as ``evaluate_in_env`` scores in it, with
    ``sensor_noise`` (default the config's); the config gets that noise too."""
    import dataclasses

    from s2r_sysid.deploy.evaluate import model_env
    from s2r_sysid.randomize.train import resolve_control_period, resolve_model

    model = resolve_model(config)
    period = resolve_control_period(config, model)
    noise = tuple(sensor_noise) if sensor_noise is not None else config.sensor_noise
    env = model_env(params=model["params"], effects=model["effects"], control_period=period,
                    track_half_length=model["track_half_length"], sensor_noise=noise or (0.0, 0.0))
    return env, model, dataclasses.replace(config, control_period=period), noise


def run_trial(trial: Trial | Mapping) -> TrialResult:
    """Train (``dqn``) or design (``reference``) and score one trial."""
    import tempfile

    from s2r_sysid.deploy.evaluate import evaluate_in_env

    trial = Trial(**trial) if isinstance(trial, Mapping) else trial
    if trial.kind not in TRIAL_KINDS:
        raise S2RError(f"trial {trial.index}: kind {trial.kind!r}; expected one of {', '.join(TRIAL_KINDS)}")
    with tempfile.TemporaryDirectory(prefix="s2r-trial-") as tmp:
        config = _train_config(trial, Path(tmp) / "policy")
        env, model, config, noise = scoring_env(config, sensor_noise=trial.sensor_noise)
        curve, steps, seconds = [], 0, 0.0
        if trial.kind == "reference":
            from s2r_sysid.control import ReferenceController

            noise = noise or (0.0, 0.0)
            runner = ReferenceController(params=model["params"], effects=model["effects"],
                                         control_period=env.control_period, noise_x=max(noise[0], 1e-4),
                                         noise_theta=max(noise[1], 1e-4))
        else:
            from s2r_sysid.deploy.runner import load_policy
            from s2r_sysid.randomize.train import read_curve, train

            summary = train(config, stream=None, plot=False)  # the folder is thrown away
            steps, seconds = int(summary["timesteps"]), float(summary["seconds"])
            curve = [[r[0], r[2]] for r in read_curve(config.out / "curve.csv")]
            runner = load_policy(config.out / "policy.zip")
        ev = evaluate_in_env(runner, env, episodes=trial.episodes, duration=trial.episode_s, seed=trial.eval_seed,
                             harness=trial.group)
    return TrialResult(trial.index, ev.survival, [round(e.seconds, 4) for e in ev.ends], curve, steps, seconds)


def check_workers(workers: int) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 1024:
        raise S2RError(f"--workers {workers!r} must be an integer in [1, 1024]")
    return workers


def trial_key(trial: Trial | Mapping) -> str:
    """What a trial's result depends on (not its index or labels), as canonical JSON; a
    randomisation file counts by its content, not by where it lies."""
    d = json.loads(json.dumps(dict(trial._asdict() if isinstance(trial, Trial) else trial)))
    for k in ("index", "group", "coords"):
        d.pop(k, None)
    if d.get("sensor_noise") is None:  # the keys of trials written before the field existed
        d.pop("sensor_noise", None)
    dr = d.get("train", {}).get("dr")
    if dr is not None and Path(dr).is_file():
        d["train"]["dr"] = json.loads(Path(dr).read_text())
    return json.dumps(d, sort_keys=True)


def read_progress(path: Path) -> dict[str, TrialResult]:
    """The finished trials of a ``trials.jsonl`` by ``trial_key`` (``--reuse``)."""
    found = {}
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise S2RError(f"--reuse {path}: cannot read it ({exc.strerror})") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            found[trial_key(d["trial"])] = TrialResult(**d["result"])
        except (ValueError, KeyError, TypeError):
            raise S2RError(f"--reuse {path}: line {n} is not a trial record of study trials.jsonl") from None
    return found


def run_trials(trials: Sequence[Trial], *, workers: int, ray: str | None = None, progress: Path | None = None,
               reuse: Mapping[str, TrialResult] | None = None, stream=sys.stderr,
               show_progress: bool = True) -> list[TrialResult]:
    """Run ``trials``; results in trial order. ``ray``: ``None`` (process pool), ``"local"``
    or a Ray cluster address. ``reuse``: results of identical trials already run
    (``read_progress``); those trials are not run again. On ``stream``: one line per
    finished trial and, when ``show_progress`` and it is a terminal, a progress bar
    (``s2r_sysid.progress``: trials done, ETA, the last trial's survival)."""
    from s2r_sysid.progress import Progress

    check_workers(workers)
    trials = list(trials)
    done: dict[int, TrialResult] = {}
    t0 = time.perf_counter()
    reused = {}
    for t in trials:
        r = (reuse or {}).get(trial_key(t))
        if r is not None:
            reused[t.index] = r._replace(index=t.index)

    with Progress(total=len(trials), desc="study", unit="trial", stream=stream, enabled=show_progress) as bar:
        def finished(res: TrialResult) -> None:
            done[res.index] = res
            tr = next(t for t in trials if t.index == res.index)
            if progress is not None:
                with open(progress, "a") as f:
                    f.write(json.dumps({"trial": tr._asdict(), "result": res._asdict()}) + "\n")
            if stream is not None:
                how = f", trained {res.timesteps} steps in {res.train_s:.0f} s" if tr.kind == "dqn" else ""
                count = "" if bar.shown else f"[{len(done)}/{len(trials)} {time.perf_counter() - t0:6.0f} s] "
                bar.write(f"{count}{tr.group}, {tr.kind} seed {tr.seed}: survived {res.survival * 100:.0f}% of "
                          f"{len(res.balance_s)}{how}")
            bar.update(1, survival=f"{res.survival * 100:.0f}%")

        for r in reused.values():
            finished(r)
        todo = [t for t in trials if t.index not in reused]
        if todo and ray is not None:
            _run_ray(todo, address=ray, workers=workers, finished=finished)
        elif todo and (workers == 1 or len(todo) == 1):
            for tr in todo:
                finished(run_trial(tr))
        elif todo:
            _run_pool(todo, workers=workers, finished=finished)
    return [done[t.index] for t in trials]


#: What a trial imports (the fork server of the pool imports it once for all its workers).
TRIAL_MODULES = TRAINING_MODULES + ("s2r_sysid.deploy.evaluate", "s2r_sysid.deploy.runner", "s2r_sysid.control",
                                    "s2r_sysid.study.trials")


def _run_pool(trials, *, workers: int, finished) -> None:
    from s2r_sysid.processes import ProcessPool

    # a fork server, not fork: a trial imports torch, which must not inherit a forked parent's
    # threads; the server (no threads) imports it once for all the workers, spawn would in each
    with ProcessPool(min(workers, len(trials)), context="forkserver", preload=TRIAL_MODULES) as pool:
        for _, result in pool.imap_unordered(run_trial, [t._asdict() for t in trials]):
            finished(result)


def run_trial_json(trial: Mapping) -> dict:
    """``run_trial`` with JSON values in and out (a Ray job: ``processes.run_ray``)."""
    return run_trial(trial)._asdict()


def _run_ray(trials, *, address: str, workers: int, finished) -> None:
    from s2r_sysid.processes import run_ray

    run_ray("s2r_sysid.study.trials:run_trial_json", [dict(t._asdict()) for t in trials], address=address,
            workers=workers, finished=lambda d: finished(TrialResult(**d)), name="s2r-study",
            describe=lambda job: f"{job['group']!r} (seed {job['seed']})")


def mean_ci(values: Sequence[float], *, level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t confidence interval (0 for one value)."""
    import numpy as np
    from scipy import stats

    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), 0.0
    half = float(stats.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return float(v.mean()), half
