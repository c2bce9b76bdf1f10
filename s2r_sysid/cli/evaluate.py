"""``s2r-sysid evaluate --policy DIR/policy.zip (--rig PRESET [--set P=V ...] | --params identified.json)
[--episodes N] [--duration S] [--seed S] [--json FILE]``"""

from __future__ import annotations

import argparse
from pathlib import Path

from s2r_sysid.params import parse_assignments


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="how long a policy balances a virtual rig or an identified model",
                       description="Drive a policy through its runner (raw measurements in, command out) on a "
                       "virtual rig preset or an identified MuJoCo model; reports the balance-time "
                       "distribution, the survival rate at --duration and the causes of episode ends.")
    p.add_argument("--policy", required=True, metavar="FILE", help="policy.zip (policy.json beside it)")
    p.add_argument("--rig", default=None, metavar="PRESET", help="a virtual-rig preset")
    p.add_argument("--set", action="append", default=[], metavar="P=V", help="override a rig parameter (with --rig)")
    p.add_argument("--params", default=None, metavar="FILE", help="identified.json: evaluate on that model")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--duration", type=float, default=10.0, metavar="S")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, metavar="FILE", help="write the evaluation as JSON")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.deploy.evaluate import EvaluateConfig, run_evaluate

    config = EvaluateConfig(policy=Path(args.policy), rig=args.rig,
                            overrides=parse_assignments(args.set, what="--set"),
                            params=Path(args.params) if args.params else None, episodes=args.episodes,
                            duration=args.duration, seed=args.seed,
                            json=Path(args.json) if args.json else None)
    run_evaluate(config)
    return 0
