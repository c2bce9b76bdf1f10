"""``s2r-sysid bench render``: frames/s of ``s2r-sysid render`` and its ratio to real time.

A 10 s, 50 fps clip of a virtual-rig log (``bench`` preset) is rendered through the
shipped path (``replay.episode_clip`` and ``replay.write_clip``, mp4 through
imageio-ffmpeg) at 320x240 and 640x480, without and with the overlay (the nominal
model's prediction). Each figure: frames/s, wall seconds, and the ratio of video time to
wall time (above 1: faster than real time). Goal (issue 12): the 640x480 clip with the
overlay in under 10 s of wall time on 2 cores, a ratio above 1.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

CLIP_S = 10.0
FPS = 50.0
SIZES = ((320, 240), (640, 480))


@dataclass(frozen=True)
class BenchRenderConfig:
    json: Path | None = None
    quick: bool = False  # a 1 s clip at 320x240 only (a check that the bench runs, not a figure)
    seed: int = 0


class RenderFigure(NamedTuple):
    size: tuple[int, int]
    overlay: bool
    frames: int
    wall_s: float  # rendering and encoding (write_clip)
    prepare_s: float  # the clip: interpolation and, with the overlay, the model's prediction

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s

    @property
    def realtime(self) -> float:
        """Video seconds per wall second, preparation included."""
        return (self.frames / FPS) / (self.wall_s + self.prepare_s)


@dataclass(frozen=True)
class BenchRenderResult:
    backend: str
    clip_s: float
    figures: tuple[RenderFigure, ...]

    def goal(self) -> RenderFigure | None:
        return next((f for f in self.figures if f.size == (640, 480) and f.overlay), None)

    def table(self) -> str:
        lines = [f"bench render: a {self.clip_s:g} s clip at {FPS:g} fps, mp4, MUJOCO_GL={self.backend}",
                 f"{'size':>9} {'overlay':>7} {'frames':>6} {'frames/s':>9} {'prepare s':>9} {'wall s':>7} "
                 f"{'x real time':>11}"]
        for f in self.figures:
            lines.append(f"{f.size[0]:>4}x{f.size[1]:<4} {('yes' if f.overlay else 'no'):>7} {f.frames:>6} "
                         f"{f.fps:>9.1f} {f.prepare_s:>9.2f} {f.wall_s:>7.2f} {f.realtime:>11.2f}")
        g = self.goal()
        if g is not None:
            total = g.wall_s + g.prepare_s
            lines.append(f"goal: 640x480 with the overlay, {self.clip_s:g} s of video in {total:.1f} s of wall time "
                         f"({'met' if total < self.clip_s else 'not met'}: under {self.clip_s:g} s)")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"backend": self.backend, "clip_s": self.clip_s, "fps": FPS,
                "figures": [{"width": f.size[0], "height": f.size[1], "overlay": f.overlay, "frames": f.frames,
                             "frames_per_s": f.fps, "prepare_s": f.prepare_s, "wall_s": f.wall_s,
                             "realtime_ratio": f.realtime} for f in self.figures]}


def run_bench_render(config: BenchRenderConfig) -> BenchRenderResult:
    from s2r_sysid.identify.model import nominal_model
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.outputs import check_output_file
    from s2r_sysid.sim.gl_backend import choose_backend
    from s2r_sysid.render.replay import episode_clip, write_clip
    from s2r_sysid.rig.presets import get_preset
    from s2r_sysid.rig.run import RigConfig, run_rig
    from s2r_sysid.sim.mujoco_model import build_spec

    if config.json is not None:
        check_output_file(config.json, option="--json")
    choose_backend()
    clip_s = 1.0 if config.quick else CLIP_S
    sizes = SIZES[:1] if config.quick else SIZES
    preset = get_preset("bench")
    model = nominal_model()
    figures, backend = [], ""
    with tempfile.TemporaryDirectory(prefix="s2r-bench-render-") as tmp:
        log = run_rig(RigConfig(out=Path(tmp) / "rig.mcap", preset="bench", experiment="mixed",
                                duration=clip_s + 2.0, seed=config.seed))
        episode = read_log(log).episodes[0]
        for size in sizes:
            for overlay in (False, True):
                t0 = time.perf_counter()
                clip = episode_clip(episode, fps=FPS, duration=clip_s, model=model if overlay else None)
                prepare = time.perf_counter() - t0
                spec = build_spec(preset.params(), track_half_length=preset.track_half_length)
                res = write_clip(clip, spec, Path(tmp) / f"{size[0]}x{size[1]}-{int(overlay)}.mp4", fps=FPS,
                                 size=size, model_name="nominal")
                backend = res.backend
                figures.append(RenderFigure(size, overlay, res.frames, res.seconds, prepare))
    result = BenchRenderResult(backend, clip_s, tuple(figures))
    if config.json is not None:
        from s2r_sysid.jsonio import write_json

        write_json(config.json, result.to_json())
    return result


__all__ = ["BenchRenderConfig", "BenchRenderResult", "RenderFigure", "run_bench_render"]

