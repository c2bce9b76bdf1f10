"""The effect type and the catalogue that holds them.

An *effect* is one named, switchable piece of physics or signal path that the plain rigid
cart-pole lacks: friction, motor lag, latency, a sensor drift. It owns its parameters and
says how it enters each realisation of the model:

* the analytic model (numpy and casadi alike, through an ``ops`` namespace):
  ``cart_force(ops, state, p)`` N and ``pivot_torque(ops, state, p)`` N m add
  generalised forces; ``command(ops, u, p)`` maps the normalised command before the motor;
  ``motor_force(ops, force, state, p)`` maps the motor's force (N, after its lag) to the
  force it delivers to the cart at ``state`` (e.g. the back-EMF limit);
  ``measure(ops, theta, x, t, p)`` maps the true state to what the sensors report
  (``t`` is time since episode start, s);
* the MuJoCo model, through each parameter's ``mjcf`` writer (``s2r_sysid.params``), or
  through the same ``command``/``measure`` transforms applied around ``mujoco.rollout``.

``motor_lag`` and ``latency`` are *structural* (a motor state, a time shift of the
command): the simulators implement them from their parameters ``motor_tau``/``latency``.

A user adds an effect without editing the core: build an ``Effect`` and either pass
``default_catalogue().with_effect(effect)`` where a catalogue is taken, or expose it under
the entry-point group ``s2r_sysid.effects`` (see docs/effects.md).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from s2r_sysid.errors import S2RError
from s2r_sysid.params import RIGID_PARAMETERS, Parameter, ParameterSet


class EffectKind(enum.Enum):
    """Where an effect acts."""

    DYNAMICS = "dynamics"  # a force or torque in the equations of motion
    ACTUATOR = "actuator"  # between the logged command and the force on the cart
    SENSOR = "sensor"  # between the true state and the logged measurement


# Signatures of the analytic hooks. ``state`` is (x, x_dot, theta, theta_dot); ``p`` maps
# parameter names to values (floats, numpy arrays or casadi symbols).
ForceFn = Callable[[Any, tuple, Any], Any]
CommandFn = Callable[[Any, Any, Any], Any]
MeasureFn = Callable[[Any, Any, Any, Any, Any], tuple]
MotorForceFn = Callable[[Any, Any, tuple, Any], Any]


@dataclass(frozen=True)
class Effect:
    """A named, switchable unmodelled effect and its parameters."""

    name: str
    kind: EffectKind
    description: str
    parameters: tuple[Parameter, ...]
    cart_force: ForceFn | None = field(default=None, repr=False, compare=False)
    pivot_torque: ForceFn | None = field(default=None, repr=False, compare=False)
    command: CommandFn | None = field(default=None, repr=False, compare=False)
    measure: MeasureFn | None = field(default=None, repr=False, compare=False)
    #: ``motor_force(ops, force, state, p)``: the force (N) the motor delivers to the cart
    #: when its lagged command force is ``force`` N at ``state``.
    motor_force: MotorForceFn | None = field(default=None, repr=False, compare=False)
    #: True for effects the simulators implement natively (motor_lag, latency).
    structural: bool = False
    #: Realistic strengths for injection tests: ``{param: (low, high)}``.
    typical: dict[str, tuple[float, float]] = field(default_factory=dict, compare=False)
    #: False: an opt-in effect, left out of ``all`` (``--effects all``, ``diagnose``'s
    #: candidates) and used only when named, e.g. ``--effects all,NAME``.
    in_all: bool = True
    #: The effect this one refines (its parameters sit on that one's, e.g. ``stribeck`` on
    #: ``cart_coulomb``): ``diagnose`` reports when the held-out data cannot tell the
    #: refined model from the plain one (``diagnose.select``, nested alternatives).
    refines: str | None = None

    def __post_init__(self):
        if not self.name.isidentifier():
            raise S2RError(f"effect name {self.name!r} must be a Python identifier")
        for p in self.parameters:
            if p.effect != self.name:
                raise S2RError(
                    f"effect {self.name}: parameter {p.name} declares effect {p.effect!r}"
                )

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)


@dataclass(frozen=True)
class Catalogue:
    """An immutable collection of effects over the rigid-body parameters."""

    effects: tuple[Effect, ...]
    rigid: tuple[Parameter, ...] = RIGID_PARAMETERS

    def __post_init__(self):
        names = [e.name for e in self.effects]
        for n in names:
            if names.count(n) > 1:
                raise S2RError(f"effect {n!r} registered twice")
        pnames = [p.name for p in self.parameters]
        for n in pnames:
            if pnames.count(n) > 1:
                raise S2RError(f"parameter {n!r} defined by two effects")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.effects)

    @property
    def all_names(self) -> tuple[str, ...]:
        """What ``all`` means: every effect but the opt-in ones (``Effect.in_all``)."""
        return tuple(e.name for e in self.effects if e.in_all)

    @property
    def parameters(self) -> tuple[Parameter, ...]:
        """Rigid-body parameters first, then every effect's, in catalogue order."""
        out = list(self.rigid)
        for e in self.effects:
            out.extend(e.parameters)
        return tuple(out)

    def effect(self, name: str) -> Effect:
        for e in self.effects:
            if e.name == name:
                return e
        raise S2RError(f"unknown effect {name!r}; known: {', '.join(self.names)}")

    def parameter(self, name: str) -> Parameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise S2RError(
            f"unknown parameter {name!r}; known: {', '.join(p.name for p in self.parameters)}"
        )

    def with_effect(self, effect: Effect) -> Catalogue:
        """A new catalogue with ``effect`` added (the original is unchanged)."""
        return Catalogue(self.effects + (effect,), self.rigid)

    def without(self, *names: str) -> Catalogue:
        """A new catalogue without the effects ``names`` (each must be in it)."""
        for n in names:
            self.effect(n)
        return Catalogue(tuple(e for e in self.effects if e.name not in names), self.rigid)

    def nominal(self) -> ParameterSet:
        return ParameterSet(self.parameters)

    def params(self, values=None, *, source: str = "") -> ParameterSet:
        """A ParameterSet over this catalogue's parameters (missing values nominal)."""
        return ParameterSet(self.parameters, dict(values or {}), source=source)

    def resolve(self, spec: str | Iterable[str] | None, *, what: str = "--effects") -> tuple[str, ...]:
        """Parse ``all``, ``none`` or ``a,b`` into effect names in catalogue order
        (``all``: ``all_names``; ``all,NAME``: those and NAME, e.g. an opt-in effect)."""
        if spec is None:
            return ()
        if isinstance(spec, str):
            s = spec.strip()
            if s == "all":
                return self.all_names
            if s == "none":
                return ()
            items = [x.strip() for x in s.split(",") if x.strip()]
            if not items:
                raise S2RError(f"{what} {spec!r} is empty: give all, none or a comma-separated list of "
                               f"{', '.join(self.names)}")
        else:
            items = [str(x) for x in spec]
        for it in items:
            if it not in self.names and it not in ("all", "none"):
                raise S2RError(f"{what}: unknown effect {it!r}; known: all, none, {', '.join(self.names)}")
        if "none" in items and len(items) > 1:
            raise S2RError(f"{what} {','.join(items)}: 'none' cannot be combined with other effects")
        if "all" in items:  # all,NAME: every effect in all, and NAME (an opt-in one)
            return tuple(n for n in self.names if n in self.all_names or n in items)
        return tuple(n for n in self.names if n in items)

    def active(self, names: Iterable[str]) -> tuple[Effect, ...]:
        wanted = set(names)
        for n in wanted:
            self.effect(n)
        return tuple(e for e in self.effects if e.name in wanted)

    def owner(self, param: str) -> str | None:
        return self.parameter(param).effect
