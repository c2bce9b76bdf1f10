"""``s2r-sysid bench fit``: fit 5 minutes of 50 Hz virtual-rig data with every required
effect on, and report wall time, iterations and parameter errors against the truth.

The data come from the MuJoCo virtual rig (``bench`` preset with deadband and gyro bias
added, so all seven required effects are present). Scale-dependent parameters are
compared as the ratios the data determine when no mass is known, and directly when the
rig metadata give the masses (as the bench preset's builder measured).

``solver``: ``casadi`` (default), ``scipy`` or ``mujoco`` (``fit_episodes(solver=...)``),
or ``all`` / a comma-separated list: every named solver fits the SAME simulated logs in
one process, one after the other, and the report gives each one's wall time, also as a
ratio to the CasADi run of the same process (``casadi`` is run first whenever it is
listed, ``all`` lists it), and each one's parameter errors against the truth side by
side. The CasADi and scipy solvers fit the analytic model, ``mujoco`` the MJCF through
``mujoco.rollout``, so their errors also measure how well each realisation matches the
rig's MuJoCo physics.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from s2r_sysid.effects import REQUIRED_EFFECTS
from s2r_sysid.errors import S2RError

#: Truth overrides that switch on the effects the bench preset lacks.
EXTRA_EFFECTS = {"deadband": 0.1, "gyro_bias": 0.015}
#: The solvers ``--solver all`` runs, in this order (the ratio reference first).
ALL_SOLVERS = ("casadi", "scipy", "mujoco")


def parse_solvers(spec: str) -> tuple[str, ...]:
    """``all``, one solver name or a comma-separated list -> names (casadi first)."""
    from s2r_sysid.identify.fit import SOLVERS

    text = str(spec).strip()
    names = list(ALL_SOLVERS if text == "all" else [s.strip() for s in text.split(",") if s.strip()])
    if not names:
        raise S2RError(f"--solver {spec!r}: expected all, or one or more of {', '.join(SOLVERS)}")
    for s in names:
        if s not in SOLVERS:
            raise S2RError(f"--solver {spec!r}: unknown solver {s!r}; expected all, or one or more of "
                           f"{', '.join(SOLVERS)} (comma-separated)")
    if len(set(names)) != len(names):
        raise S2RError(f"--solver {spec!r}: a solver is named twice")
    if "casadi" in names:
        names.remove("casadi")
        names.insert(0, "casadi")
    return tuple(names)


@dataclass(frozen=True)
class BenchFitConfig:
    json: Path | None = None
    quick: bool = False
    seed: int = 0
    duration: float = 300.0
    solver: str = "casadi"  # a solver, a comma-separated list, or "all"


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
    #: CPU time of the fit, s (all threads of this process: less sensitive than wall
    #: time to other jobs on the machine)
    cpu_s: float | None = None

    def table(self) -> str:
        lines = [f"bench fit: {self.duration_s:g} s of 50 Hz virtual-rig data (all required effects), "
                 f"{self.windows} windows, solver {self.solver}",
                 f"  fit wall time {self.wall_s:.1f} s ({self.iterations} iterations, {self.status}); "
                 f"simulating the rig took {self.simulate_s:.1f} s",
                 f"  {'parameter':16s} {'truth':>10s} {'fit':>10s} {'error':>10s}"]
        for name, e in self.errors.items():
            lines.append(f"  {name:16s} {e['truth']:10.4g} {e['fit']:10.4g} {_fmt_error(e):>10s}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"duration_s": self.duration_s, "windows": self.windows, "wall_s": self.wall_s,
                "simulate_s": self.simulate_s, "iterations": self.iterations, "status": self.status,
                "solver": self.solver, "cpu_s": self.cpu_s, "errors": self.errors}


@dataclass(frozen=True)
class BenchFitComparison:
    """Several solvers on the same logs: one ``BenchFitResult`` each, in run order."""

    runs: tuple[BenchFitResult, ...]

    @property
    def reference(self) -> BenchFitResult | None:
        """The CasADi run (the wall-time reference), if there is one."""
        return next((r for r in self.runs if r.solver == "casadi"), None)

    def wall_ratios(self) -> dict[str, float | None]:
        """Wall time of each solver / that of the CasADi run of the same process."""
        ref = self.reference
        return {r.solver: (r.wall_s / ref.wall_s if ref is not None and ref.wall_s > 0 else None) for r in self.runs}

    def table(self) -> str:
        first = self.runs[0]
        ratios = self.wall_ratios()
        lines = [f"bench fit: {first.duration_s:g} s of 50 Hz virtual-rig data (all required effects), "
                 f"{first.windows} windows; every solver on the same logs, one process "
                 f"(simulating the rig took {first.simulate_s:.1f} s)",
                 f"  {'solver':8s} {'wall s':>8s} {'x casadi':>9s} {'cpu s':>8s} {'iterations':>10s}  status"]
        for r in self.runs:
            ratio = f"{ratios[r.solver]:.2f}" if ratios[r.solver] is not None else "-"
            cpu = f"{r.cpu_s:.1f}" if r.cpu_s is not None else "-"
            lines.append(f"  {r.solver:8s} {r.wall_s:8.1f} {ratio:>9s} {cpu:>8s} {r.iterations:10d}  {r.status}")
        names = list(dict.fromkeys(n for r in self.runs for n in r.errors))
        head = "".join(f" {r.solver:>10s}" for r in self.runs)
        lines.append(f"  {'parameter':16s} {'truth':>10s}{head}   (error vs truth)")
        for n in names:
            truth = next(r.errors[n]["truth"] for r in self.runs if n in r.errors)
            cells = "".join(f" {_fmt_error(r.errors[n]) if n in r.errors else '-':>10s}" for r in self.runs)
            lines.append(f"  {n:16s} {truth:10.4g}{cells}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        first = self.runs[0]
        return {"duration_s": first.duration_s, "windows": first.windows, "simulate_s": first.simulate_s,
                "solvers": [r.solver for r in self.runs], "wall_ratio_vs_casadi": self.wall_ratios(),
                "runs": {r.solver: r.to_json() for r in self.runs}}


def _fmt_error(e: Mapping) -> str:
    return f"{100 * e['relative']:+.2f}%" if e["relative"] is not None else f"{e['error']:+.2g}"


def _errors(res, truth) -> dict:
    errors = {}
    for p in res.params:
        if p.fixed or p.source == "effect off":
            continue
        t = float(truth[p.name])
        errors[p.name] = {"truth": t, "fit": p.value, "error": p.value - t,
                          "relative": (p.value - t) / t if abs(t) > 1e-12 else None}
    return errors


def run_bench_fit(config: BenchFitConfig) -> BenchFitResult | BenchFitComparison:
    """Simulate the bench logs once, fit them with each solver of ``config.solver``; a
    ``BenchFitResult`` for one solver, a ``BenchFitComparison`` for several."""
    from s2r_sysid.identify.fit import FitOptions, fit_episodes
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import RigConfig, simulate

    if config.json is not None:
        from s2r_sysid.outputs import check_output_file

        check_output_file(config.json, option="--json")
    solvers = parse_solvers(config.solver)
    duration = 40.0 if config.quick else float(config.duration)
    if not (math.isfinite(duration) and duration >= 5.0):
        raise S2RError(f"--duration {config.duration!r}: expected at least 5 s of data")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        rig = simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=duration,
                                 seed=config.seed, overrides=EXTRA_EFFECTS))
        sim_s = time.perf_counter() - t0
        log = read_log(path)
    truth = rig.truth
    runs = []
    for solver in solvers:
        t0, c0 = time.perf_counter(), time.process_time()
        outcome = fit_episodes(log.episodes, options=FitOptions(effects=",".join(REQUIRED_EFFECTS), solver=solver),
                               progress=None)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        res = outcome.result
        runs.append(BenchFitResult(duration, outcome.problem.windows.n, wall, sim_s, res.iterations,
                                   res.status.value, _errors(res, truth), solver, cpu))
    out = runs[0] if len(runs) == 1 else BenchFitComparison(tuple(runs))
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, out.to_json())
    return out
