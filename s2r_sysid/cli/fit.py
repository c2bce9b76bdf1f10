"""``s2r-sysid fit LOGS... [--effects all|none|NAME,...] [--fix NAME=VALUE ...]
[--solver casadi|scipy] [--heldout LOGS...] [--out DIR] [--seed N]``"""

from __future__ import annotations

import argparse

from s2r_sysid.cli.common import existing_files
from s2r_sysid.params import parse_assignments


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="identify a rig from its logs (masses, friction, motor lag, latency, bias)",
                       description="Fit the analytic cart-pole with the chosen effects to contract logs "
                       "(multiple shooting over short windows; CasADi/IPOPT or scipy). Writes "
                       "identified.json (s2r-fit/1) and cartpole.identified.xml into --out.")
    p.add_argument("logs", nargs="+", metavar="LOGS", help="s2r-log/1 MCAP files")
    p.add_argument("--effects", default="all", help="all, none, or a comma-separated list of effects")
    p.add_argument("--fix", action="append", default=[], metavar="NAME=VALUE",
                   help="hold a parameter at a known value (repeatable, or comma-separated)")
    p.add_argument("--solver", choices=("casadi", "scipy"), default="casadi")
    p.add_argument("--heldout", nargs="+", default=[], metavar="LOGS", help="logs to score the fit on")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/fit-<timestamp>/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=float, default=0.5, metavar="S", help="window length, s (0.2-1)")
    p.add_argument("--max-iter", type=int, default=100, help="solver iterations per stage")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.identify.fit import FitConfig, run_fit

    config = FitConfig(
        logs=tuple(str(p) for p in existing_files(args.logs)),
        effects=args.effects,
        fix=tuple(parse_assignments(args.fix, what="--fix").items()),
        solver=args.solver,
        heldout=tuple(str(p) for p in existing_files(args.heldout)) if args.heldout else (),
        out=args.out,
        seed=args.seed,
        window_s=args.window,
        max_iter=args.max_iter,
    )
    run_fit(config)
    return 0
