"""``s2r-sysid bench diagnose [--preset bench|slow]``: time a diagnosis over the full
catalogue, and check what it found.

``--preset bench`` (default): 5 minutes of 50 Hz logs from the virtual rig's ``bench``
preset (viscous and dry friction, pivot damping, motor lag and latency on); goal under
60 s on 2 cores.

``--preset slow``: the reference study's slow, noisy rig (``rig.presets`` ``slow``:
300 +- 100 ms frames, ultrasonic x with spikes, dry friction, gyro drift) with an 80 ms
dead time and rig metadata 3% off, as ``SLOW_LOGS`` logs of swing episodes (9 minutes in
all, about 120 episodes; ``--duration`` sets the total); goal under 3 minutes on 2 cores,
naming the latency and the dry friction.

``--preset study``: the reference study's own rig (``rig.presets`` ``study``: 300-500 ms
frames, one frame of latency, a drifting integrated gyro, ultrasonic x in whole mm with
spikes) as one log of swings (150 s; ``--duration`` sets it); right when exactly the
preset's effects (viscous friction, the latency, the gyro drift) are named and the latency
is within 30 ms. This was a unit test until issue 21 (it took 2 minutes of ``make test``).

Candidate fits run in parallel worker processes.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

PRESETS = ("bench", "slow", "study")
#: the slow preset's logs (the issue's case: 6 logs of swings) and the dead time, s
SLOW_LOGS = 6
SLOW_LATENCY = 0.08
#: default seconds of logs per preset (``--quick``: the second value)
DURATIONS = {"bench": (300.0, 60.0), "slow": (540.0, 120.0), "study": (150.0, 150.0)}
GOALS_S = {"bench": 60.0, "slow": 180.0, "study": 180.0}
#: the study preset's log: the seed the unit test used (issue 21 moved it here)
STUDY_SEED = 2


@dataclass(frozen=True)
class BenchDiagnoseConfig:
    json: Path | None = None
    quick: bool = False
    seed: int = 0
    #: seconds of logs in all; None: the preset's (``DURATIONS``)
    duration: float | None = None
    workers: int = 2
    preset: str = "bench"

    def __post_init__(self):
        from s2r_sysid.errors import S2RError, check_range

        if self.preset not in PRESETS:
            raise S2RError(f"--preset {self.preset!r}: expected one of {', '.join(PRESETS)}")
        if self.duration is not None:
            check_range("--duration", self.duration, low=10.0, high=3600.0, unit="s")
        check_range("--workers", self.workers, low=1, integer=True)

    @property
    def total_duration(self) -> float:
        if self.duration is not None:
            return float(self.duration)
        full, quick = DURATIONS[self.preset]
        return quick if self.quick else full


@dataclass(frozen=True)
class BenchDiagnoseResult:
    duration_s: float
    wall_s: float
    fits: int
    steps: int
    truth_effects: tuple[str, ...]
    selected: tuple[str, ...]
    baseline_error: float
    final_error: float
    workers: int
    fit_seconds: float = 0.0
    extra: dict = field(default_factory=dict)
    preset: str = "bench"
    logs: int = 1
    episodes: int = 0
    truth: dict = field(default_factory=dict)
    found_params: dict = field(default_factory=dict)

    def table(self) -> str:
        found = set(self.selected) & set(self.truth_effects)
        rate = {"bench": "50 Hz", "slow": "300 +- 100 ms frame", "study": "300-500 ms frame"}[self.preset]
        lines = [
            f"bench diagnose: {self.duration_s:g} s of {rate} virtual-rig logs ({self.preset} preset; "
            f"{self.logs} log(s), {self.episodes} episodes), full catalogue, {self.workers} worker processes",
            f"  wall time {self.wall_s:.1f} s (goal < {GOALS_S.get(self.preset, 180.0):g} s on a free 2-core "
            f"machine); {self.fits} fits in {self.steps} selection steps "
            f"({self.fit_seconds:.0f} s of fitting and scoring in the workers)",
            f"  injected effects: {', '.join(self.truth_effects)}",
            f"  selected effects: {', '.join(self.selected) or 'none'} ({len(found)}/{len(self.truth_effects)} found, "
            f"{len(set(self.selected) - set(self.truth_effects))} extra)",
            f"  held-out NRMSE {self.baseline_error:.4f} -> {self.final_error:.4f}",
        ]
        if "latency" in self.truth and "latency" in self.found_params:
            lines.append(f"  latency: found {1000 * self.found_params['latency']:.1f} ms, "
                         f"truth {1000 * self.truth['latency']:.1f} ms")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"duration_s": self.duration_s, "wall_s": self.wall_s, "fits": self.fits, "steps": self.steps,
                "truth_effects": list(self.truth_effects), "selected": list(self.selected),
                "baseline_error": self.baseline_error, "final_error": self.final_error, "workers": self.workers,
                "fit_seconds": self.fit_seconds, "preset": self.preset, "logs": self.logs,
                "episodes": self.episodes, "truth": dict(self.truth), "found_params": dict(self.found_params)}


def run_bench_diagnose(config: BenchDiagnoseConfig) -> BenchDiagnoseResult:
    from s2r_sysid.diagnose.diagnose import diagnose_episodes
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    if config.json is not None:
        from s2r_sysid.outputs import check_output_file

        check_output_file(config.json, option="--json")
    duration = config.total_duration
    episodes, truth, active = [], {}, ()
    with tempfile.TemporaryDirectory() as tmp:
        if config.preset == "bench":
            runs = [RigConfig(out=Path(tmp) / "bench.mcap", preset="bench", experiment="mixed", duration=duration,
                              seed=config.seed)]
        elif config.preset == "study":
            runs = [RigConfig(out=Path(tmp) / "study.mcap", preset="study", experiment="swing", duration=duration,
                              seed=STUDY_SEED + config.seed)]
        else:
            runs = [RigConfig(out=Path(tmp) / f"slow{k}.mcap", preset="slow", experiment="swing",
                              duration=duration / SLOW_LOGS, seed=config.seed + k, metadata_error=0.03,
                              overrides={"latency": SLOW_LATENCY}) for k in range(SLOW_LOGS)]
        for rc in runs:
            rig = simulate(rc)
            truth, active = dict(rig.truth), tuple(rig.active_effects)
            eps = read_log(rc.out).episodes
            if episodes:  # one rig, measured once: every log carries the first log's metadata
                eps = [replace(ep, rig=dict(episodes[0].rig)) for ep in eps]
            episodes.extend(eps)
    t0 = time.perf_counter()
    d = diagnose_episodes(episodes, workers=config.workers, seed=config.seed, progress=None)
    wall = time.perf_counter() - t0
    sel = d.selection
    fits = sum(len(ev.values) for ev in sel.evaluations.values())
    fit_s = sum(ev.seconds for ev in sel.evaluations.values())
    found = {k: v for r in d.ranking if r.selected for k, v in r.params.items()}
    out = BenchDiagnoseResult(duration, wall, fits, len(sel.steps), active, d.selected,
                              d.baseline_error, d.final_error, config.workers, fit_s, preset=config.preset,
                              logs=len(runs), episodes=len(episodes),
                              truth={k: float(truth[k]) for k in ("latency",) if k in truth}, found_params=found)
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, out.to_json())
    return out
