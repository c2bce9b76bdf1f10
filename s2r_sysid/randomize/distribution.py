"""The domain-randomisation distribution (``s2r-dr/1``), one documented file.

The shipped default is ``s2r_sysid/data/randomize.json`` (documented in
``docs/randomize.md``); ``train --dr FILE`` replaces it and the file used is saved next to
the policy. Its fields:

``parameters``
    ``widen`` (factor on the fit's std), ``min_rel_spread`` (floor of the std as a
    fraction of the value), ``max_rel_spread`` (widening stops at this fraction of the
    value, or at the fit's own std where that is larger; absent: no cap),
    ``unidentified_rel_range`` (a parameter the fit marks not identifiable, or without a
    std, is sampled uniformly within this fraction of its value; one whose ratio the fit
    gives is drawn through it, ``RATIO_PARAMETERS``), ``clip_sigma`` (a normal draw is truncated at this many std) and ``overrides``:
    ``{name: {"low": L, "high": H}}`` absolute uniform ranges that win over the above.
``control_period``
    ``rel_spread``: the frame period of an episode is uniform within this fraction of the
    nominal one; ``jitter_s``: each frame's interval varies uniformly by this much.
``sensor_noise``
    ``x`` m and ``theta`` rad: ``[low, high]`` ranges of the Gaussian noise std, drawn per
    episode. ``from_fit``: ``[low, high]`` factors; around a fit that has a residual scale
    (``identified.json`` ``noise``) the ranges are these factors times that scale, channel
    by channel, instead of ``x`` and ``theta`` (which stay the ranges for a fit without it,
    and for models that are not fits).
``initial_state``
    ``low``/``high``: the four initial state variables are uniform in this range.

Every sample stays within the ``Parameter`` bounds of the catalogue (a draw outside them
is clipped to them), and a sample is a function of the generator only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.jsonio import read_json

FORMAT = "s2r-dr/1"
_TOP = ("format", "description", "parameters", "control_period", "sensor_noise", "initial_state")


def default_distribution_path() -> Path:
    """The shipped distribution file."""
    return Path(str(resources.files("s2r_sysid") / "data" / "randomize.json"))


def _num(where: str, v, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise S2RError(f"{where} = {v!r} must be a number in [{lo:g}, {hi:g}]")
    return float(v)


def _range(where: str, v, *, lo: float = 0.0, hi: float = math.inf) -> tuple[float, float]:
    if not (isinstance(v, (list, tuple)) and len(v) == 2):
        raise S2RError(f"{where} = {v!r} must be [low, high]")
    a, b = _num(f"{where}[0]", v[0], lo=lo, hi=hi), _num(f"{where}[1]", v[1], lo=lo, hi=hi)
    if a > b:
        raise S2RError(f"{where} = {v!r}: low > high")
    return a, b


@dataclass(frozen=True)
class Distribution:
    """The randomisation settings of one ``s2r-dr/1`` document (see the module docstring)."""

    widen: float = 2.0
    min_rel_spread: float = 0.05
    #: ``parameters.max_rel_spread``: widening never takes a std beyond this fraction of the
    #: value, or beyond the fit's own std where that is larger (``None``: no cap).
    max_rel_spread: float | None = None
    unidentified_rel_range: float = 0.5
    clip_sigma: float = 3.0
    overrides: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    period_rel_spread: float = 0.05
    jitter_s: float = 0.001
    noise_x: tuple[float, float] = (0.0, 0.001)
    noise_theta: tuple[float, float] = (0.0, 0.005)
    #: ``sensor_noise.from_fit``: factors on the fit's residual scale (``None``: the fixed ranges).
    noise_from_fit: tuple[float, float] | None = None
    init_low: float = -0.05
    init_high: float = 0.05
    source: str = "default"

    def __post_init__(self):
        object.__setattr__(self, "overrides", MappingProxyType(dict(self.overrides)))

    @classmethod
    def from_json(cls, doc, *, where: str = "distribution") -> Distribution:
        if not isinstance(doc, Mapping):
            raise S2RError(f"{where}: expected a JSON object, got {type(doc).__name__}")
        if doc.get("format") != FORMAT:
            raise S2RError(f"{where}: field 'format' is {doc.get('format')!r}, expected {FORMAT!r}")
        for k in doc:
            if k not in _TOP:
                raise S2RError(f"{where}: unknown field {k!r}; known: {', '.join(_TOP)}")

        def section(name):
            s = doc.get(name, {})
            if not isinstance(s, Mapping):
                raise S2RError(f"{where}: field {name!r} must be an object")
            return s

        par, per, noise, init = (section(n) for n in ("parameters", "control_period", "sensor_noise",
                                                      "initial_state"))
        d = cls()
        ov = par.get("overrides", {})
        if not isinstance(ov, Mapping):
            raise S2RError(f"{where}: field 'parameters.overrides' must be an object")
        overrides = {}
        for name, r in ov.items():
            if not isinstance(r, Mapping):
                raise S2RError(f"{where}: field 'parameters.overrides.{name}' must be {{low, high}}")
            overrides[name] = _range(f"{where}: parameters.overrides.{name}", [r.get("low"), r.get("high")],
                                     lo=-math.inf)
        return cls(
            widen=_num(f"{where}: parameters.widen", par.get("widen", d.widen), lo=0.0, hi=100.0),
            min_rel_spread=_num(f"{where}: parameters.min_rel_spread",
                                par.get("min_rel_spread", d.min_rel_spread), lo=0.0, hi=1.0),
            max_rel_spread=None if par.get("max_rel_spread") is None else _num(
                f"{where}: parameters.max_rel_spread", par.get("max_rel_spread"), lo=0.0, hi=10.0),
            unidentified_rel_range=_num(f"{where}: parameters.unidentified_rel_range",
                                        par.get("unidentified_rel_range", d.unidentified_rel_range),
                                        lo=0.0, hi=1.0),
            clip_sigma=_num(f"{where}: parameters.clip_sigma", par.get("clip_sigma", d.clip_sigma),
                            lo=0.1, hi=10.0),
            overrides=overrides,
            period_rel_spread=_num(f"{where}: control_period.rel_spread",
                                   per.get("rel_spread", d.period_rel_spread), lo=0.0, hi=0.5),
            jitter_s=_num(f"{where}: control_period.jitter_s", per.get("jitter_s", d.jitter_s), lo=0.0, hi=0.1),
            noise_x=_range(f"{where}: sensor_noise.x", noise.get("x", list(d.noise_x)), hi=1.0),
            noise_theta=_range(f"{where}: sensor_noise.theta", noise.get("theta", list(d.noise_theta)), hi=1.0),
            noise_from_fit=None if noise.get("from_fit") is None else _range(
                f"{where}: sensor_noise.from_fit", noise.get("from_fit"), hi=10.0),
            init_low=_num(f"{where}: initial_state.low", init.get("low", d.init_low), lo=-0.5, hi=0.5),
            init_high=_num(f"{where}: initial_state.high", init.get("high", d.init_high), lo=-0.5, hi=0.5),
            source=str(where),
        )

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "parameters": {"widen": self.widen, "min_rel_spread": self.min_rel_spread,
                           **({} if self.max_rel_spread is None else {"max_rel_spread": self.max_rel_spread}),
                           "unidentified_rel_range": self.unidentified_rel_range,
                           "clip_sigma": self.clip_sigma,
                           "overrides": {k: {"low": a, "high": b} for k, (a, b) in self.overrides.items()}},
            "control_period": {"rel_spread": self.period_rel_spread, "jitter_s": self.jitter_s},
            "sensor_noise": dict({"x": list(self.noise_x), "theta": list(self.noise_theta)},
                                 **({} if self.noise_from_fit is None else {"from_fit": list(self.noise_from_fit)})),
            "initial_state": {"low": self.init_low, "high": self.init_high},
        }


    def with_fit_noise(self, noise: tuple[float, float] | None) -> Distribution:
        """The sensor-noise ranges around a fit's residual scale ``noise`` ``(x m, theta rad)``:
        ``from_fit`` times it (clipped to 1), or this distribution as it is without
        ``from_fit`` or without ``noise``."""
        import dataclasses

        if self.noise_from_fit is None or noise is None:
            return self
        lo, hi = self.noise_from_fit
        nx, nt = (float(v) for v in noise)
        return dataclasses.replace(self, noise_x=(min(1.0, lo * nx), min(1.0, hi * nx)),
                                   noise_theta=(min(1.0, lo * nt), min(1.0, hi * nt)))


    def spread(self, value: float, std: float) -> float:
        """The std a parameter (or ratio) of fitted ``value`` +- ``std`` is drawn with:
        ``widen * std``, at most ``max_rel_spread * |value|`` unless ``std`` itself is larger
        (an ill-determined parameter is drawn with the std the fit gives it, not a multiple),
        at least ``min_rel_spread * |value|``."""
        s = self.widen * float(std)
        if self.max_rel_spread is not None:
            s = min(s, max(self.max_rel_spread * abs(value), float(std)))
        return max(s, self.min_rel_spread * abs(value))


def read_distribution(path=None) -> Distribution:
    """The distribution in ``path`` (default: the shipped file), with one-line errors."""
    p = Path(path) if path is not None else default_distribution_path()
    return Distribution.from_json(read_json(p, what="randomisation file"), where=str(p))


class ParamSpread(NamedTuple):
    """How one parameter is drawn: ``normal`` (mean, std) truncated at ``low``/``high``, or
    ``uniform`` over ``[low, high]``; ``fixed`` at ``mean``."""

    name: str
    kind: str
    mean: float
    std: float
    low: float
    high: float


#: A fit without a known mass or force determines only ratios (``identified.json`` ``ratios``,
#: ``identify.fit.RATIO_DEFS``): the dynamics in the normalised command are the same for any
#: common scale of the masses, the force and the friction coefficients. A parameter the fit
#: marks not identifiable whose ratio it gives (with a std) is drawn through that ratio:
#: ``{ratio name: (parameter, denominator)}``, the denominator ``mass_total`` (cart + pole) or
#: ``mass_pole``; ``mass_pole/mass_total`` sets ``mass_cart`` with ``mass_pole`` held at its
#: value (the scale the fit pinned). Drawing each of these parameters on its own, uniform
#: within ``unidentified_rel_range``, spread the ratios the fit had to 3% over a factor of 6.
RATIO_PARAMETERS: Mapping[str, tuple[str, str]] = MappingProxyType({
    "mass_pole/mass_total": ("mass_cart", "mass_pole"),
    "force_max/mass_total": ("force_max", "mass_total"),
    "cart_viscous/mass_total": ("cart_viscous", "mass_total"),
    "cart_coulomb/mass_total": ("cart_coulomb", "mass_total"),
    "pivot_damping/mass_pole": ("pivot_damping", "mass_pole"),
})


class RatioSpread(NamedTuple):
    """A ratio drawn in place of its ``parameter`` (``RATIO_PARAMETERS``): normal (mean, std)
    truncated at ``low``/``high``; the parameter is the ratio times ``denominator``."""

    name: str
    parameter: str
    denominator: str
    mean: float
    std: float
    low: float
    high: float


class EpisodeDraw(NamedTuple):
    """One episode's sample."""

    params: dict[str, float]
    control_period: float
    jitter_s: float
    noise_x: float
    noise_theta: float
    init_low: float
    init_high: float


@dataclass(frozen=True)
class Sampler:
    """Draws ``EpisodeDraw``s around a model's values (``spreads``) for a nominal period."""

    spreads: tuple[ParamSpread, ...]
    control_period: float
    distribution: Distribution
    effects: tuple[str, ...] = ()
    #: Ratios drawn in place of their parameters (``RATIO_PARAMETERS``), ``mass_pole/mass_total``
    #: first; their parameters' ``spreads`` are ``fixed`` (overwritten by the ratio's draw).
    ratios: tuple[RatioSpread, ...] = ()

    def sample(self, rng: np.random.Generator) -> EpisodeDraw:
        values = {}
        for s in self.spreads:
            if s.kind == "fixed":
                v = s.mean
            elif s.kind == "uniform":
                v = float(rng.uniform(s.low, s.high))
            else:
                v = float(np.clip(rng.normal(s.mean, s.std), s.low, s.high))
            values[s.name] = v
        bounds = {s.name: (s.low, s.high) for s in self.spreads}
        for r in self.ratios:
            ratio = float(np.clip(rng.normal(r.mean, r.std), r.low, r.high))
            if r.name == "mass_pole/mass_total":  # mass_cart from the pole's share of the total
                v = values["mass_pole"] * (1.0 - ratio) / ratio
            else:
                v = ratio * (values["mass_cart"] + values["mass_pole"] if r.denominator == "mass_total"
                             else values[r.denominator])
            values[r.parameter] = float(np.clip(v, *bounds[r.parameter]))
        d = self.distribution
        period = self.control_period * float(rng.uniform(1 - d.period_rel_spread, 1 + d.period_rel_spread))
        return EpisodeDraw(values, period, d.jitter_s, float(rng.uniform(*d.noise_x)),
                           float(rng.uniform(*d.noise_theta)), d.init_low, d.init_high)

    def to_json(self) -> dict:
        return {"control_period": self.control_period, "effects": list(self.effects),
                "distribution": self.distribution.to_json(),
                "parameters": {s.name: {"kind": s.kind, "mean": s.mean, "std": s.std,
                                        "low": s.low, "high": s.high} for s in self.spreads},
                "ratios": {r.name: {"parameter": r.parameter, "kind": "normal", "mean": r.mean, "std": r.std,
                                    "low": r.low, "high": r.high} for r in self.ratios}}


def make_sampler(values: Mapping[str, float], stds: Mapping[str, float | None], *, effects, control_period: float,
                 distribution: Distribution, catalogue=None,
                 identifiable: Mapping[str, bool] | None = None, fixed: tuple[str, ...] = (),
                 ratios: Mapping[str, tuple[float, float | None]] | None = None) -> Sampler:
    """A sampler around ``values`` (the model a policy is trained for).

    ``stds`` are the fit's standard deviations (``None``: not determined); parameters of
    effects that are off stay off (fixed at their off value); ``fixed`` names stay exact.
    ``ratios``: the fit's ``{name: (value, std)}`` (``identified.json`` ``ratios``); a
    parameter not identifiable (``identifiable`` false, or no std) whose ratio is there with
    a std is drawn through it (``RATIO_PARAMETERS``), its std widened and floored as a
    parameter's, and ``mass_pole`` is then held at its value.
    """
    from s2r_sysid.effects import default_catalogue

    cat = catalogue or default_catalogue()
    d = distribution
    for name in d.overrides:
        cat.parameter(name)  # a one-line error for an unknown name
    active = set(effects)
    ident = dict(identifiable or {})

    def unknown(name):
        sd = stds.get(name)
        return sd is None or not math.isfinite(sd) or not ident.get(name, True)

    by_ratio = {}  # parameter -> (ratio name, value, std)
    for rname, (rv, rsd) in dict(ratios or {}).items():
        target = RATIO_PARAMETERS.get(rname)
        if (target is None or rsd is None or not (math.isfinite(rv) and math.isfinite(rsd) and rv > 0)
                or target[0] in fixed or target[0] in d.overrides or not unknown(target[0])):
            continue
        by_ratio[target[0]] = (rname, float(rv), float(rsd))
    if "mass_cart" in by_ratio:  # the scale: mass_pole held where the fit pinned it
        fixed = tuple(fixed) + ("mass_pole",)
    ratio_spreads = []
    spreads = []
    for par in cat.parameters:
        v = float(values.get(par.name, par.nominal if (par.effect is None or par.effect in active) else par.off_value))
        lo, hi = par.lower, par.upper
        if par.effect is not None and par.effect not in active:
            spreads.append(ParamSpread(par.name, "fixed", par.off_value, 0.0, par.off_value, par.off_value))
            continue
        if par.name in d.overrides:
            a, b = d.overrides[par.name]
            a, b = max(a, lo), min(b, hi)
            if a > b:
                raise S2RError(f"{d.source}: parameters.overrides.{par.name} = [{a:g}, {b:g}] is outside the "
                               f"parameter's bounds [{lo:g}, {hi:g}]")
            spreads.append(ParamSpread(par.name, "uniform", v, 0.0, a, b))
            continue
        if par.name in fixed or par.name in by_ratio:
            spreads.append(ParamSpread(par.name, "fixed", v, 0.0, lo, hi) if par.name in by_ratio
                           else ParamSpread(par.name, "fixed", v, 0.0, v, v))
            if par.name in by_ratio:
                rname, rv, rsd = by_ratio[par.name]
                s = d.spread(rv, rsd)
                ratio_spreads.append(RatioSpread(rname, par.name, RATIO_PARAMETERS[rname][1], rv, s,
                                                 max(1e-6 * rv, rv - d.clip_sigma * s), rv + d.clip_sigma * s))
            continue
        std = stds.get(par.name)
        if std is None or not math.isfinite(std) or not ident.get(par.name, True):
            r = d.unidentified_rel_range * abs(v)
            spreads.append(ParamSpread(par.name, "uniform", v, 0.0, max(lo, v - r), min(hi, v + r)))
            continue
        s = d.spread(v, float(std))
        spreads.append(ParamSpread(par.name, "normal", v, s, max(lo, v - d.clip_sigma * s),
                                   min(hi, v + d.clip_sigma * s)))
    # mass_cart first (the others scale with the total it gives); the pole's share stays below 1
    ratio_spreads = sorted((r._replace(high=min(r.high, 1.0 - 1e-6)) if r.name == "mass_pole/mass_total" else r
                            for r in ratio_spreads), key=lambda r: r.name != "mass_pole/mass_total")
    return Sampler(tuple(spreads), float(control_period), d, tuple(n for n in cat.names if n in active),
                   tuple(ratio_spreads))


def sampler_from_fit(fit, *, control_period: float, distribution: Distribution, catalogue=None,
                     values: Mapping[str, float] | None = None, effects=None) -> Sampler:
    """A sampler around an identified ``FitResult`` (its values and calibrated std, and its
    residual scale for the sensor-noise ranges: ``Distribution.with_fit_noise``);
    ``values``/``effects`` replace the fit's (e.g. a latency set for a study)."""
    return make_sampler(fit.values if values is None else values, {p.name: p.std for p in fit.params},
                        effects=fit.effects if effects is None else effects,
                        control_period=control_period, distribution=distribution.with_fit_noise(fit.noise),
                        catalogue=catalogue,
                        identifiable={p.name: p.identifiable for p in fit.params},
                        fixed=tuple(p.name for p in fit.params if p.fixed),
                        ratios={r.name: (r.value, r.std) for r in fit.ratios})
