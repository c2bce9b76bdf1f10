"""Shared test helpers and session fixtures (import helpers with ``from tests.conftest
import ...``; fixtures are found by pytest).

* ``TRUTH``, ``RIG``, ``simulate_episode``, ``fit_result``: synthetic episodes of the
  analytic model under random commands, and a ``FitResult`` holding given values;
* ``REPO``, ``BUNDLED_INI``: the checkout and its bundled INI recordings;
* ``small_log`` (session): a short valid virtual-rig log (MCAP) with a few episodes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.effects import default_catalogue
from s2r_sysid.identify.result import FitResult, FitStatus, ParamEstimate, Rmse
from s2r_sysid.logio.episode import Episode
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY

REPO = Path(__file__).resolve().parents[1]
BUNDLED_INI = REPO / "logs" / "ini"

TRUTH = {"mass_cart": 0.6, "mass_pole": 0.1, "pole_length": 0.5, "force_max": 5.0}
RIG = {"mass_cart_kg": "0.6", "mass_pole_kg": "0.1", "pole_length_m": "0.5", "force_max_n": "5.0",
       "track_half_length_m": "0.5"}


def simulate_episode(values=TRUTH, effects=(), *, duration=20.0, period=0.02, h=0.005, seed=0,
                     theta0=math.pi, noise=(0.0, 0.0), rig=RIG, source="synthetic", index=0,
                     amp=(0.3, 0.8), hold=(0.1, 0.4), slack_s=0.0, gravity=analytic.GRAVITY) -> Episode:
    """An episode of the analytic model under random zero-order-hold commands (one per
    frame, a random level plus a weak pull to the centre), RK4 at ``h`` s substeps.
    ``latency`` is honoured in substeps; ``slack_s`` s after each command reversal the
    motor pushes nothing (a backlash-like effect no catalogue model has)."""
    cat = default_catalogue()
    p = cat.params(values).with_effects(effects)
    active = cat.active(effects)
    rng = np.random.default_rng(seed)
    n = int(round(duration / period)) + 1
    sub = int(round(period / h))
    lat = int(round(p["latency"] / h)) if "latency" in effects else 0
    t = np.arange(n) * period
    level, switch = 0.0, 0.0
    last_sign, t_rev = 0.0, -1e9
    state = (0.0, 0.0, float(theta0), 0.0)
    u, xs, ths = np.zeros(n), np.zeros(n), np.zeros(n)
    hist: list[float] = []
    for k in range(n):
        xs[k], ths[k] = state[0], state[2]
        if t[k] >= switch:
            level = rng.choice([-1.0, 1.0]) * rng.uniform(*amp)
            switch = t[k] + rng.uniform(*hold)
        u[k] = float(np.clip(level - 1.5 * state[0] - 0.5 * state[1], -1.0, 1.0))
        if abs(u[k]) > 0.02:
            if last_sign and np.sign(u[k]) != last_sign:
                t_rev = t[k]
            last_sign = np.sign(u[k])
        um = float(analytic.command_map(NUMPY, np.array(u[k]), p, active))
        if slack_s and t[k] - t_rev < slack_s:
            um = 0.0
        for _ in range(sub):
            hist.append(um)
            i = len(hist) - 1 - lat
            state = analytic.rk4_step(NUMPY, state, p["force_max"] * (hist[i] if i >= 0 else 0.0), h, p, active,
                                      gravity)
    xm = xs + noise[0] * rng.standard_normal(n)
    tm = ths + noise[1] * rng.standard_normal(n)
    tm = (tm + math.pi) % (2 * math.pi) - math.pi
    return Episode(source=source, index=index, t0_ns=0, t_cmd=t.copy(), u=u, t_meas=t.copy(), x=xm, theta=tm,
                   rig=dict(rig))


def fit_result(values, effects) -> FitResult:
    """A minimal ``FitResult`` holding ``values`` (the other parameters nominal)."""
    cat = default_catalogue()
    pset = cat.params(values).with_effects(effects)
    params = tuple(ParamEstimate(d.name, d.unit, pset[d.name], None, True, False, False, d.lower, d.upper, "fit")
                   for d in cat.parameters)
    return FitResult(FitStatus.CONVERGED, params, tuple(effects), Rmse(0.0, 0.0), None, ("test",), "test", 0.0, 0)


@pytest.fixture(scope="session")
def small_log(tmp_path_factory) -> Path:
    """A few seconds of the ideal virtual rig (balance episodes, several chunks): a small
    valid log to read, cut or mutate. Do not modify it: copy it first."""
    from s2r_sysid.rig.run import RigConfig, run_rig

    path = tmp_path_factory.mktemp("small_log") / "small.mcap"
    return run_rig(RigConfig(out=path, preset="ideal", experiment="balance", duration=6.0, seed=3))


def write_foreign_mcap(path: Path, *, chunk_size: int, compression, n: int = 2000,
                       t0: int = 1_700_000_000 * 10**9) -> Path:
    """An MCAP written with the bare ``mcap`` writer (no episode topic, no rig metadata):
    ``n`` measurements at 50 Hz, x = 1 mm per frame, theta 0.5 rad."""
    import json

    from mcap.writer import Writer

    from s2r_sysid.logio import contract as C

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression)
        w.start()
        m = w.register_channel(C.TOPIC_MEASUREMENT, "json", 0)
        for k in range(n):
            t = t0 + k * 20 * 1_000_000
            w.add_message(m, log_time=t, publish_time=t, data=json.dumps({"x": 0.001 * k, "theta": 0.5}).encode())
        w.finish()
    return path


# --- tstudy: one small trained policy for the whole run (session, shared by xdist workers) ---

#: Steps of the shared policy: enough that seed 0 balances the ideal rig far better than
#: chance (3000 steps: 15 x chance's median balance time, 2000 steps: 2.7 x; measured).
TRAINED_POLICY_STEPS = 3000


@pytest.fixture(scope="session")
def trained_policy(tmp_path_factory) -> Path:
    """The folder of a DQN trained ``TRAINED_POLICY_STEPS`` steps on the nominal model
    (seed 0, a checkpoint half way): the contract files of ``train``. Trained once per run:
    under xdist the workers share it (a file lock; the first trains, the others wait).
    Read it only: copy it to change it."""
    import os

    pytest.importorskip("stable_baselines3", reason="training needs the train extra (stable-baselines3)")
    from filelock import FileLock

    from s2r_sysid.randomize.train import TrainConfig, run_train

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        root = tmp_path_factory.mktemp("trained_policy")
    else:  # the run's temporary root, shared by its workers (each has its own basetemp below it)
        root = tmp_path_factory.getbasetemp().parent / "trained_policy"
        root.mkdir(exist_ok=True)
    out = root / "policy"
    with FileLock(str(root / "train.lock")):
        if not (out / "train.result.json").is_file():
            run_train(TrainConfig(out=out, model="nominal", timesteps=TRAINED_POLICY_STEPS, seed=0, progress=False,
                                  checkpoint_every=TRAINED_POLICY_STEPS // 2, eval_episodes=1), stream=None)
    return out


# --- the order of the run: the heaviest files first ----------------------------------------

#: Test files by CPU, heaviest first (measured with a per-test CPU plugin on a free 2-core
#: machine). ``make test``'s xdist workers take the run in order and steal from each
#: other's tail, so the long tests go first and the last to finish are short ones. A file
#: not listed keeps its place after these; the order never changes what a test checks.
HEAVY_FIRST = ("test_diagnose.py", "test_study.py", "test_signals.py", "test_identify.py", "test_ini.py",
               "test_bench_fit.py", "test_loop.py", "test_render.py", "test_train.py", "test_mujoco_solver.py",
               "test_outside.py", "test_prior_conflicts.py", "test_priors.py")


def pytest_configure(config):
    """The suite's processes use BLAS as the command line does: one thread (unless the
    user sized the pool), see ``processes.limit_blas_threads``."""
    from s2r_sysid.processes import limit_blas_threads

    limit_blas_threads()


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    # a stable sort: each file's tests stay together and in their order (module fixtures once)
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
