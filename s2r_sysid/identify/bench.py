"""``s2r-sysid bench fit``: fit 5 minutes of 50 Hz virtual-rig data with every required
effect on, and report wall time, iterations and parameter errors against the truth.

The data come from the MuJoCo virtual rig (``bench`` preset with deadband and gyro bias
added, so all seven required effects are present); the fit is the analytic CasADi model,
so the figures also measure how well the two realisations agree. Scale-dependent
parameters are compared as the ratios the data determine when no mass is known, and
directly when the rig metadata give the masses (as the bench preset's builder measured).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from s2r_sysid.effects import REQUIRED_EFFECTS

#: Truth overrides that switch on the effects the bench preset lacks.
EXTRA_EFFECTS = {"deadband": 0.1, "gyro_bias": 0.015}


@dataclass(frozen=True)
class BenchFitConfig:
    json: Path | None = None
    quick: bool = False
    seed: int = 0
    duration: float = 300.0
    solver: str = "casadi"


@dataclass(frozen=True)
class BenchFitResult:
    duration_s: float
    windows: int
    wall_s: float
    simulate_s: float
    iterations: int
    status: str
    errors: dict = field(default_factory=dict)  # name -> {"truth", "fit", "error", "relative"}
    solver: str = "casadi"

    def table(self) -> str:
        lines = [f"bench fit: {self.duration_s:g} s of 50 Hz virtual-rig data (all required effects), "
                 f"{self.windows} windows, solver {self.solver}",
                 f"  fit wall time {self.wall_s:.1f} s ({self.iterations} iterations, {self.status}); "
                 f"simulating the rig took {self.simulate_s:.1f} s",
                 f"  {'parameter':16s} {'truth':>10s} {'fit':>10s} {'error':>10s}"]
        for name, e in self.errors.items():
            rel = f"{100 * e['relative']:+.2f}%" if e["relative"] is not None else f"{e['error']:+.2g}"
            lines.append(f"  {name:16s} {e['truth']:10.4g} {e['fit']:10.4g} {rel:>10s}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"duration_s": self.duration_s, "windows": self.windows, "wall_s": self.wall_s,
                "simulate_s": self.simulate_s, "iterations": self.iterations, "status": self.status,
                "solver": self.solver, "errors": self.errors}


def run_bench_fit(config: BenchFitConfig) -> BenchFitResult:
    from s2r_sysid.identify.fit import fit_episodes
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    duration = 40.0 if config.quick else float(config.duration)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        rig = simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=duration,
                                 seed=config.seed, overrides=EXTRA_EFFECTS))
        sim_s = time.perf_counter() - t0
        log = read_log(path)
    truth = rig.truth
    t0 = time.perf_counter()
    outcome = fit_episodes(log.episodes, effects=",".join(REQUIRED_EFFECTS), solver=config.solver, progress=None)
    wall = time.perf_counter() - t0
    res = outcome.result
    errors = {}
    for p in res.params:
        if p.fixed or p.source == "effect off":
            continue
        t = float(truth[p.name])
        errors[p.name] = {"truth": t, "fit": p.value, "error": p.value - t,
                          "relative": (p.value - t) / t if abs(t) > 1e-12 else None}
    out = BenchFitResult(duration, outcome.problem.windows.n, wall, sim_s, res.iterations, res.status.value,
                         errors, config.solver)
    if config.json is not None:
        Path(config.json).parent.mkdir(parents=True, exist_ok=True)
        Path(config.json).write_text(json.dumps(out.to_json(), indent=2) + "\n")
    return out
