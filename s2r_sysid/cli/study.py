"""``s2r-sysid study frontier|hyper|delay|noise|track|final [--seeds N] [--ray ADDRESS|local]
[--quick] [--out DIR] [--json FILE] [--reuse TRIALS.JSONL]``"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = {
    "frontier": "survival of a randomised DQN policy and an LQR + Kalman reference against frame period, "
                "latency and theta noise",
    "hyper": "learning rate, gamma and epsilon sweeps around the reference study's DQN",
    "delay": "0-6 steps of delay, with the study's plain observation and with the model-based predictor",
    "noise": "measurement noise 0-0.05",
    "track": "track half-length 2.4, 1.2, 0.6 and 0.3 m",
    "final": "the study's final policy: 1 step of delay, 0.05 noise, a 0.6 m track",
}


def register(sub: argparse._SubParsersAction) -> None:
    from s2r_sysid.processes import default_workers

    p = sub.add_parser("study", help="the reference study's sweeps and the frame-period frontier",
                       description="Reproduce the reference study's experiments, each a set of DQN trainings "
                       "scored on fresh episodes, with several seeds; trials run on a local process pool or "
                       "on Ray Tune (--ray).")
    studies = p.add_subparsers(dest="study", metavar="STUDY")
    studies.required = True
    for name, text in HELP.items():
        s = studies.add_parser(name, help=text, description=text)
        s.add_argument("--seeds", type=int, default=None, help="training seeds per setting (default 3; --quick 1)")
        s.add_argument("--seed", type=int, default=0, help="first seed")
        s.add_argument("--timesteps", type=int, default=None,
                       help="training steps per trial (default 50000; --quick 1000)")
        s.add_argument("--episodes", type=int, default=None,
                       help=f"scoring episodes of 10 s per trial (default {10 if name == 'frontier' else 20}; "
                            "--quick 2 of 2 s)")
        s.add_argument("--preset", choices=("study", "tuned"), default=None,
                       help="DQN hyperparameters (default: study for hyper, tuned otherwise)")
        s.add_argument("--workers", type=int, default=default_workers(),
                       help="trials at once (default: one per core; 1: in this process)")
        s.add_argument("--ray", default=None, metavar="ADDRESS|local",
                       help="run each trial as a Ray Tune trial on this cluster ('local': start one here)")
        s.add_argument("--quick", action="store_true",
                       help="a tiny sweep: first and last values, 1 seed, 1000 steps, 2 scoring episodes of 2 s "
                            "(frontier: periods 0.02,0.4); options given explicitly win")
        s.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/study-<name>-<time>/)")
        s.add_argument("--json", default=None, metavar="FILE", help="also write the result JSON here")
        s.add_argument("--reuse", default=None, metavar="TRIALS.JSONL",
                       help="take identical trials from an earlier (or interrupted) run's trials.jsonl")
        s.add_argument("--no-progress", action="store_true",
                       help="no progress bar (none either when the output is not a terminal)")
        if name == "frontier":
            s.add_argument("--params", default=None, metavar="FILE",
                           help="identified.json (s2r-fit/1): the truth (default: models/cartpole.xml)")
            s.add_argument("--periods", default=None, metavar="S,S,...",
                           help="frame periods, s (default 0.02,0.05,0.1,0.2,0.3,0.4,0.5; --quick 0.02,0.4)")
            s.add_argument("--theta-noise", default=None, metavar="RAD,RAD", help="theta noise std (default 0.002,0.02)")
            s.add_argument("--actions", type=int, default=None, help="command levels of the policy (default 7)")
            s.add_argument("--track-half-length", type=float, default=None, metavar="M",
                           help="cart travel each way, m (default 0.6, or the fit's)")
        s.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.params import parse_floats
    from s2r_sysid.study.sweeps import StudyConfig, default_study_dir, run_study

    extra = {}
    if args.study == "frontier":
        if args.periods:
            extra["periods"] = parse_floats(args.periods, what="--periods", unit="seconds", example="0.02,0.4")
        if args.theta_noise:
            extra["theta_noise"] = parse_floats(args.theta_noise, what="--theta-noise", unit="rad",
                                                example="0.002,0.02")
        extra.update(params=Path(args.params) if args.params else None, actions=args.actions,
                     track_half_length=args.track_half_length)
    config = StudyConfig(study=args.study, out=Path(args.out) if args.out else default_study_dir(args.study),
                         seeds=args.seeds, seed=args.seed, timesteps=args.timesteps, episodes=args.episodes,
                         preset=args.preset, workers=args.workers, ray=args.ray, quick=args.quick,
                         json=Path(args.json) if args.json else None,
                         reuse=Path(args.reuse) if args.reuse else None, progress=not args.no_progress,
                         **extra)
    run_study(config)
    return 0
