"""The study's PNG plots (matplotlib, no display): learning curves with a confidence band
over seeds, the delay headline and the frontier."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _figure(ncols: int, *, width: float = 5.0, height: float = 3.6):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]


def _save(fig, path: Path) -> Path:
    from s2r_sysid.outputs import atomic_write

    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png")
    return path


def _arr(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def plot_sweep(path: Path, doc: dict) -> Path:
    """Steps balanced per training episode over training steps, one panel per sweep panel,
    one line per setting: mean over seeds and a 95% confidence band."""
    panels = list(dict.fromkeys(g["panel"] for g in doc["groups"]))
    fig, axes = _figure(len(panels))
    period = doc["base"]["control_period"]
    top = doc["config"]["episode_s"] / period  # the longest episode, frames
    for ax, panel in zip(axes, panels):
        for g in (g for g in doc["groups"] if g["panel"] == panel):
            c = g["curve"]
            x, m, h = _arr(c["step"]), _arr(c["mean"]), _arr(c["ci95"])
            s = g["survival"]
            (line,) = ax.plot(x, m, "-", label=f"{g['label']} (survival {s['mean'] * 100:.0f}%)")
            ax.fill_between(x, np.clip(m - h, 0, top), np.clip(m + h, 0, top), color=line.get_color(), alpha=0.15,
                            linewidth=0)
        ax.set_title(f"{doc['study']}: {panel}")
        ax.set_xlabel("training step")
        ax.set_ylabel(f"steps balanced per training episode ({period * 1000:g} ms)")
        ax.legend(fontsize=7, loc="upper left")
    n = len(doc["groups"][0]["seeds"]) if doc["groups"] else 0
    fig.suptitle(f"DQN ({doc['preset']} preset), mean and 95% CI over {n} seed(s)", fontsize=9)
    return _save(fig, path)


def plot_delay_survival(path: Path, doc: dict) -> Path:
    """The headline: survival of the greedy policy against the delay, per observation (the
    study's plain one, with the last commands, the model-based predictor; mean and 95% CI
    over seeds)."""
    labels = {"plain": "plain observation (the study)", "plain+commands": "plain + last 3 commands",
              "predictor": "model-based predictor"}
    fig, (ax,) = _figure(1, width=6.0)
    for obs, marker, dx in (("plain", "o", -0.1), ("plain+commands", "^", 0.0), ("predictor", "s", 0.1)):
        gs = sorted((g for g in doc["groups"] if g["coords"].get("observation") == obs),
                    key=lambda g: g["coords"]["delay_steps"])
        if not gs:
            continue
        k = [g["coords"]["delay_steps"] + dx for g in gs]  # side by side
        m = _arr([g["survival"]["mean"] for g in gs]) * 100
        h = _arr([g["survival"]["ci95"] for g in gs]) * 100
        lo, hi = m - np.clip(m - h, 0, 100), np.clip(m + h, 0, 100) - m
        bar = ax.errorbar(k, m, yerr=[lo, hi], marker=marker, capsize=3, label=labels[obs])
        seeds = [(g["coords"]["delay_steps"] + dx, v * 100) for g in gs for v in g["survival"]["per_seed"]]
        ax.plot([a for a, _ in seeds], [b for _, b in seeds], marker, ms=3, alpha=0.35, color=bar[0].get_color())
    ax.set_xlabel("delay, steps of 20 ms")
    ax.set_ylabel(f"{doc['config']['episode_s']:g} s episodes balanced, %")
    ax.set_ylim(-5, 105)
    ax.legend(loc="upper right", fontsize=8)
    n = len(doc["groups"][0]["seeds"]) if doc["groups"] else 0
    ax.set_title(f"DQN under delay: mean, 95% CI (clipped to 0-100%) and each of {n} seed(s)", fontsize=9)
    return _save(fig, path)


def plot_frontier(path: Path, doc: dict) -> Path:
    """Survival against frame period, one panel per (latency, theta noise): the randomised
    DQN policy (mean and 95% CI over seeds) and the LQR + Kalman reference."""
    pts = doc["points"]
    combos = sorted({(p["latency_s"] > 0, p["theta_noise_rad"]) for p in pts})
    fig, axes = _figure(len(combos), width=4.0)
    for ax, (lat, noise) in zip(axes, combos):
        sel = sorted((p for p in pts if (p["latency_s"] > 0) == lat and p["theta_noise_rad"] == noise),
                     key=lambda p: p["frame_period_s"])
        t = [p["frame_period_s"] * 1000 for p in sel]
        ax.plot(t, [p["survival_reference"] * 100 for p in sel], "k--s", label="LQR + Kalman (truth)")
        m = _arr([p["survival_policy"] for p in sel]) * 100
        h = _arr([p["survival_policy_ci95"] for p in sel]) * 100
        ax.errorbar(t, m, yerr=[m - np.clip(m - h, 0, 100), np.clip(m + h, 0, 100) - m], marker="o", capsize=3,
                    label="DQN, randomised (mean, 95% CI)")
        ax.set_title(f"latency {'one frame' if lat else 'none'}, theta noise {noise * 1000:g} mrad", fontsize=9)
        ax.set_xlabel("frame period, ms")
        ax.set_ylim(-5, 105)
    axes[0].set_ylabel(f"{pts[0]['episodes']} episodes of {doc['config']['episode_s']:g} s balanced, %"
                       if pts else "%")
    axes[0].legend(fontsize=7, loc="lower left")
    return _save(fig, path)
