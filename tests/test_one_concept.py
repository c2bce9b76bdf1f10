"""One implementation per concept: the rig metadata's track half length, the delayed
zero-order-hold command mean, the Gymnasium constants, joint addressing."""

from __future__ import annotations

import numpy as np
import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.logio.episode import Episode


def _episode(rig) -> Episode:
    t = np.arange(0, 4.0, 0.02)
    return Episode("bad.mcap", 0, 0, t, 0.5 * np.sin(t), t, 0.1 * np.sin(t), np.pi + 0.1 * np.cos(t), rig=rig)


@pytest.mark.parametrize("value", ["abc", "-0.4", "0"])
def test_track_half_length_has_one_reader(value):
    """fit, where, diagnose and the MuJoCo solver read the travel limit through
    identify.priors.track_half_length: a bad value is the same one-line error in each."""
    from s2r_sysid.diagnose.where import analyse_where
    from s2r_sysid.identify import mujoco_fit
    from s2r_sysid.identify.priors import track_half_length
    from s2r_sysid.identify.score import window_errors
    from s2r_sysid.identify.windows import make_windows

    ep = _episode({"track_half_length_m": value})
    with pytest.raises(S2RError, match="bad.mcap: rig metadata track_half_length_m"):
        track_half_length([ep])
    w = make_windows([ep], window_s=0.5)
    with pytest.raises(S2RError, match="bad.mcap: rig metadata track_half_length_m"):
        mujoco_fit._track_half_length(w)
    from s2r_sysid.effects import default_catalogue

    cat = default_catalogue()
    vals = cat.nominal().with_effects(()).to_dict()
    err = window_errors(w, vals, ())
    with pytest.raises(S2RError, match="bad.mcap: rig metadata track_half_length_m"):
        analyse_where(w, err, values=vals, effects=(), label="base")
    assert track_half_length([_episode({}), _episode({"track_half_length_m": "0.45"})]) == 0.45


def test_one_delayed_zoh_mean(monkeypatch):
    """CommandSignal, sim.rollout and the rig's analytic engine all take the mean of the
    delayed zero-order-hold command from sim.commands.zoh_mean, and agree."""
    from s2r_sysid.effects import default_catalogue
    from s2r_sysid.rig import engine as eng
    from s2r_sysid.sim import commands, rollout
    from s2r_sysid.sim.commands import CommandSignal

    rng = np.random.default_rng(3)
    period, n_prior, delay = 0.02, 3, 0.033
    u = rng.uniform(-1, 1, size=(2, 12))
    t = (np.arange(12) - n_prior) * period
    a = np.linspace(0.0, 0.15, 16)[:-1]
    b = a + 0.01
    calls = []
    real = commands.zoh_mean

    def spy(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(commands, "zoh_mean", spy)
    monkeypatch.setattr(rollout, "zoh_mean", spy, raising=False)
    monkeypatch.setattr(eng, "zoh_mean", spy, raising=False)
    got = rollout._mean_delayed(u, n_prior, period, a, b, np.full(2, delay))
    assert calls, "rollout does not use commands.zoh_mean"
    for r in range(2):
        sig = CommandSignal(t, u[r])
        np.testing.assert_allclose(got[r], sig.mean_delayed(a, b, delay), atol=1e-12)

    cat = default_catalogue()
    p = cat.params({**cat.nominal().to_dict(), "latency": 0.0031})
    e = eng.AnalyticEngine(p, ("latency",), track_half_length=1.0)
    e.reset(0.0, np.pi)
    calls.clear()
    sent_t, sent_u, means = [], [], []
    for k in range(40):
        if k % 5 == 0:
            sent_t.append(e.time)
            sent_u.append(float(rng.uniform(-1, 1)))
            e.send(sent_u[-1])
        means.append(e._mean_command(e.time, e.time + e.dt))
        e.k += 1
    assert calls, "the analytic engine does not use commands.zoh_mean"
    sig = CommandSignal(np.array(sent_t), np.array(sent_u))
    starts = np.arange(40) * e.dt
    np.testing.assert_allclose(means, sig.mean_delayed(starts, starts + e.dt, 0.0031), atol=1e-12)


def test_gymnasium_constants_are_defined_once():
    """identify.model takes the CartPole-v1 constants from sim.gym_baseline (one source),
    and importing the model table does not load MuJoCo for them."""
    import subprocess
    import sys

    from s2r_sysid.identify import model as models
    from s2r_sysid.sim import gym_baseline

    assert models.GYMNASIUM_GRAVITY is gym_baseline.GYMNASIUM_GRAVITY
    assert dict(models.GYMNASIUM_VALUES) == {k: gym_baseline.GYMNASIUM_PARAMS[k] for k in models.GYMNASIUM_VALUES}
    src = open(models.__file__, encoding="utf-8").read()
    assert "9.8\n" not in src and '"force_max": 10.0' not in src
    code = "import sys, s2r_sysid.sim.gym_baseline; print('s2r_sysid.sim.rollout' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_joints_are_addressed_by_name(monkeypatch):
    """The rig's MuJoCo engine, the env and the rollouts find x and theta through
    mujoco_model.joint_addresses (by joint name): a model with one more joint (a marker
    body on its own slide joint) still reads and sets the cart-pole state right."""
    import mujoco

    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.rig import engine as eng
    from s2r_sysid.sim import mujoco_model as mjm

    real = mjm.build_model

    def with_marker(*args, **kw):
        spec = mjm.build_spec(*args, **kw)
        body = spec.worldbody.add_body(name="marker", pos=[0, 2.0, 1.0], mass=0.01, inertia=[1e-5, 1e-5, 1e-5],
                                       explicitinertial=True)
        body.add_joint(name="marker_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], contype=0, conaffinity=0, mass=0.01)
        return spec.compile()

    monkeypatch.setattr(eng, "build_model", with_marker)
    cat = builtin_catalogue()
    e = eng.MujocoEngine(cat.nominal().with_effects(()), (), track_half_length=1.0, catalogue=cat)
    assert e.model.nq == 3
    e.reset(0.1, 3.0, 0.2, -0.3)
    assert e.state() == pytest.approx((0.1, 0.2, 3.0, -0.3))
    adr = mjm.joint_addresses(e.model)
    assert adr == mjm.joint_addresses(real(cat.nominal()))
    state = mjm.nominal_state(e.model, x=0.05, theta=1.0)
    assert state[1 + adr.x] == 0.05 and state[1 + adr.theta] == 1.0
