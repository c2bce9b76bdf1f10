"""The virtual rig: presets, experiments, engines, determinism, contract conformance."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from s2r_sysid.cli import main
from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.engine import AnalyticEngine, MujocoEngine
from s2r_sysid.rig.presets import PRESET_NAMES, PRESETS, get_preset, resolve_truth
from s2r_sysid.rig.run import DEFAULT_START_NS, RigConfig, run_rig, simulate
from s2r_sysid.sim.commands import CommandSignal


def rig(tmp_path: Path, name: str = "r", **kw) -> Path:
    kw.setdefault("duration", 20.0)
    kw.setdefault("seed", 1)
    return run_rig(RigConfig(out=tmp_path / f"{name}.mcap", **kw))


@pytest.fixture(scope="module")
def bench_mixed(tmp_path_factory) -> Path:
    return rig(tmp_path_factory.mktemp("rig"), "bench", preset="bench", experiment="mixed", duration=60.0)


@pytest.fixture(scope="module")
def study_mixed(tmp_path_factory) -> Path:
    return rig(tmp_path_factory.mktemp("rig"), "study", preset="study", experiment="mixed", duration=60.0,
               raw=True)


def test_presets_are_documented_and_consistent():
    assert set(PRESET_NAMES) == {"study", "bench", "ideal", "slow", "lagged", "noisy"}
    cat = builtin_catalogue()
    for p in PRESETS.values():
        assert p.description
        assert set(p.effects) <= set(cat.names)
        assert set(p.measured) <= set(C.RIG_KEYS)
        p.params()  # truth within bounds
    study = get_preset("study")
    assert study.clock.period == 0.4 and study.clock.jitter == 0.1
    assert study.truth["latency"] == pytest.approx(study.clock.period)
    assert study.track_half_length == 0.6 and "gyro_bias" in study.effects
    assert set(study.measured) == {"pole_length_m", "track_half_length_m"}
    assert get_preset("ideal").effects == ()
    slow = get_preset("slow")
    assert slow.clock.period == 0.3 and slow.clock.jitter == 0.1 and slow.track_half_length == 0.3
    assert set(slow.effects) == {"latency", "cart_coulomb", "gyro_bias"}
    assert 0.05 <= slow.truth["latency"] <= 0.1
    with pytest.raises(S2RError, match="unknown rig preset"):
        get_preset("garage")


def test_every_message_passes_the_json_schemas(bench_mixed, study_mixed):
    validators = {t: jsonschema.Draft202012Validator(json.loads(C.schema_file(t).read_text()))
                  for t in C.TOPICS}
    for path in (bench_mixed, study_mixed):
        reader = make_reader(open(path, "rb"))
        n = Counter()
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data) == C.SCHEMAS[channel.topic][1]
            validators[channel.topic].validate(json.loads(message.data))
            n[channel.topic] += 1
        assert n[C.TOPIC_COMMAND] > 0 and n[C.TOPIC_MEASUREMENT] > 0 and n[C.TOPIC_EPISODE] >= 2
    assert n[C.TOPIC_RAW] > 0  # study was run with raw=True


def test_bench_log_contents(bench_mixed):
    log = read_log(bench_mixed)
    assert not log.recovered and log.warnings == ()
    rig_md = log.rig
    assert {k for k in C.RIG_KEYS if k in rig_md} == set(get_preset("bench").measured)
    assert float(rig_md["mass_cart_kg"]) == float(rig_md["truth_mass_cart"]) == 0.8
    assert rig_md["truth_effects"] == "cart_viscous,cart_coulomb,pivot_damping,latency,motor_lag"
    assert float(rig_md["truth_deadband"]) == 0.0  # an inactive effect is at its off value
    assert float(rig_md["truth_latency"]) == 0.02
    kinds = Counter(e.start_reason for e in log.episodes)
    assert kinds["swing"] >= 2 and kinds["balance"] >= 1
    assert log.start_ns == DEFAULT_START_NS
    half = float(rig_md["track_half_length_m"])
    for e in log.episodes:
        assert e.end_reason in ("fall", "track_limit", "time_limit", "end_of_run")
        assert np.all(np.abs(e.x) < half)
        assert np.all(np.abs(e.u) <= 1.0)
        assert np.all(np.diff(e.t_meas) > 0.017) and np.all(np.diff(e.t_meas) < 0.023)
        # commands follow their frame within one simulation step
        lag = e.t_cmd - e.t_meas[: e.t_cmd.size]
        assert np.all(lag >= -1e-9) and np.all(lag < 0.002 + 1e-9)
        assert not e.fields  # bench logs no raw fields and no velocities
        if e.start_reason == "balance":
            assert np.all(np.abs(e.theta) < 0.6)
        else:
            assert np.all(np.cos(e.theta) < 0.5)  # hanging
    # the balance controller holds the pole up on the bench rig
    assert any(e.end_reason in ("time_limit", "end_of_run") for e in log.episodes if e.start_reason == "balance")


def test_study_rig_sensors(study_mixed):
    log = read_log(study_mixed)
    assert log.rig["sensing"] == "sonar_gyro"
    assert float(log.rig["truth_latency"]) == 0.4 and float(log.rig["truth_gyro_bias"]) == 0.02
    d = np.concatenate([np.diff(e.t_meas) for e in log.episodes])
    assert d.min() >= 0.3 - 1e-9 and d.max() <= 0.5 + 1e-9 and d.std() > 0.02
    e = max(log.episodes, key=lambda ep: ep.t_meas.size)
    rn, rp = e.fields["range_neg"], e.fields["range_pos"]
    np.testing.assert_allclose(rn * 1000, np.round(rn * 1000), atol=1e-6)  # whole millimetres
    np.testing.assert_allclose(e.x, 0.5 * (rn - rp), atol=1e-12)
    assert "gyro" in e.fields
    assert log.messages[C.TOPIC_RAW] == log.messages[C.TOPIC_MEASUREMENT]
    # a one-frame latency with 0.4 s frames: balancing fails fast
    bal = [ep for ep in log.episodes if ep.start_reason == "balance"]
    assert bal and all(ep.end_reason in ("fall", "track_limit", "end_of_run") for ep in bal)


def test_same_seed_same_bytes(tmp_path):
    # 22 s: the mixed experiment's 20-s swing block and the start of its balance block (episode draws)
    a = rig(tmp_path, "a", preset="study", experiment="mixed", duration=22.0, seed=7)
    b = rig(tmp_path, "b", preset="study", experiment="mixed", duration=22.0, seed=7)
    c = rig(tmp_path, "c", preset="study", experiment="mixed", duration=22.0, seed=8)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_swing_stays_on_the_track(tmp_path):
    log = read_log(rig(tmp_path, preset="bench", experiment="swing", duration=60.0, seed=3))
    assert len(log.episodes) == 1 and log.episodes[0].end_reason == "end_of_run"
    e = log.episodes[0]
    assert np.ptp(e.x) > 0.1 and np.ptp(e.theta_unwrapped) > 1.0  # it is excited
    assert np.abs(e.x).max() < 0.5 * get_preset("bench").track_half_length


def test_balance_episodes_reset(tmp_path):
    path = rig(tmp_path, preset="bench", experiment="balance", duration=40.0, seed=2,
               overrides={"latency": 0.12})
    log = read_log(path)
    assert len(log.episodes) >= 2
    starts = [e.t0_ns for e in log.episodes]
    assert all(b > a for a, b in zip(starts, starts[1:]))
    for e in log.episodes:
        assert e.start_reason == "balance"
        assert abs(e.theta[0]) < 0.1
    assert any(e.end_reason in ("fall", "track_limit") for e in log.episodes)


def test_overrides_and_effects(tmp_path):
    truth, active = resolve_truth(get_preset("bench"), overrides={"mass_cart": 0.9, "deadband": 0.1})
    assert truth["mass_cart"] == 0.9 and "deadband" in active and truth["deadband"] == 0.1
    truth, active = resolve_truth(get_preset("study"), effects="none")
    assert active == () and truth["latency"] == 0.0 and truth["gyro_bias"] == 0.0
    with pytest.raises(S2RError, match="unknown parameter"):
        resolve_truth(get_preset("bench"), overrides={"mass_kart": 1.0})
    with pytest.raises(S2RError, match="outside its bounds"):
        resolve_truth(get_preset("bench"), overrides={"mass_cart": -1.0})
    with pytest.raises(S2RError, match="switched off"):
        resolve_truth(get_preset("bench"), overrides={"deadband": 0.1}, effects="none")
    with pytest.raises(S2RError, match="unknown effect"):
        resolve_truth(get_preset("bench"), effects="wind")
    log = read_log(rig(tmp_path, preset="ideal", experiment="swing", duration=2.0,
                       overrides={"mass_cart": 0.7}, effects="latency"))
    assert log.rig["mass_cart_kg"] == "0.7" and log.rig["truth_effects"] == "latency"


def test_bad_config_is_a_one_line_error(tmp_path):
    for kw, word in (({"duration": 0.0}, "--duration"), ({"seed": -1}, "--seed"),
                     ({"experiment": "dance"}, "--experiment"), ({"engine": "bullet"}, "--engine"),
                     ({"preset": "garage"}, "--preset")):
        with pytest.raises(S2RError, match=word):
            RigConfig(out=tmp_path / "x.mcap", **kw)


def test_cli_rig_run_writes_config(tmp_path, capsys):
    out = tmp_path / "cli.mcap"
    assert main(["rig", "run", "--preset", "ideal", "--experiment", "swing", "--duration", "2",
                 "--seed", "4", "--set", "mass_pole=0.2", "--out", str(out)]) == 0
    cfg = json.loads((tmp_path / "cli.mcap.config.json").read_text())
    assert cfg["command"] == "rig run" and cfg["config"]["overrides"] == {"mass_pole": 0.2}
    assert "wrote" in capsys.readouterr().out
    assert read_log(out).rig["mass_pole_kg"] == "0.2"
    assert main(["rig", "run", "--preset", "bench", "--set", "mass_kart=1", "--out", str(out)]) == 2
    assert "mass_kart" in capsys.readouterr().err


def test_engines_agree_in_closed_loop(tmp_path):
    eps = {}
    for engine in ("mujoco", "analytic"):
        log = read_log(rig(tmp_path, engine, preset="bench", experiment="swing", duration=3.0, seed=3,
                           engine=engine))
        eps[engine] = log.episodes[0]
    a, b = eps["mujoco"], eps["analytic"]
    n = min(a.t_meas.size, b.t_meas.size)
    assert n > 140
    assert np.abs(a.x[:n] - b.x[:n]).max() < 5e-3
    assert np.abs(a.theta_unwrapped[:n] - b.theta_unwrapped[:n]).max() < 0.02


@pytest.mark.parametrize("engine_cls", [MujocoEngine, AnalyticEngine])
def test_engine_latency_is_dead_time(engine_cls):
    cat = builtin_catalogue()
    params = cat.params({"latency": 0.02, "motor_tau": 0.0}).with_effects(["latency"])
    eng = engine_cls(params, ("latency",), track_half_length=0.4)
    eng.reset(0.0, math.pi, 0.0, 0.0)
    for _ in range(5):
        eng.step()
    eng.send(1.0)  # at t = 0.01 s: the motor sees it from 0.03 s on
    xs = []
    for _ in range(20):
        eng.step()
        xs.append(eng.state()[1])
    v = np.array(xs)  # cart velocity after steps ending at 0.012 .. 0.05 s
    assert np.all(np.abs(v[:9]) < 1e-9)  # up to 0.028 s
    assert v[10] > 0.01


def test_analytic_engine_command_mean_matches_command_signal():
    rng = np.random.default_rng(0)
    cat = builtin_catalogue()
    params = cat.params({"latency": 0.013}).with_effects(["latency"])
    eng = AnalyticEngine(params, ("latency",), track_half_length=0.4)
    eng.reset(0.0, math.pi)
    t_send, u_send, means = [], [], []
    for k in range(300):
        if k % 7 == 0:
            u = float(rng.uniform(-1, 1))
            eng.send(u)
            t_send.append(eng.time)
            u_send.append(u)
        means.append(eng._mean_command(eng.time, eng.time + eng.dt))
        eng.k += 1
    sig = CommandSignal(np.array(t_send), np.array(u_send))
    a = np.arange(300) * eng.dt
    np.testing.assert_allclose(means, sig.mean_delayed(a, a + eng.dt, 0.013), atol=1e-12)


def test_bench_data_frames_and_wall_time_reported(tmp_path):
    """How fast the rig simulates is a benchmark figure (``bench fit`` reports "simulating
    the rig took", ``rig run`` its wall time), not asserted here: the run reports it."""
    result = simulate(RigConfig(out=tmp_path / "fast.mcap", preset="bench", experiment="mixed",
                                duration=20.0, seed=5))
    assert 0.9 * 20.0 / 0.02 < result.measurements <= 20.0 / 0.02 + 1
    assert math.isfinite(result.wall_s) and result.wall_s > 0


def test_sensing_latency_shows_an_older_state(tmp_path, monkeypatch):
    import dataclasses

    import s2r_sysid.rig.run as run_mod

    base = get_preset("ideal")
    logs = {}
    for lat in (0.0, 0.013):
        preset = dataclasses.replace(base, sensing_latency=lat)
        monkeypatch.setattr(run_mod, "get_preset", lambda name, p=preset: p)
        logs[lat] = read_log(rig(tmp_path, f"lat{lat}", preset="ideal", experiment="swing", duration=1.0))
    a, b = logs[0.0].episodes[0], logs[0.013].episodes[0]
    # same seed, same start: frame 1 (t = 0.02 s) shows the pole at 0.007 s, nearer the start
    assert b.rig["sensing_latency_s"] == "0.013"
    assert abs(b.theta[1] - b.theta[0]) < abs(a.theta[1] - a.theta[0])


def _spring_force(ops, s, p):
    return -p["cable_stiffness"] * s[0]


def test_a_plug_in_force_acts_on_both_engines_alike(tmp_path):
    """A plug-in effect has no MJCF realisation; the MuJoCo engine applies its force
    through qfrc_applied, so both engines simulate the same rig."""
    from s2r_sysid.effects import builtin_catalogue
    from s2r_sysid.effects.base import Effect, EffectKind
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.params import Parameter

    spring = Effect("cable_spring", EffectKind.DYNAMICS, "a cable pulling the cart to the centre",
                    (Parameter("cable_stiffness", "N/m", 0.0, 0.0, 100.0, "stiffness", effect="cable_spring",
                               off_value=0.0),),
                    cart_force=_spring_force)
    cat = builtin_catalogue().with_effect(spring)
    x = {}
    for engine, k in (("mujoco", 20.0), ("analytic", 20.0), ("mujoco", 0.0)):
        cfg = RigConfig(out=tmp_path / f"{engine}-{k:g}.mcap", preset="ideal", experiment="swing", duration=6.0,
                        seed=4, engine=engine, catalogue=cat, effects="cable_spring",
                        overrides={"cable_stiffness": k})
        x[engine, k] = read_log(run_rig(cfg)).episodes[0].x
    n = min(len(v) for v in x.values())
    same = np.sqrt(np.mean((x["mujoco", 20.0][:n] - x["analytic", 20.0][:n]) ** 2))
    without = np.sqrt(np.mean((x["mujoco", 20.0][:n] - x["mujoco", 0.0][:n]) ** 2))
    assert without > 0.01  # the spring matters (m)
    assert same < 0.1 * without, (same, without)


def test_a_sensor_effect_bends_the_logged_angle_only(tmp_path):
    """The rig applies the catalogue's sensor hooks (here ``angle_nonlinearity``) to the
    true angle before its sensor chain: the same swing, logged through a bowed sensor."""
    from s2r_sysid.logio.reader import read_log

    logs = {}
    for name, effects, over in (("plain", "none", {}), ("bowed", "angle_nonlinearity", {"angle_bow": -0.14})):
        cfg = RigConfig(out=tmp_path / f"{name}.mcap", preset="ideal", experiment="swing", duration=6.0,
                        seed=4, effects=effects, overrides=over)
        logs[name] = read_log(run_rig(cfg)).episodes[0]
    plain, bowed = logs["plain"], logs["bowed"]
    assert np.array_equal(plain.x, bowed.x)  # the physics is the same
    th = plain.theta_unwrapped
    assert np.ptp(th) > 1.0
    assert np.allclose(bowed.theta_unwrapped, th - 0.14 * np.sin(th), atol=1e-6)
    assert np.max(np.abs(bowed.theta_unwrapped - th)) > 0.05


def test_metadata_scale_makes_one_hand_measured_value_wrong(tmp_path):
    """``metadata_scale`` (``rig run --metadata-scale``): a builder's wrong scale reading;
    the other keys and the truth keys stay as they were; a key that is not hand-measured,
    or an absurd factor, is one line."""
    from s2r_sysid.errors import S2RError
    from s2r_sysid.rig.presets import get_preset, resolve_truth
    from s2r_sysid.rig.run import RigConfig, rig_metadata

    preset = get_preset("bench")
    truth, active = resolve_truth(preset)
    plain = rig_metadata(RigConfig(out=tmp_path / "a.mcap"), preset, truth, active)
    wrong = rig_metadata(RigConfig(out=tmp_path / "a.mcap", metadata_scale={"mass_cart_kg": 1.2}), preset, truth,
                         active)
    assert wrong["mass_cart_kg"] == pytest.approx(1.2 * truth["mass_cart"])
    assert {k: v for k, v in wrong.items() if k != "mass_cart_kg"} == {k: v for k, v in plain.items()
                                                                         if k != "mass_cart_kg"}
    for bad, what in (({"mass_cart": 1.2}, "not a hand-measured"), ({"mass_pole_kg": 9.0}, r"\[0.2, 5\]")):
        with pytest.raises(S2RError, match=what):
            RigConfig(out=tmp_path / "a.mcap", metadata_scale=bad)


@pytest.mark.parametrize("effect,overrides", [("back_emf", {"back_emf": 1.5}),
                                              ("pole_inertia", {"pole_com_ratio": 1.25, "pole_gyration_ratio": 0.4})])
def test_the_analytic_engine_realises_the_motor_and_pole_effects(effect, overrides):
    """The analytic engine and the MuJoCo engine (whose MJCF realises both effects) agree on
    a back-EMF rig and a tip-mass pole, and each differs from the rig without the effect: the
    analytic engine once passed only the friction hooks to its RK4 step."""
    cat = builtin_catalogue()
    on = cat.params(overrides).with_effects([effect])
    off = cat.params({}).with_effects([])

    def run(cls, params, active):
        eng = cls(params, active, track_half_length=5.0)
        eng.reset(0.0, math.pi - 0.6)
        eng.send(0.8)
        states = []
        for _ in range(500):  # 1 s
            eng.step()
            states.append(eng.state())
        return np.array(states)

    an, mj = run(AnalyticEngine, on, (effect,)), run(MujocoEngine, on, (effect,))
    rigid = run(AnalyticEngine, off, ())
    gap = np.abs(an - mj)[:, [0, 2]].max(axis=0)
    moved = np.abs(an - rigid)[:, [0, 2]].max(axis=0)
    assert np.all(moved > 20 * gap), (effect, gap, moved)
