"""s2r-sysid: find out why a simulation-trained cart-pole policy fails on the real rig,
and fix the simulator until it doesn't.

Layout: ``params`` (the one parameter set), ``effects/`` (the effect catalogue and sensor
models), ``sim/`` (analytic numpy/casadi model, MuJoCo model, rollouts, Gymnasium envs),
``logio/`` (the s2r-log/1 contract), ``rig/`` (virtual rig), ``identify/`` (fitting),
``diagnose/`` (compare, diagnose, validate), ``randomize/`` and ``deploy/`` (training and
running policies), ``cli/`` (the ``s2r-sysid`` command).
"""

__version__ = "0.1.0"


# Gymnasium environments (``s2r_sysid/CartPoleMuJoCo-v0``), registered on import;
# idempotent, and light: MuJoCo loads only when an environment is made.
from s2r_sysid.sim.env import ENV_ID, register_envs  # noqa: E402

register_envs()
