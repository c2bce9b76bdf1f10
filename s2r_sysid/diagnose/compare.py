"""``s2r-sysid compare``: every model's open-loop error on the same real windows.

Protocol (the scoring protocol of ``s2r_sysid.identify.score``): the logs are cut into
windows as long as the longest horizon (``identify.windows.make_windows``, one every
``stride_s`` s); for each model, each window's initial state is fitted to its first
``n_init`` intervals (``estimate_states``; ``n_init`` spans about ``--stretch`` s, by
default ``INIT_SPAN_S``, and at least 2 intervals, since frames can be 0.3-0.5 s apart);
the model then runs open loop under the logged commands, and its errors are scored at
every measurement node (windows never span an interval over ``--max-gap`` frames).

Metrics, for each horizon ``h`` (nodes at most ``h`` s into their window, pooled over
windows; ``h`` is matched to the node times within half a frame):

* RMSE of x (m) and theta (rad);
* RMSE of x and theta over the open-loop nodes alone (``rmse_open_loop``): the nodes
  after the initial-state stretch (``--stretch``), up to the horizon; the RMSE above
  counts the stretch's nodes too, where every model is fitted to the measurements;
* RMSE of theta on the circle (rad): each error wrapped to [-pi, pi), so a pole
  predicted a whole turn ahead counts where it is. It parts from the plain theta RMSE
  only once a prediction has swung over the top the wrong way, which past about 1 s of
  open loop is what the plain theta RMSE mostly counts (turns, not the pole's place);
* NRMSE ``||y - y_hat|| / ||y - mean(y)||`` per channel, where ``mean(y)`` is each
  window's own mean over the nodes scored, and the fit % of MATLAB's ``compare``,
  ``100 (1 - NRMSE)`` (100: perfect; 0: no better than the window mean; may be negative);
* k-step-ahead error: RMSE at node ``k`` (k = 1..K frames) with its median time.

Models are ranked by the mean of their x and theta NRMSE at the reference horizon
(``REFERENCE_HORIZON`` s, or the longest horizon below it that holds a node).

The black-box anchor (``--model arx --train LOGS...``; ``compare_models(arx_train=...)``):
a ridge ARX predictor of x and theta (``diagnose.arx``) fitted on the training logs alone
(orders and penalty by cross-validation on them), scored on the same windows and
horizons as the physical models, open loop from the measured first ``n_init`` intervals
of each window: what the data alone can predict. The training logs must not be among
the scored ones. Its JSON entry carries an ``arx`` key (orders, lambda, coefficients).

The stochastic forecast (``--model ensemble --train LOGS...``; ``compare_models(
ensemble_train=...)``, needs the ``identified`` model): the identified model with white
process noise on the accelerations, its two intensities chosen on the training logs by
CRPS, scored as the mean of its runs (``diagnose.ensemble``), row
``identified_ensemble``: the physical counterpart of a least-squares predictor, which
estimates the mean of what follows. Its JSON entry carries an ``ensemble`` key.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from s2r_sysid.identify.model import identified_model, ModelSpec, standard_models
from s2r_sysid.errors import S2RError, check_range
from s2r_sysid.jsonio import finite
from s2r_sysid.identify.score import INIT_SPAN_S, WindowErrors, init_intervals, window_errors
from s2r_sysid.identify.windows import (GAP_FACTOR, GAP_FACTOR_RANGE, ProblemSizeError, WindowSet, check_size,
                                        frame_statistics, make_windows)
from s2r_sysid.logio.episode import Episode

FORMAT = "s2r-compare/1"
DEFAULT_HORIZONS = (0.1, 0.2, 0.3, 0.5, 1.0, 2.0)
#: Horizon (s) at which models are ranked.
REFERENCE_HORIZON = 1.0
#: Time span (s) of a window's initial-state fit.
#: Fewest windows a comparison accepts.
MIN_WINDOWS = 3
#: Rig metadata keys that identify a rig: two logs that disagree on one come from
#: different rigs (keys ``truth_*`` of the virtual rig count too).
RIG_IDENTITY_KEYS = ("rig", "preset", "mass_cart_kg", "mass_pole_kg", "pole_length_m", "force_max_n",
                     "track_half_length_m")
#: ``--stretch-tilt``'s upper end
TILT_MAX = 10.0
#: Errors beyond this (m or rad) count as a diverged simulation and are clipped.
DIVERGED = 1e3


# --- helpers shared with diagnose ---------------------------------------------------------


def check_same_rig(episodes: Sequence[Episode]) -> dict[str, str]:
    """The rig identity keys the episodes agree on; a one-line error when two logs
    disagree (logs from different rigs must be analysed separately). Hand-measured
    values (masses, length, force) agree when they are within their uncertainty
    (``identify.priors.metadata_priors``), not only when equal. A ``rig`` value that names
    the program that wrote the log (``logio.contract.PROGRAM_RIG_LABELS``: ``record``'s and
    ``deploy``'s) says nothing of the rig: the loop fits a rig's recordings and deployments
    together."""
    from s2r_sysid.identify.priors import METADATA_KEYS, metadata_priors
    from s2r_sysid.logio.contract import PROGRAM_RIG_LABELS

    metadata_priors(episodes)  # raises when measured values are further apart than their uncertainty
    seen: dict[str, tuple[str, str]] = {}
    for ep in episodes:
        for key, value in ep.rig.items():
            if key in METADATA_KEYS or (key not in RIG_IDENTITY_KEYS and not key.startswith("truth_")):
                continue
            v = str(value)
            if key == "rig" and v in PROGRAM_RIG_LABELS:
                continue
            if key not in seen:
                seen[key] = (v, ep.source)
                continue
            v0, src0 = seen[key]
            if v == v0:
                continue
            try:
                same = math.isclose(float(v), float(v0), rel_tol=1e-6, abs_tol=1e-12)
            except ValueError:
                same = False
            if not same:
                raise S2RError(f"logs from different rigs: {src0} has rig metadata {key}={v0}, "
                               f"{ep.source} has {key}={v}; analyse them separately")
    return {k: v for k, (v, _) in seen.items()}


def horizon_mask(windows: WindowSet, horizon: float | None, *, period: float | None = None) -> np.ndarray:
    """(N, M+1) nodes with a measurement at most ``horizon`` s into their window (within
    the smaller of half a frame and 10% of the horizon, for frame jitter); every measured
    node when ``horizon`` is None."""
    m = windows.mask.copy()
    if horizon is not None:
        p = period if period is not None else float(np.median(np.diff(windows.t, axis=1)))
        m &= (windows.t - windows.t[:, :1]) <= horizon + min(0.5 * p, 0.1 * horizon)
    return m


def channel_rmse(error: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(2,) RMSE of x (m) and theta (rad) over the selected nodes (NaN if none)."""
    n = sel.sum()
    if n == 0:
        return np.full(2, np.nan)
    e = np.where(sel[..., None], error, 0.0)
    return np.sqrt(np.sum(e**2, axis=(0, 1)) / n)


def channel_nrmse(windows: WindowSet, error: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """(2,) NRMSE per channel over the selected nodes: ``||e|| / ||y - mean_w(y)||``, each
    window's own mean removed; NaN where the data do not vary or no node is selected."""
    s = sel[..., None].astype(float)
    cnt = s.sum(axis=1, keepdims=True)
    ybar = (windows.y * s).sum(axis=1, keepdims=True) / np.maximum(cnt, 1.0)
    dev = np.where(sel[..., None], windows.y - ybar, 0.0)
    num = np.sqrt(np.sum(np.where(sel[..., None], error, 0.0) ** 2, axis=(0, 1)))
    den = np.sqrt(np.sum(dev**2, axis=(0, 1)))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(den > 1e-12, num / np.maximum(den, 1e-300), np.nan)
    return np.where(sel.sum() > 0, out, np.nan)


def _clean_errors(errors: WindowErrors, windows: WindowSet) -> tuple[WindowErrors, int]:
    """Errors with diverged nodes clipped to ``DIVERGED``; the count of windows affected."""
    e = errors.error
    bad = windows.mask[..., None] & ~np.isfinite(e)
    big = np.isfinite(e) & (np.abs(e) > DIVERGED)
    if not (bad.any() or big.any()):
        return errors, 0
    e = np.where(bad, DIVERGED, np.clip(e, -DIVERGED, DIVERGED))
    e = np.where(windows.mask[..., None], e, np.nan)
    n = int(np.any(bad | big, axis=(1, 2)).sum())
    return WindowErrors(e, errors.t_rel, errors.states0), n


# --- results ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelScore:
    """One model's errors on the windows (x in m, theta in rad, times in s)."""

    name: str
    note: str
    effects: tuple[str, ...]
    horizons_s: tuple[float, ...]
    rmse_x: tuple[float, ...]
    rmse_theta: tuple[float, ...]
    nrmse_x: tuple[float, ...]
    nrmse_theta: tuple[float, ...]
    kstep_t: tuple[float, ...]
    kstep_rmse_x: tuple[float, ...]
    kstep_rmse_theta: tuple[float, ...]
    diverged_windows: int = 0
    #: RMSE of theta wrapped to [-pi, pi) per horizon, rad (module doc)
    rmse_theta_circle: tuple[float, ...] = ()
    #: RMSE of the open-loop nodes alone (after the initial-state stretch) per horizon,
    #: m and rad (module doc)
    rmse_open_x: tuple[float, ...] = ()
    rmse_open_theta: tuple[float, ...] = ()
    spec: ModelSpec | None = field(default=None, repr=False, compare=False)
    errors: WindowErrors | None = field(default=None, repr=False, compare=False)
    #: the fitted black-box model (``diagnose.arx.ArxModel``) of the ``arx`` row
    black_box: object | None = field(default=None, repr=False, compare=False)
    #: the ``ensemble`` JSON of the ``identified_ensemble`` row (``diagnose.ensemble``)
    ensemble: dict | None = field(default=None, repr=False, compare=False)

    @property
    def fit_x(self) -> tuple[float, ...]:
        """MATLAB ``compare`` fit % of x at each horizon."""
        return tuple(100.0 * (1.0 - v) for v in self.nrmse_x)

    @property
    def fit_theta(self) -> tuple[float, ...]:
        return tuple(100.0 * (1.0 - v) for v in self.nrmse_theta)

    def at(self, horizon: float) -> dict[str, float]:
        """The metrics at one of the horizons."""
        i = _index(self.horizons_s, horizon)
        return {"rmse_x": self.rmse_x[i], "rmse_theta": self.rmse_theta[i],
                "rmse_theta_circle": self.rmse_theta_circle[i] if self.rmse_theta_circle else math.nan,
                "nrmse_x": self.nrmse_x[i],
                "nrmse_theta": self.nrmse_theta[i], "fit_x": self.fit_x[i], "fit_theta": self.fit_theta[i]}

    def to_json(self) -> dict:
        doc = {
            "horizons_s": list(self.horizons_s),
            "rmse_x": list(self.rmse_x),
            "rmse_theta": list(self.rmse_theta),
            "rmse_theta_circle": list(self.rmse_theta_circle),
            "rmse_open_loop": {"x": list(self.rmse_open_x), "theta": list(self.rmse_open_theta)},
            "fit_percent": {"x": list(self.fit_x), "theta": list(self.fit_theta)},
            "nrmse": {"x": list(self.nrmse_x), "theta": list(self.nrmse_theta)},
            "kstep": {"k": list(range(1, len(self.kstep_t) + 1)), "t_s": list(self.kstep_t),
                      "rmse_x": list(self.kstep_rmse_x), "rmse_theta": list(self.kstep_rmse_theta)},
            "effects": list(self.effects),
            "note": self.note,
            "diverged_windows": self.diverged_windows,
        }
        if self.spec is not None:
            doc["params"] = dict(self.spec.values)
            doc["gravity"] = self.spec.gravity
        if self.black_box is not None:
            doc["arx"] = self.black_box.to_json()
        if self.ensemble is not None:
            doc["ensemble"] = dict(self.ensemble)
        return doc


def _index(horizons: Sequence[float], horizon: float) -> int:
    for i, h in enumerate(horizons):
        if math.isclose(h, horizon, rel_tol=1e-9, abs_tol=1e-12):
            return i
    raise S2RError(f"horizon {horizon:g} s is not one of the compared horizons "
                   f"({', '.join(f'{h:g}' for h in horizons)})")


@dataclass(frozen=True)
class CompareResult:
    """Every model's scores on one window set (``models`` in the order given)."""

    models: tuple[ModelScore, ...]
    logs: tuple[str, ...]
    horizons_s: tuple[float, ...]
    window_s: float
    stride_s: float | None
    n_init: int
    frame_period_s: float
    reference_horizon_s: float
    n_windows: int
    notes: tuple[str, ...] = ()
    windows: WindowSet | None = field(default=None, repr=False, compare=False)
    plots: tuple[str, ...] = ()
    #: no window spans an interval longer than so many median frame periods
    gap_factor: float = GAP_FACTOR
    #: the initial-state fit's lean on the stretch's end (``estimate_states``' ``tilt``)
    stretch_tilt: float = 0.0

    def model(self, name: str) -> ModelScore:
        for m in self.models:
            if m.name == name:
                return m
        raise S2RError(f"no model {name!r} in the comparison; models: {', '.join(m.name for m in self.models)}")

    def score(self, name: str) -> float:
        """Mean of the x and theta NRMSE at the reference horizon (lower is better)."""
        m = self.model(name).at(self.reference_horizon_s)
        v = 0.5 * (m["nrmse_x"] + m["nrmse_theta"])
        return v if math.isfinite(v) else math.inf

    @property
    def ranking(self) -> tuple[str, ...]:
        """Model names, best first."""
        return tuple(sorted((m.name for m in self.models), key=self.score))

    def to_json(self) -> dict:
        rank = self.ranking
        models = {}
        for m in self.models:
            d = m.to_json()
            d["rank"] = rank.index(m.name) + 1
            models[m.name] = d
        return finite({
            "format": FORMAT,
            "models": models,
            "logs": list(self.logs),
            "windows": self.n_windows,
            "window_s": self.window_s,
            "stride_s": self.stride_s,
            "n_init": self.n_init,
            "max_gap_frames": self.gap_factor,
            "stretch_tilt": self.stretch_tilt,
            "init_span_s": self.n_init * self.frame_period_s,
            "frame_period_s": self.frame_period_s,
            "horizons_s": list(self.horizons_s),
            "reference_horizon_s": self.reference_horizon_s,
            "ranking": list(rank),
            "notes": list(self.notes),
            "plots": list(self.plots),
        })

    def format_table(self) -> str:
        """The terminal table: RMSE and fit % per model and horizon, then the ranking."""
        hs = self.horizons_s
        head = f"{'':26s}" + "".join(f"{h:>9.3g}s" for h in hs)
        lines = [f"compare: {len(self.logs)} log(s), {self.n_windows} windows of {self.window_s:g} s"
                 + (f" every {self.stride_s:g} s" if self.stride_s else " back to back")
                 + f", initial state from the first {self.n_init} frames ({self.n_init * self.frame_period_s:.2f} s),"
                 f" frames {self.frame_period_s * 1000:.0f} ms"
                 + (f", no window spanning an interval over {self.gap_factor:g} frames"
                    if self.gap_factor != GAP_FACTOR else "")
                 + (f", the initial-state fit tilted {self.stretch_tilt:g} toward the stretch's end"
                    if self.stretch_tilt else "")]

        def block(title, get, scale, fmt):
            lines.append(title)
            lines.append(head)
            for m in self.models:
                vals = get(m)
                lines.append(f"  {m.name:24s}" + "".join(
                    f"{fmt.format(v * scale):>10s}" if math.isfinite(v) else f"{'-':>10s}" for v in vals))

        block("RMSE x (mm), open loop, nodes up to the horizon", lambda m: m.rmse_x, 1000.0, "{:.2f}")
        block("RMSE theta (mrad)", lambda m: m.rmse_theta, 1000.0, "{:.1f}")
        block("RMSE theta on the circle (mrad; errors wrapped to a half turn: whole turns not counted)",
              lambda m: m.rmse_theta_circle, 1000.0, "{:.1f}")
        block(f"RMSE x (mm), open-loop nodes only (after the {self.n_init}-frame initial stretch)",
              lambda m: m.rmse_open_x, 1000.0, "{:.2f}")
        block("RMSE theta (mrad), open-loop nodes only", lambda m: m.rmse_open_theta, 1000.0, "{:.1f}")
        block("fit % x (MATLAB compare: 100 (1 - NRMSE))", lambda m: m.fit_x, 1.0, "{:.1f}")
        block("fit % theta", lambda m: m.fit_theta, 1.0, "{:.1f}")
        ranked = []
        for n in self.ranking:
            a = self.model(n).at(self.reference_horizon_s)
            ranked.append(f"{n} ({_pct(a['fit_x'])} x, {_pct(a['fit_theta'])} theta)")
        lines.append(f"ranking at {self.reference_horizon_s:g} s (mean NRMSE of x and theta): " + ", ".join(ranked))
        for m in self.models:
            lines.append(f"  {m.name}: {m.note}")
        for n in self.notes:
            lines.append(f"note: {n}")
        return "\n".join(lines)


def _pct(v: float) -> str:
    return f"{v:.1f}%" if math.isfinite(v) else "-"


# --- the comparison -----------------------------------------------------------------------


def check_window_options(*, stretch_s: float | None, longest_horizon: float, gap_factor: float,
                         stretch_tilt: float) -> None:
    """One-line errors for ``--stretch`` (in (0, the longest horizon); ``None``: not checked),
    ``--max-gap`` and ``--stretch-tilt``: ``CompareConfig``'s checks and ``compare_models``'."""
    if stretch_s is not None:
        check_range("--stretch", stretch_s, low=0.0, high=longest_horizon, low_open=True, high_open=True,
                    unit="s (shorter than the longest horizon)")
    check_range("--max-gap", gap_factor, low=GAP_FACTOR_RANGE[0], high=GAP_FACTOR_RANGE[1], unit="frame periods")
    check_range("--stretch-tilt", stretch_tilt, low=0.0, high=TILT_MAX)


def _subsample(windows: WindowSet, max_windows: int | None) -> WindowSet:
    if max_windows is None or windows.n <= max_windows:
        return windows
    idx = np.unique(np.round(np.linspace(0, windows.n - 1, max_windows)).astype(int))
    return windows.subset(idx)


def score_errors(windows: WindowSet, errors: WindowErrors, horizons: Sequence[float], *,
                 period: float, n_init: int = 0) -> dict[str, np.ndarray]:
    """RMSE, NRMSE, theta RMSE on the circle (per horizon) and k-step RMSE of one
    model's errors; ``rmse_open``: the RMSE of the open-loop nodes alone (after node
    ``n_init``, the end of the initial-state stretch) up to each horizon."""
    rm, nr, circ, opn = [], [], [], []
    after = np.arange(windows.mask.shape[1])[None, :] > n_init
    wrapped = np.remainder(errors.error[..., 1:2] + np.pi, 2.0 * np.pi) - np.pi
    longest = max(horizons)
    for h in horizons:
        # the longest horizon is the window length: every node, whatever the frame jitter
        sel = horizon_mask(windows, None if h >= longest else h, period=period)
        if not np.any(sel & (errors.t_rel > 0)):
            rm.append(np.full(2, np.nan))
            nr.append(np.full(2, np.nan))
            circ.append(np.nan)
            opn.append(np.full(2, np.nan))
            continue
        rm.append(channel_rmse(errors.error, sel))
        opn.append(channel_rmse(errors.error, sel & after))
        circ.append(channel_rmse(wrapped, sel)[0])
        nr.append(channel_nrmse(windows, errors.error, sel))
    e2 = np.where(windows.mask[..., None], errors.error, 0.0) ** 2
    cnt = windows.mask.sum(axis=0)[1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        ks = np.sqrt(e2.sum(axis=0)[1:] / cnt[:, None])
    kt = np.median(errors.t_rel[:, 1:], axis=0)
    return {"rmse": np.array(rm), "nrmse": np.array(nr), "rmse_theta_circle": np.array(circ), "kstep": ks,
            "kstep_t": kt, "rmse_open": np.array(opn)}


def compare_models(episodes: Sequence[Episode], models: Sequence[ModelSpec], *,
                   horizons: Sequence[float] = DEFAULT_HORIZONS, stride_s: float | None = 0.5,
                   n_init: int | None = None, stretch_s: float = INIT_SPAN_S, stretch_tilt: float = 0.0,
                   gap_factor: float = GAP_FACTOR,
                   reference_horizon: float = REFERENCE_HORIZON,
                   max_windows: int | None = 2000, min_windows: int = MIN_WINDOWS,
                   arx_train: Sequence[Episode] = (), arx_options=None,
                   ensemble_train: Sequence[Episode] = (), ensemble_options=None) -> CompareResult:
    """Score every model on the same windows (see module doc). ``stride_s``: one window
    every so many s (None: back to back); ``stretch_s``: the initial-state stretch, s
    (``init_intervals``; ``n_init``, in intervals, overrides it); ``stretch_tilt``: the
    physical models' initial-state fit leans on the stretch's end (``estimate_states``'
    ``tilt``; 0: every node alike); ``gap_factor``: no window
    spans an interval longer than so many median frame periods; ``max_windows``: evenly
    spaced subset beyond it;
    ``arx_train``: training episodes of the black-box ``arx`` row (``diagnose.arx``; none:
    no ARX), never the scored ``episodes``; ``arx_options``: its ``ArxOptions``;
    ``ensemble_train``, ``ensemble_options``: the same for the ``identified_ensemble`` row
    (``diagnose.ensemble``; needs a model named ``identified``)."""
    if not episodes:
        raise S2RError("no episodes to compare on: the logs hold no measurements")
    if not models:
        raise S2RError("no models to compare")
    names = [m.name for m in models]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise S2RError(f"model {dup[0]!r} given twice")
    if arx_train and "arx" in names:
        raise S2RError("--model arx: a model named 'arx' is already compared")
    if ensemble_train:
        if "identified" not in names:
            raise S2RError("--model ensemble: it is the identified model's ensemble: give --params identified.json")
        if "identified_ensemble" in names:
            raise S2RError("--model ensemble: a model named 'identified_ensemble' is already compared")
    scored = {id(ep) for ep in episodes}
    for train in (arx_train, ensemble_train):
        if any(id(ep) in scored for ep in train):
            raise S2RError("--train: the training episodes include scored ones; give logs the models are not "
                           "scored on")
        if train:
            check_same_rig(list(train) + list(episodes))
    hs = tuple(sorted({float(h) for h in horizons}))
    if not hs or hs[0] <= 0 or not all(math.isfinite(h) for h in hs) or hs[-1] > 10.0:
        raise S2RError(f"--horizons {', '.join(f'{h:g}' for h in horizons)}: horizons must be in (0, 10] s")
    if stride_s is not None and not (stride_s > 0 and math.isfinite(stride_s)):
        raise S2RError(f"--stride {stride_s!r}: must be a positive number of s")
    check_window_options(stretch_s=None if n_init is not None else stretch_s, longest_horizon=hs[-1],
                         gap_factor=gap_factor, stretch_tilt=stretch_tilt)
    check_same_rig(episodes)
    sources = tuple(sorted({ep.source for ep in episodes}))
    if not any(ep.u.size for ep in episodes):
        where = sources[0] if len(sources) == 1 else f"{len(sources)} logs"
        raise S2RError(f"{where}: no /cartpole/command messages: the models would be simulated with nothing "
                       "pushing the cart; compare needs the commands that drove it")
    period, _ = frame_statistics(episodes)
    window_s = hs[-1]
    total = sum(ep.duration for ep in episodes)
    longest = max(ep.duration for ep in episodes)
    if longest < window_s:
        raise S2RError(f"too little data: the longest episode lasts {longest:.2f} s, shorter than the longest "
                       f"horizon {window_s:g} s; give longer logs or shorter --horizons")
    n_i = int(n_init) if n_init is not None else init_intervals(period, span_s=stretch_s)
    if n_i < 1:
        raise S2RError(f"n_init = {n_init!r}: at least 1 interval is needed")
    try:
        windows = make_windows(episodes, window_s=window_s, stride_s=stride_s, gap_factor=gap_factor)
    except ProblemSizeError:
        raise
    except S2RError as exc:
        raise S2RError(f"too little data ({total:.1f} s in {len(episodes)} episodes): {exc}") from None
    windows = _subsample(windows, max_windows)
    check_size(windows, what="the comparison")
    if windows.n < min_windows:
        raise S2RError(f"too little data: {total:.1f} s of measurements give {windows.n} window(s) of "
                       f"{window_s:g} s; at least {min_windows} are needed")
    n_i = min(n_i, windows.n_intervals)
    from s2r_sysid.identify.priors import metadata_coverage

    notes = [n for n in (metadata_coverage(episodes),) if n]
    scores = []

    def add(name, note, effects, errs, *, spec=None, black_box=None, ensemble=None):
        errs, n_div = _clean_errors(errs, windows)
        if n_div:
            notes.append(f"model {name} diverged in {n_div} window(s) (errors clipped at {DIVERGED:g})")
        s = score_errors(windows, errs, hs, period=period, n_init=n_i)
        scores.append(ModelScore(
            name=name, note=note, effects=tuple(effects), horizons_s=hs,
            rmse_x=tuple(float(v) for v in s["rmse"][:, 0]), rmse_theta=tuple(float(v) for v in s["rmse"][:, 1]),
            nrmse_x=tuple(float(v) for v in s["nrmse"][:, 0]),
            nrmse_theta=tuple(float(v) for v in s["nrmse"][:, 1]),
            kstep_t=tuple(float(v) for v in s["kstep_t"]),
            kstep_rmse_x=tuple(float(v) for v in s["kstep"][:, 0]),
            kstep_rmse_theta=tuple(float(v) for v in s["kstep"][:, 1]),
            rmse_theta_circle=tuple(float(v) for v in s["rmse_theta_circle"]),
            rmse_open_x=tuple(float(v) for v in s["rmse_open"][:, 0]),
            rmse_open_theta=tuple(float(v) for v in s["rmse_open"][:, 1]),
            diverged_windows=n_div, spec=spec, errors=errs, black_box=black_box, ensemble=ensemble,
        ))

    def add_ensemble(spec, point):
        from s2r_sysid.diagnose.ensemble import fit_ensemble

        try:
            train = make_windows(ensemble_train, window_s=window_s, stride_s=stride_s,
                                 n_intervals=windows.n_intervals, n_sub=windows.n_sub, gap_factor=gap_factor)
        except S2RError as exc:
            raise S2RError(f"--train: too little data for the ensemble's calibration: {exc}") from None
        train = _subsample(train, max_windows)
        check_size(train, what="the ensemble's calibration")
        ens = fit_ensemble(train, spec.values, spec.active, gravity=spec.gravity, n_init=n_i,
                           options=ensemble_options, tilt=stretch_tilt)
        errs, crps = ens.window_errors(windows, point=point)
        add(ens.name, ens.note, spec.effects, errs, ensemble=ens.to_json(crps))

    for spec in models:
        with np.errstate(all="ignore"):
            errs = window_errors(windows, spec.values, spec.active, n_init=n_i, gravity=spec.gravity,
                                 tilt=stretch_tilt)
        add(spec.name, spec.note, spec.effects, errs, spec=spec)
        if ensemble_train and spec.name == "identified":
            add_ensemble(spec, errs)
    if arx_train:
        from s2r_sysid.diagnose.arx import fit_arx

        arx = fit_arx(arx_train, n_init=n_i, horizons=hs, options=arx_options, period=period)
        add(arx.name, arx.note, (), arx.window_errors(windows, n_init=n_i), black_box=arx)
    empty = [h for i, h in enumerate(hs) if not math.isfinite(scores[0].rmse_x[i])]
    if empty:
        notes.append(f"horizon{'s' if len(empty) > 1 else ''} {', '.join(f'{h:g}' for h in empty)} s "
                     f"{'are' if len(empty) > 1 else 'is'} shorter than one frame ({period:.3g} s): no node to score")
    ref = [h for h in hs if h <= reference_horizon + 1e-9 and h not in empty]
    ref_h = ref[-1] if ref else hs[-1]
    return CompareResult(models=tuple(scores), logs=sources, horizons_s=hs, window_s=window_s,
                         stride_s=stride_s, n_init=n_i, frame_period_s=period, gap_factor=gap_factor,
                         stretch_tilt=float(stretch_tilt),
                         reference_horizon_s=ref_h,
                         n_windows=windows.n, notes=tuple(notes), windows=windows)


def representative_windows(result: CompareResult, *, count: int = 3) -> list[tuple[int, str]]:
    """Windows worth plotting, as ``(index, why)``: the median-error window overall, and
    the median among hanging (cos theta < -0.5) and near-upright (cos theta > 0.9) ones."""
    w = result.windows
    if w is None or w.n == 0:
        return []
    score = np.zeros(w.n)
    for m in result.models:
        e = np.where(w.mask[..., None], m.errors.error, 0.0)
        per = np.sqrt((e**2).sum(axis=1) / np.maximum(w.mask.sum(axis=1), 1)[:, None])  # (N, 2)
        ref = np.median(per, axis=0)
        score += np.mean(per / np.where(ref > 0, ref, 1.0), axis=1)

    def median_of(idx):
        idx = np.asarray(idx)
        if idx.size == 0:
            return None
        order = idx[np.argsort(score[idx], kind="stable")]
        return int(order[(order.size - 1) // 2])

    c = np.cos(w.y[:, 0, 1])
    picks = [(median_of(np.arange(w.n)), "median error")]
    picks.append((median_of(np.flatnonzero(c < -0.5)), "hanging, median error"))
    picks.append((median_of(np.flatnonzero(c > 0.9)), "upright, median error"))
    order = np.argsort(score, kind="stable")
    picks.append((int(order[int(0.9 * (w.n - 1))]), "90th-percentile error"))
    out, seen = [], set()
    for i, why in picks:
        if i is None or i in seen:
            continue
        seen.add(i)
        out.append((i, why))
        if len(out) >= count:
            break
    return out


#: The files ``write_plots`` writes (``count`` = 3 windows).
PLOT_FILES = ("compare_window_1.png", "compare_window_2.png", "compare_window_3.png",
              "compare_error_vs_horizon.png", "compare_fit_percent.png")


def write_plots(result: CompareResult, out_dir, *, count: int = 3) -> list[Path]:
    """PNG overlays of the real trajectory and every model on representative windows,
    and the error against horizon; returns the paths."""
    from s2r_sysid.diagnose import plots

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    w = result.windows
    paths = []
    for j, (i, why) in enumerate(representative_windows(result, count=count)):
        ep = w.episodes[int(w.episode[i])]
        t = w.t[i]
        y = np.where(w.mask[i][:, None], w.y[i], np.nan)
        preds = {m.name: y + m.errors.error[i] for m in result.models}
        sel = (ep.t_cmd >= t[0] - 0.2) & (ep.t_cmd <= t[-1])
        title = f"{ep.label}, t = {t[0]:.2f}-{t[-1]:.2f} s ({why})"
        paths.append(plots.trajectory_overlay(t - t[0], y, preds, d / f"compare_window_{j + 1}.png",
                                              u=(ep.t_cmd[sel] - t[0], ep.u[sel]), title=title))
    paths.append(plots.error_vs_horizon(
        result.horizons_s, {m.name: (m.rmse_x, m.rmse_theta) for m in result.models},
        d / PLOT_FILES[-2],
        kstep={m.name: (m.kstep_t, m.kstep_rmse_x, m.kstep_rmse_theta) for m in result.models}))
    paths.append(plots.fit_vs_horizon(
        result.horizons_s, {m.name: (m.fit_x, m.fit_theta) for m in result.models}, d / PLOT_FILES[-1]))
    return paths


# --- the command ----------------------------------------------------------------------


@dataclass(frozen=True)
class CompareConfig:
    """Resolved options of ``s2r-sysid compare`` (times in s)."""

    logs: tuple[str, ...]
    params: str | None = None
    #: extra ``(name, identified.json)`` models (``--model NAME=FILE``)
    models: tuple[tuple[str, str], ...] = ()
    json: str | None = None
    plots: str | None = None
    horizons: tuple[float, ...] = DEFAULT_HORIZONS
    stride_s: float | None = 0.5
    n_init: int | None = None
    #: ``--stretch``: the initial-state stretch, s (about so many s of intervals, at least
    #: 2; ``n_init`` overrides it)
    stretch_s: float = INIT_SPAN_S
    #: ``--max-gap``: no window spans an interval longer than so many median frame periods
    gap_factor: float = GAP_FACTOR
    #: ``--stretch-tilt``: the initial-state fit weighs stretch node ``k`` of ``0..n`` by
    #: ``((k + 1) / (n + 1)) ** tilt`` (``identify.score.stretch_weights``)
    stretch_tilt: float = 0.0
    max_windows: int | None = 2000
    #: ``--force``: go on when a log fails a data check (``logio.checks``)
    force: bool = False
    #: ``--model arx``: add the black-box ARX anchor, fitted on ``train``
    arx: bool = False
    #: ``--train``: the logs the ARX is fitted on and the ensemble calibrated on (never
    #: the scored ``logs``)
    train: tuple[str, ...] = ()
    #: ``--model ensemble``: add the identified model's stochastic forecast
    ensemble: bool = False
    #: ``--members``: runs averaged by the ensemble
    members: int = 64
    #: ``--seed``: the ARX's cross-validation folds and the ensemble's draws
    seed: int = 0

    def ensemble_options(self):
        """The ``diagnose.ensemble.EnsembleOptions`` of ``--members`` and ``--seed``."""
        from s2r_sysid.diagnose.ensemble import EnsembleOptions

        return EnsembleOptions(members=self.members, seed=self.seed)

    def arx_options(self):
        """The ``diagnose.arx.ArxOptions`` of ``--seed`` (the rest at their defaults)."""
        from s2r_sysid.diagnose.arx import ArxOptions

        return ArxOptions(seed=self.seed)

    def __post_init__(self):  # documented ranges, checked before any work
        for h in self.horizons:
            check_range("--horizons", h, low=0.0, high=10.0, low_open=True, unit="s")
        check_window_options(stretch_s=self.stretch_s if self.horizons else None,
                             longest_horizon=max(self.horizons, default=0.0), gap_factor=self.gap_factor,
                             stretch_tilt=self.stretch_tilt)
        for flag, on in (("arx", self.arx), ("ensemble", self.ensemble)):
            if on and not self.train:
                raise S2RError(f"--model {flag}: it is fitted on training logs: give them with --train LOGS...")
        if self.train and not (self.arx or self.ensemble):
            raise S2RError(f"--train {self.train[0]}: only --model arx and --model ensemble use training logs; "
                           "add one of them")
        if self.ensemble and not self.params:
            raise S2RError("--model ensemble: it is the identified model's ensemble: give --params identified.json")
        from s2r_sysid.diagnose.ensemble import MEMBERS_RANGE

        check_range("--members", self.members, low=MEMBERS_RANGE[0], high=MEMBERS_RANGE[1], integer=True)
        check_range("--seed", self.seed, low=0, integer=True)
        if self.train:
            from pathlib import Path as _P

            scored = {_P(p).resolve() for p in self.logs}
            both = [p for p in self.train if _P(p).resolve() in scored]
            if both:
                raise S2RError(f"--train {both[0]}: is also a scored log; the ARX must be scored on logs it was "
                               "not fitted on")


def run_compare(config: CompareConfig, *, stdout=None) -> CompareResult:
    """Read the logs, score the standard models (``identified`` with ``--params``), print
    the table; write the JSON, the plots and the resolved config where asked."""
    import dataclasses

    from s2r_sysid.identify.fit import read_episodes
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import check_distinct_outputs, check_output_dir, check_output_file, sidecar

    stdout = stdout if stdout is not None else sys.stdout
    if not config.logs:
        raise S2RError("no log files given")
    inputs = (config.logs + tuple(p for p in (config.params,) if p) + tuple(p for _, p in config.models)
              + tuple(config.train))
    plot_files = PLOT_FILES + ("compare.config.json",)
    check_distinct_outputs(
        files=([("--json", config.json), ("--json", sidecar(config.json))] if config.json else [])
        + ([("--plots", Path(config.plots) / f) for f in plot_files] if config.plots else []),
        folders=[("--plots", config.plots)])
    if config.json:
        check_output_file(config.json, option="--json", inputs=inputs)
        check_output_file(sidecar(config.json), option="--json", inputs=inputs)
    if config.plots:
        check_output_dir(config.plots, option="--plots", inputs=inputs, files=PLOT_FILES + ("compare.config.json",))
    episodes = read_episodes(config.logs, force=config.force)
    if not episodes:
        raise S2RError(f"{config.logs[0]}{' ...' if len(config.logs) > 1 else ''}: the logs hold no episode "
                       "with measurements")
    check_same_rig(episodes)
    models = standard_models(episodes, params=config.params)
    names = {m.name for m in models}
    for name, path in config.models:
        if name in names:
            raise S2RError(f"--model {name}={path}: a model named {name!r} is already compared")
        names.add(name)
        models = models + (identified_model(path, name=name),)
    train = ()
    if config.train:
        train = tuple(read_episodes(config.train, force=config.force))
        if not train:
            raise S2RError(f"--train {config.train[0]}: the training logs hold no episode with measurements")
    result = compare_models(episodes, models, horizons=config.horizons, stride_s=config.stride_s,
                            n_init=config.n_init, stretch_s=config.stretch_s, stretch_tilt=config.stretch_tilt,
                            gap_factor=config.gap_factor,
                            max_windows=config.max_windows,
                            arx_train=train if config.arx else (), arx_options=config.arx_options(),
                            ensemble_train=train if config.ensemble else (),
                            ensemble_options=config.ensemble_options())
    if config.plots:
        paths = write_plots(result, config.plots)
        result = dataclasses.replace(result, plots=tuple(str(p) for p in paths))
    stdout.write(result.format_table() + "\n")
    if config.json:
        out = write_json(config.json, result.to_json())
        write_config(sidecar(out), config, command="compare")
        stdout.write(f"wrote {out}\n")
    if config.plots:
        write_config(Path(config.plots) / "compare.config.json", config, command="compare")
        stdout.write(f"wrote {len(result.plots)} plots into {config.plots}\n")
    return result
