"""Offscreen pictures of the cart-pole: ``mujoco.Renderer``, a framing camera, a
translucent second cart and pole, and caption text.

``CartPoleView(model, width=, height=)`` renders ``picture(data, ghost=, caption=)``:

* ``data``: the ``MjData`` whose cart and pole are drawn solid;
* ``ghost``: ``(x, theta)`` of a second cart and pole drawn translucent over the first
  (``mujoco.mjv_addGeoms`` of a second ``MjData``, dynamic bodies only), or ``None``;
* ``caption``: lines of text in the top-left corner (Pillow).

The camera looks along +y at the track centre, so +x is to the right and the picture's
column of the cart follows x; its distance fits the whole track and a pole of the
model's length upright or hanging. Shadows and reflections are off: software rendering
costs about 5x more with them, and multisampling, about 2x. The size must fit the model's offscreen buffer
(``<visual><global offwidth offheight>``); ``render_model`` sets it to the size asked for.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.sim.gl_backend import HINT, use_backend

#: largest picture, px (width, height)
MAX_SIZE = (1920, 1080)
GHOST_RGBA = (0.95, 0.95, 1.0, 0.35)
CART_RGBA = (0.85, 0.45, 0.1, 1.0)  # mat_cart of models/cartpole.xml: what a test looks for


def check_size(width: int, height: int, *, option: str = "--size") -> tuple[int, int]:
    """``(width, height)`` within [16, MAX_SIZE]; a one-line error otherwise."""
    w, h = int(width), int(height)
    if not (16 <= w <= MAX_SIZE[0] and 16 <= h <= MAX_SIZE[1]):
        raise S2RError(f"{option} {width}x{height}: outside 16x16 .. {MAX_SIZE[0]}x{MAX_SIZE[1]} px")
    return w, h


def parse_size(text: str, *, option: str = "--size") -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``."""
    w, sep, h = str(text).lower().partition("x")
    try:
        if not sep:
            raise ValueError
        width, height = int(w), int(h)
    except ValueError:
        raise S2RError(f"{option} {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 640x480") from None
    return check_size(width, height, option=option)  # its own message: the range


def render_model(spec: mujoco.MjSpec, *, width: int, height: int, antialias: bool = False) -> mujoco.MjModel:
    """Compile ``spec`` for pictures of ``width`` x ``height``: the offscreen buffer fits
    them, the floor is below a hanging pole, and multisampling is off unless
    ``antialias`` (4 samples: software rendering takes about 2x longer at 640x480)."""
    check_size(width, height)
    spec.visual.quality.offsamples = 4 if antialias else 0
    spec.visual.global_.offwidth = max(int(spec.visual.global_.offwidth), width)
    spec.visual.global_.offheight = max(int(spec.visual.global_.offheight), height)
    floor = spec.geom("floor")
    pole = spec.geom("pole_rod")
    if floor is not None and pole is not None:
        floor.pos = [0.0, 0.0, -(_rod_length(pole.fromto) + 0.05)]
    return spec.compile()


def _rod_length(fromto) -> float:
    a = np.asarray(fromto, float)
    return float(np.linalg.norm(a[3:] - a[:3]))


def _framing_camera(model: mujoco.MjModel, aspect: float) -> mujoco.MjvCamera:
    """A free camera at -y looking at the track centre, fitting track and pole."""
    slider = model.joint("slider").id
    track = float(np.max(np.abs(model.jnt_range[slider]))) if model.jnt_limited[slider] else 1.0
    pole = model.geom("pole_rod")
    length = float(2 * pole.size[1]) if pole.type == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.5
    half_w = track + 0.12 + 0.3 * length  # stops and a leaning pole
    half_h = length + 0.08
    fovy = math.radians(float(model.vis.global_.fovy))
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (0.0, 0.0, 0.0)
    cam.azimuth = 90.0
    cam.elevation = -5.0
    cam.distance = 1.05 * max(half_h, half_w / aspect) / math.tan(fovy / 2)
    return cam


class CartPoleView:
    """Pictures of ``model`` (a cart-pole MJCF: bodies ``cart``, ``pole``; geom ``pole_rod``)."""

    def __init__(self, model: mujoco.MjModel, *, width: int = 640, height: int = 480, camera: str | None = None):
        width, height = check_size(width, height)
        buf = (int(model.vis.global_.offwidth), int(model.vis.global_.offheight))
        if width > buf[0] or height > buf[1]:
            raise S2RError(f"size {width}x{height}: larger than the model's offscreen buffer {buf[0]}x{buf[1]} "
                           "(<visual><global offwidth offheight> in the MJCF)")
        self.backend = use_backend()
        self.model = model
        self.width, self.height = width, height
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # the GL context: a library that loads but cannot draw
            raise S2RError(f"MUJOCO_GL={self.backend}: cannot create an offscreen GL context "
                           f"({str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}); "
                           f"{HINT}") from None
        scene = self._renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.camera = camera if camera is not None else _framing_camera(model, width / height)
        self._option = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._ghost = mujoco.MjData(model)
        self._qadr = (int(model.jnt_qposadr[model.joint("slider").id]), int(model.jnt_qposadr[model.joint("hinge").id]))
        self._font = None

    def __enter__(self) -> CartPoleView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the GL context (also at garbage collection, but interpreter exit may be too late)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def place(self, data: mujoco.MjData, x: float, theta: float) -> mujoco.MjData:
        """Put the cart at ``x`` m and the pole at ``theta`` rad in ``data`` (kinematics only)."""
        data.qpos[self._qadr[0]] = x
        data.qpos[self._qadr[1]] = theta
        mujoco.mj_kinematics(self.model, data)
        return data

    def picture(self, data: mujoco.MjData, *, ghost: tuple[float, float] | None = None,
                caption=()) -> np.ndarray:
        """``(height, width, 3)`` uint8 RGB picture of ``data`` (see the module docstring)."""
        if self._renderer is None:
            raise S2RError("CartPoleView: closed")
        r = self._renderer
        r.update_scene(data, camera=self.camera, scene_option=self._option)
        if ghost is not None and all(math.isfinite(v) for v in ghost):
            self.place(self._ghost, *ghost)
            scene = r.scene
            first = scene.ngeom
            mujoco.mjv_addGeoms(self.model, self._ghost, self._option, self._pert,
                                mujoco.mjtCatBit.mjCAT_DYNAMIC, scene)
            for i in range(first, scene.ngeom):
                scene.geoms[i].rgba[:] = GHOST_RGBA
        img = r.render()
        if caption:
            img = self._caption(img, caption)
        return img

    def _caption(self, img: np.ndarray, lines) -> np.ndarray:
        from PIL import Image, ImageDraw, ImageFont

        if self._font is None:
            self._font = ImageFont.load_default(size=max(10, self.height // 30))
        pic = Image.fromarray(img)
        draw = ImageDraw.Draw(pic)
        text = "\n".join(lines)
        box = draw.multiline_textbbox((8, 6), text, font=self._font)
        draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(0, 0, 0))
        draw.multiline_text((8, 6), text, font=self._font, fill=(235, 235, 235))
        return np.asarray(pic)


__all__ = ["CART_RGBA", "MAX_SIZE", "CartPoleView", "check_size", "parse_size", "render_model"]
