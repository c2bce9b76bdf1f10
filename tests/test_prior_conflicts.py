"""Prior conflicts (issue 25 §1): a fitted value far from what the user measured is a
finding, with a likely cause and the opt-in effect to try; none on a rig that matches."""

from __future__ import annotations

import json

import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.identify import FitOptions
from s2r_sysid.identify.conflicts import CONFLICT_SIGMAS, PriorConflict, prior_conflicts
from s2r_sysid.identify.fit import FitConfig, fit_episodes, format_table
from s2r_sysid.identify.priors import Prior
from s2r_sysid.identify.result import read_fit
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate
from tests.conftest import fit_result

#: A 0.48 m rod with a tip mass a third of its own: centre of mass at 0.30 m (1.25 L/2),
#: inertia about it 1.31 times the uniform rod's; the user writes down 0.48 m.
TIP = {"pole_length": 0.48, "pole_com_ratio": 1.25, "pole_gyration_ratio": 1.3125}
QUICK = dict(robust=False, max_windows=40, max_iter=60, seed=2, std_method="white")


def _episodes(tmp_path_factory, name, overrides, effects):
    path = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    simulate(RigConfig(out=path, preset="ideal", experiment="swing", duration=12.0, seed=3,
                       overrides=overrides, effects=effects))
    return read_log(path).episodes


@pytest.fixture(scope="module")
def tip_mass(tmp_path_factory):
    return _episodes(tmp_path_factory, "tip", TIP, "pole_inertia")


@pytest.fixture(scope="module")
def uniform(tmp_path_factory):
    return _episodes(tmp_path_factory, "uniform", {"pole_length": 0.48}, "none")


def test_tip_mass_is_a_conflict_on_the_pole_length_naming_pole_inertia(tip_mass):
    assert tip_mass[0].rig["pole_length_m"] in ("0.48", 0.48)  # the user's ruler, not the com
    out = fit_episodes(tip_mass, options=FitOptions(effects="none", **QUICK), progress=None)
    res = out.result
    # a uniform rod of 1.5 g / omega^2 ... the fit's length lands near 0.576 m
    assert res.param("pole_length").value > 0.55
    (c,) = [c for c in res.conflicts if c.name == "pole_length"]
    assert c.z > CONFLICT_SIGMAS and c.try_effect == "pole_inertia" and c.fix.startswith("pole_length=0.48")
    assert "non-uniform pole" in c.cause
    assert any(n.startswith("prior conflict: pole_length") for n in res.notes)
    assert "prior conflict: pole_length" in format_table(res)


def test_the_suggested_fit_recovers_the_tip_mass(tip_mass):
    out = fit_episodes(tip_mass, options=FitOptions(effects="pole_inertia", fixed={"pole_length": 0.48}, **QUICK),
                       progress=None)
    res = out.result
    assert res.param("pole_com_ratio").value == pytest.approx(1.25, rel=0.10)
    assert res.param("pole_gyration_ratio").value == pytest.approx(1.3125, rel=0.10)
    assert not res.conflicts


def test_a_uniform_pole_has_no_conflict(uniform):
    res = fit_episodes(uniform, options=FitOptions(effects="none", **QUICK), progress=None).result
    assert res.conflicts == ()
    assert not any(n.startswith("prior conflict") for n in res.notes)


def test_conflicts_round_trip_through_identified_json(tmp_path):
    res = fit_result({"pole_length": 0.58}, ())
    pe = res.param("pole_length")
    conflicted = pe._replace(prior=Prior(0.48, 0.0096, "rig metadata")) if hasattr(pe, "_replace") else None
    import dataclasses

    conflicted = dataclasses.replace(pe, prior=Prior(0.48, 0.0096, "rig metadata"), std=0.001)
    params = tuple(conflicted if p.name == "pole_length" else p for p in res.params)
    cs = prior_conflicts(params)
    assert [c.name for c in cs] == ["pole_length"] and cs[0].z == pytest.approx(0.10 / 0.0096)
    res = dataclasses.replace(res, params=params, conflicts=cs)
    path = res.write(tmp_path / "identified.json")
    doc = json.loads(path.read_text())
    assert doc["conflicts"][0]["name"] == "pole_length" and doc["conflicts"][0]["try_effect"] == "pole_inertia"
    assert read_fit(path).conflicts == cs
    # an older file without the key reads as no conflicts
    del doc["conflicts"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    assert read_fit(tmp_path / "old.json").conflicts == ()
    doc["conflicts"] = [{"name": "pole_length"}]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(S2RError, match="field 'conflicts'"):
        read_fit(tmp_path / "bad.json")


def test_within_the_threshold_is_no_conflict_and_an_effect_in_the_fit_is_not_suggested():
    import dataclasses

    res = fit_result({"pole_length": 0.50}, ("pole_inertia",))
    pe = res.param("pole_length")
    near = dataclasses.replace(pe, prior=Prior(0.48, 0.0096, "rig metadata"))  # z = 2.1
    assert prior_conflicts([near]) == ()
    far = dataclasses.replace(pe, value=0.58, prior=Prior(0.48, 0.0096, "rig metadata"))
    (c,) = prior_conflicts([far], effects=("pole_inertia",))
    assert c.try_effect is None and c.fix is None and "try --effects" not in c.describe()
    assert isinstance(c, PriorConflict)
    with pytest.raises(ValueError, match="sigmas"):
        prior_conflicts([far], sigmas=float("nan"))


def test_prior_and_fix_of_one_parameter_are_refused_before_any_work(tmp_path):
    with pytest.raises(S2RError, match="--prior mass_cart and --fix mass_cart"):
        FitConfig(logs=(str(tmp_path / "never-read.mcap"),), fix=(("mass_cart", 0.6),),
                  priors=(("mass_cart", 0.6, 0.03),))


def test_diagnose_names_pole_inertia_from_the_conflict(tip_mass, tmp_path):
    from s2r_sysid.diagnose.diagnose import diagnose_episodes, summary_text
    from s2r_sysid.diagnose.select import selection_fit_options

    # no catalogue candidates: the naming comes from the conflict trial alone
    d = diagnose_episodes(tip_mass, candidates=(), workers=1, progress=None,
                          fit_options=selection_fit_options(max_windows=60))
    assert d.selected == () and d.explained_by_conflict == ("pole_inertia",)
    (t,) = [t for t in d.conflicts if t.conflict.name == "pole_length"]
    assert t.params["pole_com_ratio"] == pytest.approx(1.25, rel=0.10)
    assert t.params["pole_gyration_ratio"] == pytest.approx(1.3125, rel=0.10)
    assert t.fixed["pole_length"] == pytest.approx(0.48) and not t.conflict_left
    doc = d.to_json()
    assert doc["explained_by_conflict"] == ["pole_inertia"] and doc["conflicts"][0]["trial"]["explains"]
    assert "named by a prior conflict: pole_inertia" in summary_text(d)
    from s2r_sysid.diagnose.report import diagnosis_report

    md, _ = diagnosis_report(tmp_path, doc)
    text = md.read_text()
    assert "named by a prior conflict" in text and "prior conflict: pole_length" in text


def test_a_uniform_pole_gives_diagnose_no_conflict(uniform):
    from s2r_sysid.diagnose.conflict_trials import conflict_trials
    from s2r_sysid.diagnose.select import SelectionCriterion, forward_selection, selection_fit_options
    from s2r_sysid.effects import default_catalogue

    opts = selection_fit_options(max_windows=60)
    sel = forward_selection(uniform, candidates=(), workers=1, progress=None, fit_options=opts)
    assert conflict_trials(sel, uniform, catalogue=default_catalogue(), fit_options=opts,
                           criterion=SelectionCriterion()) == ()


def test_validate_plans_tip_mass_trials_with_the_rod_formulas():
    import numpy as np

    from s2r_sysid.diagnose.validate import CONFLICT_TIP, ValidateConfig, plan, tip_mass
    from s2r_sysid.effects import default_catalogue

    assert tip_mass(0.25) == pytest.approx({"pole_com_ratio": 1.25, "pole_gyration_ratio": 1.3125})
    assert tip_mass(0.0) == {"pole_com_ratio": 1.0, "pole_gyration_ratio": 1.0}  # a uniform rod
    trials = plan(default_catalogue(), ("cart_viscous",), trials=1, pairs=0, clean=0, rng=np.random.default_rng(0),
                  conflict=2)
    con = [t for t in trials if t[0] == "conflict"]
    assert len(con) == 2 and all(t[1] == ("pole_inertia",) for t in con)
    for _, _, values in con:
        f = values["pole_com_ratio"] - 1.0
        assert CONFLICT_TIP[0] <= f <= CONFLICT_TIP[1] and values == pytest.approx(tip_mass(f))
    with pytest.raises(S2RError, match="--conflict"):
        ValidateConfig(conflict=-1)


def test_a_conflict_trial_is_right_when_diagnose_names_pole_inertia():
    from s2r_sysid.diagnose.validate import run_trial, tip_mass
    from s2r_sysid.effects import default_catalogue

    values = tip_mass(0.25)
    # one ordinary candidate keeps the diagnosis quick; pole_inertia is never a candidate
    t = run_trial("conflict", ("pole_inertia",), values, seed=3, duration=12.0, experiment="swing", workers=1,
                  cat=default_catalogue(), metadata_error=0.0, candidates=("cart_viscous",))
    assert t.correct, (t.selected, t.recovery, t.finding)
    assert t.selected == ("pole_inertia",) and "prior conflict: pole_length" in t.finding
    assert all(abs(r) <= 0.10 for r in t.recovery.values())
