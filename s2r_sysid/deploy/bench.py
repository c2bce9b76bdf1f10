"""``s2r-sysid bench deploy``: frames/s and loop latency of the host runtime through a pty.

The virtual device (``rig serve``, preset ``bench``) streams 5 ms frames at real speed
through a pseudo-terminal; ``run_episodes`` drives it with the LQR + Kalman reference
controller on the preset's truth, with pyserial reading and writing as on a Pi. Reported:
frames/s received, as a ratio to the 200 frames/s the device was asked for; the loop
latency (frame line received -> command written), median and 99th percentile; and the
counts of a second run with 5% line noise and 5% dropped frames.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

PERIOD_S = 0.005


@dataclass(frozen=True)
class BenchDeployConfig:
    json: Path | None = None
    quick: bool = False  # 2 s runs instead of 10 s
    seed: int = 0


class DeployFigure(NamedTuple):
    noise: float
    drop: float
    seconds: float  # episode length, s of device time
    frames: int
    skipped: int
    dropped: int
    bad_lines: int
    commands: int
    latency_median_s: float
    latency_p99_s: float

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


@dataclass(frozen=True)
class BenchDeployResult:
    figures: tuple[DeployFigure, ...]

    def table(self) -> str:
        lines = [f"bench deploy: rig serve (bench preset) -> pty -> deploy, {PERIOD_S * 1e3:g} ms frames asked for "
                 f"({1 / PERIOD_S:g}/s), LQR on the truth",
                 f"{'noise':>5} {'drop':>5} {'frames':>6} {'frames/s':>8} {'x asked':>7} {'skipped':>7} "
                 f"{'dropped':>7} {'bad':>5} {'latency median ms':>17} {'p99 ms':>6}"]
        for f in self.figures:
            lines.append(f"{f.noise:>5.2f} {f.drop:>5.2f} {f.frames:>6} {f.frames_per_s:>8.1f} "
                         f"{f.frames_per_s * PERIOD_S:>7.2f} {f.skipped:>7} {f.dropped:>7} {f.bad_lines:>5} "
                         f"{f.latency_median_s * 1e3:>17.3f} {f.latency_p99_s * 1e3:>6.3f}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"period_s": PERIOD_S, "figures": [{**f._asdict(), "frames_per_s": f.frames_per_s}
                                                  for f in self.figures]}


def lqr_balance(port: str, *, log, truth, active, period: float, duration: float, track_half_length: float,
                timeout: float | None = None):
    """One balance episode of the LQR + Kalman reference on the rig's ``truth`` over the
    serial device ``port``, logged to ``log``: the ``RuntimeResult``."""
    from s2r_sysid.control import ReferenceController
    from s2r_sysid.deploy.runtime import RuntimeConfig, run_episodes

    ctrl = ReferenceController(params=dict(truth), effects=active, control_period=period)

    def factory():
        ctrl.reset()
        return ctrl.act

    extra = {} if timeout is None else {"timeout": timeout}
    return run_episodes(RuntimeConfig(port=port, log=str(log), duration=duration, reset_s=0.0, policy="lqr", **extra),
                        factory, control_period=period, kind="balance",
                        rig={"track_half_length_m": track_half_length}, balance=True, stream=None)


def run_bench_deploy(config: BenchDeployConfig) -> BenchDeployResult:
    from s2r_sysid.outputs import check_output_file
    from s2r_sysid.rig.presets import get_preset, resolve_truth
    from s2r_sysid.rig.serve import ServeConfig, serve_in_thread

    if config.json is not None:
        check_output_file(config.json, option="--json")
    preset = get_preset("bench")
    truth, active = resolve_truth(preset)
    duration = 2.0 if config.quick else 10.0
    figures = []
    with tempfile.TemporaryDirectory(prefix="s2r-bench-deploy-") as tmp:
        for noise, drop in ((0.0, 0.0), (0.05, 0.05)):
            handle = serve_in_thread(ServeConfig(preset="bench", seed=config.seed, noise=noise, drop=drop))
            try:
                res = lqr_balance(handle.path, log=Path(tmp) / f"run-{noise}.mcap", truth=truth, active=active,
                                  period=PERIOD_S, duration=duration, track_half_length=preset.track_half_length)
            finally:
                handle.stop()
                handle.join(timeout=10)
            ep = res.episodes[0]
            c = res.counts
            med, p99 = res.latency_quantiles()
            figures.append(DeployFigure(noise, drop, ep.seconds, c.frames, c.skipped, c.dropped, c.bad_lines,
                                        c.commands, med, p99))
    result = BenchDeployResult(tuple(figures))
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, result.to_json())
    return result


__all__ = ["BenchDeployConfig", "BenchDeployResult", "DeployFigure", "lqr_balance", "run_bench_deploy"]
