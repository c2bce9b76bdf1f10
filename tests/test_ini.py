"""Real data (issue 4): on the INI recordings, a fit on logs/ini/test beats both the INI
authors' hand-tuned values and Gymnasium's CartPole-v1 constants on logs/ini/validate,
with the same windows and the same 0.3 s open-loop horizon."""

from __future__ import annotations

import pytest

from s2r_sysid.identify.model import gymnasium_model, identified_model
from s2r_sysid.effects import default_catalogue
from s2r_sysid.identify.fit import fit_episodes, read_episodes
from s2r_sysid.identify.score import window_errors
from s2r_sysid.identify.windows import make_windows
from tests.conftest import BUNDLED_INI as INI


@pytest.mark.slow
def test_identified_beats_hand_tuned_and_gymnasium_on_heldout_ini():
    train = read_episodes(sorted(str(p) for p in (INI / "test").glob("*.mcap")))
    heldout = read_episodes(sorted(str(p) for p in (INI / "validate").glob("*.mcap")))
    assert len(train) == 50 and len(heldout) == 20
    cat = default_catalogue()
    # 100 of the training windows (a seeded, even subsample): the same claim at a fraction of
    # the fit's time (the fit on all of them is make example's). Measured on validate:
    # identified 1.6 mm / 65 mrad, hand-tuned 19.6 / 84.6, gymnasium 52.3 / 216.0
    # (the values are what is scored: the uncertainty analysis is skipped)
    fit = fit_episodes(train, effects="all", max_windows=100, progress=None, analyse_fit=False)
    windows = make_windows(heldout, window_s=0.3)
    models = {
        "identified": identified_model(fit.result, catalogue=cat),
        "hand_tuned": identified_model(INI / "hand_tuned.json", catalogue=cat, name="hand_tuned"),
        "gymnasium": gymnasium_model(catalogue=cat),
    }
    rmse = {name: window_errors(windows, m.values, cat.active(m.effects), gravity=m.gravity).rmse()
            for name, m in models.items()}
    print({k: (round(v[0] * 1000, 2), round(v[1] * 1000, 2)) for k, v in rmse.items()})
    for other in ("hand_tuned", "gymnasium"):
        assert rmse["identified"][0] < rmse[other][0], other
        assert rmse["identified"][1] < rmse[other][1], other
