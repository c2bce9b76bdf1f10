"""``s2r-sysid train [--randomize] [--params identified.json | --model gymnasium|nominal]
[--timesteps N] [--envs N] [--seed S] [--preset study|tuned] [--dr FILE] [--actions N]
[--latency S] [--effects LIST] [--sensor-noise X,THETA] [--track-half-length M] [--hp NAME=VALUE] [--out DIR]``"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a DQN policy on the (identified) MuJoCo cart-pole",
                       description="stable-baselines3 DQN on s2r_sysid/CartPoleMuJoCo-v0 seen through the rig's "
                       "eyes (estimated, model-predicted state from measured x and theta). Writes policy.zip, "
                       "policy.json (s2r-policy/1), train.config.json and the training curve into --out.")
    p.add_argument("--params", default=None, metavar="FILE", help="identified.json (s2r-fit/1) to train on")
    p.add_argument("--model", choices=("gymnasium", "nominal", "identified"), default=None,
                   help="without --params: gymnasium (CartPole-v1 constants) or nominal (models/cartpole.xml)")
    p.add_argument("--randomize", action="store_true",
                   help="domain randomisation around the model's values (the fit's std, widened)")
    p.add_argument("--dr", default=None, metavar="FILE", help="randomisation file (s2r-dr/1) instead of the default")
    p.add_argument("--timesteps", type=int, default=None,
                   help="training steps (default: the --budget-s budget at the frame period)")
    p.add_argument("--budget-s", type=float, default=None, metavar="S",
                   help="training budget in simulated seconds, steps = S / frame period (default 4000 s, within "
                        "50000-300000 steps: 200000 at 20 ms frames)")
    p.add_argument("--envs", type=int, default=1, help="vectorised environments")
    p.add_argument("--seed", type=int, default=0, help="the (first) seed")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="train N seeds (--seed .. --seed + N - 1) in parallel, each in --out/seed-S/, and keep the "
                        "one that balances best on held-out randomised episodes none of them trained on")
    p.add_argument("--workers", type=int, default=None,
                   help="with --seeds N: processes at once (default: one per core, at most N; 1: in this process)")
    p.add_argument("--select-episodes", type=int, default=20, metavar="N",
                   help="with --seeds N: held-out episodes that pick the best seed (default 20)")
    p.add_argument("--ray", default=None, metavar="ADDRESS|local",
                   help="with --seeds N: each seed a Ray Tune trial on this cluster ('local': start one here) "
                        "instead of the process pool")
    p.add_argument("--preset", choices=("study", "tuned"), default="tuned", help="DQN hyperparameters")
    p.add_argument("--actions", type=int, default=2, help="command levels evenly spaced in [-1, 1] (2: bang-bang)")
    p.add_argument("--control-period", type=float, default=None, metavar="S",
                   help="frame period, s (default: the fit's logs' control_period_s, else their median frame "
                        "interval; 0.02 without --params or when the logs are not at hand)")
    p.add_argument("--history", type=int, default=3, help="past commands in the observation")
    p.add_argument("--predictor", choices=("model", "none"), default="model",
                   help="predict the state over the model's dead time and motor lag (default) or not")
    p.add_argument("--estimator", choices=("difference", "kalman"), default="difference",
                   help="the state estimate the policy sees: backward differences (default) or a Kalman filter "
                        "on the model")
    p.add_argument("--estimator-noise", default=None, metavar="X,THETA",
                   help="the Kalman filter's measurement noise std of x (m) and theta (rad) (default: the fit's "
                        "residual scale; --sensor-noise stays the training environment's noise)")
    p.add_argument("--checkpoint-every", type=int, default=25_000, metavar="STEPS")
    p.add_argument("--eval-every", type=int, default=10_000, metavar="STEPS",
                   help="score the greedy policy on fixed training-environment episodes this often and keep "
                        "the best (0: keep the last)")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation (default 10)")
    p.add_argument("--target-survival", type=float, default=0.95, metavar="SHARE",
                   help="the evaluation gate: the policy passes when this share of the evaluation episodes lasts "
                        "to the end (default 0.95); training stops at the first evaluation that passes")
    p.add_argument("--no-early-stop", action="store_true",
                   help="train the whole budget even after an evaluation passed (the best weights are kept)")
    p.add_argument("--latency", type=float, default=None, metavar="S",
                   help="actuator dead time, s, instead of the model's (0: none); the predictor knows it")
    p.add_argument("--effects", default=None, metavar="LIST",
                   help="effects switched on instead of the model's: all, none or names, at the model's values")
    p.add_argument("--sensor-noise", default=None, metavar="X,THETA",
                   help="Gaussian measurement noise std of x (m) and theta (rad) of the training environment "
                        "(with --randomize: in every episode, instead of the randomisation file's ranges)")
    p.add_argument("--track-half-length", type=float, default=None, metavar="M",
                   help="cart travel each way, m, instead of the model's")
    p.add_argument("--hp", action="append", default=[], metavar="NAME=VALUE",
                   help="override a DQN hyperparameter of the preset (learning_rate, gamma, "
                        "exploration_initial_eps, exploration_final_eps, exploration_fraction); repeatable")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/train-<timestamp>/)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.params import parse_assignments, parse_floats
    from s2r_sysid.randomize.train import TrainConfig, default_train_dir, run_train

    config = TrainConfig(
        out=Path(args.out) if args.out else default_train_dir(),
        params=Path(args.params) if args.params else None, model=args.model, randomize=args.randomize,
        timesteps=args.timesteps, budget_s=args.budget_s, envs=args.envs, seed=args.seed, seeds=args.seeds,
        workers=args.workers, select_episodes=args.select_episodes, ray=args.ray, preset=args.preset,
        dr=Path(args.dr) if args.dr else None, actions=args.actions, control_period=args.control_period,
        history=args.history, predictor=args.predictor, estimator=args.estimator,
        estimator_noise=parse_floats(args.estimator_noise, what="--estimator-noise", example="0.001,0.002")
        if args.estimator_noise else None, checkpoint_every=args.checkpoint_every,
        eval_every=args.eval_every, eval_episodes=args.eval_episodes, target_survival=args.target_survival,
        stop_early=not args.no_early_stop,
        resume=args.resume, progress=not args.no_progress, latency=args.latency, effects=args.effects,
        sensor_noise=parse_floats(args.sensor_noise, what="--sensor-noise", example="0.001,0.002") if args.sensor_noise else None,
        track_half_length=args.track_half_length, hyperparameters=parse_assignments(args.hp, what="--hp"))
    run_train(config)
    return 0
