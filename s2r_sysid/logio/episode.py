"""Episodes as aligned arrays: what every reader yields and every analysis consumes.

A non-finite sample (NaN or infinite ``t``, ``x``, ``theta`` or ``u``) splits its episode
there (``split_nonfinite``): the data before and after it stay usable, and only what the
sample makes unknown is left out (the bad sample; for a command, the frames received
while it held). ``read_log`` applies it to every episode and reports the count.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from s2r_sysid.sim.commands import CommandSignal


@dataclass(frozen=True)
class Episode:
    """One episode of a contract log (times in s since the episode start).

    ``t_cmd``/``u``: when each command was sent and its normalised value in [-1, 1].
    ``t_meas``/``x``/``theta``: when each measurement frame arrived at the host, cart
    position (m) and pole angle (rad, as logged: wrapped, 0 upright, + toward +x).
    ``fields``: optional measurement fields aligned with ``t_meas`` (``x_dot``,
    ``theta_dot``, raw sensor fields, ``publish_time`` s), NaN where a frame lacks one.
    ``rig``: the log's rig metadata (string values, as in the contract).
    """

    source: str
    index: int
    t0_ns: int
    t_cmd: np.ndarray
    u: np.ndarray
    t_meas: np.ndarray
    x: np.ndarray
    theta: np.ndarray
    fields: Mapping[str, np.ndarray] = field(default_factory=dict)
    rig: Mapping[str, str] = field(default_factory=dict)
    start_reason: str = ""
    end_reason: str = ""

    @property
    def commands(self) -> CommandSignal:
        return CommandSignal(self.t_cmd, self.u)

    @property
    def duration(self) -> float:
        """Span of the measurements, s."""
        return float(self.t_meas[-1] - self.t_meas[0]) if self.t_meas.size > 1 else 0.0

    @property
    def theta_unwrapped(self) -> np.ndarray:
        """``theta`` with 2 pi jumps removed (continuous within the episode); a non-finite
        sample stays where it is and does not spoil the samples after it."""
        th = np.asarray(self.theta, dtype=float)
        ok = np.isfinite(th)
        if ok.all():
            return np.unwrap(th) if th.size else th
        out = th.copy()
        out[ok] = np.unwrap(th[ok])
        return out

    @property
    def t_sample(self) -> np.ndarray:
        """When each frame was *sampled*, s since the episode start: the rig's own sample
        time (``publish_time``) where the log has one for every frame and it increases,
        else ``t_meas`` (when the frame arrived). Derivatives of x and theta need the
        sample instants: arrival times carry the host's read jitter (a frame read late, two
        read at once), the same for x and theta, and a pole turning at 10 rad/s moves
        10 mrad in 1 ms of it."""
        pub = self.fields.get("publish_time")
        if pub is None:
            return self.t_meas
        pub = np.asarray(pub, float)
        if pub.size != self.t_meas.size or not np.all(np.isfinite(pub)) or np.any(np.diff(pub) <= 0):
            return self.t_meas
        return pub

    @property
    def frame_period(self) -> float:
        """Median measurement interval, s."""
        d = np.diff(self.t_meas)
        return float(np.median(d)) if d.size else float("nan")

    @property
    def label(self) -> str:
        return f"{self.source}#{self.index}"


class NonFinite(NamedTuple):
    """One non-finite sample: the field (``t``, ``x``, ``theta``, ``u``) and its time, s
    since the episode start (NaN if the time itself is not finite)."""

    field: str
    t: float


class Split(NamedTuple):
    """What ``split_nonfinite`` did to one episode."""

    pieces: tuple[Episode, ...]
    bad: tuple[NonFinite, ...]  # the non-finite samples, in time order
    frames_left_out: int  # finite frames received while a non-finite command held

    def describe(self, episode: Episode) -> str:
        """One line: ``episode 2: 1 non-finite sample (NaN or infinite: theta at 6.02 s); ...``."""
        n = len(self.bad)
        shown = ", ".join(f"{b.field} at {b.t:.4g} s" if math.isfinite(b.t) else f"{b.field} (time unknown)"
                          for b in self.bad[:3]) + (", ..." if n > 3 else "")
        text = (f"episode {episode.index}: {n} non-finite sample{'s' if n != 1 else ''} (NaN or infinite: "
                f"{shown}); split there into {len(self.pieces)} episode{'s' if len(self.pieces) != 1 else ''}")
        if self.frames_left_out:
            text += (f", {self.frames_left_out} frame{'s' if self.frames_left_out != 1 else ''} received while "
                     "an unknown command held left out")
        return text


def _finite_time(t: np.ndarray, i: int) -> float:
    """``t[i]``, or the mean of its nearest finite neighbours when it is not finite."""
    if math.isfinite(t[i]):
        return float(t[i])
    before = t[:i][np.isfinite(t[:i])]
    after = t[i + 1:][np.isfinite(t[i + 1:])]
    if before.size and after.size:
        return 0.5 * float(before[-1] + after[0])
    return float(before[-1]) if before.size else (float(after[0]) if after.size else 0.0)


def split_nonfinite(episode: Episode) -> Split:
    """``episode`` split at its non-finite samples (see the module docstring).

    A bad frame ``j`` cuts at its time ``c``: frames before ``c`` form one piece, frames
    from ``c`` on (``j`` left out) the next, which also inherits the command holding at
    ``c`` (so its motor is driven from its first frame). A bad command ``k`` makes
    ``[t_cmd[k], t_cmd[k+1])`` unknown: frames in it are left out and the next piece
    starts at command ``k + 1``. Pieces without frames are dropped; each piece's times are
    relative to its own start (``t0_ns``); the first keeps the episode's start. Pieces
    are ``index``-ed from the episode's own index; ``read_log`` renumbers them."""
    ep = episode
    tm = np.asarray(ep.t_meas, dtype=float)
    tc = np.asarray(ep.t_cmd, dtype=float)
    good_m = np.isfinite(tm) & np.isfinite(np.asarray(ep.x, float)) & np.isfinite(np.asarray(ep.theta, float))
    good_c = np.isfinite(tc) & np.isfinite(np.asarray(ep.u, float))
    if good_m.all() and good_c.all():
        return Split((ep,), (), 0)
    bad: list[tuple[float, NonFinite]] = []  # (when, sample)
    cuts: list[tuple[float, float, bool]] = []  # data in [a, b) unknown; hold: next piece inherits
    for j in np.flatnonzero(~good_m):
        c = _finite_time(tm, int(j))
        name = "t" if not math.isfinite(tm[j]) else ("x" if not math.isfinite(ep.x[j]) else "theta")
        bad.append((c, NonFinite(name, float(tm[j]) if math.isfinite(tm[j]) else math.nan)))
        cuts.append((c, c, True))
    for k in np.flatnonzero(~good_c):
        k = int(k)
        a = _finite_time(tc, k)
        later = tc[k + 1:][np.isfinite(tc[k + 1:])]
        b = float(later[0]) if later.size else math.inf
        name = "t" if not math.isfinite(tc[k]) else "u"
        bad.append((a, NonFinite(name, float(tc[k]) if math.isfinite(tc[k]) else math.nan)))
        cuts.append((a, max(a, b), False))
    cuts.sort(key=lambda c: (c[0], c[1]))
    merged: list[list] = []  # [a, b, hold], disjoint, in time order
    for a, b, hold in cuts:
        m = merged[-1] if merged else None
        if m is not None and (a < m[1] or a == m[0] == m[1]):  # overlaps, or the same instant
            if b > m[1]:
                m[1], m[2] = b, hold
            elif b == m[1]:
                m[2] = m[2] and hold
        else:
            merged.append([a, b, hold])
    bounds = [(-math.inf, False)] + [(m[1], m[2]) for m in merged]
    ends = [m[0] for m in merged] + [math.inf]
    pieces: list[Episode] = []
    kept = np.zeros(tm.size, bool)
    for (lo, hold), hi in zip(bounds, ends):
        mm = good_m & (tm >= lo) & (tm < hi)
        if not mm.any():
            continue
        kept |= mm
        cm = good_c & (tc >= lo) & (tc < hi)
        if hold:  # the command holding at the cut, if it is known
            before = np.flatnonzero(np.isfinite(tc) & (tc < lo))
            if before.size and good_c[before[-1]]:
                cm[before[-1]] = True
        first = lo == -math.inf
        offset = 0.0 if first else float(min(tm[mm][0], tc[cm][0] if cm.any() else tm[mm][0]))
        off_ns = int(round(offset * 1e9))
        shift = off_ns / 1e9
        fields = {}
        for name, v in ep.fields.items():
            vals = np.asarray(v, float)[mm]
            fields[name] = vals - shift if name == "publish_time" else vals
        pieces.append(replace(
            ep, index=ep.index + len(pieces), t0_ns=int(ep.t0_ns) + off_ns,
            t_cmd=tc[cm] - shift, u=np.asarray(ep.u, float)[cm], t_meas=tm[mm] - shift,
            x=np.asarray(ep.x, float)[mm], theta=np.asarray(ep.theta, float)[mm],
            fields=MappingProxyType(fields),
            start_reason=ep.start_reason if first else "non_finite",
            end_reason=ep.end_reason if hi == math.inf else "non_finite"))
    bad.sort(key=lambda b: b[0])
    return Split(tuple(pieces), tuple(b for _, b in bad), int(np.count_nonzero(good_m & ~kept)))


def split_all_nonfinite(episodes: Sequence[Episode]) -> tuple[Episode, ...]:
    """Every episode split at its non-finite samples (the same objects when all are
    finite)."""
    out: list[Episode] = []
    for ep in episodes:
        out.extend(split_nonfinite(ep).pieces)
    return tuple(out)


def split_episode(ep: Episode, pieces: int) -> list[Episode]:
    """Cut an episode's measurements into contiguous pieces (commands kept whole, times
    unchanged, so latency, motor warm-up and gyro drift see the real history)."""
    n = ep.t_meas.size
    edges = np.linspace(0, n, pieces + 1).astype(int)
    out = []
    for k in range(pieces):
        sl = slice(edges[k], edges[k + 1])
        fields = {key: np.asarray(v)[sl] for key, v in ep.fields.items()}
        out.append(replace(ep, t_meas=ep.t_meas[sl], x=ep.x[sl], theta=ep.theta[sl], fields=fields,
                           index=ep.index * 1000 + k))
    return out
