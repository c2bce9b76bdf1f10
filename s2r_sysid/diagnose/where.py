"""Where the gap lies: a model's open-loop error broken down by state, horizon, regime,
frequency band, and its correlation with itself and with the command.

Input: the windows (``WindowSet``) and the model's errors on them (``WindowErrors`` from
``s2r_sysid.identify.score.window_errors``); every measured node is scored. The breakdown:

* **state**: RMSE (m, rad) and NRMSE of x and theta (``compare.channel_nrmse``: each
  window's own mean removed); a channel's *share* is its NRMSE over the sum of both.
* **horizon**: the same at cumulative horizons (nodes at most ``h`` s into their window).
* **regime**, per node, from the measurements (model-independent, so two models are
  broken down over the same nodes): ``hanging`` (cos theta < -0.5), ``upright``
  (cos theta > 0.9), ``mid_swing`` (neither), ``at_rest`` (|x_dot| < ``rest_speed``, x_dot from a Savitzky-Golay
  derivative of x over about 0.1 s), ``moving``, ``after_reversal`` (the logged command
  changed sign, ignoring |u| <= ``U_EPS``, within the last ``reversal_s`` s),
  ``track_end`` (|x| > 0.8 x ``track_half_length_m`` of the rig metadata, else of the
  data's max |x|) and ``saturated`` (|u| > 0.95). For each: error RMS, share of nodes,
  ``ratio_raw`` (regime RMS over overall RMS) and ``ratio``: the same against the error
  expected at the same node of the window (the mean square over all windows at that
  node), so a regime is not blamed for merely coming late in the windows.
* **frequency band**: the residual sequences' power (boxcar periodogram, zero-padded,
  windows pooled; shares sum to 1 over the bands below the Nyquist frequency).
* **whiteness**: the residual's autocorrelation at lags of 1..L frames, pooled within
  windows, against MATLAB ``resid``'s 99% bound ``2.58 / sqrt(N)``. Short open-loop
  windows start from an estimated state whose small error drifts smoothly, so the
  residual is first projected off each window's initial-state sensitivities (what a better
  initial state could explain); a perfect model then leaves white sensor noise.
* **cross-correlation with the command**: the residual's acceleration (second difference
  over the nodes, s^-2) against the command's change across ``t - lag`` (the increment of
  the frame means of the logged command, a pre-whitened input), at lags of -L..L frames.
  The theta residual is multiplied by ``-cos(theta)`` first, so hanging and upright data,
  where a push turns the pole opposite ways, add up. A significant positive correlation at
  lags 0..d s says the model answers command changes more strongly or earlier than the rig
  over the last d s (an unmodelled dead time or motor lag shows as lags 0..about d).

* **dependence**: the acceleration mismatch (a second difference of the error over about
  ``DEP_STRIDE_S`` s, so the encoder noise does not drown it) regressed, pooled over the
  inner nodes of every window, on the measured state and the command at the same node:
  x, x_dot, sin theta, theta_dot, u, |u|, sign x_dot, sign u and |x| sign x_dot (a
  position-dependent friction) (velocities from
  Savitzky-Golay derivatives; a sign is 0 at rest or at |u| <= ``U_EPS``). One multiple
  regression per channel; each variable's partial R^2 (what it explains beyond the
  others) and t value, the standard error widened by Bartlett's factor for the serial
  correlation of the residual and of the variable. A variable counts at
  |t| > ``DEP_T`` (about 0.01 over the 18 tests) and a partial R^2 of at least
  ``DEP_MIN_R2``; then a finding names it and what physics depends on it, e.g. "the x
  acceleration mismatch grows with x: a position-dependent force (cable, spring, track
  slope)", with the implied force per unit of the variable (the total mass times the
  slope, when the model's values are given).

Findings are short sentences sorted by ``strength``, each weighted by its channel's NRMSE
share: for a regime the excess energy (error or acceleration residual above what is
expected at the same nodes) as a fraction of the channel's total; for the command
correlation the squared peak correlation (the residual variance the best lag explains);
for a dependence its partial R^2 of the acceleration mismatch above the sensor noise;
state, band and whiteness findings are descriptive and weighted low. For each regime and
channel the stronger of the error and the acceleration-mismatch reading is kept.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import signal

from s2r_sysid.diagnose.compare import DEFAULT_HORIZONS, channel_nrmse, channel_rmse, horizon_mask
from s2r_sysid.effects import Catalogue, default_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.priors import track_half_length as metadata_track_half_length
from s2r_sysid.identify.score import WindowErrors
from s2r_sysid.identify.windows import WindowSet
from s2r_sysid.sim.analytic import GRAVITY
from s2r_sysid.sim.commands import CommandSignal

DEFAULT_BANDS: tuple[tuple[float, float], ...] = ((0.0, 1.0), (1.0, 3.0), (3.0, 8.0), (8.0, 25.0))
#: Commands with |u| at most this do not count for a reversal (noise around 0).
U_EPS = 0.02
#: |u| above this is saturated.
U_SAT = 0.95
#: Fraction of the track half length beyond which the cart is "near the track ends".
TRACK_END_FRACTION = 0.8
#: 99% two-sided bound factor of MATLAB ``resid``.
BOUND_99 = 2.58
CHANNELS = ("x", "theta")
SYMBOL = {"x": "x", "theta": "θ"}
#: A regime finding needs a ratio beyond this (or below its inverse) and enough nodes.
MIN_RATIO = 1.3
MIN_NODES = 20
#: A channel whose residual, less the initial-state part, is within this many noise
#: sigmas is at the noise level.
NOISE_FACTOR = 2.0
MIN_SHARE = 0.01
MAX_SHARE = 0.9
#: The dependence regression: stride (s) of the second difference, the |t| a variable
#: needs (two-sided 0.01 / 18 tests), and the partial R^2 it must explain.
DEP_STRIDE_S = 0.06
DEP_T = 3.7
DEP_MIN_R2 = 0.005
#: The regressors: key -> (label, unit, what depends on it for the x and theta channels).
DEP_VARIABLES: Mapping[str, tuple[str, str, str, str]] = {
    "x": ("x", "m", "a position-dependent force (cable, spring, track slope)",
          "a position-dependent force on the cart felt through the coupling, or a torque that depends on the "
          "cart position (cable, spring, track slope)"),
    "x_dot": ("ẋ", "m/s", "a velocity-dependent force (viscous friction, motor back-EMF)",
              "a torque from the cart's speed (air drag on the pole, a coupling the model lacks)"),
    "sin_theta": ("sin θ", "", "a pole-angle-dependent force (pole mass, length or its centre of mass)",
                  "a gravity torque the model gets wrong (pole mass distribution, a bent or offset pole)"),
    "theta_dot": ("θ̇", "rad/s", "a force from the pole's rate (pivot friction acting on the cart)",
                  "a rate-dependent torque (pivot damping)"),
    "u": ("u", "", "the motor force is mis-scaled (force gain, saturation)",
          "the command turns the pole more or less than modelled (force gain, pole inertia)"),
    "abs_u": ("|u|", "", "a force that pushes one way whatever the command's sign: the motor's gain differs "
              "per direction (motor asymmetry)", "a torque that grows with the command's size whatever its sign "
              "(motor asymmetry)"),
    "sign_x_dot": ("sign ẋ", "", "a force that flips with the direction of motion (dry friction)",
                   "a torque that flips with the cart's direction of motion"),
    "sign_u": ("sign u", "", "a force that flips with the command's direction (deadband, motor asymmetry)",
               "a torque that flips with the command's direction"),
    "abs_x_sign_x_dot": ("|x| sign ẋ", "m", "a friction that grows toward the track's ends (a worn or dirty "
                         "track, a dragging cable)", "a torque from a friction that depends on the cart position"),
}


@dataclass(frozen=True)
class Finding:
    """One plain-language finding; ``strength`` sorts them (see module doc)."""

    text: str
    strength: float
    kind: str  # state | regime | band | crosscorr | whiteness | noise | dependence
    channel: str | None = None
    key: str | None = None

    def to_json(self) -> dict:
        return {"text": self.text, "strength": self.strength, "kind": self.kind, "channel": self.channel,
                "key": self.key}


@dataclass(frozen=True)
class RegimeStat:
    """Error in one regime: RMS (m, rad), share of nodes, ratios to the average."""

    name: str
    description: str
    nodes: int
    share: float
    rms: tuple[float, float]
    ratio: tuple[float, float]  # against the error expected at the same nodes
    ratio_raw: tuple[float, float]  # against the overall RMS
    excess: tuple[float, float]  # (sum e^2 - expected) / total sum e^2, per channel
    #: The same for the acceleration residual (second difference of the error, m/s^2 and
    #: rad/s^2): local in time, it shows where the gap *arises*, the error where it shows.
    accel_rms: tuple[float, float] = (math.nan, math.nan)
    accel_ratio: tuple[float, float] = (math.nan, math.nan)
    accel_excess: tuple[float, float] = (math.nan, math.nan)

    def to_json(self) -> dict:
        return {"description": self.description, "nodes": self.nodes, "share": self.share,
                "rms_x": self.rms[0], "rms_theta": self.rms[1], "ratio_x": self.ratio[0],
                "ratio_theta": self.ratio[1], "ratio_raw_x": self.ratio_raw[0],
                "ratio_raw_theta": self.ratio_raw[1], "excess_x": self.excess[0], "excess_theta": self.excess[1],
                "accel_rms_x": self.accel_rms[0], "accel_rms_theta": self.accel_rms[1],
                "accel_ratio_x": self.accel_ratio[0], "accel_ratio_theta": self.accel_ratio[1],
                "accel_excess_x": self.accel_excess[0], "accel_excess_theta": self.accel_excess[1]}


@dataclass(frozen=True)
class Correlation:
    """A pooled correlation function per channel: lags (s), values (L, 2), 99% bound,
    and the contiguous lag ranges (s) around the peak: above the bound, and above both
    the bound and half the peak; ``None`` where nothing is significant."""

    lags_s: tuple[float, ...]
    values: np.ndarray
    bound: float
    n: int
    significant: tuple[tuple[float, float] | None, tuple[float, float] | None]
    main: tuple[tuple[float, float] | None, tuple[float, float] | None]
    peak_lag_s: tuple[float | None, float | None]
    peak: tuple[float, float]

    def to_json(self) -> dict:
        out = {"lags_s": list(self.lags_s), "bound": self.bound, "n": self.n}
        for c, name in enumerate(CHANNELS):
            out[name] = [float(v) for v in self.values[:, c]]
            out[f"significant_lags_s_{name}"] = list(self.significant[c]) if self.significant[c] else None
            out[f"main_lags_s_{name}"] = list(self.main[c]) if self.main[c] else None
            out[f"peak_lag_s_{name}"] = self.peak_lag_s[c]
            out[f"peak_{name}"] = self.peak[c]
        return out


@dataclass(frozen=True, eq=False)
class Dependence:
    """The acceleration mismatch regressed on the state and the command (module doc):
    per variable (rows, ``variables``) and channel (columns x, theta) the slope in
    mismatch units (m/s^2, rad/s^2) per unit of the variable, its t value (Bartlett-widened),
    its partial R^2 and its R^2 alone; ``noise_share``: the part of the mismatch's variance
    that the sensor noise accounts for."""

    variables: tuple[str, ...]
    n: int
    stride_s: float
    r2: tuple[float, float]
    coef: np.ndarray  # (V, 2)
    t: np.ndarray  # (V, 2)
    partial_r2: np.ndarray  # (V, 2)
    r2_alone: np.ndarray  # (V, 2)
    bartlett: np.ndarray  # (V, 2) variance inflation for serial correlation
    noise_share: tuple[float, float]
    significant: np.ndarray  # (V, 2) bool

    def to_json(self) -> dict:
        out = {"variables": list(self.variables), "nodes": self.n, "stride_s": self.stride_s,
               "t_threshold": DEP_T, "min_partial_r2": DEP_MIN_R2}
        for c, ch in enumerate(CHANNELS):
            out[ch] = {"r2": self.r2[c], "noise_share": self.noise_share[c],
                       "by_variable": {v: {"coef": float(self.coef[j, c]), "t": float(self.t[j, c]),
                                           "partial_r2": float(self.partial_r2[j, c]),
                                           "r2_alone": float(self.r2_alone[j, c]),
                                           "bartlett": float(self.bartlett[j, c]),
                                           "significant": bool(self.significant[j, c])}
                                       for j, v in enumerate(self.variables)}}
        return out


@dataclass(frozen=True, eq=False)
class WhereResult:
    """The breakdown of one model's error (see module doc); ``to_json()`` goes under
    ``"where"`` in ``s2r-diagnosis/1``."""

    label: str
    effects: tuple[str, ...]
    n_windows: int
    n_nodes: int
    window_s: float
    frame_period_s: float
    rmse: tuple[float, float]
    nrmse: tuple[float, float]
    state_share: tuple[float, float]
    horizons_s: tuple[float, ...]
    rmse_h: np.ndarray  # (H, 2)
    nrmse_h: np.ndarray  # (H, 2)
    regimes: tuple[RegimeStat, ...]
    bands_hz: tuple[tuple[float, float], ...]
    band_power: np.ndarray  # (B, 2) mean-square error per band (m^2, rad^2); NaN above Nyquist
    band_share: np.ndarray  # (B, 2)
    whiteness: Correlation
    crosscorr: Correlation
    findings: tuple[Finding, ...]
    track_half_length_m: float | None = None
    #: Sensor noise (m, rad) estimated from the residual's frame-to-frame roughness, and
    #: the RMS of what no initial state explains; a channel is at the noise level when
    #: that is under ``NOISE_FACTOR`` noise sigmas (needs the model's values).
    noise_sigma: tuple[float, float] = (math.nan, math.nan)
    unexplained_rms: tuple[float, float] = (math.nan, math.nan)
    at_noise_level: tuple[bool, bool] = (False, False)
    #: the acceleration mismatch regressed on the state and the command (None: too few nodes)
    dependence: Dependence | None = None

    @property
    def error(self) -> float:
        """Mean of the x and theta NRMSE over every node."""
        return 0.5 * (self.nrmse[0] + self.nrmse[1])

    def regime(self, name: str) -> RegimeStat:
        for r in self.regimes:
            if r.name == name:
                return r
        raise S2RError(f"unknown regime {name!r}; known: {', '.join(r.name for r in self.regimes)}")

    def to_json(self) -> dict:
        from s2r_sysid.jsonio import finite

        return finite({
            "model": self.label,
            "effects": list(self.effects),
            "windows": self.n_windows,
            "nodes": self.n_nodes,
            "window_s": self.window_s,
            "frame_period_s": self.frame_period_s,
            "error_nrmse": self.error,
            "by_state": {name: {"rmse": self.rmse[c], "nrmse": self.nrmse[c], "share": self.state_share[c]}
                         for c, name in enumerate(CHANNELS)},
            "by_horizon": {"horizons_s": list(self.horizons_s),
                           "rmse_x": [float(v) for v in self.rmse_h[:, 0]],
                           "rmse_theta": [float(v) for v in self.rmse_h[:, 1]],
                           "nrmse_x": [float(v) for v in self.nrmse_h[:, 0]],
                           "nrmse_theta": [float(v) for v in self.nrmse_h[:, 1]]},
            "by_regime": {r.name: r.to_json() for r in self.regimes},
            "by_band": {"bands_hz": [list(b) for b in self.bands_hz],
                        "power_x": [float(v) for v in self.band_power[:, 0]],
                        "power_theta": [float(v) for v in self.band_power[:, 1]],
                        "share_x": [float(v) for v in self.band_share[:, 0]],
                        "share_theta": [float(v) for v in self.band_share[:, 1]]},
            "whiteness": self.whiteness.to_json(),
            "crosscorr_command": self.crosscorr.to_json(),
            "track_half_length_m": self.track_half_length_m,
            "noise": {"sigma_x": self.noise_sigma[0], "sigma_theta": self.noise_sigma[1],
                      "unexplained_rms_x": self.unexplained_rms[0], "unexplained_rms_theta": self.unexplained_rms[1],
                      "at_noise_level_x": self.at_noise_level[0], "at_noise_level_theta": self.at_noise_level[1]},
            "dependence": self.dependence.to_json() if self.dependence is not None else None,
            "findings": [f.to_json() for f in self.findings],
        })


# --- per-frame features -------------------------------------------------------------------


def _velocity(t: np.ndarray, x: np.ndarray, period: float) -> np.ndarray:
    """dx/dt from a Savitzky-Golay derivative over about 0.1 s (>= 5 frames)."""
    ok = np.isfinite(x)
    if ok.sum() < 2:
        return np.zeros_like(x)
    xf = np.interp(t, t[ok], x[ok])
    n = max(5, int(round(0.1 / period)) | 1)
    if xf.size >= n:
        return signal.savgol_filter(xf, n, 2, deriv=1, delta=period)
    return np.gradient(xf, t) if xf.size > 1 else np.zeros_like(xf)


def _speed(t: np.ndarray, x: np.ndarray, period: float) -> np.ndarray:
    """|x_dot| (m/s) from a Savitzky-Golay derivative over about 0.1 s (>= 5 frames)."""
    return np.abs(_velocity(t, x, period))


def _reversal_flags(t: np.ndarray, t_cmd: np.ndarray, u: np.ndarray, within: float) -> np.ndarray:
    """True at times ``t`` within ``within`` s after a sign change of the command."""
    keep = np.abs(u) > U_EPS
    if keep.sum() < 2:
        return np.zeros(t.shape, bool)
    s = np.sign(u[keep])
    tc = t_cmd[keep]
    rev = tc[1:][s[1:] != s[:-1]]
    if rev.size == 0:
        return np.zeros(t.shape, bool)
    k = np.searchsorted(rev, t, side="right") - 1
    return (k >= 0) & (t - rev[np.clip(k, 0, None)] <= within + 1e-12)


def _node_features(windows: WindowSet, *, period: float, reversal_s: float) -> dict[str, np.ndarray]:
    """(N, M+1) speed, reversal flag and |u| at the nodes, from each episode; also the
    signed x_dot, theta_dot and u (the dependence regression)."""
    n, m1 = windows.t.shape
    speed = np.zeros((n, m1))
    rev = np.zeros((n, m1), bool)
    uabs = np.zeros((n, m1))
    xdot = np.zeros((n, m1))
    thdot = np.zeros((n, m1))
    uval = np.zeros((n, m1))
    idx = windows.start[:, None] + np.arange(m1)
    for e, ep in enumerate(windows.episodes):
        sel = np.flatnonzero(windows.episode == e)
        if sel.size == 0:
            continue
        tm = np.asarray(ep.t_meas, float)
        v = _velocity(tm, np.asarray(ep.x, float), period)
        th = np.asarray(ep.theta, float)
        ok = np.isfinite(th)
        thu = np.full_like(th, np.nan)
        if ok.any():
            thu[ok] = np.unwrap(th[ok])
        w = _velocity(tm, thu, period)
        t_cmd, u = np.asarray(ep.t_cmd, float), np.asarray(ep.u, float)
        rf = _reversal_flags(tm, t_cmd, u, reversal_s)
        uv = CommandSignal(t_cmd, u).value_at(tm) if u.size else np.zeros_like(tm)
        k = idx[sel]
        speed[sel], rev[sel], uabs[sel] = np.abs(v)[k], rf[k], np.abs(uv)[k]
        xdot[sel], thdot[sel], uval[sel] = v[k], w[k], uv[k]
    return {"speed": speed, "reversal": rev, "uabs": uabs, "x_dot": xdot, "theta_dot": thdot, "u": uval}


# --- correlations -------------------------------------------------------------------------


def _ranges(lags: np.ndarray, vals: np.ndarray, bound: float):
    """Contiguous lag runs around the peak: above the bound; above the bound and half the peak."""
    a = np.abs(vals)
    if not np.any(np.isfinite(a)):
        return None, None, None, float("nan")
    a = np.where(np.isfinite(a), a, 0.0)
    i = int(np.argmax(a))
    peak = float(vals[i])
    if a[i] <= bound:
        return None, None, float(lags[i]), peak

    def run(ok):
        lo = hi = i
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        while hi < ok.size - 1 and ok[hi + 1]:
            hi += 1
        return float(lags[lo]), float(lags[hi])

    same_sign = np.sign(vals) == np.sign(peak)
    sig = run((a > bound) & same_sign)
    main = run((a > bound) & (a >= 0.5 * a[i]) & same_sign)
    return sig, main, float(lags[i]), peak


def _correlation(lags_s, vals, n, bound) -> Correlation:
    lags = np.asarray(lags_s, float)
    sig, main, pk_lag, pk = [], [], [], []
    for c in range(2):
        s, m_, pl, p = _ranges(lags, vals[:, c], bound)
        sig.append(s)
        main.append(m_)
        pk_lag.append(pl)
        pk.append(p)
    return Correlation(tuple(float(v) for v in lags), vals, bound, n, tuple(sig), tuple(main), tuple(pk_lag),
                       tuple(pk))


def _autocorrelation(e: np.ndarray, mask: np.ndarray, n_lags: int, period: float) -> Correlation:
    """Pooled within-window autocorrelation of the residual at lags 1..n_lags frames."""
    ez = np.where(mask[..., None], e, 0.0)
    den = np.sum(ez**2, axis=(0, 1))
    vals = np.full((n_lags, 2), np.nan)
    for j in range(1, n_lags + 1):
        if j >= ez.shape[1]:
            break
        vals[j - 1] = np.sum(ez[:, j:] * ez[:, :-j], axis=(0, 1)) / np.where(den > 0, den, np.nan)
    n = int(mask.sum())
    bound = BOUND_99 / math.sqrt(max(n, 1))
    return _correlation([round(j * period, 9) for j in range(1, n_lags + 1)], vals, n, bound)


#: Finite-difference steps of the initial-state sensitivities (m, m/s, rad, rad/s).
SENSITIVITY_STEP = np.array([1e-4, 1e-3, 1e-4, 1e-3])


def _project_out_initial_state(windows: WindowSet, e: np.ndarray, mask: np.ndarray, values, effects,
                               states0: np.ndarray, gravity: float, scale: np.ndarray) -> np.ndarray:
    """The residual less what a better initial state could explain: each window's error
    projected off the columns of d(prediction)/d(initial state) (least squares, channels
    weighted by ``1 / scale``)."""
    from s2r_sysid.identify.windows import predict

    base = predict(windows, values, effects, states0, gravity=gravity)
    w = mask[..., None] / scale
    cols = []
    for i in range(4):
        dz = np.zeros(4)
        dz[i] = SENSITIVITY_STEP[i]
        cols.append(((predict(windows, values, effects, states0 + dz, gravity=gravity) - base) / dz[i] * w)
                    .reshape(windows.n, -1))
    sm = np.stack(cols, axis=-1)  # (N, R, 4)
    sm = np.where(np.isfinite(sm), sm, 0.0)
    r = (np.where(mask[..., None], e, 0.0) * w).reshape(windows.n, -1)
    sts = np.einsum("nri,nrj->nij", sm, sm)
    ridge = 1e-9 * np.trace(sts, axis1=1, axis2=2)[:, None, None] * np.eye(4) + 1e-12 * np.eye(4)
    coef = np.linalg.solve(sts + ridge, np.einsum("nri,nr->ni", sm, r)[..., None])[..., 0]
    out = (r - np.einsum("nri,ni->nr", sm, coef)).reshape(e.shape) * scale
    return np.where(mask[..., None], out, 0.0)


def _acceleration_residual(windows: WindowSet, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, M-1, 2) second difference of the error at nodes 1..M-1 (units / s^2), and its mask."""
    t = windows.t
    h0 = t[:, 1:-1] - t[:, :-2]
    h1 = t[:, 2:] - t[:, 1:-1]
    d1 = (e[:, 2:] - e[:, 1:-1]) / h1[..., None]
    d0 = (e[:, 1:-1] - e[:, :-2]) / h0[..., None]
    r = 2.0 * (d1 - d0) / (h0 + h1)[..., None]
    ok = windows.mask[:, 2:] & windows.mask[:, 1:-1] & windows.mask[:, :-2] & np.all(np.isfinite(r), axis=-1)
    return np.where(ok[..., None], r, 0.0), ok


def _pooled_acf(a: np.ndarray, ok: np.ndarray, n_lags: int) -> np.ndarray:
    """(n_lags,) autocorrelation of ``a`` (N, K) at lags 1..n_lags, pooled within windows."""
    z = np.where(ok, a, 0.0)
    den = float(np.sum(z**2))
    out = np.zeros(n_lags)
    if den <= 0:
        return out
    for j in range(1, n_lags + 1):
        if j >= z.shape[1]:
            break
        out[j - 1] = float(np.sum(z[:, j:] * z[:, :-j])) / den
    return out


def _dependence(windows: WindowSet, e: np.ndarray, mask: np.ndarray, feats: Mapping[str, np.ndarray],
                period: float, sigma: np.ndarray, rest_speed: float) -> Dependence | None:
    """The dependence regression of the module doc; ``e`` (N, M+1, 2) with 0 off ``mask``."""
    t = windows.t
    m1 = t.shape[1]
    k = max(1, int(round(DEP_STRIDE_S / period)))
    if m1 < 2 * k + 1:
        k = max(1, (m1 - 1) // 2)
    if m1 < 3:
        return None
    i = np.arange(k, m1 - k)
    h0, h1 = t[:, i] - t[:, i - k], t[:, i + k] - t[:, i]
    with np.errstate(invalid="ignore", divide="ignore"):
        d = 2.0 * ((e[:, i + k] - e[:, i]) / h1[..., None] - (e[:, i] - e[:, i - k]) / h0[..., None]) \
            / (h0 + h1)[..., None]
    ok = mask[:, i - k] & mask[:, i] & mask[:, i + k] & np.all(np.isfinite(d), axis=-1)
    xdot, udot = feats["x_dot"][:, i], feats["u"][:, i]
    cols = {
        "x": windows.y[:, i, 0],
        "x_dot": xdot,
        "sin_theta": np.sin(windows.y[:, i, 1]),
        "theta_dot": feats["theta_dot"][:, i],
        "u": udot,
        "abs_u": np.abs(udot),
        "sign_x_dot": np.sign(xdot) * (np.abs(xdot) >= rest_speed),
        "sign_u": np.sign(udot) * (np.abs(udot) > U_EPS),
        "abs_x_sign_x_dot": np.abs(windows.y[:, i, 0]) * np.sign(xdot) * (np.abs(xdot) >= rest_speed),
    }
    names = tuple(cols)
    f = np.stack([cols[n] for n in names], axis=-1)  # (N, K, V)
    ok &= np.all(np.isfinite(f), axis=-1)
    n = int(ok.sum())
    nv = len(names)
    if n < 10 * (nv + 1):
        return None
    fz = f[ok]
    mu, sd = fz.mean(axis=0), fz.std(axis=0)
    live = sd > 1e-12 * np.maximum(1.0, np.abs(mu))
    zs = np.where(live, (fz - mu) / np.where(live, sd, 1.0), 0.0)
    a_full = np.column_stack([np.ones(n), zs[:, live]])
    live_idx = np.flatnonzero(live)
    shape = (nv, 2)
    coef, tval, pr2, r2a, bart = (np.full(shape, np.nan) for _ in range(5))
    sig = np.zeros(shape, bool)
    r2, noise_share = [math.nan, math.nan], [math.nan, math.nan]
    n_lags = min(ok.shape[1] - 1, 2 * k + max(1, int(round(0.2 / period))))
    hk = float(np.median(h0[ok])) if n else period
    ata_inv = np.linalg.pinv(a_full.T @ a_full)
    p = a_full.shape[1]
    # per variable, the design without it and the autocorrelation of the variable's part
    # the others do not explain (Bartlett's factor): the same for both channels
    without, rho_vars = [], []
    for col in range(live_idx.size):
        q = col + 1
        others = np.delete(a_full, q, axis=1)
        g, *_ = np.linalg.lstsq(others, a_full[:, q], rcond=None)
        fres = np.zeros(ok.shape)
        fres[ok] = a_full[:, q] - others @ g
        without.append(others)
        rho_vars.append(_pooled_acf(fres, ok, n_lags))
    for c in range(2):
        y = d[..., c][ok]
        yc = y - y.mean()
        sst = float(yc @ yc)
        if sst <= 0:
            continue
        beta = ata_inv @ (a_full.T @ y)
        res = y - a_full @ beta
        rss = float(res @ res)
        r2[c] = 1.0 - rss / sst
        if np.isfinite(sigma[c]):
            noise_share[c] = float(min(1.0, n * 6.0 * sigma[c] ** 2 / hk**4 / sst))
        s2 = rss / max(1, n - p)
        res_grid = np.zeros(ok.shape)
        res_grid[ok] = res
        rho_r = _pooled_acf(res_grid, ok, n_lags)
        for col, j in enumerate(live_idx):
            q = col + 1
            others = without[col]
            b_o, *_ = np.linalg.lstsq(others, y, rcond=None)
            rss_o = float(np.sum((y - others @ b_o) ** 2))
            pr2[j, c] = (rss_o - rss) / rss_o if rss_o > 0 else 0.0
            zj = zs[:, j]
            r2a[j, c] = float((zj @ yc) ** 2 / max((zj @ zj) * sst, 1e-300))
            bart[j, c] = max(1.0, 1.0 + 2.0 * float(np.sum(rho_r * rho_vars[col])))
            se = math.sqrt(max(s2 * ata_inv[q, q], 1e-300) * bart[j, c])
            tval[j, c] = beta[q] / se
            coef[j, c] = beta[q] / sd[j]
            sig[j, c] = bool(abs(tval[j, c]) > DEP_T and pr2[j, c] >= DEP_MIN_R2)
    return Dependence(names, n, round(k * period, 9), _t(r2), coef, tval, pr2, r2a, bart, _t(noise_share), sig)


def _command_crosscorr(windows: WindowSet, e: np.ndarray, n_lags: int, period: float) -> Correlation:
    """Correlation of the acceleration residual with the command's change at ``t - lag``."""
    r, ok = _acceleration_residual(windows, e)
    # theta: a push turns the pole one way hanging and the other upright
    r = r.copy()
    r[..., 1] *= -np.cos(windows.y[:, 1:-1, 1])
    tn = windows.t[:, 1:-1]
    lags = np.round(np.arange(-n_lags, n_lags + 1) * period, 9)
    v = np.zeros((lags.size,) + tn.shape)
    for ep_i, ep in enumerate(windows.episodes):
        sel = np.flatnonzero(windows.episode == ep_i)
        if sel.size == 0 or ep.u.size == 0:
            continue
        sig = CommandSignal(np.asarray(ep.t_cmd, float), np.asarray(ep.u, float))
        ts = tn[sel]
        for j, lag in enumerate(lags):
            after = sig.mean_delayed(ts, ts + period, lag)
            before = sig.mean_delayed(ts - period, ts, lag)
            v[j, sel] = after - before
    n = int(ok.sum())
    vals = np.full((lags.size, 2), np.nan)
    if n > 2:
        w = ok.astype(float)
        rm = (r * w[..., None]).sum(axis=(0, 1)) / n
        rc = np.where(ok[..., None], r - rm, 0.0)
        rden = np.sum(rc**2, axis=(0, 1))
        for j in range(lags.size):
            vj = v[j]
            vc = np.where(ok, vj - (vj * w).sum() / n, 0.0)
            vden = np.sum(vc**2)
            num = np.sum(rc * vc[..., None], axis=(0, 1))
            with np.errstate(invalid="ignore", divide="ignore"):
                vals[j] = np.where((rden > 0) & (vden > 0), num / np.sqrt(rden * vden), np.nan)
    bound = BOUND_99 / math.sqrt(max(n, 1))
    return _correlation(lags, vals, n, bound)


# --- the breakdown ------------------------------------------------------------------------


def _bands(e: np.ndarray, mask: np.ndarray, period: float, bands) -> tuple[np.ndarray, np.ndarray]:
    """Mean-square residual per band (pooled windows) and its share, per channel."""
    ez = np.where(mask[..., None], e, 0.0)
    m1 = ez.shape[1]
    nfft = max(64, 1 << int(math.ceil(math.log2(4 * m1))))
    fs = 1.0 / period
    f, p = signal.periodogram(ez, fs=fs, window="boxcar", nfft=nfft, detrend=False, scaling="density", axis=1)
    df = f[1] - f[0]
    total_p = p.sum(axis=0) * df  # (F, 2) summed over windows
    nyq = fs / 2.0
    power = np.full((len(bands), 2), np.nan)
    n_w = max(ez.shape[0], 1)
    for b, (lo, hi) in enumerate(bands):
        if lo >= nyq:
            continue
        last = b == len(bands) - 1 or bands[b + 1][0] >= nyq
        sel = (f >= lo) & ((f <= hi) if last else (f < hi))
        power[b] = total_p[sel].sum(axis=0) / n_w
    tot = np.nansum(power, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = power / np.where(tot > 0, tot, np.nan)
    return power, share


def _band_label(lo: float, hi: float) -> str:
    return f"{lo:g}–{hi:g} Hz"


def _ms(lo: float, hi: float) -> str:
    a, b = lo * 1000.0, hi * 1000.0
    return f"{a:.0f} ms" if math.isclose(a, b) else f"{a:.0f}–{b:.0f} ms"


def _t(v) -> tuple[float, float]:
    return tuple(float(x) for x in v)


class _Energy:
    """Squared residuals (N, K, 2) over valid nodes, with the mean square expected at each
    node index (over all windows), for regime statistics."""

    def __init__(self, r: np.ndarray, ok: np.ndarray):
        self.ok = ok
        self.r2 = np.where(ok[..., None], r, 0.0) ** 2
        cnt = ok.sum(axis=0)
        exp_k = self.r2.sum(axis=0) / np.maximum(cnt, 1)[:, None]
        self.expected = exp_k[None] * ok[..., None]
        self.total = self.r2.sum(axis=(0, 1))

    def regime(self, flag: np.ndarray):
        """Node count, RMS, ratio to the expected RMS, and excess energy share per channel."""
        sel = flag & self.ok
        k = int(sel.sum())
        if k == 0:
            nan = np.full(2, np.nan)
            return 0, nan, nan, nan
        s2 = self.r2[sel].sum(axis=0)
        ex = self.expected[sel].sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(s2 / k)
            ratio = np.where(ex > 0, np.sqrt(s2 / np.where(ex > 0, ex, 1.0)), np.nan)
            excess = np.where(self.total > 0, (s2 - ex) / np.where(self.total > 0, self.total, 1.0), np.nan)
        return k, rms, ratio, excess


def analyse_where(windows: WindowSet, errors: WindowErrors, *, values: Mapping[str, float] | None = None,
                  effects: Sequence[str] = (), gravity: float = GRAVITY, catalogue: Catalogue | None = None,
                  label: str = "", horizons: Sequence[float] = DEFAULT_HORIZONS, horizon: float | None = None,
                  track_half_length: float | None = None, bands: Sequence[tuple[float, float]] = DEFAULT_BANDS,
                  reversal_s: float = 0.1, rest_speed: float = 0.02, max_lag_s: float = 0.3) -> WhereResult:
    """Break one model's open-loop errors on ``windows`` down (see module doc).

    The model (``values``: every parameter; ``effects``: active effect names; ``gravity``
    m/s^2) is used only for the whiteness test, whose residual is first cleared of what a
    better initial state could explain (without ``values`` the raw error is tested, and the
    initial-state error makes it look coloured). ``label`` names the model in the output;
    ``horizon`` (s) scores only nodes that far into their window (default: all);
    ``track_half_length`` (m) overrides the rig metadata; ``reversal_s`` s, ``rest_speed``
    m/s and ``max_lag_s`` s tune the regimes and the correlation lags."""
    e = np.asarray(errors.error, float)
    if e.shape != windows.y.shape:
        raise S2RError(f"errors of shape {e.shape} do not match the windows' {windows.y.shape}")
    period = float(np.median(np.diff(windows.t, axis=1)))
    mask = horizon_mask(windows, horizon, period=period) & np.all(np.isfinite(e), axis=-1)
    n_nodes = int(mask.sum())
    if n_nodes < 3:
        raise S2RError(f"too little data to localise the error: {n_nodes} scored node(s)")
    e = np.where(mask[..., None], e, 0.0)
    rmse = channel_rmse(e, mask)
    nrmse = channel_nrmse(windows, e, mask)
    tot_n = np.nansum(nrmse)
    share = nrmse / tot_n if tot_n > 0 else np.full(2, 0.5)
    share = np.where(np.isfinite(share), share, 0.0)

    # by horizon
    win_s = float(np.median(windows.t[:, -1] - windows.t[:, 0]))
    hs = sorted({float(h) for h in horizons if h <= win_s + 0.5 * period} | {round(win_s, 6)})
    sels = [mask & horizon_mask(windows, None if h >= hs[-1] else h, period=period) for h in hs]
    rmse_h = np.array([channel_rmse(e, sel) for sel in sels])
    nrmse_h = np.array([channel_nrmse(windows, e, sel) for sel in sels])

    # by regime
    feats = _node_features(windows, period=period, reversal_s=reversal_s)
    c = np.cos(windows.y[..., 1])
    half = track_half_length if track_half_length is not None else metadata_track_half_length(windows.episodes)
    if half is None:
        xs = np.abs(windows.y[..., 0][windows.mask])
        half_used, half_src = (float(xs.max()) if xs.size else 0.0), "data's max |x|"
    else:
        half_used, half_src = float(half), "track half length"
    defs = (
        ("hanging", "while the pole hangs (cos θ < -0.5)", c < -0.5),
        ("upright", "near upright (cos θ > 0.9)", c > 0.9),
        ("mid_swing", "in mid-swing (-0.5 <= cos θ <= 0.9)", (c >= -0.5) & (c <= 0.9)),
        ("at_rest", f"while the cart is at rest (|ẋ| < {rest_speed:g} m/s)", feats["speed"] < rest_speed),
        ("moving", f"while the cart moves (|ẋ| >= {rest_speed:g} m/s)", feats["speed"] >= rest_speed),
        ("after_reversal", f"just after a command reversal (within {reversal_s * 1000:.0f} ms)", feats["reversal"]),
        ("track_end", f"near the track ends (|x| > {TRACK_END_FRACTION:g} × {half_used:.3g} m, {half_src})",
         np.abs(windows.y[..., 0]) > TRACK_END_FRACTION * half_used if half_used > 0 else np.zeros_like(mask)),
        ("saturated", f"at saturated commands (|u| > {U_SAT:g})", feats["uabs"] > U_SAT),
    )
    acc, acc_ok = _acceleration_residual(windows, np.where(mask[..., None], e, np.nan))
    err_stats = _Energy(e, mask)
    acc_stats = _Energy(acc, acc_ok)
    regimes = []
    for name, desc, flag in defs:
        k, rms, ratio, excess = err_stats.regime(flag)
        _, a_rms, a_ratio, a_excess = acc_stats.regime(flag[:, 1:-1])
        with np.errstate(invalid="ignore", divide="ignore"):
            raw = np.where(rmse > 0, rms / rmse, np.nan)
        regimes.append(RegimeStat(name, desc, k, k / n_nodes, _t(rms), _t(ratio), _t(raw), _t(excess),
                                  _t(a_rms), _t(a_ratio), _t(a_excess)))

    # spectra and correlations
    bands_t = tuple((float(lo), float(hi)) for lo, hi in bands)
    power, bshare = _bands(e, mask, period, bands_t)
    n_lags = max(3, int(math.ceil(max_lag_s / period - 1e-9)))
    if values is not None:
        cat = catalogue or default_catalogue()
        active = cat.active(cat.resolve(list(effects), what="where: effects"))
        scale = np.where(rmse > 0, rmse, 1.0)
        with np.errstate(all="ignore"):
            e_white = _project_out_initial_state(windows, e, mask, values, active, np.asarray(errors.states0, float),
                                                 float(gravity), scale)
    else:
        e_white = e
    acf = _autocorrelation(e_white, mask, min(n_lags, windows.n_intervals), period)
    xcc = _command_crosscorr(windows, np.where(mask[..., None], e, np.nan), n_lags, period)

    sigma = _noise_sigma(e, mask)
    dep = _dependence(windows, e, mask, feats, period, sigma, rest_speed)
    total_mass = None
    if values is not None and "mass_cart" in values and "mass_pole" in values:
        total_mass = float(values["mass_cart"]) + float(values["mass_pole"])
    if values is not None:
        unexplained = channel_rmse(e_white, mask)
        quiet = tuple(bool(np.isfinite(sigma[c]) and unexplained[c] <= NOISE_FACTOR * sigma[c]) for c in range(2))
    else:
        unexplained, quiet = np.full(2, np.nan), (False, False)
    findings = _findings(share, rmse, nrmse, regimes, bands_t, bshare, acf, xcc, period, sigma, quiet, dep,
                         total_mass)
    return WhereResult(
        label=label, effects=tuple(effects), n_windows=windows.n, n_nodes=n_nodes, window_s=win_s,
        frame_period_s=period, rmse=tuple(float(v) for v in rmse), nrmse=tuple(float(v) for v in nrmse),
        state_share=tuple(float(v) for v in share), horizons_s=tuple(hs), rmse_h=rmse_h, nrmse_h=nrmse_h,
        regimes=tuple(regimes), bands_hz=bands_t, band_power=power, band_share=bshare, whiteness=acf,
        crosscorr=xcc, findings=findings, track_half_length_m=half_used if half_used > 0 else None,
        noise_sigma=_t(sigma), unexplained_rms=_t(unexplained), at_noise_level=quiet, dependence=dep,
    )


def _noise_sigma(e: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(2,) white-noise sigma from the median |second difference| of the residual / sqrt(6)."""
    d2 = e[:, 2:] - 2.0 * e[:, 1:-1] + e[:, :-2]
    ok = mask[:, 2:] & mask[:, 1:-1] & mask[:, :-2]
    out = np.full(2, np.nan)
    for c in range(2):
        v = np.abs(d2[..., c][ok])
        if v.size >= 10:
            out[c] = 1.4826 * float(np.median(v)) / math.sqrt(6.0)
    return out


def _dependence_findings(dep: Dependence | None, share, total_mass: float | None) -> list[Finding]:
    """The two strongest significant dependences per channel (module doc)."""
    out: list[Finding] = []
    if dep is None:
        return out
    for c, ch in enumerate(CHANNELS):
        js = [j for j in range(len(dep.variables)) if dep.significant[j, c]]
        js.sort(key=lambda j: -dep.partial_r2[j, c])
        ns = dep.noise_share[c]
        signal_part = max(1.0 - ns, 0.05) if math.isfinite(ns) else 1.0
        for j in js[:2]:
            key = dep.variables[j]
            label, unit, meaning_x, meaning_theta = DEP_VARIABLES[key]
            b = float(dep.coef[j, c])
            acc = "m/s²" if c == 0 else "rad/s²"
            per = f"per {unit}" if unit else ("per unit" if key in ("u", "abs_u") else "")
            slope = f"{b:+.3g} {acc} {per}".strip()
            force = ""
            if c == 0 and total_mass is not None:
                force = (f"; as a cart force the rig has ≈ {-total_mass * b:+.3g} N"
                         + (f"/{unit}" if unit else (" per unit" if key in ("u", "abs_u") else "")) + " × "
                         + label + " that the model lacks")
            text = (f"{SYMBOL[ch]} acceleration mismatch (model − rig) {'grows' if b > 0 else 'falls'} with "
                    f"{label} ({slope}; partial R² {dep.partial_r2[j, c]:.1%}, t = {dep.t[j, c]:.1f}{force}): "
                    f"{meaning_x if c == 0 else meaning_theta}")
            strength = float(min(1.0, dep.partial_r2[j, c] / signal_part) * share[c])
            out.append(Finding(text, strength, "dependence", ch, key))
    return out


def _findings(share, rmse, nrmse, regimes, bands, bshare, acf: Correlation, xcc: Correlation,
              period: float, sigma, quiet, dep: Dependence | None = None,
              total_mass: float | None = None) -> tuple[Finding, ...]:
    out: list[Finding] = []
    out += _dependence_findings(dep, share, total_mass)
    # noise level
    if all(quiet):
        out.append(Finding(f"the error is at the sensor-noise level (x noise ≈ {sigma[0] * 1000:.2g} mm, θ noise ≈ "
                           f"{sigma[1] * 1000:.2g} mrad): apart from the initial state there is no gap to localise",
                           1.0, "noise"))
    elif any(quiet):
        c = 0 if quiet[0] else 1
        out.append(Finding(f"{SYMBOL[CHANNELS[c]]} error is at the sensor-noise level "
                           f"(≈ {sigma[c] * 1000:.2g} {'mm' if c == 0 else 'mrad'}): the gap is in "
                           f"{SYMBOL[CHANNELS[1 - c]]}", 0.5 * float(share[1 - c]), "noise", CHANNELS[c]))
    # state
    big = int(np.argmax(share))
    if share[big] >= 0.6 and not any(quiet):
        other = 1 - big
        out.append(Finding(
            f"most of the gap is in {SYMBOL[CHANNELS[big]]}: it carries {share[big]:.0%} of the NRMSE "
            f"(x RMSE {rmse[0] * 1000:.3g} mm, NRMSE {nrmse[0]:.2f}; θ RMSE {rmse[1] * 1000:.3g} mrad, "
            f"NRMSE {nrmse[1]:.2f})", float(share[big] - share[other]) * 0.25, "state", CHANNELS[big]))
    # regimes
    for r in regimes:
        if r.nodes < MIN_NODES or not (MIN_SHARE <= r.share <= MAX_SHARE):
            continue
        for c, ch in enumerate(CHANNELS):
            cands = []
            for what, ratio, ex in (("error", r.ratio[c], r.excess[c]),
                                    ("acceleration mismatch", r.accel_ratio[c], r.accel_excess[c])):
                if not (math.isfinite(ratio) and math.isfinite(ex)):
                    continue
                where = "the gap shows there" if what == "error" else "the gap arises there"
                if ratio >= MIN_RATIO and ex > 0:
                    cands.append(Finding(f"{SYMBOL[ch]} {what} {r.description} is {ratio:.1f}× the average at the "
                                         f"same time into the window ({r.share:.0%} of nodes): {where}",
                                         float(ex * share[c]), "regime", ch, r.name))
                elif ratio <= 1.0 / MIN_RATIO and ex < 0:
                    cands.append(Finding(f"{SYMBOL[ch]} {what} {r.description} is only {ratio:.2f}× the average "
                                         f"({r.share:.0%} of nodes)", float(-ex * share[c]) * 0.3, "regime", ch,
                                         r.name))
            if cands:
                out.append(max(cands, key=lambda f: f.strength))
    # command correlation
    for c, ch in enumerate(CHANNELS):
        main, peak = xcc.main[c], xcc.peak[c]
        if main is None or not math.isfinite(peak):
            continue
        strength = float(peak**2) * share[c]  # the residual variance the best lag explains
        if main[1] < 0:
            meaning = ("the command follows the residual (feedback in a closed loop), not by itself a model error")
            strength *= 0.3
        else:
            meaning = "the model answers commands " + (
                "more strongly or earlier than the rig" if peak > 0 else "more weakly or later than the rig")
        out.append(Finding(
            f"{SYMBOL[ch]} residual correlates with the command's changes at lags of {_ms(*main)} "
            f"(± one frame, {period * 1000:.0f} ms; peak {peak:+.2f} at {xcc.peak_lag_s[c] * 1000:.0f} ms, "
            f"99% bound {xcc.bound:.2f}): {meaning}",
            strength, "crosscorr", ch))
    # bands
    for c, ch in enumerate(CHANNELS):
        col = bshare[:, c]
        if not np.any(np.isfinite(col)):
            continue
        b = int(np.nanargmax(col))
        if col[b] >= 0.5 and np.isfinite(col).sum() > 1:
            out.append(Finding(f"{SYMBOL[ch]} residual power lies mostly at {_band_label(*bands[b])} "
                               f"({col[b]:.0%})", float(col[b]) * share[c] * 0.1, "band", ch, _band_label(*bands[b])))
    # whiteness
    for c, ch in enumerate(CHANNELS):
        vals = acf.values[:, c]
        fin = np.isfinite(vals)
        if fin.sum() == 0:
            continue
        outside = np.abs(vals[fin]) > acf.bound
        frac = float(outside.mean())
        if frac >= 0.5:
            inside = np.flatnonzero(fin & (np.abs(vals) <= acf.bound))
            if inside.size == 0:
                span = f"at every lag up to {acf.lags_s[-1] * 1000:.0f} ms"
            elif inside[0] == 0:
                span = f"at {frac:.0%} of the lags up to {acf.lags_s[-1] * 1000:.0f} ms"
            else:
                span = f"up to {acf.lags_s[inside[0] - 1] * 1000:.0f} ms"
            out.append(Finding(f"{SYMBOL[ch]} residual is not white: its autocorrelation exceeds the 99% bound "
                               f"{span} (model error, not sensor noise)", 0.02 * frac * share[c], "whiteness", ch))
    if all(quiet):  # at the noise level, only a strong reading is worth saying
        out = [f for f in out if f.kind == "noise" or f.strength >= 0.05]
    out.sort(key=lambda f: -f.strength)
    return tuple(out)
