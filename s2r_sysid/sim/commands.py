"""Logged commands as zero-order-hold signals, with fractional dead time.

A command ``u[k]`` sent at ``t[k]`` s holds until ``t[k+1]``; before ``t[0]`` the motor
sees 0. With latency ``d`` s the motor sees ``u_zoh(t - d)``. Simulators integrate over
substeps ``[a, b]`` with the *mean* delayed command

    mean(a, b, d) = (C(b - d) - C(a - d)) / (b - a),     C(t) = integral of u_zoh,

which is exact for a zero-order hold, continuous and piecewise linear in ``d`` (so a
latency is a continuous fit parameter, not a whole number of frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from s2r_sysid.errors import S2RError


def zoh_cumulative(t: np.ndarray, u: np.ndarray, times, *, hold_first: bool = False) -> np.ndarray:
    """``C(times)``: the integral of the zero-order hold of ``u`` (sent at ``t``, increasing)
    from ``t[0]``; 0 before ``t[0]``, or with ``hold_first`` the first value held before it
    (negative there). ``u``: ``(K,)``, or ``(B, K)`` rows of one time grid with ``times``
    ``(B, S)``."""
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    times = np.asarray(times, dtype=float)
    c = np.concatenate([np.zeros(u.shape[:-1] + (1,)), np.cumsum(u[..., :-1] * np.diff(t), axis=-1)], axis=-1)
    k = np.clip(np.searchsorted(t, times, side="right") - 1, 0, None)
    if u.ndim == 1:
        out = c[k] + u[k] * (times - t[k])
    else:
        k = np.broadcast_to(k, u.shape[:-1] + k.shape[-1:])
        out = np.take_along_axis(c, k, axis=-1) + np.take_along_axis(u, k, axis=-1) * (times - t[k])
    return out if hold_first else np.where(times < t[0], 0.0, out)


def zoh_mean(t: np.ndarray, u: np.ndarray, a, b, delay=0.0, *, hold_first: bool = False) -> np.ndarray:
    """The delayed zero-order-hold command mean (module doc): the mean of
    ``u_zoh(s - delay)`` over each ``[a, b]`` (broadcast; ``b > a``). The one
    implementation: ``CommandSignal``, ``sim.rollout`` and the rig's analytic engine."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return (zoh_cumulative(t, u, b - delay, hold_first=hold_first)
            - zoh_cumulative(t, u, a - delay, hold_first=hold_first)) / (b - a)


@dataclass(frozen=True)
class CommandSignal:
    """Zero-order-hold command: times ``t`` s (increasing) and values ``u`` (normalised)."""

    t: np.ndarray
    u: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        u = np.asarray(self.u, dtype=float)
        if t.ndim != 1 or t.shape != u.shape:
            raise S2RError(f"command times and values must be equal-length 1-D arrays, got {t.shape} and {u.shape}")
        if t.size and np.any(np.diff(t) < 0):
            raise S2RError("command times must not decrease")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", u)

    def value_at(self, times, delay: float = 0.0) -> np.ndarray:
        """``u_zoh(times - delay)`` (0 before the first command)."""
        times = np.asarray(times, dtype=float) - delay
        if self.t.size == 0:
            return np.zeros_like(times)
        k = np.searchsorted(self.t, times, side="right") - 1
        return np.where(k >= 0, self.u[np.clip(k, 0, None)], 0.0)

    def cumulative(self, times, values: np.ndarray | None = None) -> np.ndarray:
        """``C(times) = integral_{-inf}^{times} v_zoh`` for ``v = values`` (default ``u``)."""
        v = self.u if values is None else np.asarray(values, dtype=float)
        if self.t.size == 0:
            return np.zeros_like(np.asarray(times, dtype=float))
        return zoh_cumulative(self.t, v, times)

    def mean_delayed(self, a, b, delay: float | np.ndarray = 0.0,
                     values: np.ndarray | None = None) -> np.ndarray:
        """Mean of ``v_zoh(t - delay)`` over ``[a, b]`` (elementwise, ``b > a``)."""
        v = self.u if values is None else np.asarray(values, dtype=float)
        if self.t.size == 0:
            return np.zeros(np.broadcast(np.asarray(a, dtype=float), np.asarray(b, dtype=float)).shape)
        return zoh_mean(self.t, v, a, b, delay)

    def segments(self, a: np.ndarray, b: np.ndarray, d_lo: float, d_hi: float):
        """For each substep ``[a, b]``: the commands that can reach it for a delay in
        ``[d_lo, d_hi]``, as ``(values, start - a, end - a)`` arrays of shape
        ``a.shape + (K,)``. Padding segments have zero length. Used by the CasADi fit,
        where the mean delayed command is ``sum_k f(u_k) overlap_k(d) / (b - a)``."""
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        t_ext = np.concatenate([[-np.inf], self.t, [np.inf]])
        u_ext = np.concatenate([[0.0], self.u])
        # segment j of the extended signal covers [t_ext[j], t_ext[j+1]) with value u_ext[j]
        first = np.searchsorted(t_ext, a - d_hi, side="right") - 1
        last = np.searchsorted(t_ext, b - d_lo, side="left") - 1
        k_max = int(np.max(last - first)) + 1 if a.size else 1
        idx = first[..., None] + np.arange(k_max)
        valid = idx <= last[..., None]
        idx = np.clip(idx, 0, u_ext.size - 1)
        vals = np.where(valid, u_ext[idx], 0.0)
        big = 1e6  # stands in for +-inf in relative times (s)
        s0 = np.clip(t_ext[idx] - a[..., None], -big, big)
        s1 = np.clip(t_ext[idx + 1] - a[..., None], -big, big)
        s0 = np.where(valid, s0, 0.0)
        s1 = np.where(valid, s1, 0.0)
        return vals, s0, s1
