"""Virtual rig presets: which physical rig ``s2r-sysid rig run`` simulates.

Each preset fixes the truth (catalogue parameters and the active effects), how frames are
timed and sensed, the track, and which ``rig`` metadata keys its builder measured (a
contract key in the log is taken as a known measurement by the fit, so a preset lists
only what a builder of such a rig would know). The full truth is written as extra
metadata keys ``truth_<param>`` and ``truth_effects``.

=======  =====================================================================
preset   the rig
=======  =====================================================================
study    The reference study's home-built rig. Frames every 300-500 ms
         (``FrameClock(0.4, 0.1)``), one frame (0.4 s) of command latency, a
         noisy integrated-gyro theta with bias drift (``gyro_bias`` 0.02 rad/s, a
         random walk and white noise), ultrasonic x in whole millimetres from two
         rangefinders with occasional spikes (``x = (range_neg - range_pos) / 2``),
         track half-length 0.6 m, viscous cart friction. Effects: latency,
         gyro_bias, cart_viscous. Measured: pole_length_m, track_half_length_m.
bench    A well-built 50 Hz rig (``FrameClock(0.02, 0.001)``): encoders with small
         noise (x 0.2 mm, theta 1 mrad), moderate friction, a motor lag of 0.03 s
         and 0.02 s of latency. Effects: cart_viscous, cart_coulomb,
         pivot_damping, motor_lag, latency. Measured: mass_cart_kg,
         mass_pole_kg, pole_length_m, track_half_length_m, control_period_s.
ideal    No effects, no noise, exact 50 Hz frames; measured as bench.
slow     The reference study's conditions as ``validate`` meets them: 300 +- 100 ms
         frames, 0.02 rad angle noise, ultrasonic x (whole mm) with about 5% spikes
         of 5-30 cm, 75 ms of dead time, dry friction, gyro drift, a 0.6 m track
         that ends most episodes within a few seconds. Effects: cart_coulomb,
         latency, gyro_bias. Measured: mass_cart_kg, mass_pole_kg, pole_length_m,
         track_half_length_m.
=======  =====================================================================
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from s2r_sysid.effects import Catalogue, builtin_catalogue
from s2r_sysid.effects.sensors import (
    FrameClock,
    GaussianNoise,
    Outliers,
    Quantise,
    RandomWalk,
    SensorChain,
    chain_from_effects,
)
from s2r_sysid.errors import S2RError
from s2r_sysid.params import ParameterSet

#: How a rig senses: joint encoders, or two ultrasonic rangefinders plus an integrated gyro.
SENSING_KINDS = ("encoders", "sonar_gyro")

#: Distance (m) from the travel limit at which the limit switch ends an episode.
LIMIT_SWITCH_MARGIN = 0.01


@dataclass(frozen=True)
class RigPreset:
    """A simulated physical rig (SI units). ``truth``: parameter values (others nominal);
    ``effects``: active catalogue effects; ``clock``: frame timing; ``measured``: the
    contract ``rig`` keys its builder measured; ``sensing``: ``encoders`` or
    ``sonar_gyro``; ``sensor_models``: noise models after the catalogue's sensor effects;
    ``sensing_latency`` s: a frame shows the state this long before it arrives."""

    name: str
    description: str
    truth: Mapping[str, float]
    effects: tuple[str, ...]
    clock: FrameClock
    track_half_length: float
    measured: tuple[str, ...]
    sensing: str = "encoders"
    sensor_models: tuple = ()
    sensing_latency: float = 0.0
    #: PRBS amplitude range (normalised) and switching interval range (s) for ``swing``.
    swing_amplitude: tuple[float, float] = (0.4, 0.7)
    swing_switch_s: tuple[float, float] = (0.1, 0.4)
    #: Balance: dither amplitude (normalised), fall angle (rad), longest episode (s).
    dither: float = 0.08
    fall_angle: float = 0.5
    max_balance_s: float = 15.0
    #: Pause between episodes (s of log time without messages): the reset.
    reset_s: float = 1.0
    cart_range_offset: float = field(default=0.01, repr=False)

    def __post_init__(self):
        if self.sensing not in SENSING_KINDS:
            raise S2RError(f"preset {self.name}: sensing = {self.sensing!r}; expected one of {SENSING_KINDS}")

    def params(self, *, catalogue: Catalogue | None = None) -> ParameterSet:
        """The preset's full truth as a ParameterSet (every effect's value, on or off)."""
        cat = catalogue or builtin_catalogue()
        return cat.params(self.truth, source=f"preset {self.name}")

    def sensor_chain(self, params: Mapping[str, float], effects) -> SensorChain:
        """Catalogue sensor effects (e.g. ``gyro_bias`` drift) then the preset's models."""
        return chain_from_effects(params, tuple(effects), extra=self.sensor_models)


def _frozen(d: dict) -> Mapping[str, float]:
    return MappingProxyType(dict(d))


_BENCH_MEASURED = ("mass_cart_kg", "mass_pole_kg", "pole_length_m", "track_half_length_m",
                   "control_period_s")

STUDY = RigPreset(
    name="study",
    description="the reference study's rig: 300-500 ms frames, one frame of latency, "
                "integrated-gyro theta with drift, ultrasonic x in whole mm with spikes",
    truth=_frozen({"mass_cart": 0.5, "mass_pole": 0.08, "pole_length": 0.6, "force_max": 4.0,
                   "cart_viscous": 2.0, "latency": 0.4, "gyro_bias": 0.02}),
    effects=("cart_viscous", "latency", "gyro_bias"),
    clock=FrameClock(0.4, 0.1),
    track_half_length=0.6,
    measured=("pole_length_m", "track_half_length_m"),
    sensing="sonar_gyro",
    sensor_models=(
        RandomWalk("theta", 0.003),
        GaussianNoise("theta", 0.003),
        GaussianNoise("gyro", 0.01),
        Outliers("range_neg", 0.03, 0.05),
        Outliers("range_pos", 0.03, 0.05),
        Quantise("range_neg", 0.001),
        Quantise("range_pos", 0.001),
    ),
    swing_amplitude=(0.12, 0.25),
    swing_switch_s=(0.4, 1.2),
)

BENCH = RigPreset(
    name="bench",
    description="a well-built 50 Hz rig: encoders with small noise, moderate friction, "
                "motor lag 0.03 s, latency 0.02 s",
    truth=_frozen({"mass_cart": 0.8, "mass_pole": 0.12, "pole_length": 0.5, "force_max": 6.0,
                   "cart_viscous": 1.5, "cart_coulomb": 0.25, "pivot_damping": 0.002,
                   "motor_tau": 0.03, "latency": 0.02}),
    effects=("cart_viscous", "cart_coulomb", "pivot_damping", "motor_lag", "latency"),
    clock=FrameClock(0.02, 0.001),
    track_half_length=0.4,
    measured=_BENCH_MEASURED,
    sensing="encoders",
    sensor_models=(GaussianNoise("x", 0.0002), GaussianNoise("theta", 0.001)),
)

IDEAL = RigPreset(
    name="ideal",
    description="no effects, no noise, exact 50 Hz frames",
    truth=_frozen({"mass_cart": 0.5, "mass_pole": 0.1, "pole_length": 0.5, "force_max": 5.0}),
    effects=(),
    clock=FrameClock(0.02, 0.0),
    track_half_length=0.4,
    measured=_BENCH_MEASURED,
    sensing="encoders",
    dither=0.05,
)

SLOW = RigPreset(
    name="slow",
    description="the reference study's conditions: 300 +- 100 ms frames, 0.02 rad angle noise, ultrasonic x "
                "with 5% spikes of 5-30 cm, 75 ms dead time, dry friction, gyro drift, a 0.6 m track",
    truth=_frozen({"mass_cart": 0.5, "mass_pole": 0.08, "pole_length": 0.6, "force_max": 4.0,
                   "cart_coulomb": 0.3, "latency": 0.075, "gyro_bias": 0.02}),
    effects=("cart_coulomb", "latency", "gyro_bias"),
    clock=FrameClock(0.3, 0.1),
    track_half_length=0.3,
    measured=("mass_cart_kg", "mass_pole_kg", "pole_length_m", "track_half_length_m"),
    sensing="sonar_gyro",
    sensor_models=(
        GaussianNoise("theta", 0.02),
        GaussianNoise("gyro", 0.01),
        # a spike of +-0.175 m x U(0.5, 1.5) in one range moves x by 4-13 cm; 2.5% per sensor
        Outliers("range_neg", 0.025, 0.175),
        Outliers("range_pos", 0.025, 0.175),
        Quantise("range_neg", 0.001),
        Quantise("range_pos", 0.001),
    ),
    swing_amplitude=(0.12, 0.2),
    swing_switch_s=(0.6, 1.5),
    max_balance_s=5.0,
)

LAGGED = RigPreset(
    name="lagged",
    description="a 50 Hz rig that only a model of its delays balances: 30 ms dead time, a 40 ms motor lag, "
                "dry friction of 8% of the motor force",
    truth=_frozen({"mass_cart": 0.8, "mass_pole": 0.12, "pole_length": 0.5, "force_max": 6.0,
                   "cart_viscous": 1.0, "cart_coulomb": 0.48, "motor_tau": 0.04, "latency": 0.03}),
    effects=("cart_viscous", "cart_coulomb", "motor_lag", "latency"),
    clock=FrameClock(0.02, 0.001),
    track_half_length=0.4,
    measured=_BENCH_MEASURED,
    sensing="encoders",
    sensor_models=(GaussianNoise("x", 0.0002), GaussianNoise("theta", 0.001)),
)

NOISY = RigPreset(
    name="noisy",
    description="the bench rig with a noisy angle: 20 mrad of angle noise (an integrated gyro or a cheap "
                "encoder), one frame (20 ms) of dead time at 50 Hz, dry friction, a 30 ms motor lag",
    truth=_frozen({"mass_cart": 0.8, "mass_pole": 0.12, "pole_length": 0.5, "force_max": 6.0,
                   "cart_viscous": 1.5, "cart_coulomb": 0.4, "motor_tau": 0.03, "latency": 0.02}),
    effects=("cart_viscous", "cart_coulomb", "motor_lag", "latency"),
    clock=FrameClock(0.02, 0.001),
    track_half_length=0.4,
    measured=_BENCH_MEASURED,
    sensing="encoders",
    sensor_models=(GaussianNoise("x", 0.001), GaussianNoise("theta", 0.02)),
)

#: The presets by name (read-only).
PRESETS: Mapping[str, RigPreset] = MappingProxyType({p.name: p for p in (STUDY, BENCH, IDEAL, SLOW, LAGGED,
                                                                          NOISY)})
PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)


def get_preset(name: str) -> RigPreset:
    """The preset called ``name``, or a one-line error listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise S2RError(f"--preset {name!r}: unknown rig preset; known: {', '.join(PRESET_NAMES)}") from None


def resolve_truth(preset: RigPreset, *, overrides: Mapping[str, float] | None = None,
                  effects: str | None = None,
                  catalogue: Catalogue | None = None) -> tuple[ParameterSet, tuple[str, ...]]:
    """The effective truth and active effects of ``preset``.

    ``overrides`` (``--set``) change parameter values; setting a parameter of an effect
    the preset has off switches that effect on, unless ``effects`` (``--effects all|none|
    a,b``) is given and leaves it off, which is an error. Returns the ParameterSet with
    inactive effects at their off values, and the active effect names.
    """
    cat = catalogue or builtin_catalogue()
    given = dict(overrides or {})
    known = {p.name for p in cat.parameters}
    for name in given:
        if name not in known:
            raise S2RError(f"--set {name}: unknown parameter; known: {', '.join(sorted(known))}")
    base = preset.params(catalogue=cat)
    full = base.replace(given, source="--set") if given else base
    if effects is not None:
        active = cat.resolve(effects, what="--effects")
        for name in given:
            owner = cat.owner(name)
            if owner is not None and owner not in active:
                raise S2RError(f"--set {name}: effect {owner} is switched off by --effects {effects}")
    else:
        wanted = set(preset.effects)
        for name in given:
            owner = cat.owner(name)
            if owner is not None:
                wanted.add(owner)
        active = tuple(n for n in cat.names if n in wanted)
    return full.with_effects(active), active
