"""``s2r-sysid record --port DEV --experiment swing|step|chirp --log FILE [--params identified.json]
[--zero hanging|upright]``: record a system-identification experiment on the rig, without a policy."""

from __future__ import annotations

import argparse

from s2r_sysid.cli.deploy import add_runtime_options, config_from


def register(sub: argparse._SubParsersAction) -> None:
    from s2r_sysid.deploy.runtime import RECORD_ZERO, ZERO_ANGLES
    from s2r_sysid.rig.experiments import EXCITATIONS

    defaults = ", ".join(f"{k} {v}" for k, v in RECORD_ZERO.items())
    p = sub.add_parser("record", help="record an identification experiment on the rig over the serial line",
                       description="Drive the device with one of rig run's excitations (PRBS swing, steps or a "
                       "chirp, each under a PD hold of the cart near the centre) and log it in s2r-log/1, ready "
                       "for s2r-sysid fit. Safe stop and exit status as for deploy.")
    p.add_argument("--experiment", required=True, choices=EXCITATIONS)
    p.add_argument("--params", default=None, metavar="FILE",
                   help="identified.json: the position hold's gains from it (default: the nominal model)")
    p.add_argument("--zero", default=None, choices=tuple(ZERO_ANGLES),
                   help="which way the pole is held still at ZERO, the start of each episode: the log's theta is "
                   f"then pi (hanging) or 0 (upright) there (default per experiment: {defaults})")
    p.add_argument("--seed", type=int, default=0, help="(default: %(default)s)")
    add_runtime_options(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.cli.deploy import run_and_report
    from s2r_sysid.deploy.runtime import run_record

    config = config_from(args, experiment=args.experiment, params=args.params, seed=args.seed, zero=args.zero)
    return run_and_report(run_record, config, command="record")
