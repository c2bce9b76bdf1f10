"""Measured values as priors: rig metadata and ``--prior`` become Gaussian priors.

A builder's scale and ruler are a few per cent off, so a value in the ``rig`` metadata
of a log (``mass_cart_kg``, ``mass_pole_kg``, ``pole_length_m``, ``force_max_n``) is a
measurement with an uncertainty, not a truth: by default 5% for masses and force and 2%
for lengths (``DEFAULT_REL_STD``). The fit adds ``((value - mean) / std)^2`` to its
objective (``FitProblem.priors``), so the data determine what they can (the ratios
force/total mass, pole/total mass, the length) and the priors pin only the overall
scale the data cannot see, each pulled only as far as its uncertainty allows.

* ``--prior NAME=VALUE+-STD`` (or ``NAME=VALUE+-PCT%``) states a prior, replacing the
  metadata's for that parameter; ``--fix NAME=VALUE`` holds a value exactly.
* Logs whose metadata agree within their uncertainty count as one rig: the values are
  combined (their mean; the uncertainty, a systematic one, is not reduced) and a note
  says so. Beyond that, one error line names both values and the ways out.
* ``--rig-metadata FILE`` (a JSON object of ``rig`` contract keys, ``logio.contract.RIG_KEYS``;
  any other key is refused, naming the nearest known one) replaces the logs' records.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import NamedTuple

from s2r_sysid.effects.base import Catalogue
from s2r_sysid.errors import S2RError
from s2r_sysid.jsonio import read_json
from s2r_sysid.logio.episode import Episode

#: Rig metadata keys (s2r-log/1) that are measurements of canonical parameters.
METADATA_KEYS: Mapping[str, str] = MappingProxyType({
    "mass_cart_kg": "mass_cart", "mass_pole_kg": "mass_pole", "pole_length_m": "pole_length",
    "force_max_n": "force_max"})
#: Relative uncertainty of a hand-measured value: a kitchen scale, a ruler, a motor datasheet.
DEFAULT_REL_STD: Mapping[str, float] = MappingProxyType(
    {"mass_cart": 0.05, "mass_pole": 0.05, "force_max": 0.05, "pole_length": 0.02})
#: Two measurements of one value agree when they differ by at most this many standard
#: deviations of their difference (each has the relative std above).
AGREE_SIGMAS = 2.0


class Prior(NamedTuple):
    """A Gaussian prior on one parameter (SI units) and where it came from."""

    mean: float
    std: float
    source: str

    def to_json(self) -> dict:
        return {"mean": self.mean, "std": self.std, "source": self.source}


_PRIOR_RE = re.compile(r"^\s*([A-Za-z_]\w*)\s*=\s*([^+±]+?)\s*(?:\+-|±|\+/-)\s*([^%]+?)\s*(%?)\s*$")


def parse_priors(items: Iterable[str], *, catalogue: Catalogue, what: str = "--prior") -> dict[str, Prior]:
    """``NAME=VALUE+-STD`` or ``NAME=VALUE+-PCT%`` strings (comma-separated allowed) as
    priors, each checked against the parameter's bounds; a name given twice is an error."""
    out: dict[str, Prior] = {}
    for item in items or ():
        for part in str(item).split(","):
            if not part.strip():
                continue
            m = _PRIOR_RE.match(part)
            if m is None:
                raise S2RError(f"{what} {part.strip()!r}: expected NAME=VALUE+-STD or NAME=VALUE+-PCT% "
                               "(e.g. mass_cart=0.62+-0.03 or mass_cart=0.62+-5%)")
            name, val, sd, pct = m.groups()
            d = catalogue.parameter(name)  # unknown name: one line listing the known ones
            try:
                mean, std = float(val), float(sd)
            except ValueError:
                raise S2RError(f"{what} {part.strip()!r}: value and std must be numbers") from None
            if not math.isfinite(mean):
                raise S2RError(f"{what} {name}: value {val} must be a finite number")
            if pct:
                std = abs(mean) * std / 100.0
            if not math.isfinite(std) or std <= 0:
                raise S2RError(f"{what} {name}: std {sd}{pct} must be a positive number")
            mean = d.check(mean, source=what)
            if name in out and out[name][:2] != (mean, std):
                raise S2RError(f"{what} {name} is given twice with different values: "
                               f"{out[name].mean:g}+-{out[name].std:g} and {mean:g}+-{std:g}")
            out[name] = Prior(mean, std, what)
    return out


def read_rig_metadata(path) -> dict[str, object]:
    """A ``--rig-metadata`` file: a JSON object of ``rig`` keys (or ``{"rig": {...}}``)."""
    p = Path(path)
    doc = read_json(p, what="rig metadata")
    if isinstance(doc, dict) and isinstance(doc.get("rig"), dict):
        doc = doc["rig"]
    if not isinstance(doc, dict):
        raise S2RError(f"{p}: expected a JSON object of rig metadata keys, got {type(doc).__name__}")
    from s2r_sysid.logio.contract import RIG_KEYS

    for key in doc:  # a misspelt key would be ignored, and the value it holds with it
        if key not in RIG_KEYS:
            import difflib

            near = difflib.get_close_matches(str(key), RIG_KEYS, n=1)
            hint = f"did you mean {near[0]!r}?" if near else f"known: {', '.join(RIG_KEYS)}"
            raise S2RError(f"{p}: unknown rig metadata key {key!r}; {hint}")
    for key in METADATA_KEYS:
        if key in doc:
            v = doc[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise S2RError(f"{p}: field {key!r} = {v!r} must be a positive number")
    return dict(doc)


def metadata_coverage(episodes: Sequence[Episode]) -> str | None:
    """A warning when some logs carry rig metadata and others none (two rigs, or a log
    whose metadata was lost?), else ``None``."""
    keys = set(METADATA_KEYS) | {"track_half_length_m"}
    with_meta: dict[str, None] = {}
    without: dict[str, None] = {}
    for ep in episodes:
        (with_meta if keys & set(ep.rig) else without)[ep.source] = None
    without = {s: None for s in without if s not in with_meta}
    if not with_meta or not without:
        return None
    def names(d):
        s = list(d)
        return ", ".join(s[:3]) + (f" and {len(s) - 3} more" if len(s) > 3 else "")
    return (f"only {names(with_meta)} carr{'ies' if len(with_meta) == 1 else 'y'} rig metadata; "
            f"{names(without)} {'has' if len(without) == 1 else 'have'} none: its values are taken to hold for "
            "all the logs; if they come from different rigs, analyse them separately")


def metadata_priors(episodes: Sequence[Episode], *, override: Mapping[str, object] | None = None,
                    override_source: str = "--rig-metadata", rel_std: Mapping[str, float] | None = None,
                    skip: Iterable[str] = ()) -> tuple[dict[str, Prior], list[str]]:
    """Priors from the rig metadata (``override`` replaces the logs' records), and notes.

    Values of one parameter in several logs that agree within ``AGREE_SIGMAS`` are
    combined; a larger disagreement raises one line naming both values and the ways out.
    Parameters in ``skip`` (given by ``--prior`` or ``--fix``) are not read at all.
    """
    rel = {**DEFAULT_REL_STD, **dict(rel_std or {})}
    skip = set(skip)
    seen: dict[str, list[tuple[float, str, str]]] = {}
    if override is not None:
        records = [(override_source, override)]
    else:
        records = [(ep.source, ep.rig) for ep in episodes]
    for source, rig in records:
        for key, name in METADATA_KEYS.items():
            if key not in rig or name in skip:
                continue
            try:
                v = float(rig[key])
            except (TypeError, ValueError):
                raise S2RError(f"{source}: rig metadata {key} = {rig[key]!r} is not a number") from None
            if not math.isfinite(v) or v <= 0:
                raise S2RError(f"{source}: rig metadata {key} = {rig[key]!r} must be a positive number")
            seen.setdefault(name, []).append((v, source, key))
    priors: dict[str, Prior] = {}
    notes: list[str] = []
    coverage = metadata_coverage(episodes) if override is None and seen else None
    if coverage:
        notes.append(coverage)
    for name, vals in seen.items():
        lo = min(vals, key=lambda t: t[0])
        hi = max(vals, key=lambda t: t[0])
        mean = sum(v for v, _, _ in vals) / len(vals)
        std = rel[name] * mean
        if hi[0] - lo[0] > AGREE_SIGMAS * math.sqrt(2.0) * std:
            raise S2RError(
                f"logs from different rigs: {lo[1]} says {lo[2]}={lo[0]:g}, {hi[1]} says {hi[2]}={hi[0]:g} "
                f"(more than their {100 * rel[name]:g}% uncertainty apart); fit them separately, or state the "
                f"value with --prior {name}=VALUE+-STD, --fix {name}=VALUE or --rig-metadata FILE")
        distinct = sorted({v for v, _, _ in vals})
        n_src = len({s for _, s, _ in vals})
        if len(distinct) > 1:
            notes.append(f"{name}: the rig metadata of {n_src} logs range {distinct[0]:g}-{distinct[-1]:g}, "
                         f"within their {100 * rel[name]:g}% uncertainty: taken as one rig, prior "
                         f"{mean:.4g} +- {std:.2g}")
        where = lo[1] if n_src == 1 else f"{n_src} logs"
        priors[name] = Prior(mean, std, f"rig metadata of {where}")
    return priors, notes


#: The rig metadata key of the travel limit (m from the centre to an end stop).
TRACK_KEY = "track_half_length_m"


def track_half_length(episodes: Iterable[Episode]) -> float | None:
    """The rig metadata's track half length (m), from the first log that gives one; a
    value that is not a positive number is a one-line error naming the log."""
    for ep in episodes:
        rig = ep.rig if isinstance(ep.rig, Mapping) else {}
        v = rig.get(TRACK_KEY)
        if v is None:
            continue
        try:
            out = float(v)
        except (TypeError, ValueError):
            raise S2RError(f"{ep.source}: rig metadata {TRACK_KEY} = {v!r} is not a number") from None
        if not (math.isfinite(out) and out > 0):
            raise S2RError(f"{ep.source}: rig metadata {TRACK_KEY} = {v!r} must be a positive number")
        return out
    return None


def combined_metadata_values(episodes: Sequence[Episode]) -> tuple[dict[str, float], dict[str, str]]:
    """Canonical values from the rig metadata (combined over logs) and where each came from."""
    priors, _ = metadata_priors(episodes)
    return {n: p.mean for n, p in priors.items()}, {n: p.source for n, p in priors.items()}
