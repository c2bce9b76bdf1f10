"""Issue 22: the fit's MuJoCo check on independent rigs, the former Euler 2 ms MJCF
against the shipped RK4 2 ms MJCF, side by side.

Each rig is the virtual rig's analytic engine (``bench`` preset, ``mixed`` experiment,
60 s, metadata 3% off); its effects are fitted once and the fit's ``mujoco_check`` is run
twice: on the shipped model (``integrator="RK4"``, s2r_sysid/data/cartpole.xml) and on
the same file at ``integrator="Euler"`` (``S2R_MODEL``; the MJCF writers realise each
effect for the integrator they find, see ``s2r_sysid.sim.mujoco_model``). About 1-4 CPU
minutes a rig (docs/effects.md, "The MJCF twin on rigs it did not build").

    PYTHONPATH=. python scripts/mjcf_integrator_check.py [INDICES] [--model FILE]

``--model FILE`` adds a third column: the check on that MJCF (e.g. another timestep).
"""
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

import s2r_sysid.sim.mujoco_model as mjm
from s2r_sysid.diagnose import validate as V
from s2r_sysid.effects import default_catalogue
from s2r_sysid.identify.fit import FitOptions, fit_episodes
from s2r_sysid.identify.mujoco_check import mujoco_check
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate


@contextlib.contextmanager
def model_file(path):
    """``S2R_MODEL`` = ``path`` for the block (``None``: the shipped model)."""
    old = os.environ.get("S2R_MODEL")
    if path is None:
        os.environ.pop("S2R_MODEL", None)
    else:
        os.environ["S2R_MODEL"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("S2R_MODEL", None)
        else:
            os.environ["S2R_MODEL"] = old


def main(argv):
    cat = default_catalogue()
    extra = None
    if "--model" in argv:
        k = argv.index("--model")
        extra, argv = argv[k + 1], argv[:k] + argv[k + 2:]
    work = Path(tempfile.mkdtemp(prefix="mjcf_check_"))
    euler = work / "cartpole_euler.xml"
    euler.write_text(mjm.default_model_path().read_text().replace('integrator="RK4"', 'integrator="Euler"'))
    specs = []
    for lat in (0.0073, 0.0317, 0.05075, 0.0931):
        specs.append((("latency",), {"latency": lat}))
        specs.append((("latency","motor_lag","cart_coulomb"), {"latency": lat, **V.INDEPENDENT_COMBINED}))
    specs.append((("motor_lag",), {"motor_tau": 0.094}))
    specs.append((("back_emf",), {"back_emf": 1.8}))
    sel = argv[0].split(",") if argv else None  # e.g. 0,2,4
    for i, (inj, vals) in enumerate(specs):
        if sel and str(i) not in sel: continue
        t0 = time.time()
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "t.mcap"
            simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=60.0, seed=i, overrides=vals,
                               effects=",".join(inj), engine="analytic", metadata_error=0.03))
            eps = read_log(path).episodes
        out = fit_episodes(eps, options=FitOptions(effects=inj, catalogue=cat, seed=i), progress=None)
        args = (out.problem.windows, out.values, out.result.effects, out.states)
        cols = [("Euler 2ms", euler), ("RK4 2ms", None)] + ([(Path(extra).stem, extra)] if extra else [])
        text = []
        for name, path in cols:
            with model_file(path):
                c = mujoco_check(*args, catalogue=cat, track_half_length=out.result.track_half_length)
            r = V._check_ratio(c)
            text.append(f"{name} x {r['x']:.2f} th {r['theta']:.2f}")
        fv = {k: round(out.values[k], 4) for k in ("latency", "motor_tau", "cart_coulomb", "back_emf") if k in out.values}
        print(f"{i} {'+'.join(inj)} {vals} fit {fv} | {' | '.join(text)} | {time.time()-t0:.0f}s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
