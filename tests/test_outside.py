"""Effects outside the catalogue and effects that help only together: the where-analysis'
dependence regression, the pair look-ahead, and ``validate --outside``'s scoring."""

from __future__ import annotations

import io

import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.effects.base import Effect, EffectKind
from s2r_sysid.params import Parameter
from s2r_sysid.rig.run import RigConfig

# --- dry friction, and two candidates that explain it only together ----------------------
#
# The rig has dry friction c tanh(v / 0.01). Candidate A is half a dry friction welded to a
# constant push K times as strong, -a (tanh(v / 0.01) + K); candidate B the same half with
# the push the other way, -b (tanh(v / 0.01) - K). Alone, any friction a candidate adds
# comes with a steady push of K a that drives the cart off its swing, so alone it can
# explain little of the friction; together, a = b = c / 2, the pushes cancel and the
# frictions add up to the rig's exactly. (A spring in place of the push would not do: a
# spring alone mimics about 10% of a dry friction's effect on these swings.)

K = 10.0
V_S = 0.01


def _half_a(ops, s, p):
    return -p["half_a"] * (ops.tanh(s[1] / V_S) + K)


def _half_b(ops, s, p):
    return -p["half_b"] * (ops.tanh(s[1] / V_S) - K)


def _par(name, unit, low, high, effect, scale=500.0):
    return Parameter(name, unit, 0.0, low, high, name, effect=effect, off_value=0.0, scale=scale)


HALF_A = Effect("half_a", EffectKind.DYNAMICS, "half a dry friction and a steady push toward -x",
                (_par("half_a", "N", -2.0, 2.0, "half_a", 0.2),), cart_force=_half_a)
HALF_B = Effect("half_b", EffectKind.DYNAMICS, "half a dry friction and a steady push toward +x",
                (_par("half_b", "N", -2.0, 2.0, "half_b", 0.2),), cart_force=_half_b)


def _log(tmp_path_factory, name, *, effects, overrides, duration=30.0, seed=3, plug=None, experiment="swing"):
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import simulate

    path = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    cat = builtin_catalogue().with_effect(plug) if plug is not None else None
    cfg = RigConfig(out=path, preset="bench", experiment=experiment, duration=duration, seed=seed,
                    overrides=overrides, effects=effects, catalogue=cat)
    res = simulate(cfg)
    return res, read_log(path).episodes


@pytest.fixture(scope="module")
def dry_episodes(tmp_path_factory):
    """A bench rig with 0.3 N of dry friction, 30 s of swings (read-only: both tests'
    selections take copies)."""
    return _log(tmp_path_factory, "dry", effects="cart_coulomb", overrides={"cart_coulomb": 0.3})[1]


def test_pair_needed_when_neither_alone_is_significant(dry_episodes):
    from s2r_sysid.diagnose.select import forward_selection

    episodes = dry_episodes
    cat = builtin_catalogue().with_effect(HALF_A).with_effect(HALF_B)
    out = io.StringIO()
    sel = forward_selection(episodes, catalogue=cat, candidates=("half_a", "half_b"), workers=2, seed=0,
                            progress=out)
    single = sel.steps[0]
    print(out.getvalue())
    for name in ("half_a", "half_b"):
        c = single.candidates[name]
        print(f"{name} alone: improvement {100 * c.improvement:+.2f}%, p={c.p_value:.3g}")
        assert not (c.improvement >= 0.05 and c.p_value < 0.01), (name, c)
    assert set(sel.selected) == {"half_a", "half_b"}
    (pn,) = sel.pairs_needed
    tog = pn["together"]
    print(f"together: improvement {100 * tog.improvement:+.2f}%, p={tog.p_value:.3g}, level {pn['level']:.3g}")
    assert tog.improvement >= 0.05 and tog.p_value < pn["level"]
    assert "a pair was needed" in out.getvalue()
    assert sel.pairs_needed_text()[0].startswith("a pair was needed: half_a and half_b together")
    assert "structure" in pn["note"]
    vals = sel.final.mean_values()
    # the pushes cancel, the halves add up to the rig's friction: a = b ~ 0.3 / 2 N
    print("fitted", {k: vals[k] for k in ("half_a", "half_b")})
    assert vals["half_a"] + vals["half_b"] == pytest.approx(0.3, rel=0.35)
    assert vals["half_a"] == pytest.approx(vals["half_b"], rel=0.1)


def _overflowing_force(ops, s, p):
    # a plug-in that overflows whatever its strength: every fit with it gives NaN
    return p["overflow"] * 0.0 + 1e3 * ops.exp(200.0 * (s[0] * s[0] - 0.0025))


OVERFLOW = Effect("overflow", EffectKind.DYNAMICS, "a force that overflows",
                  (_par("overflow", "N", -1.0, 1.0, "overflow", 0.1),), cart_force=_overflowing_force)


def test_a_candidate_whose_fit_fails_does_not_end_the_diagnosis(dry_episodes):
    """One candidate's fit giving NaN (a validate trial met it at one window) is scored as
    infinitely bad and said so; the diagnosis goes on and finds the rig's effect."""
    import math

    from s2r_sysid.diagnose.select import forward_selection

    episodes = dry_episodes
    cat = builtin_catalogue().with_effect(OVERFLOW)
    out = io.StringIO()
    # at most 40 windows a fit (the log has 59): the rig's 0.3 N dry friction is still plain
    sel = forward_selection(episodes, catalogue=cat, candidates=("overflow", "cart_coulomb"), workers=2, seed=0,
                            progress=out, max_windows=40)
    assert sel.selected == ("cart_coulomb",)
    first = sel.steps[0].candidates["overflow"]
    assert math.isinf(first.heldout_error_with) and first.p_value == 1.0
    assert "the fit of overflow on fold 1 failed" in out.getvalue()
    assert "NaN or overflow" in out.getvalue()
