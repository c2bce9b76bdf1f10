"""``s2r-sysid record --port DEV --experiment swing|step|chirp --log FILE [--params identified.json]``:
record a system-identification experiment on the rig, without a policy."""

from __future__ import annotations

import argparse

from s2r_sysid.cli.deploy import add_runtime_options, config_from


def register(sub: argparse._SubParsersAction) -> None:
    from s2r_sysid.rig.experiments import EXCITATIONS

    p = sub.add_parser("record", help="record an identification experiment on the rig over the serial line",
                       description="Drive the device with one of rig run's excitations (PRBS swing, steps or a "
                       "chirp, each under a PD hold of the cart near the centre) and log it in s2r-log/1, ready "
                       "for s2r-sysid fit. Safe stop as for deploy.")
    p.add_argument("--experiment", required=True, choices=EXCITATIONS)
    p.add_argument("--params", default=None, metavar="FILE",
                   help="identified.json: the position hold's gains from it (default: the nominal model)")
    p.add_argument("--seed", type=int, default=0)
    add_runtime_options(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.deploy.runtime import run_record
    from s2r_sysid.jsonio import write_config
    from s2r_sysid.outputs import check_output_file, sidecar

    config = config_from(args, experiment=args.experiment, params=args.params, seed=args.seed)
    check_output_file(sidecar(config.log), option="--log")
    result = run_record(config)
    write_config(sidecar(result.log), config, command="record")
    print(result.summary())
    return 0
