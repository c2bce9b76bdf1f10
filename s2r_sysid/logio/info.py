"""``s2r-sysid log info``: what is in a log, and what looks wrong with it.

Per file: size, contract version, duration, episodes (with start/end reasons), message
counts and rates per topic, frame timing (median period, jitter, gaps), value ranges,
rig metadata, and warnings: the reader's (recovery, ordering) plus suspicious content
(angles that look like degrees, positions that look like millimetres, time going
backwards, duplicate frame times, NaN, commands outside [-1, 1], positions beyond the
track, frozen sensors, frames received before they were sampled).

``info_json`` gives the JSON document ``{"files": [...]}``; each file has at least
``path``, ``messages`` (topic -> count), ``episodes`` (int), ``duration_s``,
``recovered`` and ``warnings`` (``lost_messages`` null: unknown). ``run_info`` reports a
file it cannot read (``{"path", "error"}`` in the JSON), goes on with the others, and
fails at the end.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.logio.checks import check_log
from s2r_sysid.logio.reader import Log, read_log


@dataclass(frozen=True)
class InfoConfig:
    """Options of ``s2r-sysid log info``."""

    files: tuple[Path, ...]
    json: Path | None = None


@dataclass(frozen=True)
class FileInfo:
    """Summary of one log (SI units)."""

    path: str
    size_bytes: int
    profile: str
    complete: bool
    recovered: bool
    lost_bytes: int
    lost_messages: int | None  # None: unknown
    messages: Mapping[str, int]
    rates_hz: Mapping[str, float]
    episodes: int
    duration_s: float
    episode_duration_s: float
    episode_list: tuple = ()
    timing: Mapping[str, float] = field(default_factory=dict)
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    rig: Mapping[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    lost_messages_exact: bool = True  # False: an estimate

    def to_json(self) -> dict:
        return {
            "path": self.path,
            "messages": dict(self.messages),
            "episodes": self.episodes,
            "duration_s": _finite(self.duration_s),
            "recovered": self.recovered,
            "warnings": list(self.warnings),
            "size_bytes": self.size_bytes,
            "profile": self.profile,
            "complete": self.complete,
            "lost_bytes": self.lost_bytes,
            "lost_messages": self.lost_messages,
            "lost_messages_exact": self.lost_messages_exact,
            "rates_hz": {k: _finite(v) for k, v in self.rates_hz.items()},
            "episode_duration_s": _finite(self.episode_duration_s),
            "episode_list": [dict(e) for e in self.episode_list],
            "timing": {k: _finite(v) for k, v in self.timing.items()},
            "ranges": {k: [_finite(a), _finite(b)] for k, (a, b) in self.ranges.items()},
            "rig": dict(self.rig),
        }


def _finite(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _concat(arrays) -> np.ndarray:
    arrays = [np.asarray(a, dtype=float) for a in arrays]
    return np.concatenate(arrays) if arrays else np.zeros(0)


def _range(v: np.ndarray) -> tuple[float, float]:
    ok = v[np.isfinite(v)]
    return (float(ok.min()), float(ok.max())) if ok.size else (math.nan, math.nan)


def suspicious(log: Log) -> list[str]:
    """Warnings about content that is probably wrong (units, signs, timing, values)."""
    out: list[str] = []
    eps = log.episodes
    x = _concat(e.x for e in eps)
    th = _concat(e.theta for e in eps)
    u = _concat(e.u for e in eps)
    for name, v in (("x", x), ("theta", th), ("u", u)):
        bad = int(np.count_nonzero(~np.isfinite(v)))
        if bad:
            out.append(f"{name}: {bad} values are NaN or infinite")
    for e in eps:
        for name, v in e.fields.items():
            if name != "publish_time" and np.any(np.isinf(v)):
                out.append(f"episode {e.index}: field {name} has infinite values")
    out.extend(p.text for p in check_log(log))  # units, scales, signs: logio.checks
    for topic, n in log.out_of_order.items():
        out.append(f"{topic}: time is not monotonic ({n} steps backwards in file order)")
    for e in eps:
        d = np.diff(e.t_meas)
        dup = int(np.count_nonzero(d == 0))
        if dup:
            out.append(f"episode {e.index}: {dup} measurement frames share a timestamp")
        if e.t_meas.size >= 10:
            for name, v in (("x", e.x), ("theta", e.theta)):
                if np.isfinite(v).all() and float(np.ptp(v)) == 0.0:
                    out.append(f"episode {e.index}: {name} never changes over {e.t_meas.size} frames: sensor dead?")
        pub = e.fields.get("publish_time")
        if pub is not None:
            early = int(np.count_nonzero(pub > e.t_meas + 1e-6))
            if early:
                out.append(f"episode {e.index}: {early} frames received before they were sampled "
                           "(publish_time after log_time): clocks not aligned?")
    if not log.messages.get(C.TOPIC_MEASUREMENT):
        out.append(f"no {C.TOPIC_MEASUREMENT} messages")
    if not log.messages.get(C.TOPIC_COMMAND):
        out.append(f"no {C.TOPIC_COMMAND} messages")
    return out


def _timing(log: Log) -> dict[str, float]:
    eps = log.episodes
    d = _concat(np.diff(e.t_meas) for e in eps)
    dc = _concat(np.diff(e.t_cmd) for e in eps)
    t = {}
    if d.size:
        med = float(np.median(d))
        t.update({
            "frame_period_s": med,
            "frame_jitter_s": float(np.std(d)),
            "frame_interval_min_s": float(d.min()),
            "frame_interval_p99_s": float(np.percentile(d, 99)),
            "frame_interval_max_s": float(d.max()),
            "frame_gaps": int(np.count_nonzero(d > C.GAP_PERIODS * med)) if med > 0 else 0,
        })
    if dc.size:
        t["command_period_s"] = float(np.median(dc))
    # command delay after the preceding frame (host compute time)
    lags = []
    for e in eps:
        if e.t_meas.size and e.t_cmd.size:
            k = np.searchsorted(e.t_meas, e.t_cmd, side="right") - 1
            ok = k >= 0
            lags.append(e.t_cmd[ok] - e.t_meas[k[ok]])
    lag = _concat(lags)
    if lag.size:
        t["command_after_frame_s"] = float(np.median(lag))
    return t


def file_info(path, *, log: Log | None = None) -> FileInfo:
    """Summary of one log file (read with ``read_log`` unless given)."""
    log = log if log is not None else read_log(path)
    eps = log.episodes
    dur = log.duration_s
    rates = {k: (v / dur if dur > 0 else math.nan) for k, v in log.messages.items()}
    ranges: dict[str, tuple[float, float]] = {}
    if eps:
        ranges["x"] = _range(_concat(e.x for e in eps))
        ranges["theta"] = _range(_concat(e.theta for e in eps))
        ranges["u"] = _range(_concat(e.u for e in eps))
        names = sorted({n for e in eps for n in e.fields if n != "publish_time"})
        for n in names:
            ranges[n] = _range(_concat(e.fields[n] for e in eps if n in e.fields))
    ep_list = tuple({"index": e.index, "start_s": (e.t0_ns - (log.start_ns or e.t0_ns)) / 1e9,
                     "duration_s": e.duration, "frames": int(e.t_meas.size), "commands": int(e.t_cmd.size),
                     "start_reason": e.start_reason, "end_reason": e.end_reason} for e in eps)
    return FileInfo(
        path=log.path, size_bytes=log.size_bytes, profile=log.profile, complete=log.complete,
        recovered=log.recovered, lost_bytes=log.lost_bytes,
        lost_messages=log.lost_messages if log.lost_messages_known else None,
        lost_messages_exact=log.lost_messages_exact,
        messages=dict(log.messages), rates_hz=rates, episodes=len(eps), duration_s=dur,
        episode_duration_s=float(sum(e.duration for e in eps)), episode_list=ep_list,
        timing=_timing(log), ranges=ranges, rig=dict(log.rig),
        warnings=tuple(log.warnings) + tuple(suspicious(log)),
    )


def info_json(infos: Iterable[FileInfo]) -> dict:
    return {"format": "s2r-log-info/1", "files": [i.to_json() for i in infos]}


def _fmt(v: float, unit: str = "") -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.4g}{unit}"


def format_info(info: FileInfo) -> str:
    """Human-readable text of one file's summary."""
    lines = [f"{info.path}"]
    lost = ("an unknown number of" if info.lost_messages is None
            else f"{'' if info.lost_messages_exact else 'about '}{info.lost_messages}")
    state = "complete" if info.complete and not info.recovered else (
        "EMPTY" if info.size_bytes == 0 else f"RECOVERED ({info.lost_bytes} bytes, {lost} messages lost)")
    lines.append(f"  format    {info.profile or '(no profile)'}, {info.size_bytes} bytes, {state}")
    lines.append(f"  duration  {_fmt(info.duration_s, ' s')}, {info.episodes} episodes "
                 f"({_fmt(info.episode_duration_s, ' s')} in episodes)")
    for topic in sorted(info.messages):
        lines.append(f"  {topic:<24} {info.messages[topic]:>8} messages  {_fmt(info.rates_hz.get(topic), ' Hz')}")
    t = info.timing
    if "frame_period_s" in t:
        lines.append(f"  frames    period {_fmt(t['frame_period_s'] * 1e3, ' ms')}, jitter (std) "
                     f"{_fmt(t['frame_jitter_s'] * 1e3, ' ms')}, interval {_fmt(t['frame_interval_min_s'] * 1e3)}"
                     f"..{_fmt(t['frame_interval_max_s'] * 1e3, ' ms')}, gaps > {C.GAP_PERIODS:g} periods: "
                     f"{int(t['frame_gaps'])}")
    if "command_after_frame_s" in t:
        lines.append(f"  commands  sent {_fmt(t['command_after_frame_s'] * 1e3, ' ms')} after a frame (median)")
    units = {"x": " m", "theta": " rad", "u": "", "x_dot": " m/s", "theta_dot": " rad/s",
             "range_neg": " m", "range_pos": " m", "gyro": " rad/s"}
    for name, (a, b) in info.ranges.items():
        lines.append(f"  range     {name:<10} {_fmt(a)} .. {_fmt(b)}{units.get(name, '')}")
    reasons: dict[str, int] = {}
    for e in info.episode_list:
        key = f"{e['start_reason'] or '?'}->{e['end_reason'] or '?'}"
        reasons[key] = reasons.get(key, 0) + 1
    if reasons:
        lines.append("  episodes  " + ", ".join(f"{k} x{v}" for k, v in sorted(reasons.items())))
    if info.rig:
        contract = [f"{k}={info.rig[k]}" for k in C.RIG_KEYS if k in info.rig]
        others = [k for k in info.rig if k not in C.RIG_KEYS]
        lines.append(f"  rig       {', '.join(contract) if contract else '(no contract keys)'}")
        if others:
            lines.append(f"            other keys: {', '.join(others)}")
    else:
        lines.append("  rig       (no rig metadata)")
    for w in info.warnings:
        lines.append(f"  WARNING   {w}")
    return "\n".join(lines)


def run_info(config: InfoConfig) -> list[FileInfo]:
    """Print every file's summary; write the JSON (and its config beside it) if asked."""
    from s2r_sysid.jsonio import write_config, write_json
    from s2r_sysid.outputs import check_output_file, existing_files, sidecar

    if not config.files:
        existing_files(config.files, what="log")  # the one-line error
    if config.json is not None:  # checked before any file is read
        present = [p for p in config.files if Path(p).is_file()]
        check_output_file(config.json, option="--json", inputs=present)
        check_output_file(sidecar(config.json), option="--json", inputs=present)
    infos, docs, failed = [], [], []
    for p in config.files:  # one bad file is reported, and the others are still read
        try:
            info = file_info(existing_files([p], what="log")[0])
        except S2RError as exc:
            if len(config.files) == 1:
                raise
            print(f"s2r-sysid: error: {exc}", file=sys.stderr)
            failed.append(str(p))
            docs.append({"path": str(p), "error": str(exc)})
            continue
        if infos:
            print()
        print(format_info(info))
        infos.append(info)
        docs.append(info.to_json())
    if config.json is not None:
        write_json(config.json, {**info_json(()), "files": docs})
        write_config(sidecar(config.json), config, command="log info")
    if failed:
        raise S2RError(f"{len(failed)} of {len(config.files)} files could not be read: {', '.join(failed)}")
    return infos
