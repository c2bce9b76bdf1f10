"""Episodes as aligned arrays: what every reader yields and every analysis consumes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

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
        """``theta`` with 2 pi jumps removed (continuous within the episode)."""
        return np.unwrap(self.theta) if self.theta.size else self.theta

    @property
    def frame_period(self) -> float:
        """Median measurement interval, s."""
        d = np.diff(self.t_meas)
        return float(np.median(d)) if d.size else float("nan")

    @property
    def label(self) -> str:
        return f"{self.source}#{self.index}"
