"""See it: offscreen videos of logs, of a model against a log, and of policies.

* ``sim.gl_backend`` (re-exported here): which OpenGL backend renders without a display
  (OSMesa, EGL, ``MUJOCO_GL``);
* ``sim.view`` (re-exported here): ``CartPoleView``, pictures of a cart-pole MJCF with
  ``mujoco.Renderer`` (also the environment's ``render_mode="rgb_array"``);
* ``video``: ``VideoWriter``, mp4 through imageio-ffmpeg or GIF;
* ``replay``: ``s2r-sysid render`` (``RenderConfig``, ``run_render``);
* ``bench``: ``s2r-sysid bench render``.
"""

from s2r_sysid.sim.gl_backend import choose_backend, use_backend
from s2r_sysid.render.replay import Clip, RenderConfig, RenderResult, episode_clip, run_render, write_clip
from s2r_sysid.render.video import VideoWriter
from s2r_sysid.sim.view import CartPoleView, parse_size, render_model

__all__ = ["CartPoleView", "Clip", "RenderConfig", "RenderResult", "VideoWriter", "choose_backend",
           "episode_clip", "parse_size", "render_model", "run_render", "use_backend", "write_clip"]
