"""``s2r-sysid bench diagnose``: time the diagnosis of 5 minutes of 50 Hz logs over the
full catalogue (goal: under 3 minutes on 2 cores), and check what it found.

The log comes from the virtual rig's ``bench`` preset (viscous and dry friction, pivot
damping, motor lag and latency on); candidate fits run in parallel worker processes.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class BenchDiagnoseConfig:
    json: Path | None = None
    quick: bool = False
    seed: int = 0
    duration: float = 300.0
    workers: int = 2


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

    def table(self) -> str:
        found = set(self.selected) & set(self.truth_effects)
        return "\n".join([
            f"bench diagnose: {self.duration_s:g} s of 50 Hz virtual-rig logs (bench preset), full catalogue, "
            f"{self.workers} worker processes",
            f"  wall time {self.wall_s:.1f} s (goal < 180 s); {self.fits} fits in {self.steps} selection steps "
            f"({self.fit_seconds:.0f} s of fitting and scoring in the workers)",
            f"  injected effects: {', '.join(self.truth_effects)}",
            f"  selected effects: {', '.join(self.selected) or 'none'} ({len(found)}/{len(self.truth_effects)} found, "
            f"{len(set(self.selected) - set(self.truth_effects))} extra)",
            f"  held-out NRMSE {self.baseline_error:.4f} -> {self.final_error:.4f}",
        ])

    def to_json(self) -> dict:
        return {"duration_s": self.duration_s, "wall_s": self.wall_s, "fits": self.fits, "steps": self.steps,
                "truth_effects": list(self.truth_effects), "selected": list(self.selected),
                "baseline_error": self.baseline_error, "final_error": self.final_error, "workers": self.workers,
                "fit_seconds": self.fit_seconds}


def run_bench_diagnose(config: BenchDiagnoseConfig) -> BenchDiagnoseResult:
    from s2r_sysid.diagnose.diagnose import diagnose_episodes
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    if config.json is not None:
        from s2r_sysid.outputs import check_output_file

        check_output_file(config.json, option="--json")
    duration = 60.0 if config.quick else float(config.duration)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rig = simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=duration, seed=config.seed))
        log = read_log(path)
    t0 = time.perf_counter()
    d = diagnose_episodes(log.episodes, workers=config.workers, seed=config.seed, progress=None)
    wall = time.perf_counter() - t0
    sel = d.selection
    fits = sum(len(ev.values) for ev in sel.evaluations.values())
    fit_s = sum(ev.seconds for ev in sel.evaluations.values())
    out = BenchDiagnoseResult(duration, wall, fits, len(sel.steps), tuple(rig.active_effects), d.selected,
                              d.baseline_error, d.final_error, config.workers, fit_s)
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, out.to_json())
    return out
