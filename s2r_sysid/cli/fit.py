"""``s2r-sysid fit LOGS... [--effects all|none|NAME,...] [--fix NAME=VALUE ...]
[--prior NAME=VALUE+-STD|NAME=VALUE+-PCT% ...] [--rig-metadata FILE] [--std-method cluster|white]
[--solver casadi|scipy] [--heldout LOGS...] [--x-weight W] [--out DIR] [--seed N]``"""

from __future__ import annotations

import argparse
import sys

from s2r_sysid.cli.common import disjoint_heldout, existing_files
from s2r_sysid.params import parse_assignments


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="identify a rig from its logs (masses, friction, motor lag, latency, bias)",
                       description="Fit the analytic cart-pole with the chosen effects to contract logs "
                       "(multiple shooting over short windows; CasADi/IPOPT or scipy). Writes "
                       "identified.json (s2r-fit/1) and cartpole.identified.xml into --out.")
    p.add_argument("logs", nargs="+", metavar="LOGS", help="s2r-log/1 MCAP files")
    p.add_argument("--effects", default="all", help="all, none, or a comma-separated list of effects")
    p.add_argument("--fix", action="append", default=[], metavar="NAME=VALUE",
                   help="hold a parameter at an exact value (repeatable, or comma-separated)")
    p.add_argument("--prior", action="append", default=[], metavar="NAME=VALUE+-STD",
                   help="a measured value with its uncertainty, e.g. mass_cart=0.62+-0.03 or mass_cart=0.62+-5%% "
                        "(repeatable); replaces the rig metadata's prior for that parameter (default priors: "
                        "metadata masses and force +-5%%, length +-2%%)")
    p.add_argument("--rig-metadata", default=None, metavar="FILE",
                   help="a JSON object of rig metadata keys (mass_cart_kg, mass_pole_kg, pole_length_m, "
                        "force_max_n, track_half_length_m, control_period_s; others are refused) that replaces "
                        "the logs' records")
    p.add_argument("--std-method", choices=("cluster", "white"), default="cluster",
                   help="standard deviations: cluster-robust over blocks of windows (default) or white residuals")
    p.add_argument("--solver", choices=("casadi", "scipy", "mujoco"), default="casadi")
    p.add_argument("--heldout", nargs="+", default=[], metavar="LOGS", help="logs to score the fit on")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/fit-<timestamp>/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=float, default=0.5, metavar="S", help="window length, s (0.2-1)")
    p.add_argument("--x-weight", type=float, default=1.0, metavar="W",
                   help="weight of the cart position's residuals against the pole angle's, each first divided "
                        "by its noise level (0.01-100; default 1)")
    p.add_argument("--max-iter", type=int, default=100, help="solver iterations per stage")
    p.add_argument("--force", action="store_true",
                   help="go on when a log fails a data check (millimetres, degrees, |u| > 1, time in ms, a "
                        "flipped theta sign), with a warning")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.effects import default_catalogue
    from s2r_sysid.identify.priors import parse_priors, read_rig_metadata

    priors = parse_priors(args.prior, catalogue=default_catalogue())
    if args.rig_metadata is not None:
        read_rig_metadata(args.rig_metadata)  # checked before any work
    from s2r_sysid.identify.fit import FitConfig, run_fit
    logs = tuple(str(p) for p in existing_files(args.logs))
    heldout = tuple(str(p) for p in existing_files(args.heldout)) if args.heldout else ()
    disjoint_heldout(logs, heldout)
    config = FitConfig(
        logs=logs,
        effects=args.effects,
        fix=tuple(parse_assignments(args.fix, what="--fix").items()),
        solver=args.solver,
        heldout=heldout,
        out=args.out,
        seed=args.seed,
        window_s=args.window,
        max_iter=args.max_iter,
        priors=tuple((k, v.mean, v.std) for k, v in priors.items()),
        rig_metadata=args.rig_metadata,
        std_method=args.std_method,
        force=args.force,
        x_weight=args.x_weight,
    )
    from s2r_sysid.identify.result import FitStatus

    result = run_fit(config)
    if result.status is FitStatus.FAILED:
        why = next((n[len("FAILED: "):] for n in result.notes if n.startswith("FAILED: ")), "the solver failed")
        print(f"s2r-sysid: fit FAILED: {why}", file=sys.stderr)
        return 1
    return 0
