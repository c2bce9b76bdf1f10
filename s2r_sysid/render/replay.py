"""``s2r-sysid render``: videos of a log, of a model against it, and of a policy.

* **Replay.** A log's measured ``x`` and ``theta`` (interpolated linearly between frames
  to the video's frame times) drive the cart and pole of the MJCF: ``models/cartpole.xml``
  with the log's track length, or the identified model with ``--params``.
* **Overlay.** ``overlay=True`` adds the model's open-loop prediction under the logged
  commands as a translucent second cart and pole: ``identify.score.window_errors``, the
  prediction ``compare`` scores, over back-to-back windows of about ``anchor_s`` s, each
  started from the state estimated from its first frames. So every ``anchor_s`` s the
  ghost is put back on the measurement, and in between the viewer sees the two drift
  apart. The model is the identified one with ``--params``, else the nominal MJCF.
* **Policy.** ``policy=DIR/policy.zip`` (or ``lqr:identified.json``, as ``evaluate`` and
  ``deploy`` take it) with ``rig=PRESET`` runs the policy on the virtual rig
  (``deploy.evaluate.evaluate_on_rig``, as ``evaluate`` does), logs it and replays episode
  ``episode`` of that log: the same episodes as ``evaluate --seed SEED``, the earlier ones
  run but not shown.

Each frame carries a caption: time, episode, command and, with the overlay, the model's
current error. The video is written to a temporary file beside ``out`` and renamed at
the end, so an interrupted render leaves nothing behind. ``OUT.config.json`` (``video.mp4.config.json``) records the
resolved configuration.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from s2r_sysid.errors import S2RError, check_range

VIDEO_SUFFIXES = (".mp4", ".gif")
MAX_DURATION_S = 600.0


@dataclass(frozen=True)
class RenderConfig:
    """Resolved options of ``s2r-sysid render`` (times in s, size in px)."""

    out: str
    log: str | None = None
    episode: int = 0
    policy: str | None = None
    rig: str | None = None
    params: str | None = None
    overlay: bool = False
    fps: float = 50.0
    size: tuple[int, int] = (640, 480)
    start: float = 0.0
    #: ``None``: to the end of the episode (a policy: 10 s on the rig)
    duration: float | None = None
    #: the overlay is put back on the measurement every ``anchor`` s
    anchor: float = 2.0
    seed: int = 0
    #: 4x multisampling (smoother edges; software rendering takes about 2x longer)
    antialias: bool = False

    def __post_init__(self):  # documented ranges, checked before any work
        from s2r_sysid.sim.view import check_size

        if (self.log is None) == (self.policy is None):
            raise S2RError("render: give either a log (LOG.mcap) or --policy DIR/policy.zip")
        check_range("--seed", self.seed, low=0, high=2**32 - 1, integer=True)
        if self.policy is not None and self.rig is None:
            raise S2RError("render --policy: give the virtual rig to run it on (--rig PRESET)")
        if self.log is not None and self.rig is not None:
            raise S2RError("render: --rig runs a --policy; a log is replayed as recorded")
        suffix = Path(self.out).suffix.lower()
        if suffix not in VIDEO_SUFFIXES:
            raise S2RError(f"--out {self.out}: unknown video type {suffix or '(none)'!r}; use .mp4 or .gif")
        w, h = check_size(*self.size)
        if suffix == ".mp4" and (w % 2 or h % 2):
            raise S2RError(f"--size {w}x{h}: an mp4 (H.264, yuv420p) needs an even width and height")
        if int(self.episode) != self.episode or self.episode < 0:
            raise S2RError(f"--episode {self.episode!r}: expected an episode index 0, 1, ...")
        check_range("--fps", self.fps, low=1.0, high=240.0, unit="frames/s")
        check_range("--start", self.start, low=0.0, high=MAX_DURATION_S, unit="s")
        if self.duration is not None:
            check_range("--duration", self.duration, low=0.0, high=MAX_DURATION_S, low_open=True, unit="s")
        check_range("--anchor", self.anchor, low=0.2, high=10.0, unit="s")


class Clip(NamedTuple):
    """What a video shows, one row per frame (times s since the episode start)."""

    t: np.ndarray  # (F,) frame times
    x: np.ndarray  # (F,) measured cart position, m (interpolated)
    theta: np.ndarray  # (F,) measured pole angle, rad (unwrapped, interpolated)
    u: np.ndarray  # (F,) command in force at t (NaN before the first)
    x_model: np.ndarray | None  # (F,) the model's prediction, m; NaN where it has none
    theta_model: np.ndarray | None  # (F,) rad
    title: str  # the caption's first line


class RenderResult(NamedTuple):
    path: Path
    frames: int
    seconds: float  # wall time of rendering and encoding
    backend: str  # MUJOCO_GL used


def _interp(t: np.ndarray, tm: np.ndarray, y: np.ndarray) -> np.ndarray:
    ok = np.isfinite(y) & np.isfinite(tm)
    if ok.sum() < 2:
        return np.full(t.shape, np.nan)
    return np.interp(t, tm[ok], y[ok])


def frame_times(episode, *, fps: float, start: float, duration: float | None, where: str) -> np.ndarray:
    """Video frame times within the episode: from ``start`` s after its first
    measurement, for ``duration`` s or to its end."""
    tm = np.asarray(episode.t_meas, float)
    if tm.size < 2:
        raise S2RError(f"{where}: the episode has {tm.size} measurement frame(s); nothing to show")
    t0 = float(tm[0]) + start
    t1 = float(tm[-1]) if duration is None else min(float(tm[-1]), t0 + duration)
    if t1 - t0 < 1.0 / fps:
        raise S2RError(f"{where}: --start {start:g} s is at or beyond the episode's end "
                       f"({float(tm[-1] - tm[0]):.3g} s long)")
    return t0 + np.arange(int(math.floor((t1 - t0) * fps + 1e-9)) + 1) / fps


def model_prediction(episode, model, *, anchor_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, x, theta)`` of ``model``'s open-loop prediction (``ModelSpec``) over back-to-back
    windows of about ``anchor_s`` s; ``t`` has shape (N, M+1), one row per window."""
    from s2r_sysid.identify.score import window_errors
    from s2r_sysid.identify.windows import frame_statistics, make_windows

    period = frame_statistics([episode])[0]
    n = int(np.asarray(episode.t_meas).size)
    windows_wanted = max(1, int(round((n - 1) * period / anchor_s)))
    m = max(3, (n - 1) // windows_wanted)
    ws = make_windows([episode], n_intervals=m)
    if ws.n == 0:
        raise S2RError(f"{episode.source}: episode {episode.index} is too short for a model prediction "
                       f"({n} frames)")
    err = window_errors(ws, dict(model.values), model.active, gravity=model.gravity)
    pred = ws.y + err.error
    return ws.t, pred[..., 0], pred[..., 1]


def episode_clip(episode, *, fps: float, start: float = 0.0, duration: float | None = None, model=None,
                 anchor_s: float = 2.0, title: str = "") -> Clip:
    """The ``Clip`` of ``episode``; with ``model`` (a ``ModelSpec``), its prediction too."""
    where = f"{episode.source}: episode {episode.index}"
    t = frame_times(episode, fps=fps, start=start, duration=duration, where=where)
    tm = np.asarray(episode.t_meas, float)
    x = _interp(t, tm, np.asarray(episode.x, float))
    theta = _interp(t, tm, episode.theta_unwrapped)
    tc, uc = np.asarray(episode.t_cmd, float), np.asarray(episode.u, float)
    k = np.searchsorted(tc, t, side="right") - 1
    u = np.where(k >= 0, uc[np.clip(k, 0, max(uc.size - 1, 0))] if uc.size else np.nan, np.nan)
    xm = thm = None
    if model is not None:
        wt, wx, wth = model_prediction(episode, model, anchor_s=anchor_s)
        xm, thm = np.full(t.shape, np.nan), np.full(t.shape, np.nan)
        for i in range(wt.shape[0]):  # a later window takes over at the shared node: re-anchored
            sel = (t >= wt[i, 0]) & (t <= wt[i, -1])
            xm[sel] = _interp(t[sel], wt[i], wx[i])
            thm[sel] = _interp(t[sel], wt[i], wth[i])
    return Clip(t, x, theta, u, xm, thm, title or where)


def _wrap(a: float) -> float:
    """An angle in (-pi, pi]."""
    return a - 2 * math.pi * math.ceil((a - math.pi) / (2 * math.pi))


def _caption(clip: Clip, k: int, *, t_first: float, model_name: str | None, anchor_s: float) -> list[str]:
    u = clip.u[k]
    lines = [clip.title,
             f"t {clip.t[k] - t_first:6.2f} s   u {'  n/a' if not math.isfinite(u) else f'{u:+.2f}'}   "
             f"x {clip.x[k] * 100:+6.1f} cm   theta {math.degrees(_wrap(clip.theta[k])):+7.1f} deg"]
    if clip.x_model is not None:
        ex, eth = clip.x_model[k] - clip.x[k], clip.theta_model[k] - clip.theta[k]
        if math.isfinite(ex) and math.isfinite(eth):
            eth = _wrap(eth)
            err = f"x {ex * 100:+6.1f} cm   theta {math.degrees(eth):+7.1f} deg"
        else:
            err = "n/a here"
        lines.append(f"ghost: {model_name}, open loop, re-anchored every {anchor_s:g} s; error {err}")
    return lines


def write_clip(clip: Clip, model, out, *, fps: float, size: tuple[int, int], model_name: str | None = None,
               anchor_s: float = 2.0, antialias: bool = False, stream=None) -> RenderResult:
    """Render ``clip`` with the MJCF ``model`` (an ``MjSpec``) into the video ``out``."""
    from s2r_sysid.render.video import VideoWriter
    from s2r_sysid.sim.view import CartPoleView, render_model

    w, h = size
    t_start = time.perf_counter()
    m = render_model(model, width=w, height=h, antialias=antialias)
    import mujoco

    data = mujoco.MjData(m)
    with CartPoleView(m, width=w, height=h) as view, VideoWriter(out, fps=fps, size=(w, h)) as video:
        for k in range(clip.t.size):
            view.place(data, float(clip.x[k]), float(clip.theta[k]))
            ghost = None
            if clip.x_model is not None:
                ghost = (float(clip.x_model[k]), float(clip.theta_model[k]))
            video.write(view.picture(data, ghost=ghost, caption=_caption(
                clip, k, t_first=float(clip.t[0]), model_name=model_name, anchor_s=anchor_s)))
            if stream is not None and k and k % 250 == 0:
                print(f"render: {k}/{clip.t.size} frames", file=stream, flush=True)
        backend = view.backend
    return RenderResult(Path(out), int(clip.t.size), time.perf_counter() - t_start, backend)


def _policy_inputs(policy: str) -> tuple[Path, ...]:
    """The files a ``--policy`` reads: ``policy.zip`` and its sidecar, or ``lqr:``'s fit."""
    from s2r_sysid.deploy.runner import LQR_PREFIX, sidecar_path

    if str(policy).startswith(LQR_PREFIX):
        return (Path(str(policy)[len(LQR_PREFIX):]),)
    return (Path(policy), sidecar_path(Path(policy)))


def _policy_episode(config: RenderConfig, tmp: Path):
    """Episode ``config.episode`` of the policy on the rig: the same episodes as ``evaluate
    --rig RIG --seed SEED --duration D`` (the earlier ones are run too, not rendered)."""
    from s2r_sysid.deploy.evaluate import evaluate_on_rig
    from s2r_sysid.deploy.runner import LQR_PREFIX, load_policy
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.presets import get_preset

    lqr = str(config.policy).startswith(LQR_PREFIX)
    # an lqr: policy is designed for the rig's frame period, as evaluate and deploy do
    runner = load_policy(config.policy, control_period=get_preset(config.rig).clock.period if lqr else None)
    duration = config.start + (config.duration if config.duration is not None else 10.0)
    k = int(config.episode)
    ev = evaluate_on_rig(runner, config.rig, episodes=k + 1, duration=duration, seed=config.seed,
                         out_log=tmp / "rollout.mcap")
    end = ev.ends[k]
    episode = read_log(tmp / "rollout.mcap").episodes[k]
    name = config.policy if lqr else (Path(config.policy).parent.name or config.policy)
    title = (f"policy {name} on rig {config.rig}, episode {k}: "
             f"{end.reason} after {end.seconds:.1f} s")
    return episode, title


def _log_episode(config: RenderConfig):
    from s2r_sysid.logio.reader import read_log

    log = read_log(config.log)
    for w in log.warnings:
        print(f"s2r-sysid: warning: {log.path}: {w}", file=sys.stderr)
    if not log.episodes:
        raise S2RError(f"{config.log}: the log holds no episode with measurements")
    if config.episode >= len(log.episodes):
        raise S2RError(f"--episode {config.episode}: {config.log} has {len(log.episodes)} episode(s), "
                       f"0..{len(log.episodes) - 1}")
    episode = log.episodes[config.episode]
    if config.overlay and not np.isfinite(np.asarray(episode.u, float)).any():
        raise S2RError(f"--overlay: {config.log} episode {config.episode} holds no commands (/cartpole/command): "
                       "the model's prediction needs the commands the rig was driven with; render without --overlay")
    return episode, f"{Path(config.log).name}, episode {config.episode}"


def _scene_spec(config: RenderConfig, episode, fit):
    """The MJCF the replay moves: the identified model, the rig preset's truth, or the
    shipped one with the log's track length."""
    from s2r_sysid.sim.mujoco_model import build_spec

    if fit is not None:
        from s2r_sysid.identify.model import identified_model

        return build_spec(identified_model(fit).parameter_set(), track_half_length=fit.track_half_length)
    if config.rig is not None:
        from s2r_sysid.rig.presets import get_preset

        p = get_preset(config.rig)
        return build_spec(p.params(), track_half_length=p.track_half_length)
    track = episode.rig.get("track_half_length_m")
    try:
        track = float(track) if track is not None else None
    except ValueError:
        track = None
    return build_spec(None, track_half_length=track)


def run_render(config: RenderConfig, *, stdout=None, progress=sys.stderr) -> RenderResult:
    """Check the inputs and the output, build the clip, render it, write the config."""
    from s2r_sysid.jsonio import write_config
    from s2r_sysid.outputs import check_output_file, existing_files, sidecar
    from s2r_sysid.sim.gl_backend import choose_backend

    stdout = stdout if stdout is not None else sys.stdout
    policy_files = _policy_inputs(config.policy) if config.policy is not None else ()
    inputs = tuple(p for p in (config.log, config.params) if p) + policy_files
    checked = [(config.log, "log"), (config.params, "fit result")]
    if policy_files:  # policy.zip (its sidecar is load_policy's to name), or lqr:'s fit result
        checked.append((policy_files[0], "policy" if len(policy_files) > 1 else "fit result"))
    for p, what in checked:
        if p is not None:
            existing_files([p], what=what)
    check_output_file(config.out, option="--out", inputs=inputs, keep_existing=True)
    check_output_file(sidecar(config.out), option="--out", inputs=inputs)
    if config.rig is not None:
        from s2r_sysid.rig.presets import get_preset

        get_preset(config.rig)
    choose_backend()  # a missing GL library is said now, not after the rollout
    fit = None
    if config.params is not None:
        from s2r_sysid.identify.result import read_fit

        fit = read_fit(config.params)
    model = model_name = None
    if config.overlay:
        from s2r_sysid.identify.model import identified_model, nominal_model

        model = identified_model(fit) if fit is not None else nominal_model()
        model_name = "identified" if fit is not None else "nominal"
    with tempfile.TemporaryDirectory(prefix="s2r-render-") as tmp:
        if config.policy is not None:
            episode, title = _policy_episode(config, Path(tmp))
        else:
            episode, title = _log_episode(config)
        clip = episode_clip(episode, fps=config.fps, start=config.start, duration=config.duration, model=model,
                            anchor_s=config.anchor, title=title)
        result = write_clip(clip, _scene_spec(config, episode, fit), config.out, fps=config.fps, size=config.size,
                            model_name=model_name, anchor_s=config.anchor, antialias=config.antialias,
                            stream=progress)
    write_config(sidecar(config.out), config, command="render")
    stdout.write(f"wrote {result.path}: {result.frames} frames ({result.frames / config.fps:.1f} s of video) in "
                 f"{result.seconds:.1f} s with MUJOCO_GL={result.backend}\n")
    return result


__all__ = ["Clip", "RenderConfig", "RenderResult", "episode_clip", "frame_times", "model_prediction",
           "run_render", "write_clip"]
