"""Rig metadata are measurements, not truths (issue 8, part 1).

A builder's scale is a few per cent off. The fit takes the metadata as priors (5% for
masses and force, 2% for lengths), combines logs whose metadata agree within that, and
refuses, in one line naming both values and the ways out, logs that disagree further.
On a rig with a pure dead time and metadata 2-4% off, the fit must find the dead time
and no motor lag (held fixed, those metadata turned 51 ms into 47 ms + 4 ms of lag).
"""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.fit import fit_episodes
from s2r_sysid.identify.priors import Prior, metadata_priors, parse_priors, read_rig_metadata
from s2r_sysid.identify.result import read_fit
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate

CAT = builtin_catalogue()


@pytest.fixture(scope="module")
def deadtime(tmp_path_factory):
    """A bench rig with only a 51 ms dead time, its masses and length measured 2-4% off."""
    path = tmp_path_factory.mktemp("priors") / "dead.mcap"
    res = simulate(RigConfig(out=path, preset="bench", effects="latency", overrides={"latency": 0.051},
                             duration=60.0, seed=1, metadata_error=0.03))
    return path, read_log(path), res.truth


def with_rig(episodes, source, **rig):
    return [dataclasses.replace(ep, source=source, rig={**ep.rig, **{k: str(v) for k, v in rig.items()}})
            for ep in episodes]


def test_metadata_error_perturbs_only_the_hand_measured_keys(deadtime):
    _, log, truth = deadtime
    rig = log.episodes[0].rig
    errs = [float(rig[k]) / truth[n] - 1 for k, n in (("mass_cart_kg", "mass_cart"), ("mass_pole_kg", "mass_pole"),
                                                      ("pole_length_m", "pole_length"))]
    assert all(0.001 < abs(e) < 0.1 for e in errs), errs
    assert float(rig["truth_mass_cart"]) == truth["mass_cart"]
    assert float(rig["track_half_length_m"]) == 0.4


def test_parse_priors_forms_and_errors():
    got = parse_priors(["mass_cart=0.62+-0.03", "mass_pole=0.1+-5%,pole_length=0.5±0.01"], catalogue=CAT)
    assert got["mass_cart"] == Prior(0.62, 0.03, "--prior")
    assert got["mass_pole"].std == pytest.approx(0.005)
    assert got["pole_length"].mean == 0.5
    for bad, words in [("mass_cart=0.62", "NAME=VALUE+-STD"), ("mass_cart=abc+-1", "numbers"),
                       ("mass_cart=0.6+-0", "positive"), ("mass_cart=-1+-0.1", "outside its bounds"),
                       ("mass_kart=0.6+-0.1", "unknown parameter")]:
        with pytest.raises(S2RError, match=re.escape(words)):
            parse_priors([bad], catalogue=CAT)
    with pytest.raises(S2RError, match="given twice"):
        parse_priors(["mass_cart=0.6+-0.1", "mass_cart=0.7+-0.1"], catalogue=CAT)


def test_metadata_of_one_rig_combine_and_of_two_rigs_refuse(deadtime):
    _, log, _ = deadtime
    a = with_rig(log.episodes[:3], "a.mcap", mass_cart_kg=0.621)
    b = with_rig(log.episodes[3:6], "b.mcap", mass_cart_kg=0.619)
    priors, notes = metadata_priors(a + b)
    assert priors["mass_cart"].mean == pytest.approx(0.620)
    assert priors["mass_cart"].std == pytest.approx(0.05 * 0.620)
    assert any("taken as one rig" in n and "0.619-0.621" in n for n in notes)
    c = with_rig(log.episodes[3:6], "c.mcap", mass_cart_kg=0.75)
    with pytest.raises(S2RError) as exc:
        metadata_priors(a + c)
    msg = str(exc.value)
    assert "\n" not in msg and "a.mcap" in msg and "c.mcap" in msg and "0.621" in msg and "0.75" in msg
    assert "--prior mass_cart" in msg and "--fix mass_cart" in msg and "--rig-metadata" in msg
    # a stated value replaces the disagreeing records
    priors, _ = metadata_priors(a + c, skip={"mass_cart"})
    assert "mass_cart" not in priors
    priors, _ = metadata_priors(a + c, override={"mass_cart_kg": 0.7})
    assert priors["mass_cart"].mean == 0.7 and set(priors) == {"mass_cart"}


def test_rig_metadata_file_errors(tmp_path):
    p = tmp_path / "rig.json"
    p.write_text(json.dumps({"rig": {"mass_cart_kg": 0.62, "pole_length_m": 0.5}}))
    assert read_rig_metadata(p)["mass_cart_kg"] == 0.62
    p.write_text(json.dumps({"mass_cart_kg": "heavy"}))
    with pytest.raises(S2RError, match="mass_cart_kg"):
        read_rig_metadata(p)
    with pytest.raises(S2RError, match="not found"):
        read_rig_metadata(tmp_path / "missing.json")


def test_pure_dead_time_with_metadata_off_is_found_as_latency(deadtime):
    _, log, truth = deadtime
    # an even, seeded subsample of 60 of the log's 97 windows: the same answer as all of
    # them (latency 50.93 ms, no motor lag, the same masses and std) at half the CPU
    out = fit_episodes(log.episodes, effects="all", progress=None, max_windows=60)
    v, res = out.values, out.result
    # held fixed, these metadata gave 47 ms + 3.9 ms of motor lag; as priors, the dead time
    assert abs(v["latency"] - 0.051) < 0.0015, v["latency"]
    assert v["motor_tau"] < 0.001, v["motor_tau"]
    # the masses are priors, not fixed, and their std covers the truth
    for name in ("mass_cart", "mass_pole"):
        p = res.param(name)
        assert p.prior is not None and not p.fixed
        assert abs(p.value - truth[name]) <= 2 * p.std, (name, p.value, p.std, truth[name])
    # the ratio comes from the data, not from the (inconsistent) metadata
    share = v["mass_pole"] / (v["mass_pole"] + v["mass_cart"])
    assert abs(share / (truth["mass_pole"] / (truth["mass_pole"] + truth["mass_cart"])) - 1) < 0.02
    cart = res.param("mass_cart")
    assert abs(cart.value - truth["mass_cart"]) < 0.5 * abs(cart.prior.mean - truth["mass_cart"])
    assert res.std_method == "cluster"


def test_fit_cli_prior_and_bad_priors(deadtime, tmp_path, capsys):
    path, _, _ = deadtime
    out = tmp_path / "fit"
    rc = main(["fit", str(path), "--effects", "latency", "--prior", "mass_cart=0.8+-1%",
               "--out", str(out)])
    assert rc == 0
    res = read_fit(out / "identified.json")
    cart = res.param("mass_cart")
    assert cart.prior.source == "--prior" and cart.prior.std == pytest.approx(0.008)
    assert abs(cart.value - 0.8) < 0.02
    doc = json.loads((out / "identified.json").read_text())
    assert doc["std_method"] == "cluster" and doc["params"]["mass_cart"]["prior"]["mean"] == 0.8
    capsys.readouterr()
    for args, words in [(["--prior", "mass_cart=0.8"], "NAME=VALUE"),
                        (["--prior", "mass_cart=99+-1"], "outside its bounds"),
                        (["--prior", "mass_cart=0.8+-1%", "--fix", "mass_cart=0.8"], "conflict"),
                        (["--prior", "motor_tau=0.01+-0.001"], "not in --effects"),
                        (["--rig-metadata", str(tmp_path / "none.json")], "not found")]:
        rc = main(["fit", str(path), "--effects", "latency", "--out", str(tmp_path / "bad"), *args])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and words in err and len(err.splitlines()) == 1, (args, err)
    assert not (tmp_path / "bad").exists()


def test_nan_model_gives_one_line_naming_values_and_window(deadtime):
    from s2r_sysid.identify import scipy_fit
    from s2r_sysid.identify.identifiability import analyse

    _, log, _ = deadtime
    out = fit_episodes(log.episodes, effects="latency", progress=None, max_windows=20)
    prob = out.problem
    r, jp, jz = scipy_fit.jacobian_blocks(prob, out.xi, prob.zeta_of(out.states, out.values))
    r = r.copy()
    r[3, 5] = np.nan
    with pytest.raises(S2RError, match=r"NaN or overflow in window 3 .*latency=") as exc:
        analyse(prob, r, jp, jz, out.values)
    assert "\n" not in str(exc.value)
