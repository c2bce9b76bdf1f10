"""Typed records: the MuJoCo check of a fit, the selection's candidate scores; their
JSON keeps the ``s2r-fit/1`` / ``s2r-diagnosis/1`` keys."""

from __future__ import annotations

import json
import math

import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.identify.result import FitResult, FitStatus, MujocoCheck, ParamEstimate, Rmse, read_fit

PARAM = ParamEstimate("latency", "s", 0.04, 0.001, True, False, False, 0.0, 0.3, "fit")
#: A fit result holds every rigid-body parameter (read_fit refuses one without).
RIGID = tuple(ParamEstimate(n, "", v, 0.01, True, False, False, 0.0, 100.0, "fit")
              for n, v in (("mass_cart", 0.5), ("mass_pole", 0.1), ("pole_length", 0.5), ("force_max", 5.0)))


def _result(**kw) -> FitResult:
    return FitResult(FitStatus.CONVERGED, RIGID + (PARAM,), ("latency",), Rmse(1e-3, 2e-3), None, ("a.mcap",), "casadi", 1.0, 3,
                     **kw)


def test_mujoco_check_is_a_record_with_the_old_json(tmp_path):
    check = MujocoCheck(12, 0.002, Rmse(1e-3, 2e-3), Rmse(9e-4, 1.8e-3), Rmse(1e-4, 3e-4))
    path = _result(mujoco_check=check).write(tmp_path / "identified.json")
    doc = json.loads(path.read_text())["mujoco_check"]
    assert doc == {"windows": 12, "timestep_s": 0.002, "rmse_mujoco_vs_data": {"x": 1e-3, "theta": 2e-3},
                   "rmse_analytic_vs_data": {"x": 9e-4, "theta": 1.8e-3},
                   "rmse_mujoco_vs_analytic": {"x": 1e-4, "theta": 3e-4}}
    back = read_fit(path).mujoco_check
    assert back == check and back.rmse_mujoco_vs_data.theta == 2e-3


def test_mujoco_check_absent_and_malformed(tmp_path):
    path = _result().write(tmp_path / "identified.json")
    assert read_fit(path).mujoco_check is None
    doc = json.loads(path.read_text())
    doc["mujoco_check"] = {"windows": 3, "rmse_mujoco_vs_data": [1, 2]}
    path.write_text(json.dumps(doc))
    with pytest.raises(S2RError, match="mujoco_check.rmse_mujoco_vs_data"):
        read_fit(path)


def test_candidate_scores_are_named():
    from s2r_sysid.diagnose.select import Alternative, CandidateScore

    c = CandidateScore(0.2, 0.5, 1e-4)
    assert (c.heldout_error_with, c.improvement, c.p_value) == (0.2, 0.5, 1e-4)
    assert c._asdict() == {"heldout_error_with": 0.2, "improvement": 0.5, "p_value": 1e-4}
    a = Alternative(0.21, 0.6)
    assert a._asdict() == {"heldout_error": 0.21, "p_value": 0.6, "nested": False} and not math.isnan(a.p_value)


def test_rmse_of_zero_reads_back_as_zero(tmp_path):
    """A perfect fit (RMSE 0.0, e.g. noiseless synthetic data) stays 0.0, not NaN."""
    path = FitResult(FitStatus.CONVERGED, RIGID + (PARAM,), ("latency",), Rmse(0.0, 0.0), Rmse(0.0, 1e-3), ("a.mcap",),
                     "casadi", 1.0, 3).write(tmp_path / "identified.json")
    back = read_fit(path)
    assert back.train_rmse == Rmse(0.0, 0.0)
    assert back.heldout_rmse == Rmse(0.0, 1e-3)
    doc = json.loads(path.read_text())
    doc["metrics"]["train_rmse"] = {"x": None, "theta": 0.0}
    path.write_text(json.dumps(doc))
    r = read_fit(path).train_rmse
    assert math.isnan(r.x) and r.theta == 0.0
