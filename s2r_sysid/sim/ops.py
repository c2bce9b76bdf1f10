"""Math namespaces, so the dynamics are written once and run with numpy or casadi.

Each namespace has: ``sin cos tanh exp sqrt fabs sign fmax fmin where``.
``where(cond, a, b)`` is ``np.where`` or ``casadi.if_else``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

NUMPY = SimpleNamespace(
    name="numpy", sin=np.sin, cos=np.cos, tanh=np.tanh, exp=np.exp, sqrt=np.sqrt,
    fabs=np.abs, sign=np.sign, fmax=np.maximum, fmin=np.minimum, where=np.where,
    expm1=np.expm1,
)


def casadi_ops() -> SimpleNamespace:
    """The casadi namespace (imported lazily: casadi is heavy to import)."""
    import casadi as ca

    return SimpleNamespace(
        name="casadi", sin=ca.sin, cos=ca.cos, tanh=ca.tanh, exp=ca.exp, sqrt=ca.sqrt,
        fabs=ca.fabs, sign=ca.sign, fmax=ca.fmax, fmin=ca.fmin, where=ca.if_else,
        expm1=ca.expm1,
    )
