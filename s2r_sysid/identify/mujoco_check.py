"""MuJoCo-side confirmation of a fit: does the identified MJCF reproduce the windows?

The fit runs on the analytic realisation. This check writes the identified values into
``models/cartpole.xml`` (``mujoco.MjSpec``), rolls the MuJoCo model out with
``mujoco.rollout`` from every checked window's fitted initial state under the logged
commands (their mean over each physics step, latency history and motor state filled
from the commands before the window), and scores it against the measurements and
against the analytic prediction. The end stops are moved ``END_STOP_MARGIN`` out: the
analytic model has none, and the check measures the dynamics, not an impact.

The shipped MJCF is RK4 at 2 ms, its effects written as their continuous laws
(``s2r_sysid.sim.mujoco_model.actuator_timing_continuous``, issue 22), so it predicts the
windows as well as the analytic model (RK4) does. A model written at
``integrator="Euler"`` is read as leapfrog (``rollout_batch(..., leapfrog=True)``, a
no-op for RK4; its actuator timing is written for it, ``actuator_timing``): second order
in the positions, except for the velocity-dependent centripetal force (first order).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.identify.result import MujocoCheck, Rmse
from s2r_sysid.identify.windows import WARMUP_S, WindowSet, predict
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY


def mujoco_check(windows: WindowSet, values: Mapping[str, float], effects: Sequence[str], states0: np.ndarray, *,
                 catalogue: Catalogue | None = None, max_windows: int = 48,
                 track_half_length: float | None = None, nthread: int = 2) -> MujocoCheck:
    """RMSE (x m, theta rad) of MuJoCo vs data, analytic vs data, MuJoCo vs analytic."""
    from s2r_sysid.sim import mujoco_model as mjm
    from s2r_sysid.sim.rollout import rollout_batch

    cat = catalogue or default_catalogue()
    active = cat.active(effects)
    idx = np.unique(np.linspace(0, windows.n - 1, min(max_windows, windows.n)).astype(int))
    w = windows.subset(idx)
    x0 = states0[idx]
    params = cat.params(values).with_effects(effects)
    spec = mjm.load_spec()
    dt = float(spec.option.timestep)
    t_rel = w.t - w.t[:, :1]
    n_steps = int(np.ceil(t_rel[:, -1].max() / dt)) + 1
    latency = float(values["latency"]) if "latency" in effects else 0.0
    n_prior = int(np.ceil((latency + WARMUP_S) / dt)) + 1
    controls = np.zeros((w.n, n_steps))
    prior = np.zeros((w.n, n_prior))
    # command-side effects (deadband ...) map the logged commands first, as in the analytic
    # model; the mean over a step of mapped commands is not the map of their mean
    signals = w.signals(values, active)
    for k in range(w.n):
        sig = signals[w.episode[k]]
        t0 = w.t[k, 0]
        # the mean command over each physics step: a command sent mid-step delivers the
        # same impulse as in the analytic model, whatever the phase of the step grid
        a = t0 + dt * np.arange(n_steps)
        controls[k] = sig.mean_delayed(a, a + dt)
        a = t0 - dt * np.arange(n_prior, 0, -1)
        prior[k] = sig.mean_delayed(a, a + dt)
    # an RK4 model's motor starts with the force the fit's own prediction starts from (the
    # fitted initial states are fitted with it): the same initial state for both models,
    # so the check measures the MJCF's dynamics, not the warm-up's discretisation (MuJoCo's
    # own recursion over the prior commands put a 94 ms motor-lag rig at 1.43x, this
    # 1.07x). An Euler model's discrete filter state is not that force (its timing carries
    # the half step): it starts from MuJoCo's own recursion over the prior commands
    force0 = w.warmup_force(params, active) if mjm.continuous_integrator(spec.option.integrator) else None
    # leapfrog (an Euler model): the fitted states are continuous-time (see rollout_batch). The
    # controls are already mapped: every effect stays in the model (motor_asymmetry's
    # force range with back_emf), none maps them again, and the stronger direction of
    # motor_asymmetry keeps its gain above 1 (ctrlrange +-1.5, not the driver's +-1)
    res = rollout_batch(params, x0=x0, controls=controls, control_period=dt,
                        effects=tuple(effects), catalogue=cat, mapped_commands=True,
                        u_prior=prior, nthread=nthread, track_half_length=_wide(track_half_length),
                        sensordata=False, leapfrog=True, force0=force0)
    grid = res.t
    # MuJoCo's true states at the measurement times, through the analytic measurement
    # model (sensor-side effects such as the gyro drift run on time since episode start)
    xs, ths = (np.stack([np.interp(t_rel[k], grid, res.states[k, :, col]) for k in range(w.n)]) for col in (0, 2))
    mj = np.stack(analytic.measure(NUMPY, xs, ths, w.t, values, active), axis=-1)
    an = predict(w, values, active, x0)
    mask = w.mask[..., None]

    def rmse(a, b):
        e = np.where(mask, a - b, np.nan)
        return Rmse(float(np.sqrt(np.nanmean(e[..., 0] ** 2))), float(np.sqrt(np.nanmean(e[..., 1] ** 2))))

    return MujocoCheck(int(w.n), dt, rmse(mj, w.y), rmse(an, w.y), rmse(mj, an))


#: The end stops are moved this far out for the check (m).
END_STOP_MARGIN = 1.0


def _wide(track_half_length: float | None) -> float | None:
    """The track for the check: the analytic model has no end stops, and the data never
    touch them (a limit switch ends each episode first), but an open-loop prediction
    near a track end may cross the limit; in the MJCF it would then hit the stop and
    the check would measure an impact instead of the dynamics (seen: theta 80x)."""
    return None if track_half_length is None else float(track_half_length) + END_STOP_MARGIN
