"""``s2r-sysid demo``: one command sequence through the project's models, side by side.

A hanging pole is shaken by a cosine command (amplitude ``amplitude``, ``frequency``
Hz, at 50 Hz for ``duration`` s). The same commands drive:

1. Gymnasium's CartPole-v1 model (its own constants, Euler 0.02 s);
2. the Gymnasium equations with the rig's rigid parameters;
3. the analytic rig model with every catalogue effect (RK4);
4. the MuJoCo rig without effects;
5. the MuJoCo rig with every effect: the reference the others are scored against.

The table shows each model's final state and its RMS error in x and theta against the
reference: rows 1-2 are the gap a Gymnasium-trained policy meets, row 3 against 5 is the
analytic/MuJoCo consistency with effects on, row 4 what the effects are worth.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from s2r_sysid.errors import S2RError


@dataclass(frozen=True)
class DemoConfig:
    """Demo scenario: command ``amplitude * cos(2 pi frequency t)`` (normalised), from
    ``theta = pi - theta0`` rad (hanging, displaced), for ``duration`` s at 50 Hz."""

    duration: float = 3.0
    amplitude: float = 0.5
    frequency: float = 1.5
    theta0: float = 0.2
    json: Path | None = None

    def __post_init__(self):
        if not (isinstance(self.duration, (int, float)) and 0.1 <= self.duration <= 60):
            raise S2RError(f"--duration = {self.duration!r} s is outside [0.1, 60] s")
        if not (isinstance(self.amplitude, (int, float)) and 0 <= self.amplitude <= 1):
            raise S2RError(f"--amplitude = {self.amplitude!r} is outside [0, 1]")
        if not (isinstance(self.frequency, (int, float)) and 0 <= self.frequency <= 10):
            raise S2RError(f"--frequency = {self.frequency!r} Hz is outside [0, 10] Hz")
        if not (isinstance(self.theta0, (int, float)) and abs(self.theta0) <= 1.0):
            raise S2RError(f"--theta0 = {self.theta0!r} rad is outside [-1, 1] rad")


@dataclass(frozen=True)
class DemoRow:
    model: str
    final_x: float
    final_theta: float
    rmse_x_mm: float
    rmse_theta_mrad: float


@dataclass(frozen=True)
class DemoResult:
    rows: tuple[DemoRow, ...]
    config: DemoConfig
    seconds: float

    def table(self) -> str:
        head = ("model", "final x m", "final theta rad", "RMSE x mm", "RMSE theta mrad")
        body = [(r.model, f"{r.final_x:+.4f}", f"{r.final_theta:+.4f}", f"{r.rmse_x_mm:.2f}",
                 f"{r.rmse_theta_mrad:.2f}") for r in self.rows]
        widths = [max(len(x[i]) for x in [head] + body) for i in range(len(head))]
        fmt = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                  for i, (c, w) in enumerate(zip(r, widths)))
        c = self.config
        lines = [f"s2r-sysid demo: u = {c.amplitude:g} cos(2 pi {c.frequency:g} Hz t) at 50 Hz for "
                 f"{c.duration:g} s, pole hanging at pi - {c.theta0:g} rad; errors against the MuJoCo rig "
                 "with all effects", fmt(head), "  ".join("-" * w for w in widths)]
        lines += [fmt(r) for r in body]
        lines.append(f"({self.seconds:.1f} s)")
        return "\n".join(lines)


def run_demo(config: DemoConfig) -> DemoResult:
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.sim.gym_baseline import GymnasiumModel
    from s2r_sysid.sim.rollout import rollout_analytic, rollout_batch

    if config.json is not None:
        from s2r_sysid.outputs import check_output_file

        check_output_file(config.json, option="--json")
    t_start = time.perf_counter()
    cat = builtin_catalogue()
    rig = cat.nominal()
    period = 0.02
    n = int(round(config.duration / period))
    t = np.arange(n) * period
    u = config.amplitude * np.cos(2 * math.pi * config.frequency * t)
    x0 = np.array([0.0, 0.0, math.pi - config.theta0, 0.0])
    runs = [
        ("gymnasium CartPole-v1", GymnasiumModel().simulate(x0, u).states[0]),
        ("gymnasium eqs, rig params", GymnasiumModel(rig).simulate(x0, u).states[0]),
        ("analytic rig, all effects", rollout_analytic(rig, x0=x0, controls=u, control_period=period,
                                                       effects="all", catalogue=cat).states[0]),
        ("mujoco rig, no effects", rollout_batch(rig, x0=x0, controls=u, control_period=period,
                                                 effects="none", catalogue=cat, nthread=0).states[0]),
        ("mujoco rig, all effects", rollout_batch(rig, x0=x0, controls=u, control_period=period,
                                                  effects="all", catalogue=cat, nthread=0).states[0]),
    ]
    ref = runs[-1][1]
    rows = []
    for name, s in runs:
        rmse_x = float(np.sqrt(np.mean((s[:, 0] - ref[:, 0]) ** 2)))
        rmse_th = float(np.sqrt(np.mean((s[:, 2] - ref[:, 2]) ** 2)))
        rows.append(DemoRow(name, float(s[-1, 0]), float(s[-1, 2]), 1e3 * rmse_x, 1e3 * rmse_th))
    result = DemoResult(tuple(rows), config, time.perf_counter() - t_start)
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, {"command": "demo", "config": config, "rows": list(rows)})
    return result


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="a short simulation demo: one command sequence through every model",
                              description=__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("--duration", type=float, default=3.0, help="seconds simulated (default 3)")
    p.add_argument("--amplitude", type=float, default=0.5, help="command amplitude, normalised (default 0.5)")
    p.add_argument("--frequency", type=float, default=1.5, help="command frequency, Hz (default 1.5)")
    p.add_argument("--theta0", type=float, default=0.2, help="initial displacement from hanging, rad")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the table as JSON")
    p.set_defaults(func=_run)


def _run(args) -> int:
    config = DemoConfig(duration=args.duration, amplitude=args.amplitude, frequency=args.frequency,
                        theta0=args.theta0, json=args.json)
    print(run_demo(config).table())
    return 0
