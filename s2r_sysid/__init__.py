"""s2r-sysid: find out why a simulation-trained cart-pole policy fails on the real rig,
and fix the simulator until it doesn't.

Layout: ``params`` (the one parameter set), ``effects/`` (the effect catalogue and sensor
models), ``sim/`` (analytic numpy/casadi model, MuJoCo model, rollouts, Gymnasium envs),
``logio/`` (the s2r-log/1 contract), ``control`` (linearisation, LQR + Kalman reference),
``protocol`` (the serial protocol), ``rig/`` (virtual rig), ``identify/`` (fitting),
``diagnose/`` (compare, diagnose, validate), ``randomize/`` and ``deploy/`` (training and
running policies), ``render/``, ``study/``, ``cli/`` (the ``s2r-sysid`` command). The
layers they form: ``docs/architecture.md``.
"""

__version__ = "0.1.0"


# Gymnasium environments (``s2r_sysid/CartPoleMuJoCo-v0``) are registered on import, yet
# ``import s2r_sysid`` (and so ``import s2r_sysid.params``) does not import Gymnasium: if it
# is not loaded yet, the registration runs as soon as it is (a one-shot import hook).
import sys as _sys  # noqa: E402

from s2r_sysid.sim.registration import ENV_ID, register_envs  # noqa: E402


class _RegisterEnvsOnGymnasiumImport:
    """``sys.meta_path`` finder: when ``gymnasium`` is first imported, run its module,
    then ``register_envs()``; it removes itself at once."""

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name != "gymnasium":
            return None
        if cls in _sys.meta_path:
            _sys.meta_path.remove(cls)
        import importlib.util

        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_and_register(module):
            exec_module(module)
            register_envs()

        loader.exec_module = exec_and_register
        return spec


if "gymnasium" in _sys.modules:
    register_envs()
elif _RegisterEnvsOnGymnasiumImport not in _sys.meta_path:
    _sys.meta_path.insert(0, _RegisterEnvsOnGymnasiumImport)
