"""The effect catalogue: named, switchable unmodelled effects (see ``builtin``) and the
pluggable sensor models (see ``sensors``)."""

from s2r_sysid.effects.base import Catalogue, Effect, EffectKind
from s2r_sysid.effects.builtin import (
    BUILTIN_EFFECTS,
    COULOMB_VELOCITY_SCALE,
    EXTENDED_EFFECTS,
    REQUIRED_EFFECTS,
    builtin_catalogue,
    deadband_map,
    default_catalogue,
)

__all__ = [
    "BUILTIN_EFFECTS", "COULOMB_VELOCITY_SCALE", "Catalogue", "Effect", "EffectKind",
    "EXTENDED_EFFECTS", "REQUIRED_EFFECTS", "builtin_catalogue", "deadband_map", "default_catalogue",
]
