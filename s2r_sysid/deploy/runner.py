"""One policy runner for every harness: ``load_policy(path) -> PolicyRunner``.

``path`` is a ``policy.zip`` (a stable-baselines3 model) with its sidecar ``policy.json``
(format ``s2r-policy/1``) beside it. The runner

* ``reset()`` starts an episode (forgets the estimator's past);
* ``control_period`` is the frame period (s) the policy was trained for;
* ``act(t, x, theta) -> u``: ``t`` the frame time (s, increasing within an episode,
  measured from the angle's zero: the episode start in simulation, the device's ``ZERO``
  on the rig; an identified gyro drift ``gyro_bias * t`` is removed from ``theta``, or, by
  ``lqr:``, estimated from it),
  ``x`` m and ``theta`` rad the measured values in the log contract's units and signs;
  returns the command ``u`` in [-1, 1] to send now.

It does all of its own state estimation (``s2r_sysid.deploy.estimator``: velocities,
drift, command history and the model's prediction over the dead time), so the deploy
runtime, ``evaluate`` and any outside harness drive it with raw measurements only.

**Security:** ``policy.zip`` is loaded by stable-baselines3, which unpickles parts of it.
Load only policies from a trusted source.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from s2r_sysid.deploy.estimator import Estimator, EstimatorConfig
from s2r_sysid.errors import S2RError

FORMAT = "s2r-policy/1"
FORMAT_NAME, FORMAT_VERSION = FORMAT.split("/")
SIDECAR = "policy.json"


@dataclass(frozen=True)
class PolicySpec:
    """The sidecar ``policy.json``: what the policy observes, sends and was trained on."""

    estimator: EstimatorConfig
    levels: tuple[float, ...]
    control_period: float
    model: Mapping = field(default_factory=dict)
    randomization: Mapping | None = None
    training: Mapping = field(default_factory=dict)
    algorithm: str = "DQN"

    def __post_init__(self):
        object.__setattr__(self, "levels", tuple(float(v) for v in self.levels))
        object.__setattr__(self, "model", MappingProxyType(dict(self.model)))
        if len(self.levels) < 2 or any(not -1.0 <= v <= 1.0 for v in self.levels):
            raise S2RError(f"policy action levels {self.levels!r} must be >= 2 values in [-1, 1]")
        if not (math.isfinite(self.control_period) and 0 < self.control_period <= 5.0):
            raise S2RError(f"policy control_period = {self.control_period!r} s must be in (0, 5] s")

    def to_json(self) -> dict:
        return {"format": FORMAT, "algorithm": self.algorithm,
                "observation": {"size": self.estimator.size, "estimator": self.estimator.to_json()},
                "actions": {"levels": list(self.levels)},
                "control_period": self.control_period,
                "model": dict(self.model), "randomization": self.randomization,
                "training": dict(self.training)}

    def write(self, path) -> Path:
        from s2r_sysid.jsonio import write_json

        return write_json(path, self.to_json())

    @classmethod
    def read(cls, path) -> PolicySpec:
        from s2r_sysid.jsonio import read_json

        p = Path(path)
        doc = read_json(p, what="policy sidecar")
        if not isinstance(doc, Mapping):
            raise S2RError(f"{p}: expected a JSON object")
        fmt = doc.get("format")
        name, _, ver = str(fmt).partition("/")
        if name != FORMAT_NAME:
            raise S2RError(f"{p}: field 'format' is {fmt!r}, expected {FORMAT!r}")
        if not ver.isdigit() or int(ver) != int(FORMAT_VERSION):
            raise S2RError(f"{p}: field 'format' is {fmt!r}, a version this s2r-sysid cannot read "
                           f"(it reads {FORMAT!r}); upgrade s2r-sysid")
        obs = doc.get("observation")
        if not isinstance(obs, Mapping):
            raise S2RError(f"{p}: field 'observation' must be an object")
        est = EstimatorConfig.from_json(obs.get("estimator"), where=f"{p}: field 'observation.estimator'")
        if obs.get("size") != est.size:
            raise S2RError(f"{p}: field 'observation.size' is {obs.get('size')!r}, but the estimator gives "
                           f"{est.size} values")
        acts = doc.get("actions")
        levels = acts.get("levels") if isinstance(acts, Mapping) else None
        if not (isinstance(levels, list) and all(isinstance(v, (int, float)) for v in levels)):
            raise S2RError(f"{p}: field 'actions.levels' must be a list of numbers, got {levels!r}")
        cp = doc.get("control_period")
        if isinstance(cp, bool) or not isinstance(cp, (int, float)):
            raise S2RError(f"{p}: field 'control_period' must be a number (s), got {cp!r}")
        try:
            return cls(est, tuple(levels), float(cp), doc.get("model") or {}, doc.get("randomization"),
                       doc.get("training") or {}, str(doc.get("algorithm", "DQN")))
        except S2RError as exc:
            raise S2RError(f"{p}: {exc}") from None


def sidecar_path(policy_path) -> Path:
    return Path(policy_path).with_name(SIDECAR)


class PolicyRunner:
    """A trained policy with its estimator (see the module docstring)."""

    def __init__(self, spec: PolicySpec, predict):
        self.spec = spec
        self._predict = predict
        self.estimator = Estimator(spec.estimator)
        self.levels = spec.levels

    @property
    def control_period(self) -> float:
        return self.spec.control_period

    def reset(self) -> None:
        self.estimator.reset()

    def observe(self, t: float, x: float, theta: float) -> np.ndarray:
        return self.estimator.observe(t, x, theta)

    def act(self, t: float, x: float, theta: float) -> float:
        obs = self.estimator.observe(t, x, theta)
        k = int(self._predict(obs))
        u = self.levels[k]
        self.estimator.record(u)
        return u


def check_model_matches(spec: PolicySpec, observation_shape, n_actions, *, where: str) -> None:
    """One line naming what differs between a policy and its sidecar (or an environment)."""
    if tuple(observation_shape) != (spec.estimator.size,):
        raise S2RError(f"{where}: the policy observes {tuple(observation_shape)} values but its sidecar's "
                       f"estimator gives ({spec.estimator.size},)")
    if int(n_actions) != len(spec.levels):
        raise S2RError(f"{where}: the policy has {n_actions} actions but its sidecar lists "
                       f"{len(spec.levels)} levels")


#: ``load_policy("lqr:identified.json")``: the model-based baseline
LQR_PREFIX = "lqr:"
LQR_DEFAULT_PERIOD = 0.02


def load_policy(path, *, control_period: float | None = None):
    """The runner of ``policy.zip`` at ``path`` (``policy.json`` beside it). Trusted files only:
    stable-baselines3 unpickles parts of the zip.

    ``"lqr:identified.json"``: instead, a discrete LQR with a steady-state Kalman filter
    designed on that identified model (``control.ReferenceController``), at
    ``control_period`` s (default 0.02): a model-based baseline with the same runner API.

    It limits the process to one BLAS thread (``processes.limit_blas_threads``, unless the
    user sized the pool): ``act`` runs each frame on small matrices, where a multi-threaded
    BLAS made the Kalman LQR's ``act`` 30x slower on a busy machine."""
    from s2r_sysid.processes import limit_blas_threads

    limit_blas_threads()
    if str(path).startswith(LQR_PREFIX):
        return lqr_policy(str(path)[len(LQR_PREFIX):], control_period=control_period or LQR_DEFAULT_PERIOD)
    from s2r_sysid.outputs import check_input_file, check_name_length

    p = check_name_length(path)
    if p.is_dir():
        p = p / "policy.zip"
    check_input_file(p, what="policy")
    side = sidecar_path(p)
    if not side.is_file():
        raise S2RError(f"{side}: policy sidecar not found (it must sit beside {p.name})")
    spec = PolicySpec.read(side)
    try:
        from stable_baselines3 import DQN
    except ImportError:
        raise S2RError("running a policy needs stable-baselines3: pip install -c constraints.txt "
                       "'s2r-sysid[train]'") from None
    try:
        model = DQN.load(str(p), device="cpu")
    except Exception as exc:  # a corrupt zip: SB3 raises many kinds
        raise S2RError(f"{p}: not a stable-baselines3 DQN policy ({type(exc).__name__}: {exc})") from None
    check_model_matches(spec, model.observation_space.shape, model.action_space.n, where=str(p))
    return PolicyRunner(spec, greedy_policy(model))


def policy_track_half_length(path) -> float | None:
    """The track half length (m) the policy at ``path`` was made for, if it says."""
    if str(path).startswith(LQR_PREFIX):
        from s2r_sysid.identify.result import read_fit

        return read_fit(str(path)[len(LQR_PREFIX):]).track_half_length
    p = Path(path)
    side = sidecar_path(p / "policy.zip" if p.is_dir() else p)
    value = PolicySpec.read(side).model.get("track_half_length") if side.is_file() else None
    return float(value) if value is not None else None


def lqr_policy(params_path, *, control_period: float):
    """The LQR + Kalman runner of an identified model (``identified.json``)."""
    from s2r_sysid.identify.model import identified_model
    from s2r_sysid.identify.result import read_fit
    from s2r_sysid.control import ReferenceController

    fit = read_fit(params_path)
    spec = identified_model(fit)
    ctrl = ReferenceController(params=dict(spec.values), effects=spec.effects, control_period=control_period)
    if "gyro_bias" not in spec.effects:
        return ctrl
    return DriftEstimating(ctrl, Estimator(EstimatorConfig(params=dict(spec.values), effects=spec.effects,
                                                           history=0, predictor="none", method="kalman",
                                                           noise=fit.noise)))


class DriftEstimating:
    """The LQR of a ``ReferenceController`` on the state of the ``Estimator``'s Kalman filter,
    which has the gyro drift in its state (``drift``, ``drift_rate``, starting from the
    fitted ``gyro_bias`` with its prior, see ``deploy.estimator``), as a trained policy's
    ``kalman`` estimator does: the drift is estimated, not subtracted open loop. A fitted
    bias is uncertain (a 30 s swing through the firmware in simavr fit -0.0005 +- 0.0006
    rad/s for a true 0.001) and a cart balancing on a wrong angle runs away: ``lqr:`` of that
    fit, the fitted bias subtracted, reached the track limit in 10 of 10 episodes within
    8.2 s. Same runner API; ``u = clip(-K (s, u_{k-1} .. u_{k-m}))`` with ``s`` the filter's
    physical state (x, x_dot, theta, theta_dot and, with ``motor_lag``, the motor force)."""

    def __init__(self, ctrl, estimator: Estimator):
        self.ctrl = ctrl
        self.estimator = estimator
        self._n = int(ctrl.phi.shape[0])  # the physical states; the gain's others are the buffered commands
        self._m = int(ctrl.gain.size) - self._n
        states = estimator.filter_states
        if len(states) != self._n + 2 or states[-2:] != ("drift", "drift_rate"):
            raise S2RError(f"the LQR's estimator has states {states!r}: expected the controller's {self._n} "
                           "and the drift")
        self.reset()

    @property
    def control_period(self) -> float:
        return self.ctrl.control_period

    def reset(self) -> None:
        self.estimator.reset()
        self._hist = np.zeros(self._m)  # u_{k-1} .. u_{k-m}

    def act(self, t: float, x: float, theta: float) -> float:
        self.estimator.observe(t, x, theta)
        u = self.ctrl.command(np.concatenate([self.estimator.mean[:self._n], self._hist]))
        self.estimator.record(u)
        if self._m:
            self._hist = np.concatenate([[u], self._hist[:-1]])
        return u


def greedy_policy(model):
    """``predict(obs) -> action``: a fast greedy action: the Q-network's argmax (what ``model.predict`` does, without its
    input checks, 10x faster per call)."""
    import torch

    q_net = model.q_net
    q_net.eval()

    def predict(obs: np.ndarray) -> int:
        with torch.no_grad():
            q = q_net(torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1))
        return int(q.argmax(dim=1)[0])

    return predict

