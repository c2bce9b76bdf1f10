"""``s2r-sysid render``, ``bench render`` and the environment's ``render_mode``.

The clip test renders with OSMesa, as CI does (``.ci/run`` sets ``S2R_REQUIRE_OSMESA=1``
so that a missing ``libosmesa6`` fails there instead of skipping). The other tests use
whatever backend this machine chooses (``sim.gl_backend``).
"""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from s2r_sysid.cli import main
from s2r_sysid.errors import S2RError
from s2r_sysid.sim import gl_backend as backend

REPO = Path(__file__).resolve().parents[1]
INI_LOG = REPO / "logs" / "ini" / "validate" / "Experiment-2550.mcap"
MAIN = "import sys; from s2r_sysid.cli import main; sys.exit(main())"


def _osmesa_or_skip():
    if ctypes.util.find_library("OSMesa") is None:
        if os.environ.get("S2R_REQUIRE_OSMESA"):
            pytest.fail("libOSMesa is not installed, and S2R_REQUIRE_OSMESA is set (make setup installs libosmesa6)")
        pytest.skip("libOSMesa is not installed (make setup installs libosmesa6 as root)")


def _frames(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.stack(list(iio.imiter(path)))


def _cart_column(frames: np.ndarray) -> np.ndarray:
    """Mean picture column of the cart's orange (mat_cart 0.85 0.45 0.1) in each frame."""
    f = frames.astype(int)
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    mask = (r > 140) & (g > 50) & (g < 160) & (b < 90) & (r - g > 50)
    cols = np.arange(frames.shape[2])
    return np.array([(m * cols).sum() / max(m.sum(), 1) for m in mask]), mask.sum(axis=(1, 2))


def test_a_clip_rendered_with_osmesa_shows_the_logged_cart(tmp_path):
    _osmesa_or_skip()
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.render.replay import frame_times

    out = tmp_path / "clip.mp4"
    env = dict(os.environ, MUJOCO_GL="osmesa", PYTHONPATH=str(REPO))
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([sys.executable, "-c", MAIN, "render", str(INI_LOG), "--size", "320x240", "--fps", "25",
                           "--duration", "3", "--out", str(out)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "MUJOCO_GL=osmesa" in proc.stdout
    frames = _frames(out)
    assert frames.shape[1:] == (240, 320, 3) and len(frames) == 76
    # not blank: every frame has structure
    assert min(float(f.std()) for f in frames) > 10.0
    # it changes over time
    diffs = np.abs(np.diff(frames.astype(int), axis=0)).mean(axis=(1, 2, 3))
    assert np.mean(diffs > 0.05) > 0.9
    # the cart's column follows the logged x
    episode = read_log(INI_LOG).episodes[0]
    t = frame_times(episode, fps=25, start=0.0, duration=3.0, where="test")
    x = np.interp(t, episode.t_meas, episode.x)
    col, pixels = _cart_column(frames)
    assert pixels.min() > 30
    assert np.ptp(x) > 0.05
    # a line in the rendered pictures (the test above); H.264 blurs the cart's edges by a pixel or two
    assert np.corrcoef(col, x)[0, 1] > 0.95
    cfg = out.with_name("clip.mp4.config.json")
    assert cfg.is_file() and '"render"' in cfg.read_text()


def test_gif_and_the_environment_render_the_same_model(tmp_path):
    import gymnasium as gym
    from PIL import Image

    import s2r_sysid  # noqa: F401  (registers the environment)

    out = tmp_path / "clip.gif"
    assert main(["render", str(INI_LOG), "--size", "96x72", "--fps", "10", "--duration", "1", "--out", str(out)]) == 0
    with Image.open(out) as im:
        assert im.n_frames == 11 and im.size == (96, 72)
    env = gym.make("s2r_sysid/CartPoleMuJoCo-v0", render_mode="rgb_array", render_width=96, render_height=72)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (72, 96, 3) and first.dtype == np.uint8 and first.std() > 5
    for _ in range(8):
        if env.step(1)[2]:
            break
    assert np.abs(env.render().astype(int) - first).mean() > 0.1  # the cart moved
    env.close()


def test_the_cart_column_is_linear_in_x_and_the_pole_does_not_move_it():
    import mujoco

    from s2r_sysid.sim.view import CartPoleView, render_model
    from s2r_sysid.sim.mujoco_model import build_spec

    m = render_model(build_spec(track_half_length=0.22), width=160, height=120)
    xs = np.linspace(-0.2, 0.2, 7)
    with CartPoleView(m, width=160, height=120) as view:
        d = mujoco.MjData(m)
        for theta in (0.0, 1.5, 3.0):
            col, pixels = _cart_column(np.stack([view.picture(view.place(d, x, theta)) for x in xs]))
            assert pixels.min() > 20 and np.ptp(pixels) <= 0.1 * pixels.max()  # the whole cart, always
            fit = np.polyfit(xs, col, 1)
            assert fit[0] > 0 and np.abs(col - np.polyval(fit, xs)).max() < 0.3  # px


def test_render_mode_none_warns_and_returns_nothing():
    from s2r_sysid.sim.env import CartPoleMuJoCoEnv

    env = CartPoleMuJoCoEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_human_mode_needs_a_display(monkeypatch):
    from s2r_sysid.sim.env import CartPoleMuJoCoEnv

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform in ("darwin", "win32"):
        pytest.skip("a display is assumed on macOS and Windows")
    with pytest.raises(S2RError, match="display"):
        CartPoleMuJoCoEnv(render_mode="human")
    assert "human" not in CartPoleMuJoCoEnv().metadata["render_modes"]


def test_the_overlay_is_the_model_prediction_reanchored(tmp_path):
    from s2r_sysid.identify.model import ModelSpec, gymnasium_model
    from s2r_sysid.logio.reader import read_log
    from s2r_sysid.render.replay import episode_clip
    from s2r_sysid.rig.presets import get_preset, resolve_truth
    from s2r_sysid.rig.run import RigConfig, run_rig

    log = run_rig(RigConfig(out=tmp_path / "rig.mcap", preset="bench", experiment="mixed", duration=8.0, seed=1))
    episode = read_log(log).episodes[0]
    truth, active = resolve_truth(get_preset("bench"))
    err = {}
    for name, model in (("truth", ModelSpec("truth", dict(truth), active)), ("gymnasium", gymnasium_model())):
        clip = episode_clip(episode, fps=50, model=model, anchor_s=1.0)
        assert np.isfinite(clip.theta_model).mean() > 0.9
        err[name] = float(np.sqrt(np.nanmean((clip.theta_model - clip.theta) ** 2)))
    assert err["truth"] < 0.3 * err["gymnasium"], err


@pytest.mark.parametrize("argv, match", [
    (["--episode", "3"], "has 1 episode"),
    (["--size", "4000x3000"], "4000x3000"),
    (["--size", "641x480"], "even"),
    (["--start", "60"], "beyond the episode"),
    (["--out-name", "video.avi"], "video type"),
    (["--rig", "bench"], "--rig"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, match):
    out = tmp_path / "video.mp4"
    if argv[0] == "--out-name":
        out, argv = tmp_path / argv[1], []
    assert main(["render", str(INI_LOG), *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("s2r-sysid: error:")]
    assert len(lines) == 1 and match in lines[0] and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_an_empty_log_is_refused(tmp_path, capsys):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["render", str(empty), "--out", str(tmp_path / "v.mp4")]) == 2
    err = capsys.readouterr().err
    assert "empty.mcap" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.mcap"]


@pytest.mark.parametrize("requested", ["", "osmesa"])
def test_a_missing_gl_library_names_the_package_and_mujoco_gl(monkeypatch, capsys, tmp_path, requested):
    monkeypatch.setattr(backend, "_has_library", lambda name: False)
    monkeypatch.setenv("MUJOCO_GL", requested)
    assert main(["render", str(INI_LOG), "--out", str(tmp_path / "v.mp4")]) == 2
    err = capsys.readouterr().err
    assert "libosmesa6" in err and "MUJOCO_GL" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_backend_choice(monkeypatch):
    monkeypatch.setattr(backend, "_has_library", lambda name: True)
    monkeypatch.setattr(backend, "_has_gpu", lambda: False)
    assert backend.choose_backend({}) == "osmesa"
    monkeypatch.setattr(backend, "_has_gpu", lambda: True)
    assert backend.choose_backend({}) == "egl"
    assert backend.choose_backend({"MUJOCO_GL": "OSMesa"}) == "osmesa"  # the user's choice wins
    monkeypatch.setattr(backend, "_has_library", lambda name: name == "egl")
    monkeypatch.setattr(backend, "_has_gpu", lambda: False)
    assert backend.choose_backend({}) == "egl"  # Mesa's software EGL when OSMesa is missing


def test_a_policy_renders_on_a_virtual_rig(tmp_path, trained_policy):
    out = tmp_path / "policy.gif"
    assert main(["render", "--policy", str(trained_policy / "policy.zip"), "--rig", "bench", "--duration", "1",
                 "--fps", "10", "--size", "64x48", "--overlay", "--out", str(out)]) == 0
    from PIL import Image

    with Image.open(out) as im:
        assert 2 <= im.n_frames <= 11


def test_bench_render_quick(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "render", "--quick", "--json", str(out)]) == 0
    import json

    doc = json.loads(out.read_text())
    assert [(f["width"], f["overlay"]) for f in doc["figures"]] == [(320, False), (320, True)]
    assert all(f["frames"] == 51 and f["frames_per_s"] > 0 and f["realtime_ratio"] > 0 for f in doc["figures"])
    assert "x real time" in capsys.readouterr().out
