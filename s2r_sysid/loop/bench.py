"""``s2r-sysid bench loop``: does the loop reach the issue's goals on served virtual rigs?

For each rig of ``--rigs`` and each of ``--seeds N`` loop seeds (``--seed``, ``--seed`` + 1,
...), ``loop.run.run_loop`` runs on the rig served on a pty (``--rig PRESET [--set P=V]``;
the loop is told nothing of the rig's effects) into ``WORK/<rig>-seed<s>/``. Per run it
reports what the loop's ``loop.json`` measured: the decision, the iterations used, the rig
survival of each iteration, the feasibility verdict, the wall time of each iteration and
of each of its steps, and whether the goal was met:

- ``survive`` (``lagged``, ``noisy``, any other preset): rig survival >= ``GOAL_SURVIVAL``
  within ``GOAL_ITERATIONS`` iterations;
- ``infeasible`` (``study``): the loop stops at the feasibility step of iteration 1 with
  the infeasibility verdict, in less than ``GOAL_INFEASIBLE_S``, and the verdict names a
  frame period and latency the reference holds (a ``need_*`` of the feasibility check);
- ``survive_or_infeasible`` (``lagged2x``: ``lagged`` with its dead time doubled,
  ``--set latency=<2x>``): the survive goal, or an infeasibility the reference confirms
  on the rig's truth (below ``FEASIBLE_SURVIVAL`` at the rig's own frames and latency).

For every infeasible verdict the reference (``loop.run.feasibility``) also runs on the
served rig's truth (its preset's parameters and effects, its nominal frame period and
latency, the quiet sensor), at the rig's timing and at every frame period / latency the
verdict named: whether what the fit said holds on the true rig.

Prints the table and writes ``--json FILE`` (``s2r-bench-loop/1``) after every run; the
resolved config is written beside it (``FILE.config.json``) and into the work folder
(``bench-loop.config.json``). Every figure is measured in the run (on the machine it ran
on: ``machine`` in the JSON gives its cores and load).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from s2r_sysid.errors import S2RError, check_range

FORMAT = "s2r-bench-loop/1"
#: The issue's rigs: ``noisy`` is the policy issue's preset (skipped with a note where this
#: version has none when ``--rigs`` is not given; named in ``--rigs`` it must exist).
DEFAULT_RIGS = ("lagged", "noisy", "lagged2x", "study")
GOAL_SURVIVAL = 0.95
GOAL_ITERATIONS = 3
GOAL_INFEASIBLE_S = 15 * 60.0
#: Rigs made from a preset with ``--set``: name -> (preset, parameter, factor on the preset's value).
DERIVED_RIGS = {"lagged2x": ("lagged", "latency", 2.0)}
GOALS = ("survive", "infeasible", "survive_or_infeasible")


class BenchRig(NamedTuple):
    """A rig of ``bench loop``: the served preset, its ``--set`` overrides and the goal."""

    name: str
    preset: str
    overrides: Mapping[str, float]
    goal: str


def bench_rig(name: str) -> BenchRig:
    """The rig called ``name`` (a preset, or one of ``DERIVED_RIGS``), or a one-line error."""
    from s2r_sysid.rig.presets import PRESET_NAMES, get_preset

    if name in DERIVED_RIGS:
        preset, param, factor = DERIVED_RIGS[name]
        value = float(get_preset(preset).truth[param]) * factor
        return BenchRig(name, preset, {param: round(value, 6)}, "survive_or_infeasible")
    if name not in PRESET_NAMES:
        raise S2RError(f"--rigs {name!r}: unknown rig; known: {', '.join((*PRESET_NAMES, *DERIVED_RIGS))}")
    return BenchRig(name, name, {}, "infeasible" if name == "study" else "survive")


@dataclass(frozen=True)
class BenchLoopConfig:
    """Resolved options of ``s2r-sysid bench loop`` (the loop's own as in ``LoopConfig``)."""

    json: Path | None = None
    quick: bool = False
    #: the first loop seed; the runs use seed, seed + 1, ..., seed + seeds - 1
    seed: int = 0
    #: comma-separated rigs; None: ``DEFAULT_RIGS`` (those this version serves)
    rigs: str | None = None
    seeds: int = 3
    timesteps: int = 100_000
    episodes: int = 10
    iterations: int = GOAL_ITERATIONS
    work: Path | None = None
    ray: str | None = None
    episode_s: float = 30.0
    record_s: float = 30.0
    speed: float = 1.0
    diagnose: str = "full"
    target: float = GOAL_SURVIVAL
    #: continue (or only report) the loops already in ``--work``
    resume: bool = False
    #: the rigs of ``DEFAULT_RIGS`` this version does not serve (filled in, not an option)
    skipped: tuple[str, ...] = field(default=(), init=False)

    def __post_init__(self):
        if self.quick:
            for name, v in (("seeds", 1), ("timesteps", 2000), ("episodes", 2), ("iterations", 1)):
                object.__setattr__(self, name, min(getattr(self, name), v))
            object.__setattr__(self, "episode_s", min(self.episode_s, 3.0))
            object.__setattr__(self, "record_s", min(self.record_s, 4.0))
            object.__setattr__(self, "diagnose", "off")
        from s2r_sysid.rig.presets import PRESET_NAMES

        if self.rigs is None:
            known = (*PRESET_NAMES, *DERIVED_RIGS)
            object.__setattr__(self, "skipped", tuple(r for r in DEFAULT_RIGS if r not in known))
        if not self.rig_names:
            raise S2RError(f"--rigs {self.rigs!r}: no rig named")
        if len(set(self.rig_names)) != len(self.rig_names):
            raise S2RError(f"--rigs {self.rigs!r}: a rig is named twice")
        for r in self.rig_names:
            bench_rig(r)
        check_range("--seeds", self.seeds, low=1, high=64, integer=True)
        if self.work is None and self.resume:
            raise S2RError("--resume continues the loops in --work DIR; give --work")
        self.loop_configs(Path(self.work or "."))  # every LoopConfig check (one line), before any work

    @property
    def rig_names(self) -> tuple[str, ...]:
        if self.rigs is None:
            return tuple(r for r in DEFAULT_RIGS if r not in self.skipped)
        return tuple(r.strip() for r in str(self.rigs).split(",") if r.strip())

    def loop_configs(self, work: Path) -> list[tuple[BenchRig, int, object]]:
        """``(rig, loop seed, LoopConfig)`` of every run, in order."""
        from s2r_sysid.loop.run import LoopConfig

        runs = []
        for name in self.rig_names:
            rig = bench_rig(name)
            for s in range(self.seed, self.seed + self.seeds):
                lc = LoopConfig(str(work / f"{name}-seed{s}"), rig=rig.preset, overrides=rig.overrides, seed=s,
                                target=self.target, iterations=self.iterations, episodes=self.episodes,
                                episode_s=self.episode_s, record_s=self.record_s, timesteps=self.timesteps,
                                diagnose=self.diagnose, speed=self.speed, ray=self.ray,
                                seeds=2 if self.ray is not None else 1, video=False, resume=self.resume)
                runs.append((rig, s, lc))
        return runs


class LoopRun(NamedTuple):
    """One loop of the benchmark, as its ``loop.json`` measured it."""

    rig: str
    preset: str
    overrides: Mapping[str, float]
    seed: int
    status: str
    decision: str | None
    error: str | None
    iterations: int
    survival: tuple[float | None, ...]
    verdict: str | None
    feasibility: Mapping | None
    iteration_s: tuple[float, ...]
    step_s: tuple[Mapping[str, float], ...]
    wall_s: float
    goal: str
    goal_met: bool
    goal_note: str
    truth: Mapping | None
    out: str

    def to_json(self) -> dict:
        return {**self._asdict(), "survival": list(self.survival), "iteration_s": list(self.iteration_s),
                "step_s": [dict(s) for s in self.step_s], "overrides": dict(self.overrides)}


def truth_model(rig: BenchRig) -> dict:
    """The served rig's truth as a ``resolve_model`` dict (what the reference runs on)."""
    from s2r_sysid.rig.presets import get_preset, resolve_truth

    preset = get_preset(rig.preset)
    params, effects = resolve_truth(preset, overrides=rig.overrides)
    return {"name": f"truth of {rig.name}", "params": params.to_dict(), "effects": list(effects),
            "track_half_length": float(preset.track_half_length)}


def truth_check(rig: BenchRig, feas: Mapping, *, episodes: int, duration: float, seed: int) -> dict:
    """The reference on the rig's truth (quiet sensor): at its own timing, and at each frame
    period / latency the verdict ``feas`` named."""
    from s2r_sysid.loop.run import FEASIBLE_SURVIVAL, QUIET_NOISE, reference_survival
    from s2r_sysid.rig.presets import get_preset

    model = truth_model(rig)
    period = float(get_preset(rig.preset).clock.period)
    latency = float(model["params"].get("latency", 0.0)) if "latency" in model["effects"] else 0.0
    kw = dict(noise=QUIET_NOISE, episodes=episodes, duration=duration, seed=seed)
    out = {"frame_period_s": period, "latency_s": latency, "noise": list(QUIET_NOISE),
           "survival": reference_survival(model, period=period, latency=latency, **kw)}
    out["confirms_infeasible"] = out["survival"] < FEASIBLE_SURVIVAL
    # each need at the truth's other timing value, as the verdict kept the fit's
    at = {"need_frame_period_s": lambda v: (v, latency),
          "need_frame_period_same_frames_s": lambda v: (v, latency / period * v),
          "need_latency_s": lambda v: (period, v)}
    for key, where in at.items():
        if feas.get(key) is not None:
            p, lt = where(float(feas[key]))
            out[key] = {"frame_period_s": p, "latency_s": lt,
                        "survival": reference_survival(model, period=p, latency=lt, **kw)}
    return out


def goal_of(rig: BenchRig, *, decision: str | None, iterations: int, survival, feas: Mapping | None,
            stopped_at: list[str], wall_s: float, truth: Mapping | None) -> tuple[bool, str]:
    """Whether the run met its rig's goal, and why (one phrase)."""
    reached = [k + 1 for k, s in enumerate(survival) if s is not None and s >= GOAL_SURVIVAL]
    survive = bool(reached) and reached[0] <= GOAL_ITERATIONS
    survive_note = (f"survival >= {GOAL_SURVIVAL:.0%} at iteration {reached[0]}" if reached else
                    f"survival never >= {GOAL_SURVIVAL:.0%} in {iterations} iteration(s)")
    if rig.goal == "survive":
        return survive, survive_note
    named = feas is not None and any(feas.get(k) is not None for k in (
        "need_frame_period_s", "need_frame_period_same_frames_s", "need_latency_s"))
    infeasible = decision == "infeasible"
    if rig.goal == "infeasible":
        ok = (infeasible and iterations == 1 and stopped_at[-1:] == ["feasibility"] and wall_s < GOAL_INFEASIBLE_S
              and named)
        why = [] if ok else [w for w, bad in (
            (f"decision {decision}", not infeasible), (f"{iterations} iterations", iterations != 1),
            (f"{wall_s / 60:.1f} min >= {GOAL_INFEASIBLE_S / 60:g}", wall_s >= GOAL_INFEASIBLE_S),
            ("no frame period or latency named", infeasible and not named)) if bad]
        return ok, ("infeasible at iteration 1's feasibility step in "
                    f"{wall_s / 60:.1f} min, naming what it needs" if ok else "not met: " + ", ".join(why))
    confirmed = infeasible and truth is not None and bool(truth.get("confirms_infeasible"))
    if survive:
        return True, survive_note
    if infeasible:
        return confirmed, ("infeasible, confirmed by the reference on the truth" if confirmed else
                           "infeasible, but the reference balances the truth: not confirmed")
    return False, survive_note


def summarize(rig: BenchRig, seed: int, state: Mapping, *, wall_s: float, out: str,
              truth: Mapping | None = None) -> LoopRun:
    """A ``LoopRun`` from a loop's state (``loop.json``)."""
    its = list(state.get("iterations") or [])
    survival = tuple((it.get("deploy") or {}).get("survival") for it in its)
    steps = tuple({k: float(v) for k, v in (it.get("seconds") or {}).items()} for it in its)
    feas = next((it["feasibility"] for it in reversed(its) if it.get("feasibility")), None)
    verdict = state.get("verdict") or (feas or {}).get("verdict")
    stopped_at = list(its[-1].get("done", [])) if its else []
    met, note = goal_of(rig, decision=state.get("decision"), iterations=len(its), survival=survival, feas=feas,
                        stopped_at=stopped_at, wall_s=wall_s, truth=truth)
    if state.get("status") == "failed":
        met, note = False, f"the loop failed: {state.get('error')}"
    error = state.get("error") if state.get("status") == "failed" else None
    return LoopRun(rig.name, rig.preset, dict(rig.overrides), seed, str(state.get("status")), state.get("decision"),
                   error, len(its), survival, verdict, feas,
                   tuple(round(sum(s.values()), 3) for s in steps), steps, round(float(wall_s), 3), rig.goal, met,
                   note, truth, out)


@dataclass(frozen=True)
class BenchLoopResult:
    config: BenchLoopConfig
    runs: tuple[LoopRun, ...]
    machine: Mapping

    def to_json(self) -> dict:
        from s2r_sysid.jsonio import to_jsonable

        return {"format": FORMAT, "config": to_jsonable(self.config), "machine": dict(self.machine),
                "goals": {"survival": GOAL_SURVIVAL, "iterations": GOAL_ITERATIONS,
                          "infeasible_within_s": GOAL_INFEASIBLE_S},
                "skipped": [{"rig": r, "why": "no such preset in this version"} for r in self.config.skipped],
                "runs": [r.to_json() for r in self.runs]}

    def table(self) -> str:
        lines = [f"bench loop: {len(self.runs)} run(s) on {self.machine.get('cpus')} core(s), load "
                 f"{self.machine.get('load_start')} -> {self.machine.get('load_end')}; timesteps "
                 f"{self.config.timesteps}, episodes {self.config.episodes} x {self.config.episode_s:g} s, "
                 f"diagnose {self.config.diagnose}" + (f", ray {self.config.ray}" if self.config.ray else "")]
        lines.append(f"{'rig':<10} {'seed':>4} {'decision':<15} {'iters':>5} {'survival per iteration':<24} "
                     f"{'wall min':>8}  goal")
        for r in self.runs:
            surv = " ".join("-" if s is None else f"{s:.0%}" for s in r.survival) or "-"
            lines.append(f"{r.rig:<10} {r.seed:>4} {str(r.decision or r.status):<15} {r.iterations:>5} {surv:<24} "
                         f"{r.wall_s / 60:>8.1f}  {'MET' if r.goal_met else 'not met'} ({r.goal_note})")
        for r in self.runs:
            lines.append(f"{r.rig} seed {r.seed}:")
            for k, steps in enumerate(r.step_s):
                lines.append(f"  iteration {k + 1}: {r.iteration_s[k]:.0f} s (" +
                             ", ".join(f"{s} {v:.0f}" for s, v in steps.items()) + ")")
            if r.verdict:
                lines.append(f"  verdict: {r.verdict}")
            if r.truth is not None:
                t = r.truth
                named = "; ".join(f"{k[5:]} {v['frame_period_s'] * 1e3:g} ms frames, {v['latency_s'] * 1e3:.0f} ms "
                                  f"latency: {v['survival']:.0%}" for k, v in t.items() if k.startswith("need_"))
                lines.append(f"  reference on the truth: {t['survival']:.0%} at {t['frame_period_s'] * 1e3:g} ms "
                             f"frames, {t['latency_s'] * 1e3:.0f} ms latency" + (f"; at the named: {named}" if named
                                                                                  else ""))
            if r.error:
                lines.append(f"  error: {r.error}")
        for s in self.config.skipped:
            lines.append(f"{s}: skipped (no such preset in this version)")
        return "\n".join(lines)


def _machine(load_start: str) -> dict:
    return {"cpus": os.cpu_count(), "load_start": load_start, "load_end": _load()}


def _load() -> str:
    try:
        return "/".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def run_bench_loop(config: BenchLoopConfig, *, stream=sys.stderr) -> BenchLoopResult:
    """Run every (rig, seed) loop, one after the other; ``--json`` is rewritten after each."""
    import tempfile

    from s2r_sysid.jsonio import read_json, write_config, write_json
    from s2r_sysid.loop.run import run_loop
    from s2r_sysid.outputs import check_distinct_outputs, check_output_file, sidecar

    check_distinct_outputs(files=[("--json", config.json)], folders=[("--work", config.work)])
    if config.json is not None:
        check_output_file(config.json, option="--json")
        check_output_file(sidecar(config.json), option="--json")
    if config.ray is not None:
        from s2r_sysid.processes import check_ray_address

        check_ray_address(config.ray)
    work = Path(config.work) if config.work is not None else Path(tempfile.mkdtemp(prefix="s2r-bench-loop-"))
    plan = config.loop_configs(work)
    for _, _, lc in plan:  # a run folder of another bench is refused before the first run
        d = Path(lc.out)
        if not config.resume and d.exists() and (not d.is_dir() or any(d.iterdir())):
            raise S2RError(f"--work {work}: {d} is not empty; give another --work, or --resume to continue "
                           "the loops in it")
    work.mkdir(parents=True, exist_ok=True)
    write_config(work / "bench-loop.config.json", config, command="bench loop")
    if config.json is not None:
        write_config(sidecar(config.json), config, command="bench loop")
    load_start = _load()
    runs: list[LoopRun] = []

    def result() -> BenchLoopResult:
        return BenchLoopResult(config, tuple(runs), _machine(load_start))

    for rig, seed, lc in plan:
        if stream is not None:
            print(f"bench loop: {rig.name} (--rig {rig.preset}"
                  + "".join(f" --set {k}={v:g}" for k, v in rig.overrides.items()) + f"), loop seed {seed}: "
                  f"{lc.out}", file=stream, flush=True)
        resumed = lc.resume and (Path(lc.out) / "loop.json").is_file()
        if lc.resume and not resumed:
            from dataclasses import replace

            lc = replace(lc, resume=False)
        t0 = time.monotonic()
        try:
            state = run_loop(lc, stream=stream).state
        except Exception as exc:  # noqa: BLE001 - a loop that failed is a measured outcome; its state says where
            if not isinstance(exc, S2RError) and stream is not None:
                import traceback

                traceback.print_exc(file=stream)
            path = Path(lc.out) / "loop.json"
            state = read_json(path, what="loop state") if path.is_file() else {"iterations": []}
            why = str(exc) if isinstance(exc, S2RError) else f"{type(exc).__name__}: {exc}"
            state.update(status="failed", error=state.get("error") or why)
        wall = float(state.get("wall_s", time.monotonic() - t0)) if resumed else time.monotonic() - t0
        truth = None
        feas = next((it["feasibility"] for it in reversed(state.get("iterations") or []) if it.get("feasibility")),
                    None)
        if state.get("decision") == "infeasible" and feas is not None:
            truth = truth_check(rig, feas, episodes=lc.reference_episodes, duration=lc.reference_s,
                                seed=lc.seed + 2000)
        runs.append(summarize(rig, seed, state, wall_s=wall, out=lc.out, truth=truth))
        if stream is not None:
            print(f"bench loop: {rig.name} seed {seed}: {runs[-1].decision or runs[-1].status}, "
                  f"{'goal met' if runs[-1].goal_met else 'goal not met'} ({runs[-1].goal_note})", file=stream,
                  flush=True)
        if config.json is not None:
            write_json(config.json, result().to_json())
    return result()

