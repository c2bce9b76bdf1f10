"""PNG figures of compare and diagnose (matplotlib, Agg canvas: no display, no pyplot state).

Each function takes the data and an output path, writes one PNG and returns its path.
Functions on a "where" breakdown take a ``WhereResult`` or its ``to_json()`` dict.
Units on the axes: x in mm, theta in mrad (errors) or rad (trajectories), times in s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from s2r_sysid.outputs import atomic_write

#: Fixed colours per model name (others cycle through the default palette).
MODEL_COLOURS = {"gymnasium": "tab:red", "gymnasium_rig": "tab:orange", "nominal": "tab:purple",
                 "identified": "tab:green", "base": "tab:red", "final": "tab:green"}
DPI = 100


def _figure(rows: int, cols: int, *, width: float = 9.0, height: float = 2.6, sharex: bool = False):
    fig = Figure(figsize=(width, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig: Figure, path) -> Path:
    out = Path(path)
    with atomic_write(out, "wb") as f:
        fig.savefig(f, dpi=DPI, format=out.suffix.lstrip(".").lower() or "png")
    return out


def _colour(name: str, i: int) -> str:
    return MODEL_COLOURS.get(name, f"C{i % 10}")


def _dash(name: str) -> str:
    """gymnasium_rig often lies on gymnasium: draw it dashed so both show."""
    return "--" if name == "gymnasium_rig" else "-"


def _doc(where) -> Mapping:
    return where.to_json() if hasattr(where, "to_json") else where


def _arr(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], float)


# --- compare ------------------------------------------------------------------------------


def trajectory_overlay(t: np.ndarray, y: np.ndarray, predictions: Mapping[str, np.ndarray], path, *,
                       u: tuple[np.ndarray, np.ndarray] | None = None, title: str = "") -> Path:
    """Real x (m) and theta (rad) of one window at times ``t`` (s) against each model's
    open-loop prediction (``{name: (M+1, 2)}``), with the logged command ``u = (t, u)``."""
    rows = 3 if u is not None else 2
    fig, ax = _figure(rows, 1, height=2.2, sharex=True)
    labels = ("x (m)", "θ (rad)")
    for c in range(2):
        a = ax[c, 0]
        a.plot(t, y[:, c], "k.-", lw=1.8, ms=4, label="real", zorder=5)
        for i, (name, p) in enumerate(predictions.items()):
            a.plot(t, np.asarray(p)[:, c], _dash(name), color=_colour(name, i), lw=1.2, label=name)
        a.set_ylabel(labels[c])
        a.grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8, ncol=min(5, len(predictions) + 1), loc="best")
    if u is not None:
        tu, uu = (np.asarray(v, float) for v in u)
        a = ax[2, 0]
        if tu.size:
            a.step(np.append(tu, t[-1]), np.append(uu, uu[-1]), where="post", color="0.3", lw=1.0)
        a.set_ylabel("u (1)")
        a.set_ylim(-1.1, 1.1)
        a.grid(alpha=0.3)
    ax[-1, 0].set_xlabel("time into the window (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def error_vs_horizon(horizons: Sequence[float], errors: Mapping[str, tuple[Sequence[float], Sequence[float]]],
                     path, *, kstep: Mapping[str, tuple] | None = None, title: str = "") -> Path:
    """Open-loop RMSE of x and theta against horizon per model (``{name: (rmse_x m,
    rmse_theta rad)}``); with ``kstep`` (``{name: (t s, rmse_x, rmse_theta)}``) a second
    row of the error at each node."""
    rows = 2 if kstep else 1
    fig, ax = _figure(rows, 2, height=3.0)
    h = np.asarray(horizons, float)
    for i, (name, (ex, et)) in enumerate(errors.items()):
        col = _colour(name, i)
        ax[0, 0].plot(h, _arr(ex) * 1000, "o" + _dash(name), color=col, label=name)
        ax[0, 1].plot(h, _arr(et) * 1000, "o" + _dash(name), color=col, label=name)
    ax[0, 0].set_ylabel("x RMSE (mm)")
    ax[0, 1].set_ylabel("θ RMSE (mrad)")
    for a in ax[0]:
        a.set_xlabel("horizon (s)")
        a.set_xscale("log")
        a.set_yscale("log")
        a.grid(alpha=0.3, which="both")
    ax[0, 0].legend(fontsize=8)
    if kstep:
        for i, (name, (kt, kx, kth)) in enumerate(kstep.items()):
            col = _colour(name, i)
            ax[1, 0].plot(_arr(kt), _arr(kx) * 1000, _dash(name), color=col, label=name)
            ax[1, 1].plot(_arr(kt), _arr(kth) * 1000, _dash(name), color=col, label=name)
        ax[1, 0].set_ylabel("x error at node k (mm)")
        ax[1, 1].set_ylabel("θ error at node k (mrad)")
        for a in ax[1]:
            a.set_xlabel("k-step-ahead: time into the window (s)")
            a.set_yscale("log")
            a.grid(alpha=0.3, which="both")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def fit_vs_horizon(horizons: Sequence[float], fits: Mapping[str, tuple[Sequence[float], Sequence[float]]],
                   path, *, title: str = "") -> Path:
    """NRMSE fit % (MATLAB ``compare``) of x and theta against horizon per model."""
    fig, ax = _figure(1, 2, height=3.0)
    h = np.asarray(horizons, float)
    for i, (name, (fx, ft)) in enumerate(fits.items()):
        col = _colour(name, i)
        ax[0, 0].plot(h, _arr(fx), "o" + _dash(name), color=col, label=name)
        ax[0, 1].plot(h, _arr(ft), "o" + _dash(name), color=col, label=name)
    for a, lab in zip(ax[0], ("x fit (%)", "θ fit (%)")):
        a.set_xscale("log")
        a.set_xlabel("horizon (s)")
        a.set_ylabel(lab)
        a.axhline(100, color="0.6", lw=0.8)
        a.axhline(0, color="0.6", lw=0.8, ls=":")
        lo = a.get_ylim()[0]
        a.set_ylim(max(lo, -200), 105)
        a.grid(alpha=0.3, which="both")
    ax[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# --- where --------------------------------------------------------------------------------


def regime_bars(where, path, *, title: str = "", min_nodes: int = 20) -> Path:
    """Per regime, x and theta: the open-loop error and the acceleration mismatch, each
    against what is expected at the same nodes (1 = average), with each regime's share of
    nodes; regimes with fewer than ``min_nodes`` nodes are drawn pale."""
    d = _doc(where)
    reg = d["by_regime"]
    names = list(reg)
    share = [reg[n]["share"] or 0.0 for n in names]
    few = np.array([(reg[n]["nodes"] or 0) < min_nodes for n in names])
    fig, ax = _figure(2, 1, height=2.7, sharex=True)
    pos = np.arange(len(names))
    for row, (prefix, label) in enumerate((("ratio", "error / expected"),
                                           ("accel_ratio", "accel. mismatch / expected"))):
        a = ax[row, 0]
        for off, ch, col in ((-0.2, "x", "tab:blue"), (0.2, "theta", "tab:orange")):
            vals = np.nan_to_num(_arr([reg[n].get(f"{prefix}_{ch}") for n in names]))
            bars = a.bar(pos + off, vals, 0.4, label="x" if ch == "x" else "θ", color=col)
            for b, pale in zip(bars, few):
                if pale:
                    b.set_alpha(0.3)
        a.axhline(1.0, color="k", lw=0.8)
        a.set_ylabel(label, fontsize=9)
        a.grid(alpha=0.3, axis="y")
    ax[0, 0].legend(fontsize=8)
    ax[1, 0].set_xticks(pos, [f"{n}\n{s:.0%} of nodes" for n, s in zip(names, share)], fontsize=8)
    fig.suptitle(title or f"error by regime: {d.get('model') or 'model'}", fontsize=10)
    return _save(fig, path)


def band_power(where, path, *, title: str = "") -> Path:
    """Share of the residual power per frequency band, x and theta."""
    d = _doc(where)
    b = d["by_band"]
    labels = [f"{lo:g}–{hi:g} Hz" for lo, hi in b["bands_hz"]]
    sx, st = _arr(b["share_x"]), _arr(b["share_theta"])
    fig, ax = _figure(1, 1, height=3.0, width=7.0)
    a = ax[0, 0]
    pos = np.arange(len(labels))
    a.bar(pos - 0.2, np.nan_to_num(sx) * 100, 0.4, label="x", color="tab:blue")
    a.bar(pos + 0.2, np.nan_to_num(st) * 100, 0.4, label="θ", color="tab:orange")
    for i in np.flatnonzero(~np.isfinite(sx)):
        a.text(pos[i], 2, "above\nNyquist", ha="center", fontsize=7)
    a.set_xticks(pos, labels)
    a.set_ylabel("share of residual power (%)")
    a.set_ylim(0, 105)
    a.legend(fontsize=8)
    a.grid(alpha=0.3, axis="y")
    a.set_title(title or f"residual spectrum by band: {d.get('model') or 'model'}", fontsize=10)
    return _save(fig, path)


def correlations(where, path, *, title: str = "") -> Path:
    """Residual autocorrelation (whiteness) and residual-to-command cross-correlation,
    x and theta, with the 99% bounds."""
    d = _doc(where)
    fig, ax = _figure(2, 2, height=2.6)
    for row, (key, what) in enumerate((("whiteness", "autocorrelation"),
                                       ("crosscorr_command", "corr. with command change"))):
        c = d[key]
        lags = _arr(c["lags_s"]) * 1000
        for col, ch in enumerate(("x", "theta")):
            a = ax[row, col]
            vals = _arr(c[ch])
            a.vlines(lags, 0, np.nan_to_num(vals), color="tab:blue" if ch == "x" else "tab:orange", lw=2)
            a.plot(lags, vals, ".", color="k", ms=3)
            bound = c["bound"] or 0.0
            a.axhspan(-bound, bound, color="0.85", zorder=0, label="99% bound")
            a.axhline(0, color="k", lw=0.6)
            main = c.get(f"main_lags_s_{ch}") if key == "crosscorr_command" else None
            if main:
                a.axvspan(main[0] * 1000, main[1] * 1000, color="tab:red", alpha=0.12, label="main lags")
            a.set_xlabel("lag (ms)")
            a.set_ylabel(f"{'x' if ch == 'x' else 'θ'} {what}", fontsize=8)
            a.grid(alpha=0.3)
            if row == 0 and col == 0:
                a.legend(fontsize=7)
    fig.suptitle(title or f"residual correlations: {d.get('model') or 'model'}", fontsize=10)
    return _save(fig, path)


def error_by_horizon(where, path, *, title: str = "") -> Path:
    """NRMSE of x and theta against horizon from a where breakdown."""
    d = _doc(where)
    h = d["by_horizon"]
    fig, ax = _figure(1, 1, height=3.0, width=6.0)
    a = ax[0, 0]
    a.plot(_arr(h["horizons_s"]), _arr(h["nrmse_x"]), "o-", label="x", color="tab:blue")
    a.plot(_arr(h["horizons_s"]), _arr(h["nrmse_theta"]), "o-", label="θ", color="tab:orange")
    a.set_xlabel("horizon (s)")
    a.set_ylabel("NRMSE")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    a.set_title(title or f"error by horizon: {d.get('model') or 'model'}", fontsize=10)
    return _save(fig, path)


def shrink_chart(steps: Sequence[tuple[str, float]], path, *, ylabel: str = "held-out error (NRMSE)",
                 title: str = "how far the gap shrinks") -> Path:
    """Held-out error before and after each selected effect: ``[(label, error), ...]``,
    the first the base model; bars annotated with the cumulative shrink."""
    labels = [str(s[0]) for s in steps]
    vals = np.array([float(s[1]) if s[1] is not None else math.nan for s in steps])
    fig, ax = _figure(1, 1, height=3.4, width=max(5.0, 1.3 * len(steps) + 2))
    a = ax[0, 0]
    pos = np.arange(len(steps))
    cols = ["tab:red"] + ["tab:green"] * (len(steps) - 1)
    a.bar(pos, np.nan_to_num(vals), 0.6, color=cols)
    base = vals[0] if vals.size else math.nan
    for i, v in enumerate(vals):
        if not math.isfinite(v):
            continue
        txt = f"{v:.3g}"
        if i > 0 and math.isfinite(base) and base > 0:
            txt += f"\n-{(1 - v / base) * 100:.0f}%"
        a.text(pos[i], v, txt, ha="center", va="bottom", fontsize=8)
    a.set_xticks(pos, labels, fontsize=8, rotation=0)
    a.set_ylabel(ylabel)
    top = np.nanmax(vals) if np.any(np.isfinite(vals)) else 1.0
    a.set_ylim(0, top * 1.25 if top > 0 else 1.0)
    a.grid(alpha=0.3, axis="y")
    a.set_title(title, fontsize=10)
    return _save(fig, path)


def where_figures(where, out_dir, *, prefix: str = "where") -> list[Path]:
    """Every figure of a where breakdown: regimes, bands, correlations, horizons."""
    d = Path(out_dir)
    return [regime_bars(where, d / f"{prefix}_regimes.png"), band_power(where, d / f"{prefix}_bands.png"),
            correlations(where, d / f"{prefix}_correlations.png"),
            error_by_horizon(where, d / f"{prefix}_horizon.png")]
