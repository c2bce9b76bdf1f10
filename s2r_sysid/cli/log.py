"""``s2r-sysid log info`` and ``s2r-sysid log import``."""

from __future__ import annotations

import argparse
from pathlib import Path

from s2r_sysid.cli.common import write_config
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.importers import IMPORT_CONFIG, PRESETS, ImportConfig, parse_numbers, parse_pairs, run_import
from s2r_sysid.logio.info import InfoConfig, run_info


def _info(args) -> int:
    run_info(InfoConfig(files=tuple(Path(p) for p in args.files),
                        json=Path(args.json) if args.json else None))
    return 0


def _import(args) -> int:
    if args.preset is None and not args.map:
        raise S2RError("log import needs --map time=COL,x=COL,theta=COL,u=COL or --preset "
                       + "|".join(PRESETS))
    config = ImportConfig(
        csvs=tuple(Path(p) for p in args.csv), out=Path(args.out),
        mapping=parse_pairs(args.map, what="--map"),
        signs=parse_numbers(args.sign, what="--sign"),
        scales=parse_numbers(args.scale, what="--scale"),
        offsets=parse_numbers(args.offset, what="--offset"),
        rig=parse_pairs(args.rig, what="--rig"),
        preset=args.preset, check_signs=not args.no_sign_check, delimiter=args.delimiter, force=args.force,
        check_units=not args.no_unit_check,
    )
    results = run_import(config)
    write_config(Path(args.out) / IMPORT_CONFIG, config.resolved(), command="log import")
    bad = 0
    for r in results:
        checks = ", ".join(f"{c.quantity} {c.verdict}" for c in r.checks) or "not checked"
        print(f"{r.source} -> {r.out}: {r.rows} rows, {r.duration_s:.3g} s; sign checks: {checks}")
        for w in r.warnings:
            print(f"  WARNING {w}")
        bad += bool(r.contradicted)
    print(f"imported {len(results)} files into {args.out}"
          + (f"; {bad} contradict the sign mapping (see warnings)" if bad else ""))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("log", help="inspect and import contract logs (s2r-log/1)",
                              description="Inspect s2r-log/1 MCAP logs and import CSV recordings.")
    sub = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND")
    sub.required = True

    pi = sub.add_parser("info", help="what is in a log, and what looks wrong",
                        description="Per file: duration, episodes, message counts and rates, timing "
                                    "gaps and jitter, value ranges, rig metadata, suspicious content.")
    pi.add_argument("files", nargs="+", metavar="FILE", help="MCAP log files")
    pi.add_argument("--json", metavar="FILE", help="also write the summary as JSON")
    pi.set_defaults(func=_info)

    pm = sub.add_parser("import", help="convert CSV recordings to contract logs",
                        formatter_class=argparse.RawDescriptionHelpFormatter,
                        description="Convert CSV recordings to s2r-log/1 logs, one MCAP per CSV.\n"
                                    "Each value becomes sign * scale * raw + offset (SI units).\n"
                                    "The mapping is checked against physics (see docs/log-format.md).")
    pm.add_argument("csv", nargs="+", metavar="CSV", help="CSV files ('#' lines are comments)")
    pm.add_argument("--map", action="append", metavar="FIELD=COL,...",
                    help="columns: time, x, theta, u required; x_dot, theta_dot and others optional")
    pm.add_argument("--sign", action="append", metavar="FIELD=-1,...", help="sign flips")
    pm.add_argument("--scale", action="append", metavar="FIELD=FACTOR,...", help="unit factors, e.g. x=0.001")
    pm.add_argument("--offset", action="append", metavar="FIELD=VALUE,...",
                    help="added after sign and scale, e.g. theta=3.14159 if 0 is hanging")
    pm.add_argument("--rig", action="append", metavar="KEY=VALUE,...", help="rig metadata")
    pm.add_argument("--preset", choices=sorted(PRESETS), help="a known source (ini: the INI Zurich recordings)")
    pm.add_argument("--delimiter", default=",", help="CSV delimiter (default ,)")
    pm.add_argument("--no-sign-check", action="store_true", help="skip the physics sign check")
    pm.add_argument("--no-unit-check", action="store_true",
                    help="import values that look like millimetres, degrees, an unnormalised u or time in ms "
                         "(refused by default, with the --scale that fixes them); fit, compare and diagnose "
                         "then refuse the log unless --force")
    pm.add_argument("--out", required=True, metavar="DIR", help="output folder")
    pm.add_argument("--force", action="store_true", help="replace existing logs in --out")
    pm.set_defaults(func=_import)
