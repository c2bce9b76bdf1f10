"""Running a policy on a rig: the estimator, the policy runner and ``evaluate``.

``load_policy(path) -> PolicyRunner`` (``reset()``, ``control_period``, ``act(t, x, theta)
-> u``) is the one runner every harness uses: the Pi runtime, ``s2r-sysid evaluate`` and
outside tools; ``load_policy("lqr:identified.json")`` is the model-based LQR baseline.

* ``s2r_sysid.protocol`` (shared with the virtual device): the serial protocol
  ``s2r-serial/1`` (``docs/serial-protocol.md``);
* ``runtime``: ``s2r-sysid deploy`` and ``record`` on the rig's computer (``docs/deploy.md``);
* ``bench``: ``s2r-sysid bench deploy``.
"""

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig
from s2r_sysid.deploy.runner import PolicyRunner, PolicySpec, load_policy

__all__ = ["Estimator", "EstimatorConfig", "PolicyRunner", "PolicySpec", "load_policy"]
