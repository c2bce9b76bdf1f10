"""``s2r-sysid bench transfer``: does identifying the rig make a policy that balances it?

Per rig (``bench`` and ``lagged`` presets by default):

1. record ``duration`` s of logs with the virtual rig (``rig run --experiment mixed``);
2. ``fit`` them (all effects, CasADi);
3. train four policies per seed: on ``gymnasium`` (what the reference study did), on the
   nominal MJCF, on the identified MJCF, and on the identified MJCF with ``--randomize``;
4. evaluate each on the rig, ``episodes`` episodes of ``episode_s`` s (through the runner,
   as the deploy runtime drives it).

Prints the table (survival rate per policy and seed, median balance time, training time)
and writes it as JSON with ``--json``. Every figure is measured in the run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s2r_sysid.errors import S2RError

POLICIES = ("gymnasium", "nominal", "identified", "identified+randomize")
#: Also available: the randomised policy without the estimator's model predictor, to
#: show what the prediction over the dead time and motor lag is worth.
EXTRA_POLICIES = ("identified+randomize-nopredictor",)


@dataclass(frozen=True)
class BenchTransferConfig:
    json: Path | None = None
    quick: bool = False
    seed: int = 0
    rigs: str = "bench,lagged"
    seeds: int = 3
    timesteps: int = 100_000
    episodes: int = 100
    episode_s: float = 10.0
    duration: float = 240.0
    work: Path | None = None
    policies: str = ",".join(POLICIES)
    #: A progress bar on a terminal (``--no-progress``: none).
    progress: bool = True

    def __post_init__(self):
        if self.quick:
            object.__setattr__(self, "seeds", min(self.seeds, 1))
            object.__setattr__(self, "timesteps", min(self.timesteps, 3000))
            object.__setattr__(self, "episodes", min(self.episodes, 3))
            object.__setattr__(self, "duration", min(self.duration, 40.0))
            object.__setattr__(self, "episode_s", min(self.episode_s, 2.0))
        from s2r_sysid.rig.presets import get_preset

        for r in self.rig_names:
            get_preset(r)
        for p in self.policy_names:
            if p not in POLICIES + EXTRA_POLICIES:
                raise S2RError(f"--policies {p!r}: unknown; known: {', '.join(POLICIES + EXTRA_POLICIES)}")
        for name, v in (("--seeds", self.seeds), ("--timesteps", self.timesteps), ("--episodes", self.episodes)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise S2RError(f"{name} {v!r} must be an integer >= 1")

    @property
    def policy_names(self) -> tuple[str, ...]:
        return tuple(p.strip() for p in self.policies.split(",") if p.strip())

    @property
    def rig_names(self) -> tuple[str, ...]:
        return tuple(r.strip() for r in self.rigs.split(",") if r.strip())


@dataclass(frozen=True)
class TransferRow:
    rig: str
    policy: str
    seed: int
    survival: float
    median_s: float
    train_s: float

    def to_json(self) -> dict:
        return {"rig": self.rig, "policy": self.policy, "seed": self.seed, "survival_rate": self.survival,
                "median_balance_s": self.median_s, "train_s": self.train_s}


@dataclass(frozen=True)
class TransferResult:
    config: BenchTransferConfig
    rows: tuple[TransferRow, ...]
    fits: dict

    def table(self) -> str:
        lines = [f"transfer: {self.config.episodes} episodes of {self.config.episode_s:g} s per policy, "
                 f"{self.config.timesteps} training steps, {self.config.seeds} seed(s)",
                 f"{'rig':<8} {'policy':<22} {'survival per seed':<24} {'mean':>6} {'median s':>9} {'train s':>8}"]
        for rig in self.config.rig_names:
            for pol in self.config.policy_names:
                rows = [r for r in self.rows if r.rig == rig and r.policy == pol]
                if not rows:
                    continue
                per = " ".join(f"{r.survival * 100:3.0f}%" for r in rows)
                lines.append(f"{rig:<8} {pol:<22} {per:<24} {np.mean([r.survival for r in rows]) * 100:5.0f}% "
                             f"{np.median([r.median_s for r in rows]):9.2f} {np.mean([r.train_s for r in rows]):8.0f}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        from s2r_sysid.jsonio import to_jsonable

        return {"format": "s2r-bench-transfer/1", "config": to_jsonable(self.config),
                "rows": [r.to_json() for r in self.rows], "fits": self.fits}


def run_bench_transfer(config: BenchTransferConfig, *, stream=sys.stderr) -> TransferResult:
    import tempfile

    from s2r_sysid.deploy.evaluate import evaluate_on_rig
    from s2r_sysid.deploy.runner import load_policy
    from s2r_sysid.identify.fit import FitConfig, run_fit
    from s2r_sysid.jsonio import write_json
    from s2r_sysid.randomize.train import TrainConfig, train
    from s2r_sysid.outputs import check_distinct_outputs, check_output_file
    from s2r_sysid.progress import Progress
    from s2r_sysid.rig.run import RigConfig, run_rig

    check_distinct_outputs(files=[("--json", config.json)], folders=[("--work", config.work)])  # before the work
    if config.json is not None:
        check_output_file(config.json, option="--json")
    work = Path(config.work) if config.work else Path(tempfile.mkdtemp(prefix="s2r-transfer-"))
    rows = []
    fits = {}
    total = len(config.rig_names) * config.seeds * len(config.policy_names)
    with Progress(total=total, desc="transfer", unit="policy", stream=stream, enabled=config.progress) as bar:
        for rig in config.rig_names:
            log = run_rig(RigConfig(out=work / rig / "log.mcap", preset=rig, experiment="mixed",
                                    duration=config.duration, seed=config.seed))
            t0 = time.perf_counter()
            fit = run_fit(FitConfig(logs=(str(log),), effects="all", out=str(work / rig / "fit"), seed=config.seed),
                          progress=None if bar.shown else stream)  # the fit's own lines would break the bar
            fits[rig] = {"seconds": time.perf_counter() - t0, "status": fit.status.value,
                         "values": fit.values, "effects": list(fit.effects)}
            params = work / rig / "fit" / "identified.json"
            for s in range(config.seeds):
                seed = config.seed + s
                for pol in config.policy_names:
                    out = work / rig / f"{pol.replace('+', '-')}-{seed}"
                    tc = TrainConfig(out=out, params=params if pol.startswith("identified") else None,
                                     model=None if pol.startswith("identified") else pol,
                                     randomize="randomize" in pol, timesteps=config.timesteps, seed=seed,
                                     predictor="none" if pol.endswith("nopredictor") else "model",
                                     episode_s=config.episode_s, progress=False,
                                     checkpoint_every=max(config.timesteps, 1))
                    summary = train(tc, stream=None)
                    ev = evaluate_on_rig(load_policy(out / "policy.zip"), rig, episodes=config.episodes,
                                         duration=config.episode_s, seed=10_000 + seed)
                    med = float(np.median([e.seconds for e in ev.ends]))
                    rows.append(TransferRow(rig, pol, seed, ev.survival, med, summary["seconds"]))
                    bar.write(f"{rig} {pol} seed {seed}: {ev.format()} (trained in {summary['seconds']:.0f} s)")
                    bar.update(1, survival=f"{ev.survival * 100:.0f}%")
    result = TransferResult(config, tuple(rows), fits)
    if config.json is not None:
        write_json(config.json, result.to_json())
    return result
