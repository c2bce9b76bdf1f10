"""``s2r-sysid study frontier``: can a rig with slow frames be balanced at all?

Balancing depends on the frame period, the latency and the measurement noise together. For
every frame period (20-500 ms), latency (none, one frame) and theta noise (2 and 20 mrad;
x noise 1 mm throughout), two controllers are scored on ``episodes`` 10 s episodes of the
truth (the same episodes for both):

* the randomised DQN policy: ``train --randomize`` on the truth at that frame period and
  latency, with the model-based predictor, ``actions`` command levels (default 7: a full
  push for 0.4 s leaves a 0.6 m track), randomisation ``dr/<point>.json`` (the truth's
  parameters within 10% or the fit's widened std, the point's noise within 0.5-1.5x, the
  frame period within 5%);
* the reference: a discrete-time LQR with a steady-state Kalman filter designed on the
  truth with the dead time in its model (``control.ReferenceController``), an upper
  bound for any policy.

The truth is ``--params identified.json`` (its effects and values, its track), else the
nominal ``models/cartpole.xml``'s linear physics (rigid body, viscous cart friction, pivot
damping, motor lag; ``LINEAR_EFFECTS``) on a 0.6 m half-track, the reference study's; the
point's latency replaces the model's. The reference is designed on the linearised truth:
with a fit whose effects include dry friction or a deadband it is no longer an upper bound. Outputs ``frontier.json``
(``s2r-frontier/1``: ``points`` of ``{frame_period_s, latency_s, theta_noise_rad,
survival_policy, survival_reference, episodes}``, plus the per-seed survivals) and
``frontier.png``.
"""

from __future__ import annotations

from pathlib import Path

from s2r_sysid.errors import S2RError

FORMAT = "s2r-frontier/1"
LATENCIES = ("none", "frame")
NOISE_X = 0.001
DEFAULT_ACTIONS = 7
DEFAULT_TRACK = 0.6
#: The default truth's effects: the nominal cart-pole's linear physics (dry friction and the
#: deadband are left out: a linear design cannot be an upper bound with them).
LINEAR_EFFECTS = ("cart_viscous", "pivot_damping", "motor_lag")
#: Randomisation of the truth's parameters without a fit (fraction of the value).
TRUTH_REL_RANGE = 0.1


def frontier_trials(config, out: Path):
    """``(trials, layout)``; ``layout``: per point its coordinates, DQN trial indices and the
    reference trial index. Writes the points' randomisation files into ``out/dr/``."""
    import dataclasses

    from s2r_sysid.jsonio import write_json
    from s2r_sysid.randomize.distribution import read_distribution
    from s2r_sysid.study.trials import Trial

    if config.params is not None and not Path(config.params).is_file():
        raise S2RError(f"--params {config.params}: no such file")
    base = read_distribution()
    actions = config.actions or DEFAULT_ACTIONS
    track = config.track_half_length
    if track is None and config.params is None:
        track = DEFAULT_TRACK
    trials, layout = [], []
    for period in config.periods:
        for lat in LATENCIES:
            for noise in config.theta_noise:
                latency = period if lat == "frame" else 0.0
                name = f"T{period * 1000:g}ms-lat-{lat}-noise{noise * 1000:g}mrad"
                label = f"T {period * 1000:g} ms, latency {lat}, noise {noise * 1000:g} mrad"
                dr = dataclasses.replace(base, unidentified_rel_range=TRUTH_REL_RANGE, period_rel_spread=0.05,
                                         noise_x=(0.5 * NOISE_X, 1.5 * NOISE_X), noise_theta=(0.5 * noise, 1.5 * noise),
                                         noise_from_fit=None)  # the point's noise, not the truth fit's
                dr_path = out / "dr" / f"{name}.json"
                train = dict(params=str(config.params) if config.params else None,
                             model=None if config.params else "nominal",
                             effects=None if config.params else list(LINEAR_EFFECTS), randomize=True, dr=str(dr_path),
                             control_period=period, latency=latency,
                             track_half_length=track, actions=actions, predictor="model", history=3,
                             preset=config.resolved_preset, timesteps=config.timesteps,
                             episode_s=config.episode_s, checkpoint_every=max(config.timesteps, 1),
                             eval_every=0 if config.quick else 10_000)
                coords = {"frame_period_s": period, "latency_s": latency, "theta_noise_rad": noise}
                eval_seed = 700_000 + len(layout)
                point = {"coords": coords, "name": name, "dr": dr_path, "distribution": dr, "dqn": []}
                for s in range(config.seeds):
                    point["dqn"].append(len(trials))
                    trials.append(Trial(len(trials), label, coords, config.seed + s, "dqn", train,
                                        config.episodes, config.episode_s, eval_seed, (NOISE_X, noise)))
                point["reference"] = len(trials)
                trials.append(Trial(len(trials), label, coords, config.seed, "reference", train, config.episodes,
                                    config.episode_s, eval_seed, (NOISE_X, noise)))
                layout.append(point)
    for point in layout:  # written only once every point is valid
        write_json(point.pop("dr"), point.pop("distribution").to_json())
    return trials, layout


def summarise_frontier(config, trials, layout, results) -> dict:
    """The ``s2r-frontier/1`` document."""
    import numpy as np

    from s2r_sysid.jsonio import finite, to_jsonable
    from s2r_sysid.study.trials import mean_ci

    points = []
    for point in layout:
        pol = [results[i] for i in point["dqn"]]
        ref = results[point["reference"]]
        m, h = mean_ci([r.survival for r in pol])
        points.append(dict(point["coords"], survival_policy=m, survival_reference=ref.survival,
                           episodes=config.episodes, survival_policy_ci95=h,
                           survival_policy_per_seed=[r.survival for r in pol],
                           seeds=[trials[i].seed for i in point["dqn"]],
                           median_balance_s_policy=float(np.median([s for r in pol for s in r.balance_s])),
                           median_balance_s_reference=float(np.median(ref.balance_s)),
                           name=point["name"]))
    return finite({"format": FORMAT, "config": to_jsonable(config), "noise_x_m": NOISE_X,
                   "actions": config.actions or DEFAULT_ACTIONS, "preset": config.resolved_preset,
                   "points": points,
                   "trials": [dict(t._asdict(), result=r._asdict()) for t, r in zip(trials, results)]})


def frontier_answer(doc) -> list[str]:
    """One line per (latency, noise): the longest frame period each controller holds in at
    least 90% of the episodes."""
    lines = []
    pts = doc["points"]
    for lat in sorted({p["latency_s"] > 0 for p in pts}):
        for noise in sorted({p["theta_noise_rad"] for p in pts}):
            sel = sorted((p for p in pts if (p["latency_s"] > 0) == lat and p["theta_noise_rad"] == noise),
                         key=lambda p: p["frame_period_s"])
            parts = []
            for key, who in (("survival_reference", "reference"), ("survival_policy", "DQN")):
                held = [p["frame_period_s"] for p in sel if p[key] >= 0.9]
                parts.append(f"{who} up to {max(held) * 1000:g} ms" if held else f"{who} at none")
            lines.append(f"latency {'one frame' if lat else 'none'}, theta noise {noise * 1000:g} mrad: "
                         + ", ".join(parts))
    return lines
