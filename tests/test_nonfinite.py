"""NaN and Inf (issue 9, section 4): a non-finite sample splits its episode there, the
count is reported, and nothing else is lost."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from s2r_sysid.diagnose.compare import compare_models
from s2r_sysid.identify.model import standard_models
from s2r_sysid.effects import default_catalogue
from s2r_sysid.identify.initial import regress
from s2r_sysid.identify.windows import make_windows
from s2r_sysid.logio.episode import Episode, split_nonfinite
from s2r_sysid.logio.info import file_info
from s2r_sysid.logio.reader import read_log
from s2r_sysid.rig.run import RigConfig, simulate
from tests.logedit import rewrite_log

NAN = float("nan")
K = 300  # the corrupted sample: 6 s into the first (swing) episode


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("nonfinite")
    good = d / "good.mcap"
    simulate(RigConfig(out=good, preset="bench", experiment="mixed", duration=30.0, seed=1))
    return {
        "good": good,
        "theta": rewrite_log(good, d / "nan_theta.mcap", replace={("theta", K): NAN}),
        "u": rewrite_log(good, d / "nan_u.mcap", replace={("u", K): NAN}),
        "x": rewrite_log(good, d / "inf_x.mcap", replace={("x", K): math.inf}),
    }


def _absolute(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    """Frame and command times as absolute ns."""
    return (ep.t0_ns + np.round(ep.t_meas * 1e9).astype(np.int64),
            ep.t0_ns + np.round(ep.t_cmd * 1e9).astype(np.int64))


def _missing(times: np.ndarray, kept: np.ndarray, tol_ns: int = 1000) -> int:
    """How many of ``times`` have no ``kept`` time within ``tol_ns``."""
    kept = np.sort(kept)
    i = np.clip(np.searchsorted(kept, times), 1, kept.size - 1)
    near = np.minimum(np.abs(kept[i] - times), np.abs(kept[i - 1] - times))
    return int(np.count_nonzero(near > tol_ns))


@pytest.mark.parametrize("field", ["theta", "x", "u"])
def test_a_nonfinite_sample_splits_the_episode_and_nothing_else_is_lost(logs, field):
    good, bad = read_log(logs["good"]), read_log(logs[field])
    assert len(bad.episodes) == len(good.episodes) + 1
    first, a, b = good.episodes[0], bad.episodes[0], bad.episodes[1]
    assert (a.start_reason, a.end_reason, b.start_reason, b.end_reason) == (
        first.start_reason, "non_finite", "non_finite", first.end_reason)
    for ep in bad.episodes:
        for v in (ep.t_meas, ep.x, ep.theta, ep.t_cmd, ep.u, ep.theta_unwrapped):
            assert np.all(np.isfinite(v))
    frames, commands = _absolute(first)
    kept = np.concatenate([_absolute(a)[0], _absolute(b)[0]])
    kept_cmd = np.concatenate([_absolute(a)[1], _absolute(b)[1]])
    # a bad frame loses itself; a bad command the frame received while it held (one at 50 Hz)
    assert kept.size == frames.size - 1 and _missing(frames, kept) == 1 and _missing(kept, frames) == 0
    assert _missing(commands, kept_cmd) == (1 if field == "u" else 0) and _missing(kept_cmd, commands) == 0
    # the later episodes are untouched
    for g, e in zip(good.episodes[1:], bad.episodes[2:]):
        assert e.t0_ns == g.t0_ns and np.array_equal(e.x, g.x) and np.array_equal(e.u, g.u)
    # the count is reported, by the reader and in log info
    (w,) = [w for w in bad.warnings if "non-finite" in w]
    assert "1 non-finite sample" in w and re.search(rf"{field} at (5\.9|6\.0)", w) and "NaN" in w
    assert any(w in v for v in file_info(logs[field]).warnings)


def test_a_nan_in_theta_no_longer_drops_the_rest_of_the_episode(logs):
    """The issue: 'fit then says converged on a tenth of the windows'."""
    n_good = make_windows(read_log(logs["good"]).episodes, window_s=0.5).n
    n_bad = make_windows(read_log(logs["theta"]).episodes, window_s=0.5).n
    assert n_bad >= n_good - 2


def test_theta_unwrapped_keeps_a_nan_in_place():
    th = np.array([3.0, 3.1, NAN, -3.1, -3.0])
    ep = Episode("e", 0, 0, np.zeros(0), np.zeros(0), np.arange(5) * 0.02, np.zeros(5), th)
    out = ep.theta_unwrapped
    assert math.isnan(out[2])
    assert out[3] == pytest.approx(2 * math.pi - 3.1) and out[4] == pytest.approx(2 * math.pi - 3.0)


def _episode(n=50, **bad):
    t = np.arange(n) * 0.02
    arrays = {"t_meas": t.copy(), "x": 0.01 * np.sin(t), "theta": 0.1 * np.cos(t),
              "t_cmd": t + 0.001, "u": 0.5 * np.sin(3 * t)}
    for name, idx in bad.items():
        arrays[name][idx] = NAN
    return Episode("synthetic", 4, 10**9, arrays["t_cmd"], arrays["u"], arrays["t_meas"], arrays["x"],
                   arrays["theta"], fields={"gyro": np.ones(n)}, start_reason="swing", end_reason="fall")


def test_split_times_and_commands():
    ep = _episode(theta=[20])
    split = split_nonfinite(ep)
    a, b = split.pieces
    assert a.t_meas.size == 20 and b.t_meas.size == 29 and split.frames_left_out == 0
    # the second piece starts at its own time 0, inherits the command holding at the cut
    assert b.t0_ns == 10**9 + round(ep.t_cmd[19] * 1e9)
    assert b.t_cmd[0] == 0.0 and b.u[0] == ep.u[19]
    assert b.t0_ns + b.t_meas[0] * 1e9 == pytest.approx(10**9 + ep.t_meas[21] * 1e9, abs=1)
    assert b.fields["gyro"].size == 29 and (a.index, b.index) == (4, 5)
    # a bad command: the frame received while it held is left out, no command inherited
    split = split_nonfinite(_episode(u=[20]))
    a, b = split.pieces
    assert split.frames_left_out == 1 and a.t_meas.size == 21 and b.t_meas.size == 28
    assert b.u[0] == _episode().u[21]
    # several bad samples, a bad first frame, a non-finite time
    split = split_nonfinite(_episode(theta=[0, 10, 11], t_meas=[30], u=[40]))
    assert [p.t_meas.size for p in split.pieces] == [9, 18, 10, 8] and split.frames_left_out == 1  # 41 under u[40]
    assert [b.field for b in split.bad] == ["theta", "theta", "theta", "t", "u"]
    assert "5 non-finite samples" in split.describe(_episode())
    # a finite episode is returned as it is
    ep = _episode()
    assert split_nonfinite(ep).pieces == (ep,)


def test_one_nan_in_u_gives_no_linalg_error(logs):
    """The issue: 'one NaN in u gives a LinAlgError traceback in identify/initial.py' (for
    episodes given to the library as they are, without read_log's split)."""
    good = read_log(logs["good"]).episodes
    ep = good[0]
    u = ep.u.copy()
    u[K] = NAN
    episodes = [Episode(ep.source, ep.index, ep.t0_ns, ep.t_cmd, u, ep.t_meas, ep.x, ep.theta, rig=ep.rig)]
    cat = default_catalogue()
    est = regress(episodes + list(good[1:]), effects=cat.resolve("all"), start=cat.nominal().to_dict(), fixed=())
    assert all(math.isfinite(v) for v in est.values.values())


def test_compare_does_not_score_every_model_diverged(logs):
    def scores(path):
        episodes = read_log(path).episodes
        result = compare_models(episodes, standard_models(episodes), horizons=(0.5,), stride_s=1.0)
        return result, {m.name: m.fit_x[0] for m in result.models}

    good, fit_good = scores(logs["good"])
    bad, fit_bad = scores(logs["u"])
    assert not any("diverged" in n for n in bad.notes)
    for name, v in fit_good.items():
        assert fit_bad[name] == pytest.approx(v, abs=5.0)
