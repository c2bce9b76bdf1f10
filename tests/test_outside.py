"""Effects outside the catalogue and effects that help only together: the where-analysis'
dependence regression, the pair look-ahead, and ``validate --outside``'s scoring."""

from __future__ import annotations

import io

import pytest

from s2r_sysid.effects import builtin_catalogue
from s2r_sysid.effects.base import Effect, EffectKind
from s2r_sysid.params import Parameter
from s2r_sysid.rig.run import RigConfig

# --- dry friction, and two springs that explain it only together -------------------------
#
# The rig has dry friction c tanh(v / 0.01). Candidate A is a spring whose anchor moves
# S0 ahead of the cart's motion, -k_a (x + S0 tanh(v / 0.01)); candidate B a plain spring
# -k_b x. Position and the sign of the velocity are nearly orthogonal (x and v are in
# quadrature), so either spring alone explains about S0^2 / var(x) of the friction (~1%);
# together, k_a = -k_b = c / S0, they are the friction exactly.

S0 = 0.0005
V_S = 0.01


def _spring_a(ops, s, p):
    return -p["spring_a"] * (s[0] + S0 * ops.tanh(s[1] / V_S))


def _spring_b(ops, s, p):
    return -p["spring_b"] * s[0]


def _par(name, unit, low, high, effect):
    return Parameter(name, unit, 0.0, low, high, name, effect=effect, off_value=0.0, scale=500.0)


SPRING_A = Effect("spring_a", EffectKind.DYNAMICS, "a spring anchored S0 ahead of the motion",
                  (_par("spring_a", "N/m", -2000.0, 2000.0, "spring_a"),), cart_force=_spring_a)
SPRING_B = Effect("spring_b", EffectKind.DYNAMICS, "a spring to the centre",
                  (_par("spring_b", "N/m", -2000.0, 2000.0, "spring_b"),), cart_force=_spring_b)


def _log(tmp_path_factory, name, *, effects, overrides, duration=30.0, seed=3, plug=None, experiment="swing"):
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.rig.run import simulate

    path = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    cat = builtin_catalogue().with_effect(plug) if plug is not None else None
    cfg = RigConfig(out=path, preset="bench", experiment=experiment, duration=duration, seed=seed,
                    overrides=overrides, effects=effects, catalogue=cat)
    res = simulate(cfg)
    return res, read_log(path).episodes


def test_pair_needed_when_neither_alone_is_significant(tmp_path_factory):
    from s2r_sysid.diagnose.select import forward_selection

    _, episodes = _log(tmp_path_factory, "dry", effects="cart_coulomb", overrides={"cart_coulomb": 0.3})
    cat = builtin_catalogue().with_effect(SPRING_A).with_effect(SPRING_B)
    out = io.StringIO()
    sel = forward_selection(episodes, catalogue=cat, candidates=("spring_a", "spring_b"), workers=2, seed=0,
                            progress=out)
    single = sel.steps[0]
    print(out.getvalue())
    for name in ("spring_a", "spring_b"):
        c = single.candidates[name]
        print(f"{name} alone: improvement {100 * c.improvement:+.2f}%, p={c.p_value:.3g}")
        assert not (c.improvement >= 0.05 and c.p_value < 0.01), (name, c)
    assert set(sel.selected) == {"spring_a", "spring_b"}
    (pn,) = sel.pairs_needed
    tog = pn["together"]
    print(f"together: improvement {100 * tog.improvement:+.2f}%, p={tog.p_value:.3g}, level {pn['level']:.3g}")
    assert tog.improvement >= 0.05 and tog.p_value < pn["level"]
    assert "a pair was needed" in out.getvalue()
    assert sel.pairs_needed_text()[0].startswith("a pair was needed: spring_a and spring_b together")
    assert "structure" in pn["note"]
    vals = sel.final.mean_values()
    # the two springs' positions cancel, leaving the friction: k_a S0 ~ 0.3 N
    print("fitted", {k: vals[k] for k in ("spring_a", "spring_b")})
    assert vals["spring_a"] * S0 == pytest.approx(0.3, rel=0.35)
    assert vals["spring_a"] == pytest.approx(-vals["spring_b"], rel=0.2)
