"""One implementation per concept: the rig metadata's track half length, the delayed
zero-order-hold command mean, the Gymnasium constants, joint addressing."""

from __future__ import annotations

import numpy as np
import pytest

from s2r_sysid.errors import S2RError
from s2r_sysid.logio.episode import Episode


def _episode(rig) -> Episode:
    t = np.arange(0, 4.0, 0.02)
    return Episode("bad.mcap", 0, 0, t, 0.5 * np.sin(t), t, 0.1 * np.sin(t), np.pi + 0.1 * np.cos(t), rig=rig)


@pytest.mark.parametrize("value", ["abc", "-0.4", "0"])
def test_track_half_length_has_one_reader(value):
    """fit, where, diagnose and the MuJoCo solver read the travel limit through
    identify.priors.track_half_length: a bad value is the same one-line error in each."""
    from s2r_sysid.diagnose.where import analyse_where
    from s2r_sysid.identify import mujoco_fit
    from s2r_sysid.identify.priors import track_half_length
    from s2r_sysid.identify.score import window_errors
    from s2r_sysid.identify.windows import make_windows

    ep = _episode({"track_half_length_m": value})
    with pytest.raises(S2RError, match="bad.mcap: rig metadata track_half_length_m"):
        track_half_length([ep])
    w = make_windows([ep], window_s=0.5)
    with pytest.raises(S2RError, match="bad.mcap: rig metadata track_half_length_m"):
        mujoco_fit._track_half_length(w)
    from s2r_sysid.effects import default_catalogue

    cat = default_catalogue()
    vals = cat.nominal().with_effects(()).to_dict()
    err = window_errors(w, vals, ())
    with pytest.raises(S2RError, match="bad.mcap: rig metadata track_half_length_m"):
        analyse_where(w, err, values=vals, effects=(), label="base")
    assert track_half_length([_episode({}), _episode({"track_half_length_m": "0.45"})]) == 0.45
