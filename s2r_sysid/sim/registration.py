"""The Gymnasium id of the MuJoCo cart-pole and its registration, without importing
Gymnasium until ``register_envs()`` runs (``import s2r_sysid`` stays light; see
``s2r_sysid/__init__.py``). The environment itself is ``s2r_sysid.sim.env``."""

from __future__ import annotations

#: Gymnasium id of the MuJoCo cart-pole.
ENV_ID = "s2r_sysid/CartPoleMuJoCo-v0"
ENTRY_POINT = "s2r_sysid.sim.env:CartPoleMuJoCoEnv"
#: Episode length of CartPole-v1, steps.
MAX_EPISODE_STEPS = 500


def register_envs() -> None:
    """Register ``s2r_sysid/CartPoleMuJoCo-v0`` with Gymnasium (idempotent)."""
    import gymnasium as gym

    if ENV_ID not in gym.envs.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=MAX_EPISODE_STEPS,
                     reward_threshold=475.0)
