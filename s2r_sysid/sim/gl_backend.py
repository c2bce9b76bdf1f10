"""Which OpenGL backend renders offscreen: OSMesa, EGL, or what ``MUJOCO_GL`` says.

``mujoco.Renderer`` draws through the GL context class that MuJoCo chose from the
environment variable ``MUJOCO_GL`` when it was imported (GLFW, which needs a display,
when it is unset). ``use_backend()`` makes that choice for a headless machine:

* ``MUJOCO_GL`` set by the user (``egl``, ``osmesa``, ``glfw``, ...): that backend, always;
* otherwise EGL when a GPU render device exists (``/dev/dri/renderD*``, ``/dev/nvidia*``)
  and ``libEGL`` loads; else OSMesa (Debian ``libosmesa6``: software, every machine);
  else EGL on Mesa's software driver.

The choice is made once per process, before the first ``Renderer``, and it also works
after ``mujoco`` was imported (it swaps the context class MuJoCo picked at import). A
missing library is one ``S2RError`` that names the Debian package and the ``MUJOCO_GL``
value to set.
"""

from __future__ import annotations

import ctypes.util
import glob
import os
import sys

from s2r_sysid.errors import S2RError

#: backend -> (shared library, Debian package that ships it)
LIBRARIES = {"osmesa": ("OSMesa", "libosmesa6"), "egl": ("EGL", "libegl1")}
#: MuJoCo's GL context module for each headless backend
CONTEXT_MODULES = {"osmesa": "mujoco.osmesa", "egl": "mujoco.egl"}
HINT = ("install libosmesa6 (apt-get install libosmesa6; make setup does it as root) and set MUJOCO_GL=osmesa, "
        "or set MUJOCO_GL=egl where EGL works")


def _has_library(backend: str) -> bool:
    return ctypes.util.find_library(LIBRARIES[backend][0]) is not None


def _has_gpu() -> bool:
    return bool(glob.glob("/dev/dri/renderD*") or glob.glob("/dev/nvidia[0-9]*"))


def has_display(environ=None) -> bool:
    """True where a window can open (an X or Wayland display, or macOS/Windows)."""
    environ = os.environ if environ is None else environ
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def choose_backend(environ=None) -> str:
    """The backend ``use_backend`` would take (see the module docstring)."""
    environ = os.environ if environ is None else environ
    requested = environ.get("MUJOCO_GL", "").strip().lower()
    if requested:
        if requested in LIBRARIES and not _has_library(requested):
            lib, package = LIBRARIES[requested]
            raise S2RError(f"MUJOCO_GL={requested}: lib{lib} is not installed (apt-get install {package}); "
                           "or unset MUJOCO_GL to choose a backend automatically")
        return requested
    if _has_gpu() and _has_library("egl"):
        return "egl"
    for backend in ("osmesa", "egl"):
        if _has_library(backend):
            return backend
    raise S2RError(f"no offscreen OpenGL library found: {HINT}")


def use_backend() -> str:
    """Choose the backend, make MuJoCo's ``Renderer`` use it and return its name."""
    backend = choose_backend()
    os.environ["MUJOCO_GL"] = backend
    module = CONTEXT_MODULES.get(backend)
    if module is None:  # glfw, glx, ...: MuJoCo's own choice at import
        return backend
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if "OpenGL" in sys.modules and platform not in ("", backend):
        raise S2RError(f"PyOpenGL is already loaded for PYOPENGL_PLATFORM={platform}, so MUJOCO_GL={backend} cannot "
                       f"be used in this process: set MUJOCO_GL={platform} (or unset both) before starting Python")
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    if "mujoco" in sys.modules:
        import importlib

        from mujoco.rendering.classic import gl_context

        current = getattr(gl_context, "GLContext", None)
        if getattr(current, "__module__", None) != module:
            try:
                gl_context.GLContext = importlib.import_module(module).GLContext
            except (ImportError, AttributeError, OSError) as exc:
                raise S2RError(f"MUJOCO_GL={backend}: {exc}; {HINT}") from None
    return backend


__all__ = ["choose_backend", "has_display", "use_backend"]
