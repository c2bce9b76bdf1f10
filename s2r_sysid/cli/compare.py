"""``s2r-sysid compare LOGS... [--params identified.json] [--model NAME=FILE] [--model arx] [--model ensemble
[--members K] [--seed N]] [--train LOGS...] [--stretch S] [--stretch-tilt P] [--max-gap F] [--json FILE] [--plots DIR]``"""

from __future__ import annotations

import argparse

from s2r_sysid.cli.common import existing_files
from s2r_sysid.errors import S2RError
from s2r_sysid.params import parse_floats


def _horizons(text: str) -> tuple[float, ...]:
    return parse_floats(text, what="--horizons", unit="seconds", example="0.1,0.5,1")


def register(sub: argparse._SubParsersAction) -> None:
    from s2r_sysid.diagnose.compare import DEFAULT_HORIZONS
    from s2r_sysid.identify.score import INIT_SPAN_S
    from s2r_sysid.identify.windows import GAP_FACTOR

    p = sub.add_parser("compare", help="score gymnasium, gymnasium_rig, nominal and identified models on real logs",
                       description="Simulate every model open loop under the logged commands from each window's "
                       "estimated initial state, and report RMSE, NRMSE fit % (MATLAB compare) and k-step-ahead "
                       "error of x and theta for horizons from 0.1 to 2 s.")
    p.add_argument("logs", nargs="+", metavar="LOGS", help="s2r-log/1 MCAP files (one rig)")
    p.add_argument("--params", default=None, metavar="FILE", help="identified.json (s2r-fit/1): adds 'identified'")
    p.add_argument("--model", action="append", default=[], metavar="NAME=FILE|arx|ensemble",
                   help="also score the s2r-fit/1 file FILE as model NAME (repeatable); '--model arx': the "
                        "black-box ARX anchor (ridge least squares on x and theta increments with sin(theta) and "
                        "cos(theta) u regressors, orders and lambda by cross-validation on the --train logs), "
                        "scored on the same windows: what the data alone can predict; '--model ensemble' (with "
                        "--params): the identified model with process noise on the accelerations, its intensities "
                        "chosen by CRPS on the --train logs, scored as the mean of --members runs "
                        "(identified_ensemble)")
    p.add_argument("--train", nargs="+", default=[], metavar="LOGS",
                   help="the training logs of --model arx and --model ensemble (needed by them; not among LOGS)")
    p.add_argument("--members", type=int, default=64, metavar="K",
                   help="--model ensemble: runs averaged (default 64)")
    p.add_argument("--seed", type=int, default=0, metavar="N",
                   help="seed of --model arx's cross-validation folds and --model ensemble's draws (default 0)")
    p.add_argument("--json", default=None, metavar="FILE", help="write the scores as JSON")
    p.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--horizons", default=",".join(f"{h:g}" for h in DEFAULT_HORIZONS), metavar="S,S,...",
                   help="horizons, s (the longest is the window length)")
    p.add_argument("--stride", type=float, default=0.5, metavar="S",
                   help="one window every S seconds (0: back to back)")
    p.add_argument("--stretch", type=float, default=INIT_SPAN_S, metavar="S",
                   help="initial-state stretch: each window's initial state is fitted to its first S seconds "
                        "of measurements (at least 2 intervals), then every model runs open loop "
                        f"(default {INIT_SPAN_S:g})")
    p.add_argument("--stretch-tilt", type=float, default=0.0, metavar="P",
                   help="the physical models' initial-state fit weighs stretch node k of 0..n by "
                        "((k+1)/(n+1))^P, leaning on the stretch's end where the open loop starts (0-10; "
                        "default 0: every node alike)")
    p.add_argument("--max-gap", type=float, default=GAP_FACTOR, metavar="F",
                   help="no window spans an interval between measurements longer than F median frame periods "
                        f"(default {GAP_FACTOR:g}: one dropped frame is spanned; 1.5: none)")
    p.add_argument("--force", action="store_true",
                   help="go on when a log fails a data check (millimetres, degrees, |u| > 1, time in ms, a "
                        "flipped theta sign), with a warning")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from s2r_sysid.diagnose.compare import CompareConfig, run_compare

    params = None
    if args.params is not None:
        params = str(existing_files([args.params], what="fit result")[0])
    extra = []
    arx = ensemble = False
    for item in args.model:
        if str(item).strip() == "arx":
            arx = True
            continue
        if str(item).strip() == "ensemble":
            ensemble = True
            continue
        name, sep, path = str(item).partition("=")
        if not sep or not name.strip() or not path.strip():
            raise S2RError(f"--model {item!r}: expected NAME=FILE, arx or ensemble")
        if not name.strip().isidentifier():
            raise S2RError(f"--model {item!r}: NAME must be a plain identifier")
        extra.append((name.strip(), str(existing_files([path.strip()], what="fit result")[0])))
    config = CompareConfig(
        logs=tuple(str(p) for p in existing_files(args.logs)),
        params=params,
        models=tuple(extra),
        json=args.json,
        plots=args.plots,
        horizons=_horizons(args.horizons),
        stride_s=None if args.stride == 0 else float(args.stride),
        stretch_s=args.stretch,
        gap_factor=args.max_gap,
        stretch_tilt=args.stretch_tilt,
        force=args.force,
        arx=arx,
        ensemble=ensemble,
        members=args.members,
        seed=args.seed,
        train=tuple(str(p) for p in existing_files(args.train)) if args.train else (),
    )
    run_compare(config)
    return 0
