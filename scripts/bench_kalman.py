"""Estimator benchmark: state errors and cost per step, difference vs Kalman, one process.

    PYTHONPATH=. python scripts/bench_kalman.py [--seeds 3] [--frames 500] [--noise 0.001,0.02]

Each seed is one episode of the MuJoCo cart-pole (the bench rig of tests/test_kalman.py:
viscous and dry friction, a 30 ms motor lag, a 20 ms dead time; 20 ms frames with +-4 ms
jitter, Gaussian noise on x and theta) balanced by the LQR + Kalman reference on the raw
measurements. Both estimators (predictor off) see the same measurements and commands; the
script prints each one's RMS error against MuJoCo's true state after the first 0.5 s, and
the time per ``observe`` + ``record`` of each, with the predictor on and off (the ratio is
the figure; absolute times depend on the machine's load).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig
from s2r_sysid.sim.env import CartPoleMuJoCoEnv
from s2r_sysid.control import ReferenceController

BENCH = {"mass_cart": 0.8, "mass_pole": 0.12, "pole_length": 0.5, "force_max": 6.0, "cart_viscous": 1.5,
         "cart_coulomb": 0.25, "motor_tau": 0.03, "latency": 0.02}
EFFECTS = ("cart_viscous", "cart_coulomb", "motor_lag", "latency")
METHODS = ("difference", "kalman")


def episode(seed: int, frames: int, noise, period=0.02, jitter=0.004):
    configs = {(m, pred): EstimatorConfig(params=BENCH, effects=EFFECTS, method=m, predictor=pred,
                                          **({"noise": noise} if m == "kalman" else {}))
               for m in METHODS for pred in ("none", "model")}
    ests = {k: Estimator(c) for k, c in configs.items()}
    env = CartPoleMuJoCoEnv(control_period=period, params=BENCH, effects=EFFECTS, action_type="continuous",
                            sensor_noise=(noise[0], 0.0, noise[1], 0.0), frame_jitter=jitter)
    ctrl = ReferenceController(params=BENCH, effects=EFFECTS, control_period=period, noise_x=noise[0],
                               noise_theta=noise[1])
    obs, info = env.reset(seed=seed)
    err = {m: [] for m in METHODS}
    cost = {k: 0.0 for k in ests}
    n = 0
    for i in range(frames):
        t = info["time"]
        outs = {}
        for k, e in ests.items():
            t0 = time.perf_counter()
            outs[k] = e.observe(t, float(obs[0]), float(obs[2]))
            cost[k] += time.perf_counter() - t0
        if i >= int(0.5 / period):
            for m in METHODS:
                err[m].append(np.asarray(outs[(m, "none")][:4], float) - np.asarray(info["state"][:4], float))
        u = ctrl.act(t, float(obs[0]), float(obs[2]))
        for k, e in ests.items():
            t0 = time.perf_counter()
            e.record(u)
            cost[k] += time.perf_counter() - t0
        n += 1
        obs, _, term, _, info = env.step(np.array([u], dtype=np.float32))
        if term:
            break
    return {m: np.array(v) for m, v in err.items()}, {k: c / n for k, c in cost.items()}, n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--noise", default="0.001,0.02", metavar="X,THETA")
    a = ap.parse_args()
    noise = tuple(float(v) for v in a.noise.split(","))
    errs = {m: [] for m in METHODS}
    costs: dict = {}
    for seed in range(a.seeds):
        e, c, n = episode(seed, a.frames, noise)
        for m in METHODS:
            errs[m].append(e[m])
        for k, v in c.items():
            costs.setdefault(k, []).append(v)
        print(f"seed {seed}: {n} frames")
    print(f"noise x {noise[0]} m, theta {noise[1]} rad; 20 ms frames +- 4 ms; RMS error vs MuJoCo's state:")
    print(f"{'estimator':12s} {'x mm':>8s} {'x_dot m/s':>10s} {'theta mrad':>11s} {'theta_dot rad/s':>16s}")
    for m in METHODS:
        r = np.sqrt(np.mean(np.square(np.concatenate(errs[m])), axis=0))
        print(f"{m:12s} {r[0] * 1e3:8.2f} {r[1]:10.4f} {r[2] * 1e3:11.2f} {r[3]:16.4f}")
    print("cost per step (observe + record), us:")
    for pred in ("none", "model"):
        d, k = np.mean(costs[("difference", pred)]) * 1e6, np.mean(costs[("kalman", pred)]) * 1e6
        print(f"  predictor {pred:5s}: difference {d:8.1f}, kalman {k:8.1f}, ratio {k / d:5.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
