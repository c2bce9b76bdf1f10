"""Domain randomisation around identified values, and DQN training.

``distribution``: the ``s2r-dr/1`` file and the ``Sampler``; ``envs``: the training
environment (the MuJoCo cart-pole seen through the rig's estimator); ``train``:
``s2r-sysid train``; ``transfer``: ``s2r-sysid bench transfer``.
"""
