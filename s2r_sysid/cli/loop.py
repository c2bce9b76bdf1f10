"""``s2r-sysid loop (--port DEV | --rig PRESET [--set P=V]) --out DIR [--target 0.95]
[--iterations 4] [--episodes 10] [--budget MINUTES] [--seeds N] [--ray ADDRESS] [--no-video]
[--resume]``: record, fit
and diagnose, check feasibility, train and deploy until the policy holds the rig."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from s2r_sysid.loop.run import DIAGNOSE_MODES
    from s2r_sysid.rig.presets import PRESET_NAMES

    p = sub.add_parser("loop", help="one command from a rig to a policy that holds it, or a reason why none can",
                       description="Each iteration: record identification experiments (then the policy's own "
                       "deployments), diagnose and fit all data so far, check with the reference LQR + Kalman in "
                       "simulation that the identified rig can be balanced at all (else stop and say what it would "
                       "need), train --randomize around the fit, deploy it; stop when the rig survival reaches "
                       "--target. Writes DIR/loop.json (s2r-loop/1) after every step and DIR/iter<k>/..., and when it "
                       "ends DIR/report.html with the overlay video of the last deployment. "
                       "Ctrl-C stops the motor safely and leaves a state --resume continues.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", metavar="DEV", help="the rig's serial device (or a pyserial URL)")
    where.add_argument("--rig", choices=PRESET_NAMES, metavar="PRESET",
                       help="serve this virtual rig on a pty and run the loop through it (the real serial path)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="--rig only: the served rig's simulated seconds per wall second (rig serve --speed; "
                        "default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="P=V", help="override a --rig truth parameter")
    p.add_argument("--out", required=True, metavar="DIR", help="the loop's folder (new, or with --resume)")
    p.add_argument("--target", type=float, default=0.95,
                   help="rig survival to stop at, in (0, 1] (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=4, help="(default: %(default)s)")
    p.add_argument("--episodes", type=int, default=10, help="deployment episodes per iteration (default: %(default)s)")
    p.add_argument("--episode-s", type=float, default=30.0, metavar="S",
                   help="seconds per deployment episode; surviving it counts (default: %(default)s)")
    p.add_argument("--record-s", type=float, default=30.0, metavar="S",
                   help="seconds per identification experiment (default: %(default)s)")
    p.add_argument("--budget", type=float, default=None, metavar="MINUTES",
                   help="stop before a step once this much wall time has gone (default: none)")
    p.add_argument("--seeds", type=int, default=1, help="training seeds per iteration; the best is deployed "
                   "(default: %(default)s)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the --seeds N trainings as Ray Tune trials: 'local' (an in-process Ray instance) or "
                        "HOST:PORT of a Ray cluster whose workers have s2r-sysid and see DIR (needs --seeds 2 or "
                        "more; default: none, one after the other here)")
    p.add_argument("--timesteps", type=int, default=100_000, help="training steps per seed (default: %(default)s)")
    p.add_argument("--diagnose", choices=DIAGNOSE_MODES, default="full",
                   help="full forward selection, quick (a few candidates, fewer windows) or off (fit every effect; "
                   "no shrink) (default: %(default)s)")
    p.add_argument("--no-diagnose", dest="diagnose", action="store_const", const="off",
                   help="same as --diagnose off")
    p.add_argument("--reset", type=float, default=3.0, metavar="S",
                   help="pause between episodes (default: %(default)s)")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S", help="(default: %(default)s)")
    p.add_argument("--track-half-length", type=float, default=None, metavar="M",
                   help="the measured track half length (default: --rig's own, else none)")
    p.add_argument("--period", type=float, default=None, metavar="S",
                   help="frame period the recordings ask for (default: --rig's own, else 0.02)")
    p.add_argument("--seed", type=int, default=0, help="(default: %(default)s)")
    p.add_argument("--force", action="store_true",
                   help="go on when a recorded log fails a data check (units, theta's sign), with a warning")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=True,
                   help="when the loop ends, render the last deployment with its fit's prediction overlaid "
                        "(render --overlay) into iter<k>/deploy/overlay.mp4 and show it in report.html; a machine "
                        "that cannot render gets a note, not an error (default: %(default)s)")
    p.add_argument("--video-s", type=float, default=10.0, metavar="S",
                   help="seconds of that video: the end of the first episode that fell, else of the first "
                        "(default: %(default)s)")
    p.add_argument("--clock", choices=("auto", "device"), default="auto",
                   help="the recordings' and deployments' log times: auto (the device's clock when a probe shows "
                   "it off real time, else the host's) or device (always the device's), as deploy --clock "
                   "(default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue the loop in --out")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.loop.run import LoopConfig, run_loop
    from s2r_sysid.params import parse_assignments

    config = LoopConfig(args.out, port=args.port, rig=args.rig, target=args.target, iterations=args.iterations,
                        episodes=args.episodes, budget_min=args.budget, seeds=args.seeds, resume=args.resume,
                        diagnose=args.diagnose, timesteps=args.timesteps, record_s=args.record_s,
                        episode_s=args.episode_s, reset_s=args.reset, seed=args.seed,
                        timeout=args.timeout, period=args.period, force=args.force,
                        track_half_length=args.track_half_length, speed=args.speed, ray=args.ray,
                        video=args.video, video_s=args.video_s, clock=args.clock,
                        overrides=parse_assignments(args.set, what="--set"))
    result = run_loop(config)
    print(result.summary())
    return 0 if result.decision == "target_reached" else 1
