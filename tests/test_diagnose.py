"""diagnose and validate on the virtual rig: an injected effect is found, a clean rig gets
nothing, bad input gets a clear message, the JSON follows s2r-diagnosis/1."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.diagnose.diagnose import diagnose_episodes
from s2r_sysid.diagnose.validate import ValidateConfig, run_validate
from s2r_sysid.effects import EXTENDED_EFFECTS, REQUIRED_EFFECTS, default_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate


def rig(tmp_path_factory, name, *, effects, overrides=None, duration=20.0, seed=7):
    path = tmp_path_factory.mktemp("diag") / f"{name}.mcap"
    simulate(RigConfig(out=path, preset="bench", experiment="mixed", duration=duration, seed=seed,
                       effects=effects, overrides=overrides or {}))
    return path


@pytest.fixture(scope="module")
def latency_log(tmp_path_factory):
    return rig(tmp_path_factory, "latency", effects="latency", overrides={"latency": 0.05})


#: the CLI diagnosis' candidates: the latency and the effect most like it (a motor lag
#: delays the response too; the two are the classic confusion). The whole catalogue is
#: diagnosed by test_validate_fast's clean rig and by ``validate`` and ``bench diagnose``;
#: the pair look-ahead by tests/test_outside.py and that clean rig.
CLI_CANDIDATES = "latency,motor_lag"


def test_diagnose_names_the_injected_effect(latency_log, tmp_path, capsys, monkeypatch):
    """The CLI diagnosis of a latency rig. Its report's "where" figures are asked for (base
    and final model) but not drawn: eight PNGs, seconds of matplotlib, that
    tests/test_report.py draws and checks through the same write_diagnosis_report."""
    from s2r_sysid.diagnose import plots

    asked = []
    monkeypatch.setattr(plots, "where_figures", lambda where, out_dir, *, prefix: asked.append((where.label, prefix))
                        or [])
    out_json = tmp_path / "diagnosis.json"
    report = tmp_path / "report"
    rc = main(["diagnose", str(latency_log), "--effects", CLI_CANDIDATES, "--json", str(out_json),
               "--report", str(report)])
    assert rc == 0
    doc = json.loads(out_json.read_text())
    assert doc["format"] == "s2r-diagnosis/1"
    assert set(doc) >= {"format", "heldout_error", "effects", "where"}
    assert set(doc["heldout_error"]) >= {"baseline", "final"}
    assert doc["selected"] == ["latency"]
    assert doc["heldout_error"]["final"] < 0.5 * doc["heldout_error"]["baseline"]
    names = [e["name"] for e in doc["effects"]]
    # every candidate is ranked, the selected one first
    assert names[0] == "latency" and sorted(names) == sorted(CLI_CANDIDATES.split(","))
    # the candidates of "all": the seven and the extended ones but the opt-in pole_inertia,
    # theta_offset and stribeck
    assert set(default_catalogue().all_names) == set(REQUIRED_EFFECTS + EXTENDED_EFFECTS) - {"pole_inertia",
                                                                                              "theta_offset",
                                                                                              "stribeck"}
    for e in doc["effects"]:
        assert set(e) >= {"name", "selected", "params", "heldout_error_without", "heldout_error_with"}
        assert e["selected"] == (e["name"] == "latency")
    assert abs(doc["effects"][0]["params"]["latency"] - 0.05) < 0.005
    assert doc["where"]["findings"]
    assert (report / "report.md").is_file() and (report / "report.html").is_file()
    assert (report / "shrink.png").is_file()
    assert asked == [("base", "where_base"), ("final", "where_final")]
    assert "latency" in capsys.readouterr().out


def test_too_little_heldout_data(latency_log):
    eps = read_log(latency_log).episodes
    short = replace(eps[0], t_meas=eps[0].t_meas[:40], x=eps[0].x[:40], theta=eps[0].theta[:40], fields={})
    with pytest.raises(S2RError, match="held-out"):
        diagnose_episodes(eps, heldout=[short], progress=None)


def test_logs_from_different_rigs(latency_log, tmp_path_factory):
    other = tmp_path_factory.mktemp("other") / "other.mcap"
    simulate(RigConfig(out=other, preset="ideal", experiment="swing", duration=10.0, seed=1))
    eps = read_log(latency_log).episodes + read_log(other).episodes
    with pytest.raises(S2RError, match="different rigs"):
        diagnose_episodes(eps, progress=None)


#: the single trial's candidates: the dry friction and the two effects most like it
VALIDATE_CANDIDATES = "cart_coulomb,cart_viscous,deadband"


def test_validate_fast(tmp_path, capsys, monkeypatch):
    """The fast withheld-effect check: one injected effect, one clean rig. The clean rig's
    whole-catalogue diagnosis is ``test_validate_fast_clean_rig`` (the same trial, a test
    of its own so that the two run in parallel); here it is asked for over the whole
    catalogue and answers with an error (a wrong answer, not the end of the run). The
    single trial chooses among the dry friction and the two effects most like it (the
    whole catalogue's attribution: ``validate`` itself, and
    test_diagnose_names_the_injected_effect's latency rig)."""
    from s2r_sysid.diagnose import diagnose as diagnose_mod

    asked = []
    real = diagnose_mod.diagnose_episodes

    def spy(*args, **kw):
        asked.append(kw.get("candidates"))
        if kw.get("candidates") is None:
            raise S2RError("the clean rig: test_validate_fast_clean_rig")
        return real(*args, **kw)

    monkeypatch.setattr(diagnose_mod, "diagnose_episodes", spy)
    out = tmp_path / "validate.json"
    res = run_validate(ValidateConfig(effects="cart_coulomb", trials=1, pairs=0, clean=1, slow=0, independent=0, conflict=0,
                                      stribeck=0, duration=15.0, candidates=VALIDATE_CANDIDATES,
                                      seed=2, json=str(out)), progress=None)
    # the single trial over the candidates, the clean rig over the whole catalogue (None)
    assert asked == [default_catalogue().resolve(VALIDATE_CANDIDATES), None]
    assert res.trials[1].kind == "clean" and "test_validate_fast_clean_rig" in res.trials[1].error
    assert res.single_accuracy == 1.0
    t = res.trials[0]
    assert abs(t.recovery["cart_coulomb"]) < 0.1
    # the logs' metadata were 3% off, and the fits' std still cover the injected truth
    cal = res.calibration()
    assert cal["count"] == 1 and cal["max"] <= 5.0, t.z
    # the whole-log fit's MJCF predicts about as well as the analytic model
    fid = res.mujoco_fidelity()
    assert fid["count"] == 1 and fid["worst_x"] <= 1.5 and fid["worst_theta"] <= 1.5, fid
    assert t.shrink > 0.5 and t.possible_shrink > 0.5
    doc = json.loads(out.read_text())
    assert doc["confusion"]["counts"] and doc["candidates"] == VALIDATE_CANDIDATES
    text = capsys.readouterr().out
    assert "injected (rows) against selected (columns)" in text
    assert f"candidates {VALIDATE_CANDIDATES} only; clean rigs over the whole catalogue" in text
    # the CLI flag; a candidate list without the injected effect is refused before any work
    assert main(["validate", "--effects", "cart_coulomb", "--candidates", "latency", "--duration", "15"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("s2r-sysid: error:")]
    assert len(err) == 1 and "candidates 'latency'" in err[0] and "missing cart_coulomb" in err[0], err


def test_validate_fast_clean_rig():
    """test_validate_fast's clean rig (trial 2 of seed 2: trial seed 2001, 15 s, metadata
    3% off), diagnosed over the whole catalogue: a rig without effects gets none (no false
    positive; a test of its own until issue 21), and the whole-log fit's MJCF predicts
    about as well as the analytic model."""
    from s2r_sysid.diagnose.validate import ValidateResult, run_trial

    cat = default_catalogue()
    t = run_trial("clean", (), {}, seed=2 * 1000 + 1, duration=15.0, experiment=ValidateConfig.experiment,
                  workers=2, cat=cat, metadata_error=ValidateConfig.metadata_error, candidates=None)
    assert not t.error and t.selected == () and t.correct, (t.selected, t.error)
    res = ValidateResult((t,), (), t.seconds)
    assert res.false_positive_rate == 0.0
    fid = res.mujoco_fidelity()
    assert fid["count"] == 1 and fid["worst_x"] <= 1.5 and fid["worst_theta"] <= 1.5, fid


def test_validate_plans_stribeck_trials_with_coulomb_controls():
    """Each Stribeck trial (a dip on dry friction) comes with a plain-Coulomb control; both
    are scored apart from the single-effect trials, and the table says whether the dip was
    named, reported as indistinguishable, or confused."""
    from s2r_sysid.diagnose.validate import Trial, ValidateResult, plan

    cat = default_catalogue()
    trials = plan(cat, (), trials=0, pairs=0, clean=0, rng=np.random.default_rng(0), stribeck=2)
    assert [t[:2] for t in trials] == [("stribeck", ("cart_coulomb", "stribeck")), ("coulomb", ("cart_coulomb",))] * 2
    for _, injected, values in trials:
        for e in injected:
            for name, (lo, hi) in cat.effect(e).typical.items():
                assert lo <= values[name] <= hi
    with pytest.raises(S2RError, match="--stribeck"):
        ValidateConfig(stribeck=-1)
    # mass trials: clean rigs, the logs' cart mass 20% high then low
    assert plan(cat, (), trials=0, pairs=0, clean=0, rng=np.random.default_rng(0), mass=2) == [
        ("mass", (), {"mass_cart_kg": 1.2}), ("mass", (), {"mass_cart_kg": 0.8})]

    def trial(kind, injected, selected, correct, alternatives=None):
        return Trial(kind, injected, {}, selected, correct, {}, 1.0, 0.5, 0.4, 1.0,
                     alternatives=alternatives or {})

    res = ValidateResult((trial("stribeck", ("cart_coulomb", "stribeck"), ("cart_coulomb", "stribeck"), True),
                          trial("stribeck", ("cart_coulomb", "stribeck"), ("cart_coulomb",), False,
                                {"cart_coulomb": ("stribeck",)}),
                          trial("coulomb", ("cart_coulomb",), ("cart_coulomb",), True)), ("cart_coulomb",), 1.0)
    assert res.stribeck_accuracy == 0.5 and res.stribeck_named_or_ambiguous == 1.0 and res.coulomb_not_confused == 1.0
    text = res.table()
    assert "stribeck:cart_coulomb+stribeck" in text and "coulomb:cart_coulomb" in text
    assert "Stribeck rigs with stribeck named" in text and "stribeck not confused" in text
    rows, cols, m = res.confusion()
    assert "stribeck" in cols and m[rows.index("stribeck:cart_coulomb+stribeck"), cols.index("stribeck")] == 1


@pytest.mark.parametrize("improvement, p, said", [(0.08, 0.2, True), (0.02, 0.001, True), (0.08, 0.001, False),
                                                  (0.02, 0.2, False), (-0.01, 0.001, False)])
def test_a_refinement_the_data_neither_show_nor_exclude_is_reported(improvement, p, said):
    """stribeck refines cart_coulomb: added to a final model with cart_coulomb, a gain that
    passes one of the two tests but not both is reported as not distinguishable (nested);
    both tests passed would have selected it, neither says nothing."""
    from s2r_sysid.diagnose.select import CandidateScore, SelectionCriterion, Step, _nested_alternatives

    cat = default_catalogue()
    assert cat.effect("stribeck").refines == "cart_coulomb"
    final = ("cart_coulomb",)
    steps = [Step((), 0.2, {"cart_coulomb": CandidateScore(0.01, 0.95, 1e-20)}, "cart_coulomb", True),
             Step(final, 0.01, {"stribeck": CandidateScore(0.01 * (1 - improvement), improvement, p),
                                "cart_viscous": CandidateScore(0.0099, 0.01, 0.3)}, None, False)]
    lines = []
    out = _nested_alternatives(final, steps, cat, SelectionCriterion(), {}, lines.append)
    assert bool(out) == said and len(lines) == int(said)
    if said:
        alt = out["cart_coulomb"]["stribeck"]
        assert alt.nested and alt.p_value == p and "cannot tell cart_coulomb with stribeck" in lines[0]
    # not a refinement of anything selected: nothing
    assert _nested_alternatives(("latency",), [replace(steps[1], current=("latency",))], cat, SelectionCriterion(),
                                {}, lines.append) == {}


# The reference study's rigs (issue 8: 0.3-0.5 s frames, a frame of latency, a drifting
# gyro; the slow, spiky rig with a 75-80 ms dead time and dry friction) are diagnosed by
# the benchmark, full catalogue, with their answers checked against the injected truth:
# ``s2r-sysid bench diagnose --preset study`` and ``--preset slow`` (issue 21 moved them
# there from this file, where they took 5 of make test's 12 minutes).


def test_folds_deal_the_long_episodes_apart():
    """A mixed log of two long swings and many short balance attempts: dealt by index,
    both swings fell into one fold (the other held 5 windows and the trial failed); dealt
    longest first to the emptier fold, each fold gets one swing."""
    from s2r_sysid.diagnose.select import make_folds
    from tests.conftest import simulate_episode

    eps = [simulate_episode(seed=0, index=0, duration=20.0)]
    eps += [simulate_episode(seed=i, index=i, duration=0.7) for i in range(1, 12)]
    eps += [simulate_episode(seed=12, index=12, duration=20.0)]
    folds = make_folds(eps, (), k=2, horizon=0.5)
    longs = [sum(ep.duration > 10 for ep in f.train) for f in folds]
    assert longs == [1, 1]
    assert min(f.test.n for f in folds) >= 30


def test_selection_fits_skip_only_the_metrics_they_never_read():
    """The selection's fits skip the train RMSE (``metrics=False``: 7-8% of a
    diagnosis' CPU, read by nothing); values and uncertainties are those of the full fit."""
    import math

    from s2r_sysid.diagnose.select import selection_fit_options
    from s2r_sysid.identify.fit import fit_episodes
    from tests.conftest import simulate_episode

    assert selection_fit_options().metrics is False
    opts = replace(selection_fit_options(max_windows=6), effects=("cart_viscous",), robust=False,
                   max_iter=10)
    eps = [simulate_episode(seed=3, index=0, duration=4.0)]
    lean = fit_episodes(eps, options=opts, progress=None)
    full = fit_episodes(eps, options=replace(opts, metrics=True), progress=None)
    assert lean.values == full.values
    assert [(p.name, p.std) for p in lean.result.params] == [(p.name, p.std) for p in full.result.params]
    assert math.isnan(lean.result.train_rmse.x) and math.isfinite(full.result.train_rmse.x)
