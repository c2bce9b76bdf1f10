"""``s2r-sysid rig run``: the virtual rig; ``rig serve``: the virtual rig as an ``s2r-serial/1`` device."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

from s2r_sysid.cli.common import write_config
from s2r_sysid.errors import S2RError
from s2r_sysid.outputs import check_output_file, sidecar
from s2r_sysid.params import parse_assignments
from s2r_sysid.rig.engine import ENGINES
from s2r_sysid.rig.experiments import EXPERIMENTS
from s2r_sysid.rig.presets import PRESET_NAMES
from s2r_sysid.rig.run import DEFAULT_START_NS, RigConfig, simulate


def config_path(out: Path) -> Path:
    """``OUT.mcap.config.json`` beside ``OUT.mcap`` (``outputs.sidecar``)."""
    return sidecar(out)


def _run(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".mcap":
        raise S2RError(f"--out {args.out}: the log must be a .mcap file")
    config = RigConfig(
        out=out, preset=args.preset, experiment=args.experiment, duration=args.duration,
        seed=args.seed, overrides=parse_assignments(args.set or (), what="--set"),
        effects=args.effects, engine=args.engine, start_time_ns=args.start_time, raw=args.raw,
        metadata_error=args.metadata_error, force=args.force,
        metadata_scale=parse_assignments(args.metadata_scale or (), what="--metadata-scale"),
    )
    check_output_file(config_path(out), option="--out")
    result = simulate(config)
    write_config(config_path(out), config, command="rig run")
    reasons = Counter(f"{a}->{b}" for a, b, _ in result.episodes)
    print(f"wrote {result.path}: {len(result.episodes)} episodes "
          f"({', '.join(f'{k} x{v}' for k, v in sorted(reasons.items()))}), "
          f"{result.measurements} frames, {result.commands} commands, "
          f"effects: {', '.join(result.active_effects) or 'none'}; {result.wall_s:.2f} s")
    return 0


def _serve_firmware(args) -> int:
    from s2r_sysid.rig.firmware import Fault, FirmwareConfig, serve_firmware_in_thread

    for flag, value, default in (("--port", args.port, None), ("--noise", args.noise, 0.0),
                                 ("--drop", args.drop, 0.0), ("--disconnect-after", args.disconnect_after, None)):
        if value != default:
            raise S2RError(f"{flag} {value}: not with --firmware (the firmware's own line is served on a new pty)")
    config = FirmwareConfig(args.preset, elf=Path(args.firmware) if args.firmware else None, seed=args.seed,
                            speed=args.speed, gyro_bias=args.gyro_bias,
                            faults=tuple(Fault.parse(f) for f in args.fault or ()))
    handle = serve_firmware_in_thread(config)
    try:
        print(f"serving preset {config.preset} through the firmware on {handle.path}", flush=True)
        while handle.running:
            handle.join(0.2)
    except KeyboardInterrupt:
        handle.stop()
        stats = handle.join(10.0)
        if stats is not None:
            print(f"rig serve --firmware: {stats.summary()}", file=sys.stderr, flush=True)
        raise
    stats = handle.join()
    print(f"rig serve --firmware: {stats.summary()}", file=sys.stderr, flush=True)
    return 0


def _serve(args) -> int:
    from s2r_sysid.rig.serve import ServeConfig, serve_in_thread

    if args.firmware is not None:
        return _serve_firmware(args)
    for flag, value in (("--fault", args.fault), ("--gyro-bias", args.gyro_bias)):
        if value:
            raise S2RError(f"{flag}: only with --firmware")
    config = ServeConfig(args.preset, seed=args.seed, noise=args.noise, drop=args.drop,
                         disconnect_after=args.disconnect_after, speed=args.speed, port=args.port,
                         overrides=parse_assignments(args.set or (), what="--set"))
    handle = serve_in_thread(config)
    try:
        print(f"serving preset {config.preset} on {handle.path}", flush=True)
        while handle.running:
            handle.join(0.2)  # short joins: Ctrl-C and SIGTERM arrive between them
    except KeyboardInterrupt:
        handle.stop()
        stats = handle.join(5.0)
        if stats is not None:
            print(f"rig serve: {stats.summary()}", file=sys.stderr, flush=True)
        raise
    stats = handle.join()
    print(f"rig serve: {stats.summary()}", file=sys.stderr, flush=True)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("rig", help="the virtual rig: simulate a physical cart-pole, write logs",
                              description="A simulated physical rig that writes s2r-log/1 logs.")
    sub = p.add_subparsers(dest="rig_command", metavar="SUBCOMMAND")
    sub.required = True
    r = sub.add_parser("run", help="simulate an experiment on a preset rig",
                       description="Simulate a physical rig (truth parameters, active effects, sensors) "
                                   "under an experiment and write a contract log. Presets: study "
                                   "(the reference study's rig), bench (a well-built 50 Hz rig), ideal.")
    r.add_argument("--preset", required=True, choices=PRESET_NAMES, help="the rig")
    r.add_argument("--set", action="append", metavar="PARAM=VALUE",
                   help="override a truth parameter (repeatable, comma-separated allowed)")
    r.add_argument("--effects", metavar="all|none|a,b", help="active effects instead of the preset's")
    r.add_argument("--experiment", default="mixed", choices=EXPERIMENTS, help="what the controller does")
    r.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds of log time")
    r.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (same seed, same file)")
    r.add_argument("--engine", default="mujoco", choices=ENGINES, help="physics engine")
    r.add_argument("--start-time", type=int, default=DEFAULT_START_NS, metavar="NS",
                   help="log_time of the first message, ns")
    r.add_argument("--raw", action="store_true", help="also log /cartpole/raw serial lines")
    r.add_argument("--metadata-error", type=float, default=0.0, metavar="FRACTION",
                   help="the builder's relative error on hand-measured metadata (masses, length, force), "
                        "e.g. 0.03; the truth_* keys stay exact")
    r.add_argument("--metadata-scale", action="append", metavar="KEY=FACTOR",
                   help="a hand-measured metadata value the builder got wrong, e.g. mass_cart_kg=1.2 (a scale "
                        "reading 20%% high); the truth_* keys stay exact")
    r.add_argument("--out", required=True, metavar="FILE.mcap", help="output log")
    r.add_argument("--force", action="store_true", help="replace an existing file at --out")
    r.set_defaults(func=_run)

    s = sub.add_parser("serve", help="the virtual rig as a serial device (s2r-serial/1) on a pty",
                       description="Serve a preset rig as an s2r-serial/1 device: on a new pseudo-terminal "
                                   "(--pty, the default; its /dev/pts path is printed) or an existing serial "
                                   "port (--port). Runs until Ctrl-C, SIGTERM, the peer hanging up, or "
                                   "--disconnect-after. Times in the protocol are simulated time (--speed).")
    s.add_argument("--preset", required=True, choices=PRESET_NAMES, help="the rig")
    where = s.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (default)")
    where.add_argument("--port", metavar="DEV", help="serve on this existing serial device")
    s.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (physics, sensors, line faults)")
    s.add_argument("--set", action="append", metavar="PARAM=VALUE",
                   help="override a truth parameter of the preset (repeatable; an effect's parameter switches "
                        "the effect on), as in rig run")
    s.add_argument("--noise", type=float, default=0.0, metavar="RATE",
                   help="probability per line sent of corrupting it (and RATE/10 of a burst of garbage bytes)")
    s.add_argument("--drop", type=float, default=0.0, metavar="RATE", help="probability per frame of not sending it")
    s.add_argument("--disconnect-after", type=float, default=None, metavar="S",
                   help="close the line S s (wall time) after the first START")
    s.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="simulated seconds per wall second, in (0, 100], 1 or more than 5%% from it (with "
                        "--firmware: at most this; simavr may be slower); deploy and record then log on the "
                        "device's clock")
    s.add_argument("--firmware", nargs="?", const="", default=None, metavar="ELF",
                   help="run the Uno firmware in simavr (firmware/hil/) on the rig's physics: ELF, or "
                        "firmware/build/s2r_uno.elf built with make -C firmware")
    s.add_argument("--fault", action="append", metavar="KIND@T[+D]",
                   help="with --firmware: a fault T s (emulated) after the first START, for D s: imu_nack, "
                        "imu_stall, echo_neg, echo_pos, spikes, reset, mute (the host's bytes are lost)")
    s.add_argument("--gyro-bias", type=float, default=None, metavar="RAD_S",
                   help="with --firmware: the MPU6050's gyro bias (default: the preset's, else 0.001)")
    s.set_defaults(func=_serve)
