"""``s2r-sysid loop``: one command from a rig to a policy that holds it, or a reason why none can.

Each iteration ``k`` (files under ``DIR/iter<k>/``):

1. ``record``: on the first iteration the identification experiments (``record``'s swing,
   step and chirp, ``record-<experiment>.mcap``); later iterations reuse them and add the
   previous iteration's closed-loop deployment log (the data where the policy failed).
2. ``diagnose`` (optional: ``full``, ``quick`` with a few candidates, or ``off``) on every
   log so far, k-fold by episode: the effects needed and the held-out shrink
   (``diagnosis.json``); then ``fit`` with the selected effects (``fit/identified.json``;
   every catalogue effect when the diagnosis is off).
3. ``feasibility``: the reference LQR + Kalman (``control.ReferenceController``)
   designed on the fit and run in simulation at the identified frame period, latency and
   measurement noise. If it cannot balance (survival below ``FEASIBLE_SURVIVAL``) the loop
   stops and says what the rig would need: the longest frame period the reference holds
   at this latency, and the longest latency it holds at this frame period.
4. ``train --randomize`` around the fit (``--seeds N`` seeds, ``train-seed<s>/``; the best
   by its training evaluation is deployed; with ``--ray ADDRESS|local`` the seeds run as Ray
   Tune trials, ``processes.run_ray``), then ``deploy`` for ``--episodes`` episodes
   (``deploy.mcap``).
5. The decision: ``target_reached`` when the rig survival is >= ``--target``, else go on
   (``continue``), or stop: ``infeasible``, ``iterations`` (none left), ``budget``.

When the loop ends, the last deployment is rendered with its iteration's fit overlaid
(``render --overlay``'s ``run_render``) into ``iter<k>/deploy/overlay.mp4``, shown in
``DIR/report.html``; a machine that cannot render gets a note in ``loop.json``, not a failure.

``DIR/loop.json`` (``s2r-loop/1``, see docs/loop.md) is rewritten after every step, so an
interrupted loop resumes (``--resume``) from the first step it had not finished; a step's
folder from an interrupted attempt is kept, renamed ``<step>.interrupted-<n>``. Ctrl-C
during a recording or a deployment stops the motor by deploy's rules (``U 0``, ``STOP``).
``--rig PRESET`` serves the virtual rig on a pty (``rig.serve.serve_in_thread``) and drives
it through the same serial path as a real device.
"""

from __future__ import annotations

import contextlib
import math
import os
import stat
import sys
import time
from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path

import numpy as np

from s2r_sysid.errors import S2RError, check_range

FORMAT = "s2r-loop/1"
RECORD_EXPERIMENTS = ("swing", "step", "chirp")
#: An experiment cut short by a safety stop is recorded again for the seconds left, in at
#: most this many logs, while at least ``RECORD_MIN_S`` s are left.
RECORD_MAX_LOGS = 10
RECORD_MIN_S = 1.0
DIAGNOSE_MODES = ("full", "quick", "off")
#: The candidates of ``--diagnose quick``: the effects that most often decide balancing.
QUICK_CANDIDATES = ("latency", "motor_lag", "cart_viscous", "pivot_damping")
#: The reference balances a rig when it survives this fraction of its simulated episodes.
FEASIBLE_SURVIVAL = 0.9
#: The measurement noise std ``(x m, theta rad)`` of a quiet sensor: what an infeasible rig is
#: searched with (the frame period and latency it would need), the frontier study's low point.
QUIET_NOISE = (1e-3, 2e-3)
#: The steps of one iteration, in order.
STEPS = ("record", "diagnose", "fit", "feasibility", "train", "deploy", "decision")
DECISIONS = ("continue", "target_reached", "infeasible", "iterations", "budget", "line_lost")


@dataclass(frozen=True)
class LoopConfig:
    """Resolved options of ``s2r-sysid loop`` (times in s unless named otherwise)."""

    out: str
    _: KW_ONLY
    port: str | None = None
    rig: str | None = None
    target: float = 0.95
    iterations: int = 4
    episodes: int = 10
    budget_min: float | None = None
    seeds: int = 1
    resume: bool = False
    diagnose: str = "full"
    timesteps: int = 100_000
    record_s: float = 30.0
    episode_s: float = 30.0
    reset_s: float = 3.0
    #: the feasibility check: simulated episodes of the reference and their length
    reference_episodes: int = 10
    reference_s: float = 10.0
    seed: int = 0
    baud: int = 115200
    timeout: float = 1.0
    ack_timeout: float = 0.25
    track_half_length: float | None = None
    #: the frame period the recordings ask the device for, s (default: a served preset's own, else 0.02)
    period: float | None = None
    #: ``--force``: go on when a log fails a data check (``logio.checks``), with a warning
    force: bool = False
    #: ``--set`` on a served rig: truth parameters of the preset (``rig serve --set``)
    overrides: Mapping[str, float] = field(default_factory=dict)
    #: a served rig's simulated s per wall s (``rig serve --speed``; ``--rig`` only: a real
    #: device runs in real time). Every time of the loop is the device's: recordings,
    #: episodes and logs are the same length at any speed, only sooner
    speed: float = 1.0
    #: ``--ray ADDRESS|local``: the ``--seeds N`` trainings of step 4 as Ray Tune trials
    #: (``processes.run_ray``, as ``train --seeds N --ray``); ``None``: one after the other here
    ray: str | None = None
    #: ``--video`` / ``--no-video``: render the last deployment with its iteration's fit
    #: (``render --overlay``) into ``iter<k>/deploy/overlay.mp4`` when the loop ends
    video: bool = True
    #: at most this many seconds of that video: the end of the episode shown
    video_s: float = 10.0
    #: ``--clock auto|device``: what the times of the recordings' and deployments' logs follow
    #: (``deploy --clock``, ``RuntimeConfig.clock``)
    clock: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "overrides", dict(self.overrides))
        if (self.port is None) == (self.rig is None):
            raise S2RError("give either --port DEV (a device) or --rig PRESET (the virtual rig served on a pty)")
        if self.rig is not None:
            from s2r_sysid.rig.presets import PRESET_NAMES, get_preset, resolve_truth

            if self.rig not in PRESET_NAMES:
                raise S2RError(f"--rig {self.rig!r}: unknown preset; known: {', '.join(PRESET_NAMES)}")
            resolve_truth(get_preset(self.rig), overrides=self.overrides)  # unknown names, bounds: one line
        elif self.overrides:
            raise S2RError("--set changes the virtual rig; it needs --rig PRESET, not --port")
        if self.rig is not None:
            from s2r_sysid.rig.serve import ServeConfig

            ServeConfig(self.rig, speed=self.speed)  # its range and real-time checks: one line
        elif self.speed != 1.0:
            raise S2RError(f"--speed {self.speed!r} runs the virtual rig faster; it needs --rig PRESET, not --port "
                           "(a real device runs in real time)")
        t = self.target
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and 0 < t <= 1):
            raise S2RError(f"--target {t!r}: must be a survival fraction in (0, 1]")
        check_range("--iterations", self.iterations, low=1, high=1000, integer=True)
        check_range("--episodes", self.episodes, low=1, high=100_000, integer=True)
        check_range("--seeds", self.seeds, low=1, high=64, integer=True)
        if self.budget_min is not None:
            check_range("--budget", self.budget_min, low=0.0, high=100_000.0, low_open=True, unit="min")
        if self.diagnose not in DIAGNOSE_MODES:
            raise S2RError(f"--diagnose {self.diagnose!r}: expected one of {', '.join(DIAGNOSE_MODES)}")
        check_range("--timesteps", self.timesteps, low=1, high=100_000_000, integer=True)
        check_range("--record-s", self.record_s, low=0.0, high=3600.0, low_open=True, unit="s")
        check_range("--episode-s", self.episode_s, low=0.0, high=3600.0, low_open=True, unit="s")
        check_range("--reset", self.reset_s, low=0.0, high=600.0, unit="s")
        check_range("--reference-episodes", self.reference_episodes, low=1, high=10_000, integer=True)
        check_range("--reference-s", self.reference_s, low=0.0, high=600.0, low_open=True, unit="s")
        if self.period is not None:
            check_range("--period", self.period, low=0.005, high=1.0, unit="s")
        check_range("--seed", self.seed, low=0, high=2**31 - 1, integer=True)
        if self.ray is not None:
            if not isinstance(self.ray, str) or not self.ray.strip():
                raise S2RError(f"--ray {self.ray!r}: expected local, auto or HOST:PORT of a Ray cluster")
            if self.seeds < 2:
                raise S2RError(f"--ray {self.ray}: Ray runs the trainings of --seeds N; give --seeds 2 or more")
        check_range("--video-s", self.video_s, low=0.0, high=600.0, low_open=True, unit="s")
        from s2r_sysid.deploy.runtime import LOG_CLOCKS

        if self.clock not in LOG_CLOCKS:
            raise S2RError(f"--clock {self.clock!r}: expected one of {', '.join(LOG_CLOCKS)}")


def check_port(port: str) -> None:
    """A one-line error for a ``--port`` that is no device (pyserial URLs pass)."""
    if "://" in port:
        return
    try:
        st = os.stat(port)
    except OSError as exc:
        raise S2RError(f"--port {port}: no such device ({exc.strerror})") from None
    if not stat.S_ISCHR(st.st_mode):
        raise S2RError(f"--port {port}: is not a device (a serial port such as /dev/ttyACM0 or a pty of rig serve)")


# --- the state file ---------------------------------------------------------------------


def _identity(config: LoopConfig) -> dict:
    """What must match for ``--resume`` to continue a loop."""
    return {"port": config.port, "rig": config.rig}


def _new_state(config: LoopConfig) -> dict:
    from s2r_sysid.jsonio import to_jsonable

    return {"format": FORMAT, "config": to_jsonable(config), "identity": _identity(config), "status": "running",
            "decision": None, "verdict": None, "iterations": [], "wall_s": 0.0}


def _write_state(out: Path, state: dict) -> None:
    from s2r_sysid.jsonio import finite, write_json

    write_json(out / "loop.json", finite(state))


def _open_state(config: LoopConfig) -> tuple[Path, dict]:
    """The output folder, checked, and the loop's state (new, or read for ``--resume``)."""
    from s2r_sysid.jsonio import read_json
    from s2r_sysid.outputs import check_output_dir

    out = Path(config.out)
    state_path = out / "loop.json"
    if config.resume:
        if not state_path.is_file():
            raise S2RError(f"--resume: {state_path} does not exist; there is no loop to continue in --out {out}")
        state = read_json(state_path, what="loop state")
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            got = state.get("format") if isinstance(state, dict) else state
            raise S2RError(f"{state_path}: field 'format' is {got!r}; expected {FORMAT!r}")
        if state.get("identity") != _identity(config):
            raise S2RError(f"--resume: {state_path} is a loop on {state.get('identity')}, not on "
                           f"{_identity(config)}")
        return out, state
    if state_path.exists():
        raise S2RError(f"--out {out}: holds another loop ({state_path}); continue it with --resume or choose "
                       "another folder")
    check_output_dir(out, option="--out", files=("loop.json", "loop.config.json", "report.html"))
    if out.is_dir() and any(out.iterdir()):
        raise S2RError(f"--out {out}: is not empty; the loop writes into a new or empty folder")
    return out, _new_state(config)


# --- the steps --------------------------------------------------------------------------


def measured_track(config: LoopConfig) -> float | None:
    """The measured track half length: ``--track-half-length``, else a served preset's own."""
    if config.track_half_length is not None or config.rig is None:
        return config.track_half_length
    from s2r_sysid.rig.presets import get_preset

    return float(get_preset(config.rig).track_half_length)


def record_period(config: LoopConfig) -> float:
    """The frame period of the recordings: ``--period``, else a served preset's, else 0.02 s."""
    if config.period is not None:
        return float(config.period)
    if config.rig is not None:
        from s2r_sysid.rig.presets import get_preset

        return round(float(get_preset(config.rig).clock.period), 3)
    return 0.02


def _runtime(config: LoopConfig, port: str, log: Path, **kw):
    from s2r_sysid.deploy.runtime import RuntimeConfig

    return RuntimeConfig(port=port, log=str(log), baud=config.baud, timeout=config.timeout,
                         ack_timeout=config.ack_timeout, track_half_length=measured_track(config),
                         reset_s=config.reset_s, clock=config.clock, **{"seed": config.seed, **kw})


def _runtime_summary(result) -> dict:
    return {"log": str(result.log), "status": result.status,
            "episodes": [{"reason": e.reason, "seconds": round(e.seconds, 4), "frames": e.frames}
                         for e in result.episodes]}


def step_record(config: LoopConfig, device: Device, d: Path, *, stream) -> dict:
    """``record``'s experiments, ``record_s`` s of each: ``record-<experiment>.mcap``, and
    when a safety stop (the track's end) cuts an experiment short, again into
    ``record-<experiment>-<n>.mcap`` for the seconds left, up to ``RECORD_MAX_LOGS`` logs (a
    slow rig's excitation runs into the track within seconds: at 400 ms frames one swing
    is 5-8 frames, too few to fit)."""
    from s2r_sysid.deploy.runtime import run_record

    d.mkdir(parents=True, exist_ok=True)
    logs = []
    for k, exp in enumerate(RECORD_EXPERIMENTS):
        got = 0.0
        for n in range(RECORD_MAX_LOGS):
            if n and config.port is not None and config.reset_s > 0:
                time.sleep(config.reset_s)  # a real rig settles (a served one starts afresh)
            name = f"record-{exp}.mcap" if n == 0 else f"record-{exp}-{n + 1}.mcap"
            with device.session() as port:
                rc = _runtime(config, port, d / name, experiment=exp, episodes=1, duration=config.record_s - got,
                              period=record_period(config), zero="upright" if config.rig is not None else None,
                              seed=config.seed + k + len(RECORD_EXPERIMENTS) * n)
                res = run_record(rc, stream=stream)
            logs.append(_runtime_summary(res))
            got += sum(e.seconds for e in res.episodes)
            if res.status != "safety_stop" or config.record_s - got < RECORD_MIN_S:
                break
    return {"logs": logs}


def _all_logs(state: dict, upto: int) -> list[str]:
    """Every log recorded before the end of iteration ``upto`` (1-based), in order."""
    logs = []
    for it in state["iterations"][:upto]:
        logs += [r["log"] for r in it.get("record", {}).get("logs", [])]
        dep = it.get("deploy")
        if dep and dep.get("log") and it["index"] < upto:
            logs.append(dep["log"])
    return logs


def step_diagnose(config: LoopConfig, logs: list[str], d: Path, *, stream) -> dict:
    from s2r_sysid.diagnose.diagnose import diagnose_episodes, read_episodes_checked
    from s2r_sysid.jsonio import write_json

    if config.diagnose == "off":
        return {"mode": "off", "selected": None, "shrink": None,
                "note": "diagnose off: every catalogue effect is fitted and nothing is said of the shrink"}
    episodes = read_episodes_checked(logs, force=config.force)
    candidates = QUICK_CANDIDATES if config.diagnose == "quick" else None
    dg = diagnose_episodes(episodes, candidates=candidates, seed=config.seed, workers=1,
                           max_windows=80 if config.diagnose == "quick" else 160, progress=stream)
    from s2r_sysid.diagnose.diagnose import write_diagnosis_report

    doc = dg.to_json()
    d.mkdir(parents=True, exist_ok=True)
    write_json(d / "diagnosis.json", doc)
    _, html = write_diagnosis_report(dg, d / "report")
    return {"mode": config.diagnose, "json": str(d / "diagnosis.json"), "report": str(html),
            "selected": list(dg.selected),
            "heldout_error": doc["heldout_error"], "shrink": doc["heldout_error"]["shrink"],
            "candidates": list(candidates) if candidates else "all", "remaining": doc["remaining"],
            "pairs_needed": [p["text"] for p in doc["pairs_needed"]]}


def step_fit(config: LoopConfig, logs: list[str], effects, d: Path, *, stream) -> dict:
    import io

    from s2r_sysid.effects import default_catalogue
    from s2r_sysid.identify.fit import FitConfig, run_fit
    from s2r_sysid.identify.result import FitStatus

    eff = "all" if effects is None else (",".join(effects) if effects else "none")
    fc = FitConfig(logs=tuple(logs), effects=eff, out=str(d), seed=config.seed, force=config.force)
    res = run_fit(fc, progress=stream, stdout=io.StringIO())
    out = {"identified": str(d / "identified.json"), "effects": list(res.effects), "status": str(res.status.value),
           "params": {k: float(v) for k, v in res.parameter_set(default_catalogue()).to_dict().items()}}
    if res.status is FitStatus.FAILED:
        why = next((n[len("FAILED: "):] for n in res.notes if n.startswith("FAILED: ")), "the solver failed")
        raise S2RError(f"loop: the fit of {len(logs)} log(s) failed: {why} ({d / 'identified.json'})")
    return out


def measurement_noise(logs: list[str]) -> tuple[float, float]:
    """White measurement noise std ``(x m, theta rad)`` of the logs: for a smooth signal the
    second difference of the samples is the noise's, whose variance is 6 sigma^2 (median
    absolute deviation, robust to the motion's own curvature and to steps)."""
    from s2r_sysid.logio.reader import read_logs

    dx, dth = [], []
    for log in read_logs([Path(p) for p in logs]):
        for e in log.episodes:
            if e.x.size > 3:
                dx.append(np.diff(e.x, 2))
                dth.append(np.diff(e.theta, 2))
    if not dx:
        return 1e-3, 2e-3

    def sigma(parts):
        a = np.concatenate(parts)
        a = a[np.isfinite(a)]
        return float(1.4826 * np.median(np.abs(a - np.median(a))) / math.sqrt(6.0)) if a.size else 0.0

    return sigma(dx), sigma(dth)


def reference_survival(model: dict, *, period: float, latency: float, noise: tuple[float, float],
                        episodes: int, duration: float, seed: int) -> float:
    from s2r_sysid.deploy.evaluate import evaluate_in_env, model_env
    from s2r_sysid.control import ReferenceController

    params = dict(model["params"], latency=latency)
    effects = [e for e in model["effects"] if e != "latency"] + (["latency"] if latency > 0 else [])
    try:
        ref = ReferenceController(params=params, effects=effects, control_period=period, latency=latency,
                                  noise_x=max(noise[0], 1e-4), noise_theta=max(noise[1], 1e-4))
    except S2RError:
        return 0.0
    env = model_env(params=params, effects=effects, control_period=period,
                    track_half_length=model["track_half_length"], sensor_noise=noise)
    ev = evaluate_in_env(ref, env, episodes=episodes, duration=duration, seed=seed, harness="reference")
    return float(ev.survival)


def step_feasibility(config: LoopConfig, identified: str, logs: list[str]) -> dict:
    """The feasibility check of the fit ``identified`` at the logs' frame period and noise."""
    from s2r_sysid.randomize.train import TrainConfig, logs_control_period, resolve_model

    model = resolve_model(TrainConfig(out=Path(os.devnull), params=Path(identified)))
    period = logs_control_period(logs) or 0.02
    latency = float(model["params"].get("latency", 0.0)) if "latency" in model["effects"] else 0.0
    return feasibility(model, period=period, latency=latency, noise=measurement_noise(logs),
                       episodes=config.reference_episodes, duration=config.reference_s, seed=config.seed + 1000)


def feasibility(model: Mapping, *, period: float, latency: float, noise: tuple[float, float], episodes: int,
                duration: float, seed: int) -> dict:
    """Can the reference (LQR + Kalman designed on ``model``, a ``resolve_model`` dict) balance
    it at this frame period, latency and noise ``(x m, theta rad)`` in simulation? If not,
    the longest frame period it holds at this latency and the longest latency it holds at
    this frame period (searched on a coarse grid below the rig's)."""
    kw = dict(episodes=episodes, duration=duration, seed=seed)
    surv = reference_survival(model, period=period, latency=latency, noise=noise, **kw)
    out = {"frame_period_s": period, "latency_s": latency, "noise_x_m": noise[0], "noise_theta_rad": noise[1],
           "reference_survival": surv, "episodes": episodes, "episode_s": duration,
           "threshold": FEASIBLE_SURVIVAL, "feasible": surv >= FEASIBLE_SURVIVAL}
    if out["feasible"]:
        out["verdict"] = (f"feasible: the reference (LQR + Kalman on the fit) balances {surv:.0%} of "
                          f"{episodes} simulated episodes at {period * 1e3:g} ms frames, "
                          f"{latency * 1e3:.0f} ms latency")
        return out
    # the timing, with a quiet sensor: the noise estimate includes the motion at slow frames
    out_noise = tuple(noise)
    quiet = (min(noise[0], QUIET_NOISE[0]), min(noise[1], QUIET_NOISE[1]))
    quiet_surv = surv if quiet == tuple(noise) else reference_survival(model, period=period, latency=latency,
                                                                        noise=quiet, **kw)
    out.update(quiet_noise=list(quiet), reference_survival_quiet=quiet_surv)
    noise = quiet
    grid = quiet_surv < FEASIBLE_SURVIVAL  # a quiet sensor is not enough: the timing must change
    need_period = None
    shorter = sorted({round(period * f, 4) for f in (0.8, 0.6, 0.4, 0.25, 0.15, 0.1, 0.05)}, reverse=True)
    for p in shorter if grid else ():
        if p >= 0.005 and reference_survival(model, period=p, latency=latency, noise=noise, **kw) >= FEASIBLE_SURVIVAL:
            need_period = p
            break
    frames = latency / period  # the latency in frames, kept when the frames get shorter
    need_period_scaled = None
    if latency > 0 and grid:
        for p in shorter:
            if p >= 0.005 and reference_survival(model, period=p, latency=frames * p, noise=noise,
                                                  **kw) >= FEASIBLE_SURVIVAL:
                need_period_scaled = p
                break
    need_latency = None
    for frac in (0.75, 0.5, 0.25, 0.0) if grid else ():
        lat = latency * frac
        if lat < latency and reference_survival(model, period=period, latency=lat, noise=noise,
                                                 **kw) >= FEASIBLE_SURVIVAL:
            need_latency = lat
            break
    parts = []
    if quiet_surv >= FEASIBLE_SURVIVAL:
        parts.append(f"a quieter sensor: theta noise <= {quiet[1] * 1e3:g} mrad (estimated "
                     f"{out['noise_theta_rad'] * 1e3:.2g} mrad), at which the reference holds {quiet_surv:.0%} at "
                     "these frames and latency")
    found = any(v is not None for v in (need_period, need_period_scaled, need_latency))
    quietly = f" (with theta noise {quiet[1] * 1e3:.2g} mrad)" if found and quiet != tuple(out_noise) else ""
    if need_period is not None:
        parts.append(f"frames <= {need_period * 1e3:g} ms at this latency ({latency * 1e3:.0f} ms)")
    if need_period_scaled is not None:
        parts.append(f"frames <= {need_period_scaled * 1e3:g} ms with the latency at {frames:.2g} frame(s) "
                     f"({frames * need_period_scaled * 1e3:.0f} ms)")
    if need_latency is not None:
        parts.append(f"latency <= {need_latency * 1e3:.0f} ms at {period * 1e3:g} ms frames")
    if not parts:
        parts.append(f"a different rig: even with theta noise {noise[1] * 1e3:.2g} mrad, neither frames down to "
                     f"{max(0.05 * period, 0.005) * 1e3:g} ms (at this latency, or at {frames:.2g} frame(s) of "
                     "latency) nor less latency let the reference balance")
    out.update(need_frame_period_s=need_period, need_frame_period_same_frames_s=need_period_scaled,
               need_latency_s=need_latency,
               verdict=f"infeasible: the reference (LQR + Kalman on the fit) balances only {surv:.0%} at "
                       f"{period * 1e3:g} ms frames, {latency * 1e3:.0f} ms latency; the rig would need "
                       + ", or ".join(parts) + quietly)
    return out


def train_job(config: LoopConfig, identified: str, d: Path, *, seed: int) -> dict:
    """One training of step 4 as JSON values (``train_run``'s job; a Ray trial's too)."""
    return {"out": str(d / f"train-seed{seed}"), "params": str(identified), "timesteps": config.timesteps,
            "seed": seed}


def train_run(job: Mapping, *, stream=None) -> dict:
    """``train --randomize --params`` the fit for one seed of step 4 (``train_job``), and its
    figures (JSON values: it also runs as a Ray trial, ``train_run_json``)."""
    from s2r_sysid.jsonio import read_json
    from s2r_sysid.randomize.train import TrainConfig, run_train

    out, steps, seed = Path(job["out"]), int(job["timesteps"]), int(job["seed"])
    tc = TrainConfig(out=out, params=Path(job["params"]), randomize=True, timesteps=steps, seed=seed, progress=False,
                     checkpoint_every=max(steps, 1), eval_every=min(10_000, steps),
                     eval_episodes=5 if steps < 10_000 else 10)
    summary = run_train(tc, stream=stream)
    sel = read_json(out / "policy.json", what="policy").get("training", {}).get("selected") or {}
    return {"seed": seed, "policy": summary["policy"], "timesteps": summary["timesteps"],
            "seconds": summary["seconds"], "episodes": summary["episodes"],
            "mean_length_last_50": summary["mean_length_last_50"],
            "score_frames": sel.get("score_frames"), "curve": str(out / "curve.png")}


def train_run_json(job: Mapping) -> dict:
    """``train_run`` as a Ray job (``processes.run_ray``): quiet, JSON values in and out
    (Python's ``json`` carries a NaN ``mean_length_last_50`` through)."""
    return train_run(job, stream=None)


def step_train(config: LoopConfig, identified: str, d: Path, *, seed0: int, stream) -> dict:
    """The ``--seeds N`` trainings, one after the other here, or with ``--ray`` as Ray Tune
    trials of one CPU each (``processes.run_ray``; the paths absolute, for the workers); the
    one with the best training evaluation is deployed."""
    seeds = [seed0 + s for s in range(config.seeds)]
    if config.ray is None:
        runs = [train_run(train_job(config, identified, d, seed=s), stream=stream) for s in seeds]
    else:
        from s2r_sysid.processes import default_workers, run_ray

        d.mkdir(parents=True, exist_ok=True)
        jobs = [train_job(config, str(Path(identified).resolve()), d.resolve(), seed=s) for s in seeds]
        got: dict[int, dict] = {}

        def finished(run: dict) -> None:
            got[run["seed"]] = run
            if stream is not None:
                print(f"loop: training seed {run['seed']} (Ray {config.ray}): {run['timesteps']} steps in "
                      f"{run['seconds']:.0f} s", file=stream, flush=True)

        run_ray("s2r_sysid.loop.run:train_run_json", jobs, address=config.ray,
                workers=min(config.seeds, default_workers()), finished=finished, name="s2r-loop-train",
                describe=lambda job: f"training seed {job['seed']}")
        runs = [got[s] for s in seeds]
    best = max(runs, key=lambda r: (r["score_frames"] if r["score_frames"] is not None else -1.0,
                                    r["mean_length_last_50"] if math.isfinite(r["mean_length_last_50"]) else -1.0))
    out = {"runs": runs, "policy": best["policy"], "chosen_seed": best["seed"]}
    if config.ray is not None:
        out["ray"] = config.ray
    return out


def step_deploy(config: LoopConfig, device: Device, policy: str, d: Path, *, stream) -> dict:
    from s2r_sysid.deploy.runtime import run_deploy

    d.mkdir(parents=True, exist_ok=True)
    with device.session() as port:
        res = run_deploy(_runtime(config, port, d / "deploy.mcap", policy=policy, episodes=config.episodes,
                                  duration=config.episode_s), stream=stream)
    out = _runtime_summary(res)
    held = sum(1 for e in res.episodes if e.reason == "end_of_run")
    out["survival"] = held / config.episodes
    return out


#: The overlay video of the last deployment: its name beside ``deploy.mcap``, picture size, px, and rate.
VIDEO_NAME = "overlay.mp4"
VIDEO_SIZE = (640, 480)
VIDEO_FPS = 50.0


def _last_deployment(state: dict) -> dict | None:
    """The last iteration whose deployment wrote a log with episodes (and whose fit exists)."""
    for it in reversed(state["iterations"]):
        dep = it.get("deploy") or {}
        if dep.get("log") and dep.get("episodes") and (it.get("fit") or {}).get("identified"):
            return it
    return None


def video_of_last_deployment(config: LoopConfig, state: dict, *, stream) -> dict:
    """``render --overlay`` of the last deployment with its iteration's fit (the model the
    policy was trained on) into ``iter<k>/deploy/overlay.mp4``: the first episode that fell
    (else the first), its last ``video_s`` seconds. Never fails the loop: when the video
    cannot be made (no OSMesa or EGL, a render error) ``path`` is null and ``error`` says why."""
    if not config.video:
        return {"path": None, "note": "--no-video"}
    it = _last_deployment(state)
    if it is None:
        return {"path": None, "note": "no deployment to show"}
    dep = it["deploy"]
    log, fit = Path(dep["log"]), Path(it["fit"]["identified"])
    episode = next((k for k, e in enumerate(dep["episodes"]) if e["reason"] != "end_of_run"), 0)
    start = max(0.0, float(dep["episodes"][episode]["seconds"]) - config.video_s)
    path = log.with_name(VIDEO_NAME)
    doc = {"path": None, "log": str(log), "identified": str(fit), "iteration": it["index"], "episode": episode,
           "reason": dep["episodes"][episode]["reason"], "start_s": round(start, 3)}
    try:
        import io

        from s2r_sysid.outputs import sidecar
        from s2r_sysid.render.replay import RenderConfig, run_render

        for p in (path, sidecar(path)):  # an interrupted attempt's files, kept under another name
            _set_aside(p)
        rc = RenderConfig(out=str(path), log=str(log), episode=episode, params=str(fit), overlay=True,
                          fps=VIDEO_FPS, size=VIDEO_SIZE, start=start, duration=config.video_s, seed=config.seed)
        res = run_render(rc, stdout=io.StringIO(), progress=stream)
    except Exception as exc:  # noqa: BLE001 - the video is the report's; the loop's outcome stands
        why = str(exc) if isinstance(exc, S2RError) else f"{type(exc).__name__}: {exc}"
        doc["error"] = " ".join(why.split())[:500]
        if stream is not None:
            print(f"s2r-sysid: warning: loop: no overlay video of {log}: {doc['error']}", file=stream, flush=True)
        return doc
    doc.update(path=str(res.path), frames=res.frames, duration_s=round(res.frames / VIDEO_FPS, 3),
               seconds=round(res.seconds, 3), backend=res.backend,
               anchor_s=rc.anchor)
    if stream is not None:
        print(f"loop: wrote {res.path} ({doc['duration_s']:g} s of episode {episode}, the fit's prediction "
              f"overlaid)", file=stream, flush=True)
    return doc


# --- the loop ---------------------------------------------------------------------------


class Device:
    """The rig's port for one recording or deployment: ``--port`` as it is, or, with
    ``--rig``, a virtual rig served on a new pty for each session (the served device ends
    when the host hangs up). ``motor_u``: the served motor's command when the last session
    ended (``None`` for a real port: the host's safe stop is all there is to know)."""

    def __init__(self, config: LoopConfig, *, stream):
        self.config, self.stream = config, stream
        self.sessions = 0
        self.motor_u: float | None = None

    @contextlib.contextmanager
    def session(self):
        if self.config.rig is None:
            yield self.config.port
            return
        from s2r_sysid.rig.serve import ServeConfig, serve_in_thread

        handle = serve_in_thread(ServeConfig(self.config.rig, seed=self.config.seed + self.sessions,
                                             overrides=self.config.overrides, speed=self.config.speed))
        self.sessions += 1
        try:
            yield handle.path
        finally:
            handle.stop()
            handle.join(5.0)
            self.motor_u = float(handle.device.motor_u)


class LoopResult:
    def __init__(self, state: dict, path: Path):
        self.state, self.path = state, path

    @property
    def decision(self) -> str | None:
        return self.state["decision"]

    def summary(self) -> str:
        its = self.state["iterations"]
        lines = []
        for it in its:
            dep = it.get("deploy") or {}
            feas = it.get("feasibility") or {}
            effects = ", ".join((it.get("fit") or {}).get("effects", [])) or "none"
            lines.append(f"iteration {it['index']}: effects {effects}"
                         f"; {feas.get('verdict', 'no feasibility check')}"
                         + (f"; rig survival {dep['survival']:.0%}" if 'survival' in dep else "")
                         + f"; {it.get('decision') or 'unfinished'}")
        lines.append(f"loop: {self.state['decision']}"
                     + (f": {self.state['verdict']}" if self.state.get("verdict") else "") + f"; wrote {self.path}")
        return "\n".join(lines)


def write_report(out: Path, state: dict) -> Path:
    """``DIR/report.html``: the overlay video of the last deployment (or why there is none),
    then per iteration the data, the diagnosis (its own report linked), the fit, the
    feasibility verdict, the training curves and the rig survival, and the decision."""
    import html

    def link(path, text=None):
        rel = os.path.relpath(path, out)
        return f'<a href="{html.escape(rel)}">{html.escape(text or rel)}</a>'

    e = html.escape
    parts = [f"<h1>s2r-sysid loop: {e(str(state.get('decision') or state.get('status')))}</h1>"]
    if state.get("verdict"):
        parts.append(f"<p><b>{e(state['verdict'])}</b></p>")
    if state.get("error"):
        parts.append(f"<p>error: {e(state['error'])}</p>")
    video = state.get("video")
    if video and video.get("path"):
        parts.append(f"<h2>The last deployment (iteration {video['iteration']}, episode {video['episode']}: "
                     f"{e(video['reason'])})</h2>"
                     f'<video controls width="640" src="{e(os.path.relpath(video["path"], out))}"></video>'
                     f"<p>{link(video['path'])}: {video['duration_s']:g} s from {video['start_s']:g} s of "
                     f"{link(video['log'])}, with the open-loop prediction of {link(video['identified'])} "
                     f"(translucent, put back on the measurement every {video['anchor_s']:g} s)</p>")
    elif video and video.get("error"):
        parts.append(f"<p>no overlay video of the last deployment ({link(video['log'])}): {e(video['error'])}</p>")
    for it in state["iterations"]:
        parts.append(f"<h2>Iteration {it['index']}: {e(str(it.get('decision') or 'unfinished'))}</h2><ul>")
        parts.append("<li>data: " + ", ".join(link(p, Path(p).name) for p in it.get("data", [])) + "</li>")
        dg = it.get("diagnose")
        if dg:
            shrink = f"held-out shrink {dg['shrink']:.0%}" if dg.get("shrink") is not None else "no shrink"
            rep = f" ({link(dg['report'], 'report')})" if dg.get("report") else ""
            parts.append(f"<li>diagnose ({e(dg['mode'])}): {e(', '.join(dg.get('selected') or []) or '-')}; "
                         f"{shrink}{rep}</li>")
        if it.get("fit"):
            parts.append(f"<li>fit: {e(', '.join(it['fit']['effects']) or 'no effects')} "
                         f"({link(it['fit']['identified'])})</li>")
        if it.get("feasibility"):
            parts.append(f"<li>feasibility: {e(it['feasibility']['verdict'])}</li>")
        if it.get("deploy") and "survival" in it["deploy"]:
            dep = it["deploy"]
            ends = ", ".join(f"{x['reason']} {x['seconds']:.1f} s" for x in dep.get("episodes", []))
            parts.append(f"<li>rig survival {dep['survival']:.0%} ({e(ends)}; {link(dep['log'])})</li>")
        if it.get("seconds"):
            parts.append("<li>wall s: " + e(", ".join(f"{k} {v:.0f}" for k, v in it["seconds"].items())) + "</li>")
        parts.append("</ul>")
        for run in (it.get("train") or {}).get("runs", []):
            parts.append(f"<p>training, seed {run['seed']}: {run['timesteps']} steps, {run['seconds']:.0f} s</p>"
                         f'<img src="{e(os.path.relpath(run["curve"], out))}" width="480">')
    doc = ("<!doctype html><html><head><meta charset=\"utf-8\"><title>s2r-sysid loop</title></head><body>"
           + "\n".join(parts) + "</body></html>\n")
    from s2r_sysid.outputs import write_text

    return write_text(out / "report.html", doc)


def _set_aside(d: Path) -> None:
    """An interrupted step's folder, kept under a new name so the retry writes afresh."""
    if d.exists():
        n = 1
        while d.with_name(f"{d.name}.interrupted-{n}").exists():
            n += 1
        d.rename(d.with_name(f"{d.name}.interrupted-{n}"))


def run_loop(config: LoopConfig, *, stream=sys.stderr) -> LoopResult:
    """Run (or resume) the loop; returns the final state. The input checks (port, output
    folder, state) come before any work; ``loop.json`` is written after every step."""
    from s2r_sysid.jsonio import write_config

    if config.port is not None:
        check_port(config.port)
    if config.ray is not None:
        from s2r_sysid.processes import check_ray_address

        check_ray_address(config.ray)  # one line within RAY_CONNECT_TIMEOUT_S, before any work
    out, state = _open_state(config)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out / "loop.config.json", config, command="loop")
    if config.resume:
        from s2r_sysid.jsonio import to_jsonable

        its = state["iterations"]
        if state["decision"] == "iterations" and its and len(its) < config.iterations:
            its[-1]["decision"] = "continue"  # more iterations asked for: go on with the data so far
            state["status"], state["decision"] = "running", None
        if state["status"] != "done":
            state.setdefault("resumed", []).append({"config": to_jsonable(config), "at_wall_s": state["wall_s"]})
            if state.get("error"):  # the failure resumed from: kept with the resumption, not as the loop's
                state["resumed"][-1]["after_error"] = state.pop("error")
            state["config"] = to_jsonable(config)
    if state["status"] == "done":
        return LoopResult(state, out / "loop.json")
    t0 = time.monotonic() - float(state.get("wall_s", 0.0))
    device = Device(config, stream=stream)
    try:
        state["status"] = "running"
        _iterate(config, out, state, device, t0, stream=stream)
        if "video" not in state:
            state["video"] = video_of_last_deployment(config, state, stream=stream)
        state["status"] = "done"
    except KeyboardInterrupt as exc:
        state["status"] = "interrupted"
        note = f"the loop's state is in {out / 'loop.json'}: continue it with --resume"
        exc.__notes__ = [*getattr(exc, "__notes__", ()), note]  # add_note is Python >= 3.11
        raise
    except S2RError as exc:
        state["status"] = "failed"
        state["error"] = str(exc)
        raise
    finally:
        state["wall_s"] = time.monotonic() - t0
        if device.motor_u is not None:
            state["rig_motor_u_at_end"] = device.motor_u
        _write_state(out, state)
        try:  # the report must never hide the loop's own outcome
            write_report(out, state)
        except Exception as exc:  # noqa: BLE001
            if stream is not None:
                print(f"s2r-sysid: warning: {out / 'report.html'} not written: {exc!r}", file=stream)
    return LoopResult(state, out / "loop.json")


def _iterate(config: LoopConfig, out: Path, state: dict, device: Device, t0: float, *, stream) -> None:
    def save():
        state["wall_s"] = time.monotonic() - t0
        _write_state(out, state)

    def over_budget() -> bool:
        return config.budget_min is not None and time.monotonic() - t0 > 60.0 * config.budget_min

    while True:
        its = state["iterations"]
        if not its or its[-1].get("decision") is not None:
            if its and its[-1]["decision"] != "continue":
                state["decision"] = its[-1]["decision"]
                return
            if len(its) >= config.iterations:
                state["decision"] = "iterations"
                return
            its.append({"index": len(its) + 1, "done": [], "started_s": time.monotonic() - t0})
            save()
        it = its[-1]
        k = it["index"]
        d = out / f"iter{k}"
        for step in STEPS:
            if step in it["done"]:
                continue
            if step != "decision" and over_budget():
                it["decision"] = "budget"
                state["decision"] = "budget"
                state["verdict"] = f"the budget of {config.budget_min:g} min ran out before {step} of iteration {k}"
                save()
                return
            it["current"] = step
            save()
            ts = time.monotonic()
            _run_step(config, state, it, step, d, device, stream=stream)
            it.setdefault("seconds", {})[step] = round(time.monotonic() - ts, 3)
            it["done"].append(step)
            it.pop("current", None)
            save()
            if it.get("decision") is not None:
                break
        if it["decision"] != "continue":
            state["decision"] = it["decision"]
            if it["decision"] == "infeasible":
                state["verdict"] = it["feasibility"]["verdict"]
            return


def _run_step(config: LoopConfig, state: dict, it: dict, step: str, d: Path, device: Device, *, stream) -> None:
    from s2r_sysid.deploy.runtime import LineLostError

    k = it["index"]
    if step == "record":
        if k == 1:
            _set_aside(d / "record")
            it["record"] = step_record(config, device, d / "record", stream=stream)
        else:
            it["record"] = {"logs": [], "note": "the experiments of iteration 1, and the deployments since"}
        it["data"] = _all_logs(state, k)
    elif step == "diagnose":
        _set_aside(d / "diagnose")
        it["diagnose"] = step_diagnose(config, it["data"], d / "diagnose", stream=stream)
    elif step == "fit":
        _set_aside(d / "fit")
        effects = it["diagnose"]["selected"] if it["diagnose"]["mode"] != "off" else None
        if effects is not None and "latency" not in effects:
            # the feasibility check and the training need the dead time: fitted whatever the
            # diagnosis said (at 400 ms frames a frame of latency was not significant, p=0.06,
            # and the verdict came at "0 ms latency"); a rig without one fits about 0
            effects = [*effects, "latency"]
        it["fit"] = step_fit(config, it["data"], effects, d / "fit", stream=stream)
    elif step == "feasibility":
        it["feasibility"] = step_feasibility(config, it["fit"]["identified"], it["data"])
        if stream is not None:
            print(f"loop: iteration {k}: {it['feasibility']['verdict']}", file=stream, flush=True)
        if not it["feasibility"]["feasible"]:
            it["decision"] = "infeasible"
    elif step == "train":
        _set_aside(d / "train")
        it["train"] = step_train(config, it["fit"]["identified"], d / "train", seed0=config.seed + 100 * (k - 1),
                                 stream=stream)
    elif step == "deploy":
        _set_aside(d / "deploy")
        try:
            it["deploy"] = step_deploy(config, device, it["train"]["policy"], d / "deploy", stream=stream)
        except LineLostError as exc:
            it["deploy"] = {"error": str(exc)}
            it["decision"] = "line_lost"
            state["verdict"] = str(exc)
            return
        if it["deploy"]["status"] == "line_lost":
            it["decision"] = "line_lost"
            state["verdict"] = f"the line was lost during the deployment ({it['deploy']['log']})"
    elif step == "decision":
        surv = it["deploy"]["survival"]
        if surv >= config.target:
            it["decision"] = "target_reached"
        elif k >= config.iterations:
            it["decision"] = "iterations"
        else:
            it["decision"] = "continue"
        it["reason"] = (f"rig survival {surv:.0%} {'>=' if surv >= config.target else '<'} target "
                        f"{config.target:.0%}")
