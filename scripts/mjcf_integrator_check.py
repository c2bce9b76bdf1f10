"""Issue 22: the fit's MuJoCo check on independent rigs, Euler 2 ms (the shipped MJCF)
against an RK4 2 ms prototype of the MJCF realisation, side by side.

Not part of the package: the prototype patches the MJCF writers and the rollout inside
``rk4()`` to measure what switching the shipped model to RK4 would give (docs/effects.md,
"The MJCF twin on rigs it did not build"). Each rig is the virtual rig's analytic engine
(``bench`` preset, ``mixed`` experiment, 60 s, metadata 3% off); its effects are fitted
and the fit's ``mujoco_check`` is run twice. About 1-4 CPU minutes a rig.

    PYTHONPATH=. python scripts/mjcf_integrator_check.py [INDICES]

The prototype: ``integrator="RK4"``, no leapfrog reading; ``delay`` = latency + h/2 with
linear interpolation of the ctrl history (a ramp centred on the true command edge; below
1.5 steps, a first-order lag of the same group delay); a continuous ``filter`` motor (no
``actearly``) started at the continuous model's force; dry friction as the continuous
clipped-linear law (no implicit-midpoint correction).
"""
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

import s2r_sysid.params as P
import s2r_sysid.sim.mujoco_model as mjm
from s2r_sysid.diagnose import validate as V
from s2r_sysid.effects import default_catalogue
from s2r_sysid.identify.fit import FitOptions, fit_episodes
from s2r_sysid.identify.mujoco_check import mujoco_check
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate
from s2r_sysid.sim import rollout as R


def timing_rk4(lat, tau, h):
    lat = max(0.0, lat); tau = max(0.0, tau)
    if tau < 0.5 * h:  # a lag far below the step: a dead time of the same group delay
        lat, tau = lat + tau, 0.0
    d = lat + 0.5 * h if lat >= 1.5 * h else 0.0
    if 0 < lat < 1.5 * h and tau == 0.0:
        tau = max(lat, 0.75 * h)  # a lag of the same group delay (crude)
    return d, tau

def wat(spec, params):
    act = spec.actuator("motor"); h = float(spec.option.timestep)
    d, tau = timing_rk4(float(params.get("latency", 0)), float(params.get("motor_tau", 0)), h)
    act.delay = d; act.nsample = int(np.ceil(d / h)) + 3 if d > 0 else 0
    act.interp = 1
    dyn = list(act.dynprm)
    if tau > 0: act.dyntype = mujoco.mjtDyn.mjDYN_FILTER; dyn[0] = tau
    else: act.dyntype = mujoco.mjtDyn.mjDYN_NONE; dyn[0] = 1
    act.dynprm = dyn; act.actearly = False

@contextlib.contextmanager
def rk4():
    from s2r_sysid.effects.builtin import COULOMB_VELOCITY_SCALE
    saved = (P._write_actuator_timing, mjm.actuator_timing, mjm.build_spec, mjm.load_spec, R.rollout_batch)
    ob, ol, orb = mjm.build_spec, mjm.load_spec, R.rollout_batch
    def bs(params=None, **kw):
        spec = ob(params, **kw)
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
        if params is not None and float(params.get("cart_coulomb", 0)) > 0:
            inv = P.slider_inverse_mass(params); fc = float(params["cart_coulomb"])
            for el, (share, factor) in zip((spec.joint("slider"), spec.tendon("slider_passive")), P.COULOMB_PIECES):
                lam = share * factor * fc / COULOMB_VELOCITY_SCALE * inv
                el.solref_friction = [-1.0, -lam]; el.solimp_friction = [1e-4, 1e-4, 0.001, 0.5, 2.0]
        wat(spec, params if params is not None else {})
        return spec
    def ls(path=None):
        s = ol(path); s.option.integrator = mujoco.mjtIntegrator.mjINT_RK4; return s
    def rb(params, **kw):
        kw["leapfrog"] = False
        if kw.get("force0") is None and kw.get("u_prior") is not None:
            # the motor filter starts at the continuous model's force (the truth's warm-up)
            from s2r_sysid.effects import default_catalogue
            cat = kw.get("catalogue") or default_catalogue()
            eff = cat.resolve(kw.get("effects") or "all", what="effects")
            plist = [p.with_effects(eff) for p in R._params_list(params, cat)]
            b = R._prepare(plist, x0=kw["x0"], controls=kw["controls"], control_period=kw["control_period"],
                           effects=eff, catalogue=cat, u_prior=kw["u_prior"], force0=None,
                           mapped_commands=kw.get("mapped_commands", False))
            if any(e.name == "motor_lag" for e in b.active):
                kw["force0"] = R._warmup_force(b, 2.5e-4)
        return orb(params, **kw)
    P._write_actuator_timing = wat; mjm.actuator_timing = timing_rk4; mjm.build_spec = bs; mjm.load_spec = ls
    R.rollout_batch = rb
    try:
        yield
    finally:
        P._write_actuator_timing, mjm.actuator_timing, mjm.build_spec, mjm.load_spec, R.rollout_batch = saved


def main(argv):
    cat = default_catalogue()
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
        c = mujoco_check(*args, catalogue=cat, track_half_length=out.result.track_half_length)
        r = V._check_ratio(c)
        with rk4():
            c2 = mujoco_check(*args, catalogue=cat, track_half_length=out.result.track_half_length)
        r2 = V._check_ratio(c2)
        fv = {k: round(out.values[k], 4) for k in ("latency", "motor_tau", "cart_coulomb", "back_emf") if k in out.values}
        print(f"{i} {'+'.join(inj)} {vals} fit {fv} | Euler 2ms x {r['x']:.2f} th {r['theta']:.2f} | RK4 2ms x {r2['x']:.2f} th {r2['theta']:.2f} | {time.time()-t0:.0f}s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
