"""compare: the model zoo, metrics on synthetic episodes from a known model, JSON, plots, CLI."""

from __future__ import annotations

import json
import math

import pytest

from s2r_sysid.cli import main
from s2r_sysid.diagnose.compare import (
    CompareConfig,
    check_same_rig,
    compare_models,
    init_intervals,
    run_compare,
)
from s2r_sysid.identify.model import (
    ModelSpec,
    gymnasium_model,
    gymnasium_rig_model,
    identified_model,
    nominal_model,
    standard_models,
)
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.episode import Episode
from tests.conftest import RIG, TRUTH, fit_result, simulate_episode


@pytest.fixture(scope="module")
def clean_episodes():
    return [simulate_episode(seed=s, index=s, source=f"clean{s}.mcap", duration=12.0) for s in range(2)]


@pytest.fixture(scope="module")
def latency_episodes():
    vals = dict(TRUTH, latency=0.06)
    return [simulate_episode(vals, ("latency",), seed=10 + s, index=s, source=f"lat{s}.mcap", duration=12.0,
                             noise=(2e-4, 1e-3)) for s in range(2)]


def test_model_zoo():
    g = gymnasium_model()
    assert (g.values["mass_cart"], g.values["mass_pole"], g.values["pole_length"], g.values["force_max"]) == \
        (1.0, 0.1, 1.0, 10.0)
    assert g.gravity == 9.8 and g.effects == ()
    assert g.values["latency"] == 0.0 and g.values["cart_viscous"] == 0.0
    ep = simulate_episode(duration=1.0, rig={"mass_cart_kg": "0.7"})
    r = gymnasium_rig_model([ep])
    assert r.values["mass_cart"] == 0.7 and r.values["force_max"] == 10.0 and r.gravity == 9.81
    assert "mass_cart_kg" in r.note and "force_max_n" in r.note and "missing" in r.note
    full = gymnasium_rig_model([simulate_episode(duration=1.0)])
    assert full.values["force_max"] == 5.0 and "missing" not in full.note
    n = nominal_model()
    assert "latency" in n.effects and "motor_lag" in n.effects and "gyro_bias" not in n.effects
    assert math.isclose(n.values["latency"], 0.02)
    with pytest.raises(S2RError, match="unknown effect"):
        ModelSpec("bad", dict(TRUTH), ("backlash",))
    with pytest.raises(S2RError, match="different rigs"):
        gymnasium_rig_model([ep, simulate_episode(duration=1.0, rig={"mass_cart_kg": "0.9"})])


def test_known_model_ranks_first_with_fit_100(clean_episodes):
    res = compare_models(clean_episodes, standard_models(clean_episodes))
    assert res.ranking[0] == "gymnasium_rig"
    best = res.model("gymnasium_rig")
    assert all(f > 99.9 for f in best.fit_x + best.fit_theta)
    assert max(best.rmse_x) < 1e-4 and max(best.rmse_theta) < 1e-3
    assert all(v < 1e-3 for v in best.kstep_rmse_x)
    other = res.model("gymnasium")
    assert other.fit_x[-1] < 90.0 and other.rmse_theta[-1] > 10 * best.rmse_theta[-1]
    # errors grow with horizon for a wrong model
    assert other.rmse_x[-1] > other.rmse_x[0]
    assert res.n_init == init_intervals(0.02) == 5
    assert len(best.kstep_t) == res.windows.n_intervals and math.isclose(best.kstep_t[0], 0.02, rel_tol=1e-6)


def test_model_with_the_effect_beats_one_without(latency_episodes, tmp_path):
    path = fit_result(dict(TRUTH, latency=0.06), ("latency",)).write(tmp_path / "identified.json")
    models = (gymnasium_rig_model(latency_episodes), identified_model(path))
    assert models[1].effects == ("latency",) and math.isclose(models[1].values["latency"], 0.06)
    res = compare_models(latency_episodes, models, horizons=(0.1, 0.5, 1.0))
    assert res.ranking == ("identified", "gymnasium_rig")
    ident, rigid = res.model("identified"), res.model("gymnasium_rig")
    assert ident.fit_x[-1] > 95 and ident.fit_x[-1] > rigid.fit_x[-1] + 10
    assert ident.rmse_x[1] < 0.3 * rigid.rmse_x[1]


def test_slow_frames_and_short_horizons():
    # small swings: at 0.4 s frames a pole turning faster than pi per frame aliases theta
    eps = [simulate_episode(period=0.4, h=0.01, duration=40.0, seed=3, source="slow.mcap", amp=(0.05, 0.15),
                            hold=(0.4, 1.6))]
    res = compare_models(eps, (gymnasium_rig_model(eps),))
    assert res.n_init == 2
    m = res.model("gymnasium_rig")
    assert math.isnan(m.rmse_x[0]) and math.isnan(m.rmse_x[1])  # 0.1 and 0.2 s: no node within them
    assert m.fit_theta[-1] > 99.0
    doc = res.to_json()
    assert doc["models"]["gymnasium_rig"]["rmse_x"][0] is None
    assert any("shorter than one frame" in n for n in doc["notes"])
    json.dumps(doc, allow_nan=False)


def test_bad_input(clean_episodes):
    other = simulate_episode(duration=3.0, rig=dict(RIG, mass_cart_kg="0.9"), source="other.mcap")
    with pytest.raises(S2RError, match="different rigs"):
        check_same_rig([clean_episodes[0], other])
    with pytest.raises(S2RError, match="different rigs"):
        compare_models([clean_episodes[0], other], (gymnasium_model(),))
    short = simulate_episode(duration=1.0, source="short.mcap")
    with pytest.raises(S2RError, match="too little data"):
        compare_models([short], (gymnasium_model(),))
    with pytest.raises(S2RError, match="too little data"):
        compare_models([simulate_episode(duration=2.5, source="s.mcap")], (gymnasium_model(),), stride_s=None)
    with pytest.raises(S2RError, match="given twice"):
        compare_models(clean_episodes, (gymnasium_model(), gymnasium_model()))
    with pytest.raises(S2RError, match="horizons"):
        compare_models(clean_episodes, (gymnasium_model(),), horizons=(0.0, 1.0))


def _write_log(path, episode: Episode):
    from s2r_sysid.logio.writer import LogWriter

    t0 = 1_700_000_000 * 10**9
    with LogWriter(path, rig=dict(episode.rig)) as log:
        log.start_episode(t0, "test")
        for tc, uc, tm, x, th in zip(episode.t_cmd, episode.u, episode.t_meas, episode.x, episode.theta):
            log.measurement(t0 + int(round(tm * 1e9)), float(x), float(th))
            log.command(t0 + int(round(tc * 1e9)) + 1000, float(uc))
        log.end_episode(t0 + int(round(episode.t_meas[-1] * 1e9)) + 2000, "end")
    return path


def test_cli_json_keys_plots_and_config(clean_episodes, tmp_path, capsys):
    logs = [str(_write_log(tmp_path / f"log{i}.mcap", ep)) for i, ep in enumerate(clean_episodes)]
    fit = str(fit_result(TRUTH, ()).write(tmp_path / "identified.json"))
    out_json = tmp_path / "out" / "cmp.json"
    plots = tmp_path / "plots"
    rc = main(["compare", *logs, "--params", fit, "--json", str(out_json), "--plots", str(plots),
               "--horizons", "0.1,0.5,1"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "RMSE x (mm)" in text and "ranking at 1 s" in text
    doc = json.loads(out_json.read_text())
    assert set(doc["models"]) == {"gymnasium", "gymnasium_rig", "nominal", "identified"}
    for m in doc["models"].values():
        assert {"horizons_s", "rmse_x", "rmse_theta", "fit_percent", "note"} <= set(m)
        assert set(m["fit_percent"]) == {"x", "theta"}
        assert m["horizons_s"] == [0.1, 0.5, 1.0] and len(m["rmse_x"]) == 3 and len(m["fit_percent"]["theta"]) == 3
        assert len(m["kstep"]["rmse_x"]) == len(m["kstep"]["t_s"]) > 0
    assert sorted(doc["logs"]) == sorted(logs) and isinstance(doc["windows"], int) and doc["windows"] > 3
    assert doc["ranking"][0] in ("gymnasium_rig", "identified")
    assert doc["models"]["identified"]["fit_percent"]["x"][-1] > 99.9
    pngs = sorted(plots.glob("*.png"))
    assert len(pngs) >= 4 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert any(p.name.startswith("compare_window_") for p in pngs)
    assert (plots / "compare.config.json").is_file() and (out_json.parent / "cmp.json.config.json").is_file()
    cfg = json.loads((plots / "compare.config.json").read_text())
    assert cfg["command"] == "compare" and cfg["config"]["params"] == fit


def test_cli_errors_are_one_line(tmp_path, capsys):
    rc = main(["compare", str(tmp_path / "missing.mcap")])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("s2r-sysid: error:") and "\n" not in err
    with pytest.raises(S2RError, match="no log files"):
        run_compare(CompareConfig(logs=()))


def test_theta_on_the_circle_does_not_count_whole_turns(clean_episodes):
    """A prediction a whole turn ahead is where the pole is: the circle RMSE ignores the
    2 pi, the plain RMSE counts it; an error of a half turn and more wraps to its rest."""
    import numpy as np

    from s2r_sysid.diagnose.compare import score_errors
    from s2r_sysid.identify.score import WindowErrors

    res = compare_models(clean_episodes, standard_models(clean_episodes), horizons=(0.5, 1.0))
    w = res.windows
    e = np.where(np.repeat(w.mask[..., None], 2, axis=-1), 0.0, np.nan)
    t_rel = w.t - w.t[:, :1]
    late = t_rel > 0.5
    e[..., 1] = np.where(late & w.mask, 2 * np.pi + 0.01, e[..., 1])  # a turn and 10 mrad ahead
    s = score_errors(w, WindowErrors(e, t_rel, np.zeros((w.n, 4))), (0.5, 1.0), period=res.frame_period_s)
    share = np.sum(late & w.mask) / np.sum(w.mask)
    assert s["rmse_theta_circle"][0] == 0.0 and s["rmse"][0, 1] == 0.0  # nothing before 0.5 s
    assert s["rmse_theta_circle"][1] == pytest.approx(0.01 * math.sqrt(share), rel=1e-6)
    assert s["rmse"][1, 1] == pytest.approx((2 * np.pi + 0.01) * math.sqrt(share), rel=1e-6)
    e[..., 1] = np.where(late & w.mask, -3 * np.pi / 2, e[..., 1])  # three quarters back: a quarter ahead
    s = score_errors(w, WindowErrors(e, t_rel, np.zeros((w.n, 4))), (0.5, 1.0), period=res.frame_period_s)
    assert s["rmse_theta_circle"][1] == pytest.approx(np.pi / 2 * math.sqrt(share), rel=1e-6)
    # the scores carry it; up to a half turn of error it is the plain RMSE
    best = res.model("gymnasium_rig")
    assert best.rmse_theta_circle == pytest.approx(best.rmse_theta, rel=1e-12)
    assert res.to_json()["models"]["gymnasium"]["rmse_theta_circle"] == list(res.model("gymnasium").rmse_theta_circle)


def test_stretch_sets_the_initial_state_fit_and_the_open_loop_rmse(clean_episodes):
    """``--stretch``: 0.12 s at 50 Hz is 6 intervals; the open-loop RMSE counts only the
    nodes after them (errors put on the stretch alone leave it at 0); bad values get one
    line naming the flag (the CLI's: ``test_cli_inputs``); the resolved config carries it."""
    import numpy as np

    from s2r_sysid.diagnose.compare import score_errors
    from s2r_sysid.identify.score import WindowErrors

    res = compare_models(clean_episodes, (gymnasium_model(),), horizons=(0.12, 0.42), stretch_s=0.12)
    assert res.n_init == 6 and res.to_json()["n_init"] == 6
    g = res.model("gymnasium")
    assert len(g.rmse_open_x) == 2 and g.rmse_open_x[1] > g.rmse_x[1]  # a wrong model: errors grow after it
    assert math.isnan(g.rmse_open_x[0])  # no open-loop node by 0.12 s
    w = res.windows
    e = np.where(np.repeat(w.mask[..., None], 2, axis=-1), 0.0, np.nan)
    e[:, 1:7] = 1.0  # error on the stretch's nodes only
    s = score_errors(w, WindowErrors(e, w.t - w.t[:, :1], np.zeros((w.n, 4))), (0.42,),
                     period=res.frame_period_s, n_init=6)
    assert s["rmse_open"][0, 0] == 0.0 and s["rmse"][0, 0] > 0.4
    with pytest.raises(S2RError, match=r"--stretch 0.5: must be in \(0, 0.42\) s"):
        CompareConfig(logs=("a.mcap",), horizons=(0.12, 0.42), stretch_s=0.5)
    with pytest.raises(S2RError, match="--stretch 0.5"):
        compare_models(clean_episodes, (gymnasium_model(),), horizons=(0.42,), stretch_s=0.5)
    assert "open-loop nodes only (after the 6-frame initial stretch)" in res.format_table()
    assert set(res.to_json()["models"]["gymnasium"]["rmse_open_loop"]) == {"x", "theta"}
    from s2r_sysid.jsonio import to_jsonable

    assert to_jsonable(CompareConfig(logs=("a.mcap",), stretch_s=0.12))["stretch_s"] == 0.12  # the resolved config


def test_stretch_tilt_leans_the_initial_state_fit_on_the_stretch_end(clean_episodes):
    """``--stretch-tilt P``: stretch node k of 0..n weighs ((k+1)/(n+1))^P in the
    initial-state fit; a wrong model's forecast then changes, the known model's stays exact."""
    import numpy as np

    from s2r_sysid.identify.score import stretch_weights

    assert np.array_equal(stretch_weights(6, 0.0), np.ones(7))
    assert stretch_weights(6, 3.0)[-1] == 1.0 and stretch_weights(6, 3.0)[0] == pytest.approx(7.0**-3)
    kw = dict(horizons=(0.12, 0.42), stretch_s=0.12)
    models = (gymnasium_model(), gymnasium_rig_model(clean_episodes))
    flat = compare_models(clean_episodes, models, **kw)
    tilted = compare_models(clean_episodes, models, stretch_tilt=3.0, **kw)
    assert tilted.model("gymnasium").rmse_open_x[1] != flat.model("gymnasium").rmse_open_x[1]
    assert tilted.model("gymnasium_rig").rmse_open_x[1] < 1e-4
    assert tilted.to_json()["stretch_tilt"] == 3.0 and "tilted 3 toward the stretch's end" in tilted.format_table()


def test_max_gap_keeps_dropped_frames_out_of_the_windows(clean_episodes):
    """``--max-gap 1.5``: no scored window spans a dropped frame; by default (2.5) one
    dropped frame is spanned."""
    import dataclasses

    import numpy as np

    ep = clean_episodes[0]
    keep = np.ones(ep.t_meas.size, bool)
    keep[50::60] = False  # a dropped frame every 1.2 s
    gappy = dataclasses.replace(ep, t_meas=ep.t_meas[keep], x=ep.x[keep], theta=ep.theta[keep], fields={})
    longest = lambda r: float(np.max(np.diff(r.windows.t, axis=1)))  # noqa: E731
    default = compare_models([gappy], (gymnasium_model(),), horizons=(0.42,), stride_s=None)
    strict = compare_models([gappy], (gymnasium_model(),), horizons=(0.42,), stride_s=None, gap_factor=1.5)
    assert longest(default) > 0.035 and longest(strict) < 0.025
    assert strict.to_json()["max_gap_frames"] == 1.5 and "no window spanning an interval over 1.5" in \
        strict.format_table()
    with pytest.raises(S2RError, match=r"--max-gap 1.0: must be in \[1.2, 10\] frame periods"):
        compare_models([gappy], (gymnasium_model(),), horizons=(0.42,), gap_factor=1.0)


def test_a_rigs_recordings_and_deployments_are_one_rig():
    """``record`` and ``deploy`` write the program's name as the ``rig`` value: their logs of
    one rig go together (the loop's iteration 2 fits both; it was refused as "different
    rigs"), and two rigs that name themselves still differ."""
    from s2r_sysid.logio.contract import PROGRAM_RIG_LABELS

    rec = simulate_episode(duration=1.0, rig=dict(RIG, rig=PROGRAM_RIG_LABELS[1]), source="record.mcap")
    dep = simulate_episode(duration=1.0, rig=dict(RIG, rig=PROGRAM_RIG_LABELS[0]), source="deploy.mcap")
    check_same_rig([rec, dep])
    a = simulate_episode(duration=1.0, rig=dict(RIG, rig="rig A"), source="a.mcap")
    with pytest.raises(S2RError, match="different rigs: a.mcap has rig metadata rig=rig A"):
        check_same_rig([a, simulate_episode(duration=1.0, rig=dict(RIG, rig="rig B"), source="b.mcap")])
