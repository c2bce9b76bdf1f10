"""``s2r-sysid bench deploy --firmware``: the host runtime against the Uno firmware in simavr.

``rig serve --firmware`` (the unmodified ``s2r_uno.elf`` in ``firmware/hil/``, preset
``bench``) behind a pty; ``run_episodes`` balances it with the LQR + Kalman reference
controller designed on the preset's truth, at the frame periods asked for (``PERIODS_MS``).
Measured, on the emulated clock unless said: frames/s received at 115200 baud (and the
ratio to the rate asked for: a frame that does not fit the UART is dropped by the
firmware), the frame period's jitter (the spread of the frames' ``t_us`` steps around the
period, µs), the loop latency as the firmware sees it (from the end of a frame's line to
the start of the next ``U`` line entering the AVR, ms emulated) and as the host measures
it (frame line received -> command written, ms wall), and the emulated/real speed ratio.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

PERIODS_MS = (20, 10, 5)


@dataclass(frozen=True)
class BenchFirmwareConfig:
    json: Path | None = None
    quick: bool = False  # 2 s episodes instead of 10 s
    seed: int = 0


class FirmwareFigure(NamedTuple):
    period_ms: int
    seconds: float  # emulated s of the episode
    frames: int  # received by the host
    frames_sent: int  # sent by the firmware (seq counts the dropped ones too)
    seq_span: int  # frames the firmware counted
    jitter_us_std: float
    jitter_us_max: float
    latency_emulated_ms_median: float
    latency_emulated_ms_p99: float
    latency_wall_ms_median: float
    latency_wall_ms_p99: float
    speed_ratio: float  # emulated s per wall s
    reason: str

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else math.nan


@dataclass(frozen=True)
class BenchFirmwareResult:
    figures: tuple[FirmwareFigure, ...]

    def table(self) -> str:
        lines = ["bench deploy --firmware: s2r_uno.elf in simavr (bench preset) -> pty -> deploy, LQR on the truth; "
                 "times emulated unless 'wall'",
                 f"{'period':>6} {'s':>5} {'frames/s':>8} {'x asked':>7} {'jitter std us':>13} {'max us':>7} "
                 f"{'latency ms':>10} {'p99':>6} {'wall ms':>7} {'p99':>6} {'speed':>5} end"]
        for f in self.figures:
            lines.append(f"{f.period_ms:>4} ms {f.seconds:>5.1f} {f.frames_per_s:>8.1f} "
                         f"{f.frames_per_s * f.period_ms / 1000:>7.2f} {f.jitter_us_std:>13.1f} {f.jitter_us_max:>7.0f} "
                         f"{f.latency_emulated_ms_median:>10.2f} {f.latency_emulated_ms_p99:>6.2f} "
                         f"{f.latency_wall_ms_median:>7.2f} {f.latency_wall_ms_p99:>6.2f} {f.speed_ratio:>5.2f} "
                         f"{f.reason}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"figures": [{**f._asdict(), "frames_per_s": f.frames_per_s} for f in self.figures]}


def _quantiles(v) -> tuple[float, float]:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return math.nan, math.nan
    return float(np.median(v)), float(np.quantile(v, 0.99))


def run_bench_deploy_firmware(config: BenchFirmwareConfig) -> BenchFirmwareResult:
    from s2r_sysid.deploy.bench import lqr_balance
    from s2r_sysid.outputs import check_output_file
    from s2r_sysid.rig.firmware import FirmwareConfig, build_firmware, build_harness, serve_firmware_in_thread
    from s2r_sysid.rig.presets import get_preset, resolve_truth

    if config.json is not None:
        check_output_file(config.json, option="--json")
    preset = get_preset("bench")
    truth, active = resolve_truth(preset)
    duration = 2.0 if config.quick else 10.0
    figures = []
    with tempfile.TemporaryDirectory(prefix="s2r-bench-firmware-") as tmp:
        elf, harness = build_firmware(Path(tmp) / "fw"), build_harness(Path(tmp) / "hil")
        for period_ms in PERIODS_MS:
            period = period_ms / 1000.0
            handle = serve_firmware_in_thread(FirmwareConfig("bench", elf=elf, harness=harness, seed=config.seed))
            try:
                res = lqr_balance(handle.path, log=Path(tmp) / f"run-{period_ms}.mcap", truth=truth, active=active,
                                  period=period, duration=duration, track_half_length=preset.track_half_length,
                                  timeout=5.0)
            finally:
                handle.stop()
                stats = handle.join(timeout=30)
            rec = handle.record
            t0 = rec.starts[0] if rec.starts else 0.0
            t_end = t0 + res.episodes[0].seconds
            frames = [f for tl, f in rec.frames if t0 < tl <= t_end + 0.01]
            t_us = np.array([f.t_us for f in frames], dtype=float)
            seq = np.array([f.seq for f in frames], dtype=float)
            dev = []
            if len(t_us) > 2:  # per frame step, the period's part: t_us step / seq step - period
                steps = np.diff(t_us) / np.maximum(np.diff(seq), 1)
                dev = steps - period_ms * 1000.0
            lat_emul = [(a - b) * 1e3 for a, b in rec.commands if t0 < a <= t_end and math.isfinite(b)]
            em, ep = _quantiles(lat_emul)
            wm, wp = res.latency_quantiles()
            ep_ = res.episodes[0]
            figures.append(FirmwareFigure(
                period_ms, ep_.seconds, res.counts.frames, len(frames),
                int(seq[-1] - seq[0] + 1) if len(seq) else 0,
                float(np.std(dev)) if len(dev) else math.nan, float(np.max(np.abs(dev))) if len(dev) else math.nan,
                em, ep, wm * 1e3, wp * 1e3, stats.ratio if stats is not None else math.nan, ep_.reason))
    result = BenchFirmwareResult(tuple(figures))
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, result.to_json())
    return result


__all__ = ["BenchFirmwareConfig", "BenchFirmwareResult", "FirmwareFigure", "run_bench_deploy_firmware"]
