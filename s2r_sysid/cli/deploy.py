"""``s2r-sysid deploy --port DEV [--baud B] --policy FILE|lqr:identified.json --log logs/run.mcap
[--episodes N] [--duration S]``: run a policy on the rig over the serial protocol.

Exit status (``docs/deploy.md``): 0 every episode ran its duration; 3 a safety stop (fall,
track limit, runner error, no command sent); 4 the line was lost; 2 refused input; 130
interrupted."""

from __future__ import annotations

import argparse


def add_runtime_options(p: argparse.ArgumentParser) -> None:
    """The options ``deploy`` and ``record`` share."""
    p.add_argument("--port", required=True, metavar="DEV",
                   help="serial device (/dev/ttyACM0, a pty from rig serve, or a pyserial URL)")
    p.add_argument("--baud", type=int, default=115200, help="(default: %(default)s)")
    p.add_argument("--log", required=True, metavar="FILE.mcap", help="the log to write (s2r-log/1)")
    p.add_argument("--episodes", type=int, default=1, help="(default: %(default)s)")
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="seconds per episode (default: %(default)s)")
    p.add_argument("--period", type=float, default=None, metavar="S",
                   help="frame period (record, and lqr: policies; default 0.02)")
    p.add_argument("--track-half-length", type=float, default=None, metavar="M",
                   help="the track's half length as you measured it: logged as measured (default: not logged)")
    p.add_argument("--track-limit", type=float, default=None, metavar="M",
                   help="stop an episode at |x| >= M (default 0.95 of the track half length: measured, else the "
                   "policy's, else 0.3 m)")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S",
                   help="no usable frame for S seconds: the line is lost, stop (default: %(default)s)")
    p.add_argument("--ack-timeout", type=float, default=0.25, metavar="S",
                   help="wait S seconds for a command's ACK before sending it again, 4 tries (default: %(default)s)")
    p.add_argument("--watchdog", type=int, default=500, metavar="MS",
                   help="the device's watchdog timeout (default: %(default)s)")
    p.add_argument("--deadband", type=float, default=0.0, metavar="U",
                   help="the device's deadband compensation, of full command (default: %(default)s)")
    p.add_argument("--reset", type=float, default=3.0, metavar="S",
                   help="pause between episodes (default: %(default)s)")
    p.add_argument("--clock", choices=("auto", "device"), default="auto",
                   help="the log's times: auto (the device's clock when a probe before the first episode shows it "
                   "off real time, else the host's) or device (always the device's: for a simulated or emulated "
                   "device whose speed varies, e.g. rig serve --firmware) (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="replace an existing log")


def config_from(args, **extra):
    from s2r_sysid.deploy.runtime import RuntimeConfig

    return RuntimeConfig(port=args.port, log=args.log, baud=args.baud, episodes=args.episodes,
                         duration=args.duration, track_limit=args.track_limit, timeout=args.timeout,
                         ack_timeout=args.ack_timeout, track_half_length=args.track_half_length,
                         watchdog_ms=args.watchdog, deadband=args.deadband, reset_s=args.reset, force=args.force,
                         period=args.period, clock=args.clock, **extra)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="run a policy on the rig over the serial line (the Pi runtime)",
                       description="Read sensor frames from the device (s2r-serial/1, docs/serial-protocol.md), "
                       "call the policy's runner on each and write the motor command; log everything in "
                       "s2r-log/1. The motor is stopped and the log finished on serial loss, the track or angle "
                       "limit, a runner error, Ctrl-C or SIGTERM. Exit status: 0 every episode ran its duration, "
                       "3 a safety stop, 4 the line was lost, 2 refused input, 130 interrupted.")
    p.add_argument("--policy", required=True, metavar="FILE",
                   help="policy.zip (policy.json beside it), or lqr:identified.json for the model-based LQR")
    p.add_argument("--angle-limit", type=float, default=0.6, metavar="RAD",
                   help="stop at |theta| beyond this (default: %(default)s)")
    add_runtime_options(p)
    p.set_defaults(func=_run)


def run_and_report(run, config, *, command: str) -> int:
    """Run ``run(config)``, write its config sidecar and print the summary; the exit status."""
    import sys

    from s2r_sysid.deploy.runtime import LineLostError
    from s2r_sysid.jsonio import write_config
    from s2r_sysid.outputs import check_output_file, sidecar

    check_output_file(sidecar(config.log), option="--log")
    try:
        result = run(config)
    except LineLostError as exc:
        print(f"s2r-sysid: error: {exc}", file=sys.stderr)
        return exc.exit_code
    write_config(sidecar(result.log), config, command=command)
    print(result.summary())
    return result.exit_code


def _run(args) -> int:
    from s2r_sysid.deploy.runtime import run_deploy

    return run_and_report(run_deploy, config_from(args, policy=args.policy, angle_limit=args.angle_limit),
                          command="deploy")
