"""Running a policy on a rig: the estimator, the policy runner and ``evaluate``.

``load_policy(path) -> PolicyRunner`` (``reset()``, ``control_period``, ``act(t, x, theta)
-> u``) is the one runner every harness uses: the Pi runtime, ``s2r-sysid evaluate`` and
outside tools. The Arduino firmware and the serial protocol arrive with a later issue.
"""

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig
from s2r_sysid.deploy.runner import PolicyRunner, PolicySpec, load_policy

__all__ = ["Estimator", "EstimatorConfig", "PolicyRunner", "PolicySpec", "load_policy"]
