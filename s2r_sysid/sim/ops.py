"""Math namespaces, so the dynamics are written once and run with numpy or casadi.

Each namespace has: ``sin cos tanh exp sqrt fabs sign fmax fmin where``.
``where(cond, a, b)`` is ``np.where`` or ``casadi.if_else``.
"""

from __future__ import annotations

from types import SimpleNamespace

import math

import numpy as np

NUMPY = SimpleNamespace(
    name="numpy", sin=np.sin, cos=np.cos, tanh=np.tanh, exp=np.exp, sqrt=np.sqrt,
    fabs=np.abs, sign=np.sign, fmax=np.maximum, fmin=np.minimum, where=np.where,
    expm1=np.expm1,
)


def _sign(v):
    return (v > 0) - (v < 0)


#: Scalar math on Python floats (faster than numpy for one state at a time).
SCALAR = SimpleNamespace(
    name="math", sin=math.sin, cos=math.cos, tanh=math.tanh, exp=math.exp, sqrt=math.sqrt,
    fabs=abs, sign=_sign, fmax=max, fmin=min, where=lambda c, a, b: a if c else b,
    expm1=math.expm1,
)


def casadi_ops() -> SimpleNamespace:
    """The casadi namespace (imported lazily: casadi is heavy to import)."""
    import casadi as ca

    return SimpleNamespace(
        name="casadi", sin=ca.sin, cos=ca.cos, tanh=ca.tanh, exp=ca.exp, sqrt=ca.sqrt,
        fabs=ca.fabs, sign=ca.sign, fmax=ca.fmax, fmin=ca.fmin, where=ca.if_else,
        expm1=ca.expm1,
    )
