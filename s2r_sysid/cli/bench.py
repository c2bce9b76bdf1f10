"""``s2r-sysid bench sim|fit|diagnose|transfer|render|deploy|loop [--json FILE]``: benchmarks.

``sim`` runs ``s2r_sysid.sim.bench.run_bench_sim``. ``fit`` and ``diagnose`` dispatch to
``s2r_sysid.identify.bench.run_bench_fit``, ``s2r_sysid.diagnose.bench.run_bench_diagnose``,
``s2r_sysid.randomize.transfer.run_bench_transfer``, ``s2r_sysid.render.bench.run_bench_render``,
``s2r_sysid.deploy.bench.run_bench_deploy`` and ``s2r_sysid.loop.bench.run_bench_loop``
(imported when asked for). Their config is the module's ``BenchFitConfig`` /
``BenchDiagnoseConfig``, built from the options it has fields for (``json``, ``quick``,
``seed``; ``fit`` also ``--solver casadi|scipy|mujoco|A,B|all`` and ``--duration S``; ``diagnose``
also ``--preset bench|slow``, ``--duration S`` and ``--workers N``);
a result with a ``table()`` method is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from pathlib import Path

from s2r_sysid.errors import S2RError

#: target -> (module, run function, config class)
LATER_BENCHES = {
    "fit": ("s2r_sysid.identify.bench", "run_bench_fit", "BenchFitConfig"),
    "diagnose": ("s2r_sysid.diagnose.bench", "run_bench_diagnose", "BenchDiagnoseConfig"),
    "transfer": ("s2r_sysid.randomize.transfer", "run_bench_transfer", "BenchTransferConfig"),
    "render": ("s2r_sysid.render.bench", "run_bench_render", "BenchRenderConfig"),
    "deploy": ("s2r_sysid.deploy.bench", "run_bench_deploy", "BenchDeployConfig"),
    "loop": ("s2r_sysid.loop.bench", "run_bench_loop", "BenchLoopConfig"),
}


def register(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="measure simulation, fitting or diagnosis speed",
                                   description="Speed benchmarks, measured in one run on this machine.")
    targets = parser.add_subparsers(dest="bench_target", metavar="TARGET")
    targets.required = True
    sim = targets.add_parser("sim", help="steps/s of Gymnasium, analytic, MuJoCo env and batched rollouts")
    _common(sim)
    sim.add_argument("--nthread", type=int, default=2, help="rollout threads (default 2)")
    sim.add_argument("--repeats", type=int, default=3, help="timed runs per figure; the best counts (default 3)")
    sim.set_defaults(func=_run_sim)
    for name in LATER_BENCHES:
        p = targets.add_parser(name, help=f"speed of {name}")
        _common(p)
        if name == "fit":
            p.add_argument("--solver", default="casadi", metavar="NAME[,NAME...]|all",
                           help="casadi (default), scipy, mujoco, a comma-separated list or all: several "
                                "solvers fit the same logs in one run, wall time also as a ratio to casadi's")
            p.add_argument("--duration", type=float, default=300.0, metavar="S",
                           help="seconds of virtual-rig data (default 300; --quick: 40)")
        if name == "diagnose":
            p.add_argument("--preset", default="bench",
                           help="bench (default): 5 min of 50 Hz logs of the bench preset (goal < 60 s); slow: "
                                "6 logs of swings on the slow, noisy preset (300 +- 100 ms frames, an 80 ms dead "
                                "time; 9 min of logs, goal < 3 min); study: 150 s of swings on the reference study's rig "
                                "(300-500 ms frames, a frame of latency, a drifting gyro)")
            p.add_argument("--duration", type=float, default=None, metavar="S",
                           help="seconds of virtual-rig logs in all (default: the preset's, 300, 540 or 150; "
                                "--quick: 60, 120 or 150)")
            p.add_argument("--workers", type=int, default=2, help="worker processes of the fits (default 2)")
        if name == "transfer":
            p.add_argument("--rigs", default="bench,lagged", help="virtual-rig presets (comma-separated)")
            p.add_argument("--seeds", type=int, default=3, help="training seeds per policy (default 3)")
            p.add_argument("--timesteps", type=int, default=100_000, help="training steps per policy")
            p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per policy")
            p.add_argument("--policies", default="gymnasium,nominal,identified,identified+randomize",
                           help="which policies to train (also: identified+randomize-nopredictor)")
            p.add_argument("--work", type=Path, default=None, metavar="DIR",
                           help="keep logs, fits and policies here (default: a temporary folder)")
            p.add_argument("--no-progress", action="store_true",
                           help="no progress bar (none either when the output is not a terminal)")
        if name == "loop":
            p.add_argument("--rigs", default=None, metavar="RIG[,RIG...]",
                           help="served virtual rigs: presets, or lagged2x (lagged with its dead time doubled, "
                                "--set latency=0.06) (default: lagged,noisy,lagged2x,study, those this version serves)")
            p.add_argument("--seeds", type=int, default=3, help="loop seeds per rig: --seed, --seed + 1, ... "
                           "(default 3)")
            p.add_argument("--iterations", type=int, default=3, help="loop iterations at most (default 3)")
            p.add_argument("--timesteps", type=int, default=100_000, help="training steps per iteration")
            p.add_argument("--episodes", type=int, default=10, help="deployment episodes per iteration (default 10)")
            p.add_argument("--episode-s", type=float, default=30.0, metavar="S",
                           help="seconds per deployment episode (default 30)")
            p.add_argument("--record-s", type=float, default=30.0, metavar="S",
                           help="seconds per identification experiment (default 30)")
            p.add_argument("--speed", type=float, default=1.0, metavar="X",
                           help="the served rigs' simulated seconds per wall second (default 1: real time)")
            p.add_argument("--diagnose", choices=("full", "quick", "off"), default="full",
                           help="the loop's --diagnose (default full)")
            p.add_argument("--ray", default=None, metavar="ADDRESS",
                           help="train two seeds per iteration as Ray Tune trials (the loop's --seeds 2 --ray)")
            p.add_argument("--work", type=Path, default=None, metavar="DIR",
                           help="keep every loop here, DIR/<rig>-seed<s>/ (default: a temporary folder)")
            p.add_argument("--resume", action="store_true",
                           help="continue (or only report, when finished) the loops already in --work")
        if name == "deploy":
            p.add_argument("--firmware", action="store_true",
                           help="through the Uno firmware in simavr (rig serve --firmware): frames/s at 115200 "
                                "baud, frame-period jitter and loop latency on the emulated clock")
        p.set_defaults(func=_run_later, bench_name=name)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--quick", action="store_true", help="a tiny configuration (smoke test)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def _run_sim(args) -> int:
    from s2r_sysid.sim.bench import BenchSimConfig, run_bench_sim

    opts = dict(json=args.json, seed=args.seed, nthread=args.nthread, repeats=args.repeats)
    config = BenchSimConfig.quick(**opts) if args.quick else BenchSimConfig(**opts)
    result = run_bench_sim(config)
    print(result.table())
    if args.json is not None:
        print(f"wrote {args.json}")
    return 0


def _run_later(args) -> int:
    module_name, func_name, config_name = LATER_BENCHES[args.bench_name]
    if args.bench_name == "deploy" and getattr(args, "firmware", False):
        module_name, func_name, config_name = ("s2r_sysid.deploy.firmware_bench", "run_bench_deploy_firmware",
                                               "BenchFirmwareConfig")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name in (module_name, module_name.rsplit(".", 1)[0]):
            raise S2RError(f"bench {args.bench_name} is not available in this version") from None
        raise
    run = getattr(module, func_name, None)
    config_cls = getattr(module, config_name, None)
    if run is None or config_cls is None:
        raise S2RError(f"bench {args.bench_name} is not available in this version")
    fields = {f.name for f in dataclasses.fields(config_cls)} if dataclasses.is_dataclass(config_cls) else set()
    given = {"json": args.json, "quick": args.quick, "seed": args.seed}
    given.update({k: getattr(args, k) for k in ("solver", "duration", "rigs", "seeds", "timesteps", "episodes",
                                                 "work", "policies", "preset", "workers", "iterations",
                                                 "episode_s", "record_s", "speed", "diagnose", "ray", "resume")
                  if hasattr(args, k)})
    if hasattr(args, "no_progress"):
        given["progress"] = not args.no_progress
    config = config_cls(**{k: v for k, v in given.items() if k in fields})
    result = run(config)
    if hasattr(result, "table"):
        print(result.table())
    if args.json is not None:
        print(f"wrote {args.json}")
    return 0
