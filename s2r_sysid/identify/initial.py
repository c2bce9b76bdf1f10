"""Starting values for the fit from linear regressions on smoothed derivatives.

A nonconvex fit needs a sensible start. The two equations of motion are linear in
groups of the unknowns once x, theta and their derivatives are known:

* pendulum: ``g sin(th) - cos(th) x'' = (2L/3) th'' + (2 b_p / (m L)) th'``, which gives
  the pole length ``L`` (and the pivot damping, given the pole mass);
* cart: ``x'' = (F_max/M_t) u_f - (b/M_t) x' - (F_c/M_t) tanh(x'/v_s)
  - (m L / (2 M_t)) (cos(th) th'' - sin(th) th'^2)``, where ``u_f`` is the logged
  command after deadband, latency and motor lag. Grid searches over latency, motor
  time constant and deadband pick the ``u_f`` that explains ``x''`` best.

Derivatives come from Savitzky-Golay filters on the measurements resampled to a uniform
grid. The regressions are biased by noise (errors in variables), so they only start
the nonlinear fit; they never replace it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter, savgol_filter

from s2r_sysid.effects.builtin import COULOMB_VELOCITY_SCALE, deadband_map
from s2r_sysid.logio.episode import Episode, split_all_nonfinite
from s2r_sysid.sim.analytic import GRAVITY
from s2r_sysid.sim.commands import CommandSignal
from s2r_sysid.sim.ops import NUMPY

#: Parameters whose values fix the otherwise unobservable mass/force scale, in order of
#: preference when several are known.
SCALE_ANCHORS = ("mass_cart", "mass_pole", "force_max")
#: At most this many delayed-command samples (8 bytes each) are kept for reuse by one
#: ``regress`` grid search.
DELAYED_CACHE_SAMPLES = 10_000_000


@dataclass(frozen=True)
class Derivatives:
    """Uniformly resampled signals and derivatives of all episodes, concatenated."""

    t: list  # per-episode uniform times, s
    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    th: np.ndarray
    thd: np.ndarray
    thdd: np.ndarray
    episode: np.ndarray
    dt: float


def derivatives(episodes: Sequence[Episode], *, gyro_bias: float = 0.0, window_s: float = 0.18) -> Derivatives | None:
    """Savitzky-Golay derivatives (cubic, about ``window_s`` s) on a uniform grid."""
    periods = [ep.frame_period for ep in episodes if ep.t_meas.size > 10]
    if not periods:
        return None
    dt = float(np.median(periods))
    win = max(5, int(round(window_s / dt)) | 1)
    parts = {k: [] for k in ("x", "xd", "xdd", "th", "thd", "thdd", "episode")}
    ts = []
    for e, ep in enumerate(episodes):
        tm = np.asarray(ep.t_meas, float)
        if tm.size < win + 4:
            ts.append(np.array([]))
            continue
        th_m = ep.theta_unwrapped - gyro_bias * tm
        ok = np.isfinite(ep.x) & np.isfinite(th_m)
        tg = np.arange(tm[ok][0], tm[ok][-1], dt)
        if tg.size < win + 4:
            ts.append(np.array([]))
            continue
        xg = np.interp(tg, tm[ok], np.asarray(ep.x, float)[ok])
        thg = np.interp(tg, tm[ok], th_m[ok])
        cut = slice(win // 2, tg.size - win // 2)
        for name, sig in (("x", xg), ("th", thg)):
            for order, suffix in ((0, ""), (1, "d"), (2, "dd")):
                parts[name + suffix].append(savgol_filter(sig, win, 3, deriv=order, delta=dt)[cut])
        parts["episode"].append(np.full(tg[cut].size, e))
        ts.append(tg[cut])
    if not parts["x"]:
        return None
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return Derivatives(ts, cat["x"], cat["xd"], cat["xdd"], cat["th"], cat["thd"], cat["thdd"],
                       cat["episode"].astype(int), dt)


def gyro_drift_rate(episodes: Sequence[Episode]) -> float:
    """Duration-weighted slope (rad/s) of a line through the angle of episodes in which the
    pole only swings about hanging (a drifting integrated gyro shows as a trend there);
    0 when no episode qualifies (a balancing controller hides the drift in the cart)."""
    num = den = 0.0
    for ep in episodes:
        if ep.duration < 3.0:
            continue
        th = ep.theta_unwrapped
        ok = np.isfinite(th)
        if ok.sum() < 10 or np.ptp(th[ok]) > np.pi or np.mean(np.cos(th[ok])) > -0.8:
            continue
        slope = np.polyfit(ep.t_meas[ok], th[ok], 1)[0]
        num += slope * ep.duration
        den += ep.duration
    return num / den if den > 0 else 0.0


def delayed_command(episodes: Sequence[Episode], d: Derivatives, *, latency: float, deadband: float,
                    fine: float = 0.005) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per episode with derivatives: the fine time grid ``tf`` and the command after the
    deadband and the dead time on it (the mean over each ``fine`` s cell), before the lag."""
    out = []
    for e, ep in enumerate(episodes):
        tg = d.t[e]
        if tg.size == 0:
            continue
        sig = ep.commands
        u = np.asarray(deadband_map(NUMPY, sig.u, deadband), float) if deadband > 0 else sig.u
        tf = np.arange(tg[0] - 1.0, tg[-1] + fine, fine)
        out.append((tf, CommandSignal(sig.t, u).mean_delayed(tf, tf + fine, latency)))
    return out


def lagged_command(d: Derivatives, delayed: list[tuple[np.ndarray, np.ndarray]], *, tau: float,
                   fine: float = 0.005) -> np.ndarray:
    """``delayed_command`` through a first-order lag of ``tau`` s, on the derivative grid."""
    out = []
    for tg, (tf, uf) in zip((t for t in d.t if t.size), delayed):
        if tau > 0:
            a = np.exp(-fine / tau)
            uf = lfilter([1 - a], [1, -a], uf, zi=[a * uf[0]])[0]
        out.append(np.interp(tg, tf + fine, uf))
    return np.concatenate(out)


@dataclass(frozen=True)
class InitialEstimate:
    """Regression estimates (any may be ``None`` when the data cannot give it)."""

    values: dict
    latency: float | None
    residual_rms: float
    notes: tuple[str, ...]


def regress(episodes: Sequence[Episode], *, effects: Sequence[str], start: dict, fixed: Sequence[str],
            latency_range: tuple[float, float] = (0.0, 0.3), gravity: float = GRAVITY) -> InitialEstimate:
    """Starting values for the rigid-body and actuator parameters (see module doc)."""
    notes = []
    values: dict = {}
    episodes = split_all_nonfinite(episodes)  # one NaN command would make every regression row NaN
    bias = start.get("gyro_bias", 0.0)
    if "gyro_bias" in effects and "gyro_bias" not in fixed:
        bias = gyro_drift_rate(episodes)
        values["gyro_bias"] = bias
    d = derivatives(episodes, gyro_bias=bias)
    if d is None or d.x.size < 50:
        return InitialEstimate(values, None, float("nan"), ("too little data for a regression start",))
    s, c = np.sin(d.th), np.cos(d.th)
    # pendulum equation -> pole length (and pivot damping)
    lhs = gravity * s - c * d.xdd
    cols = [d.thdd] + ([d.thd] if "pivot_damping" in effects else [])
    coef, *_ = np.linalg.lstsq(np.stack(cols, 1), lhs, rcond=None)
    length = 1.5 * coef[0]
    if "pole_length" not in fixed and 0.05 < length < 3.0:
        values["pole_length"] = float(length)
    length = values.get("pole_length", start["pole_length"])
    if "pivot_damping" in effects and "pivot_damping" not in fixed:
        m_pole = start["mass_pole"]
        values["pivot_damping"] = float(np.clip(coef[1] * m_pole * length / 2.0, 0.0, 1.0))

    # cart equation -> ratios to the total mass, grid over the actuator effects
    lat_grid = [start.get("latency", 0.0)]
    if "latency" in effects and "latency" not in fixed:
        step = max(d.dt / 2, 0.005)
        lat_grid = list(np.arange(latency_range[0], latency_range[1] + 1e-9, step))
    tau_grid = [start.get("motor_tau", 0.0) if "motor_lag" in effects else 0.0]
    if "motor_lag" in effects and "motor_tau" not in fixed:
        tau_grid = [0.005, 0.015, 0.03, 0.05, 0.08, 0.12, 0.2]
    db_grid = [start.get("deadband", 0.0) if "deadband" in effects else 0.0]
    if "deadband" in effects and "deadband" not in fixed:
        db_grid = [0.0, 0.05, 0.1, 0.15, 0.2, 0.3]
    coupling = c * d.thdd - s * d.thd**2
    base = [-coupling]
    names = ["k_coupling"]
    if "cart_viscous" in effects:
        base.append(-d.xd)
        names.append("k_viscous")
    if "cart_coulomb" in effects:
        base.append(-np.tanh(d.xd / COULOMB_VELOCITY_SCALE))
        names.append("k_coulomb")
    # stribeck has no column: at any Stribeck velocity its term is nearly the Coulomb tanh
    # at low speed, and the collinear pair moved the mass ratios' start (on the INI logs to
    # a point the fit did not converge from); it starts at its off value, 0
    # (latency, deadband) -> delayed_command: the lag's grid and the second latency pass
    # reuse them (up to DELAYED_CACHE_SAMPLES samples in all: long logs recompute)
    delayed: dict = {}
    kept = [0]  # samples in ``delayed``

    def evaluate(lat, tau, db):
        got = delayed.get((lat, db))
        if got is None:
            got = delayed_command(episodes, d, latency=lat, deadband=db)
            if kept[0] < DELAYED_CACHE_SAMPLES:
                delayed[(lat, db)] = got
                kept[0] += sum(uf.size for _, uf in got)
        uf = lagged_command(d, got, tau=tau)
        a = np.stack([uf] + base, 1)
        k, *_ = np.linalg.lstsq(a, d.xdd, rcond=None)
        return float(np.sqrt(np.mean((a @ k - d.xdd) ** 2))), k

    # coordinate-wise grid search: latency, motor lag, deadband, latency again
    lat, tau, db = lat_grid[0], tau_grid[0], db_grid[0]
    best = None
    for grid_name in ("lat", "tau", "db", "lat"):
        grid = {"lat": lat_grid, "tau": tau_grid, "db": db_grid}[grid_name]
        for v in grid:
            trial = {"lat": lat, "tau": tau, "db": db, grid_name: v}
            rms, k = evaluate(trial["lat"], trial["tau"], trial["db"])
            if best is None or rms < best[0]:
                best = (rms, trial["lat"], trial["tau"], trial["db"], k)
        _, lat, tau, db, _ = best
    rms, lat, tau, db, k = best
    if "latency" in effects and "latency" not in fixed:
        values["latency"] = float(lat)
    if "motor_lag" in effects and "motor_tau" not in fixed:
        values["motor_tau"] = float(tau)
    if "deadband" in effects and "deadband" not in fixed:
        values["deadband"] = float(db)
    ratios = dict(zip(["k_force"] + names, k))
    # scale: one anchor among the known values
    k_force, k_c = ratios["k_force"], ratios["k_coupling"]
    l_half = length / 2.0
    anchor = next((a for a in SCALE_ANCHORS if a in fixed), "mass_pole")
    m_total = None
    if k_force > 0 and 0 < k_c < l_half:
        if anchor == "mass_cart":
            m_pole = k_c * start["mass_cart"] / (l_half - k_c)
            m_total = start["mass_cart"] + m_pole
        elif anchor == "mass_pole":
            m_total = start["mass_pole"] * l_half / k_c
        else:
            m_total = start["force_max"] / k_force
    if m_total is None:
        notes.append("the cart-equation regression gave no usable mass ratios; starting from nominal masses")
        return InitialEstimate(values, values.get("latency"), rms, tuple(notes))
    m_pole = k_c * m_total / l_half
    guess = {"mass_cart": m_total - m_pole, "mass_pole": m_pole, "force_max": k_force * m_total}
    if "k_viscous" in ratios:
        guess["cart_viscous"] = max(0.0, ratios["k_viscous"] * m_total)
    if "k_coulomb" in ratios:
        guess["cart_coulomb"] = max(0.0, ratios["k_coulomb"] * m_total)
    for name, v in guess.items():
        if name not in fixed and np.isfinite(v) and v > 0:
            values[name] = float(v)
    return InitialEstimate(values, values.get("latency"), rms, tuple(notes))
