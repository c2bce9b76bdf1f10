"""``s2r-sysid deploy --port DEV [--baud B] --policy FILE|lqr:identified.json --log logs/run.mcap
[--episodes N] [--duration S]``: run a policy on the rig over the serial protocol."""

from __future__ import annotations

import argparse


def add_runtime_options(p: argparse.ArgumentParser) -> None:
    """The options ``deploy`` and ``record`` share."""
    p.add_argument("--port", required=True, metavar="DEV",
                   help="serial device (/dev/ttyACM0, a pty from rig serve, or a pyserial URL)")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--log", required=True, metavar="FILE.mcap", help="the log to write (s2r-log/1)")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--duration", type=float, default=30.0, metavar="S", help="seconds per episode")
    p.add_argument("--period", type=float, default=None, metavar="S",
                   help="frame period (record, and lqr: policies; default 0.02)")
    p.add_argument("--track-limit", type=float, default=None, metavar="M",
                   help="stop an episode at |x| >= M (default 0.95 of the track half length)")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S",
                   help="no valid frame for S seconds: the line is lost, stop")
    p.add_argument("--watchdog", type=int, default=500, metavar="MS", help="the device's watchdog timeout")
    p.add_argument("--deadband", type=float, default=0.0, metavar="U",
                   help="the device's deadband compensation, of full command")
    p.add_argument("--reset", type=float, default=3.0, metavar="S", help="pause between episodes")
    p.add_argument("--force", action="store_true", help="replace an existing log")


def config_from(args, **extra):
    from s2r_sysid.deploy.runtime import RuntimeConfig

    return RuntimeConfig(port=args.port, log=args.log, baud=args.baud, episodes=args.episodes,
                         duration=args.duration, track_limit=args.track_limit, timeout=args.timeout,
                         watchdog_ms=args.watchdog, deadband=args.deadband, reset_s=args.reset, force=args.force,
                         period=args.period, **extra)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="run a policy on the rig over the serial line (the Pi runtime)",
                       description="Read sensor frames from the device (s2r-serial/1, docs/serial-protocol.md), "
                       "call the policy's runner on each and write the motor command; log everything in "
                       "s2r-log/1. The motor is stopped and the log finished on serial loss, the track or angle "
                       "limit, a runner error, Ctrl-C or SIGTERM.")
    p.add_argument("--policy", required=True, metavar="FILE",
                   help="policy.zip (policy.json beside it), or lqr:identified.json for the model-based LQR")
    p.add_argument("--angle-limit", type=float, default=0.6, metavar="RAD", help="stop at |theta| beyond this")
    add_runtime_options(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.deploy.runtime import run_deploy
    from s2r_sysid.jsonio import write_config
    from s2r_sysid.outputs import check_output_file, sidecar

    config = config_from(args, policy=args.policy, angle_limit=args.angle_limit)
    check_output_file(sidecar(config.log), option="--log")
    result = run_deploy(config)
    write_config(sidecar(result.log), config, command="deploy")
    print(result.summary())
    return 0
