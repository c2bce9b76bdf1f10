"""``s2r-sysid diagnose LOGS... [--heldout LOGS...] [--base rigid|gymnasium_rig] [--json FILE]
[--report DIR]`` and ``s2r-sysid validate [--effects all] [--trials N] [--seed S] [--json FILE]``."""

from __future__ import annotations

import argparse

from s2r_sysid.cli.common import disjoint_heldout, existing_files


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("diagnose", help="where the sim-to-real gap lies and which unmodelled effect causes it",
                       description="Break the base model's held-out error down, then add catalogue effects by "
                       "greedy forward selection while the held-out improvement is significant. Writes "
                       "s2r-diagnosis/1 JSON (--json) and a Markdown + HTML report with plots (--report).")
    p.add_argument("logs", nargs="+", metavar="LOGS")
    p.add_argument("--heldout", nargs="+", default=[], metavar="LOGS",
                   help="score on these logs (default: k-fold by episode)")
    p.add_argument("--base", choices=("rigid", "gymnasium_rig"), default="rigid")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--report", default=None, metavar="DIR")
    p.add_argument("--effects", default="all", help="candidate effects: all or a comma-separated list")
    p.add_argument("--horizon", type=float, default=0.5, metavar="S", help="held-out open-loop horizon, s")
    p.add_argument("--folds", type=int, default=2, help="k for k-fold held-out scoring (default 2)")
    p.add_argument("--min-improvement", type=float, default=0.05, help="relative held-out gain to add an effect")
    p.add_argument("--alpha", type=float, default=0.01, help="paired-test significance level")
    p.add_argument("--solver", choices=("casadi", "scipy"), default="casadi")
    p.add_argument("--workers", type=int, default=2, help="parallel candidate fits (processes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true",
                   help="go on when a log fails a data check (millimetres, degrees, |u| > 1, time in ms, a "
                        "flipped theta sign), with a warning")
    p.set_defaults(func=_diagnose)

    v = sub.add_parser("validate", help="the withheld-effect check: inject effects on the virtual rig, "
                       "diagnose blind, score the attribution",
                       description="For each catalogue effect (and pairs, and a clean rig) the virtual rig "
                       "injects the effect at a random realistic strength; diagnose is run blind; the "
                       "confusion table, parameter recovery, false-positive rate and shrink are reported.")
    v.add_argument("--effects", default="all", help="effects to inject: all or a comma-separated list")
    v.add_argument("--candidates", default=None, metavar="EFFECTS",
                   help="the effects diagnose may select in the single and pair trials (a comma-separated "
                        "list holding every injected effect; default: the whole catalogue). Clean, slow and "
                        "mass rigs are always diagnosed over the whole catalogue")
    v.add_argument("--trials", type=int, default=1, help="trials per effect (default 1)")
    v.add_argument("--pairs", type=int, default=None, help="number of effect pairs (default: as many as effects)")
    v.add_argument("--clean", type=int, default=None, help="clean-rig trials (default: --trials + 1)")
    v.add_argument("--duration", type=float, default=60.0, metavar="S", help="log length per trial, s")
    v.add_argument("--slow", type=int, default=None,
                   help="slow, noisy rig trials like the reference study's (default: --trials + 1)")
    v.add_argument("--slow-duration", type=float, default=120.0, metavar="S", help="log length per slow trial, s")
    v.add_argument("--metadata-error", type=float, default=0.03, metavar="FRACTION",
                   help="relative error of every log's hand-measured metadata (default 0.03)")
    v.add_argument("--outside", type=int, nargs="?", const=3, default=0, metavar="N",
                   help="N trials (default 3 when given without N) whose rig has an effect outside the catalogue "
                        "(cable spring, worn track ends, motor asymmetry): the right answer selects no catalogue "
                        "effect of weight and names where the residual lives")
    v.add_argument("--conflict", type=int, default=None, metavar="N",
                   help="N trials whose pole has a tip mass the notes leave out: the right answer names "
                        "pole_inertia through the prior conflict on pole_length (default: --trials)")
    v.add_argument("--stribeck", type=int, default=None, metavar="N",
                   help="N trials whose dry friction has a Stribeck dip (the right answer selects stribeck, "
                        "with all,stribeck as candidates), each with a plain-Coulomb control that must select "
                        "cart_coulomb alone (default: --trials)")
    v.add_argument("--mass", type=int, default=0, metavar="N",
                   help="N clean rigs whose logs' cart mass is 20%% off (high, low in turn): the right answer "
                        "reports the prior conflict on mass_cart and names no effect (default 0)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--json", default=None, metavar="FILE")
    v.add_argument("--workers", type=int, default=2)
    v.add_argument("--no-progress", action="store_true",
                   help="no progress bar (none either when the output is not a terminal)")
    v.set_defaults(func=_validate)


def _diagnose(args) -> int:
    from s2r_sysid.diagnose.diagnose import DiagnoseConfig, run_diagnose

    logs = tuple(str(p) for p in existing_files(args.logs))
    heldout = tuple(str(p) for p in existing_files(args.heldout)) if args.heldout else ()
    disjoint_heldout(logs, heldout)
    config = DiagnoseConfig(
        logs=logs,
        heldout=heldout,
        base=args.base, json=args.json, report=args.report, effects=args.effects, horizon=args.horizon,
        folds=args.folds, min_improvement=args.min_improvement, alpha=args.alpha, solver=args.solver,
        workers=args.workers, seed=args.seed, force=args.force,
    )
    d = run_diagnose(config)
    for line in d.selection.pairs_needed_text():
        print(line)
    return 0


def _validate(args) -> int:
    from s2r_sysid.diagnose.validate import ValidateConfig, run_validate

    config = ValidateConfig(effects=args.effects, trials=args.trials, pairs=args.pairs, clean=args.clean,
                            duration=args.duration, seed=args.seed, json=args.json, workers=args.workers,
                            slow=args.slow, slow_duration=args.slow_duration, metadata_error=args.metadata_error,
                            outside=args.outside, conflict=args.conflict, stribeck=args.stribeck,
                            mass=args.mass, candidates=args.candidates,
                            progress=not args.no_progress)
    run_validate(config)
    return 0
