"""Choosing MuJoCo's offscreen OpenGL backend (EGL or OSMesa) on a machine without a display.

MuJoCo picks its GL backend once, from ``MUJOCO_GL``, when ``mujoco`` is first imported; PyOpenGL likewise from
``PYOPENGL_PLATFORM``. ``configure_gl`` therefore runs before anything else imports mujoco (``adp play`` calls it
first thing), or switches an already imported mujoco over (tests). This module imports neither mujoco nor OpenGL
at import time.

Order: ``MUJOCO_GL`` if the user set it to egl / osmesa (checked), else EGL when ``libEGL`` is on the system
(Mesa's EGL renders on the CPU through llvmpipe without a display or a GPU), else OSMesa (``libOSMesa``, pure
software), else ``GLError`` naming the missing library and the packages that provide it.
"""

from __future__ import annotations

import ctypes.util
import os
import shutil
import sys

BACKENDS = ("egl", "osmesa")
LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}  # ctypes.util.find_library names
EGL_VENDORS = ("EGL_mesa", "EGL_nvidia")
FIX = (
    "offscreen rendering needs EGL or OSMesa. Fix: `bash scripts/test.sh` or `bash scripts/up.sh` as root "
    "installs it (scripts/system_deps.sh), or by hand on Debian/Ubuntu `apt-get install libosmesa6` "
    "(software OSMesa) or `apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri` (Mesa EGL); then "
    "MUJOCO_GL=osmesa or MUJOCO_GL=egl selects it"
)


class GLError(RuntimeError):
    """No usable offscreen GL backend; the message names the missing library and the fix."""


def library_present(backend: str) -> bool:
    """True if the backend's shared library can be found by the dynamic loader; for EGL also a vendor library
    (glvnd's libEGL alone dispatches to nothing: Mesa's or NVIDIA's implementation must be there too)."""
    if ctypes.util.find_library(LIBRARIES[backend]) is None:
        return False
    if backend == "egl":
        return any(ctypes.util.find_library(v) is not None for v in EGL_VENDORS)
    return True


def choose_backend(env: dict[str, str] | None = None) -> str:
    """The backend to use (see module docstring); raises GLError if none is installed."""
    env = dict(os.environ) if env is None else env
    asked = env.get("MUJOCO_GL", "").strip().lower()
    if asked:
        if asked not in BACKENDS:
            raise GLError(
                f"MUJOCO_GL={asked!r}: offscreen rendering here needs 'egl' or 'osmesa' (glfw/glx need "
                f"a display). {FIX}"
            )
        if not library_present(asked):
            raise GLError(f"MUJOCO_GL={asked} but lib{LIBRARIES[asked]} is not installed. {FIX}")
        return asked
    for b in BACKENDS:
        if library_present(b):
            return b
    raise GLError(f"neither libEGL nor libOSMesa is installed. {FIX}")


def configure_gl(*, export_env: bool = True) -> str:
    """Bind MuJoCo's renderer to the chosen backend now and return it.

    Sets MUJOCO_GL / PYOPENGL_PLATFORM, then imports mujoco and the backend's GL context module (PyOpenGL reads
    its platform once, at import). If mujoco was already imported with another backend (a library caller, a test
    session), its GL context class is switched to the chosen one: MuJoCo's ``Renderer`` looks the class up when
    it is created, and no context of the old backend can have existed, because without a display it cannot be
    created. ``export_env=False`` restores both variables afterwards, so processes started later (the services a
    test spawns) do not load GL libraries they never use.
    """
    backend = choose_backend()
    names = ("MUJOCO_GL", "PYOPENGL_PLATFORM")
    saved = {k: os.environ.get(k) for k in names}
    platform = saved["PYOPENGL_PLATFORM"] or ""
    if "OpenGL" in sys.modules and platform and platform != backend:
        raise GLError(
            f"PyOpenGL was already imported for PYOPENGL_PLATFORM={platform}; rendering needs "
            f"{backend}: set MUJOCO_GL={backend} PYOPENGL_PLATFORM={backend} before starting Python"
        )
    os.environ["MUJOCO_GL"] = backend
    os.environ["PYOPENGL_PLATFORM"] = backend
    try:
        import mujoco  # noqa: F401  (binds the backend if this is the first import)

        if backend == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext  # type: ignore[no-redef]
        gl_mod = sys.modules.get("mujoco.rendering.classic.gl_context")
        if gl_mod is not None and getattr(gl_mod, "_MUJOCO_GL", backend) != backend:
            gl_mod.GLContext = GLContext  # type: ignore[attr-defined]
            gl_mod._MUJOCO_GL = backend  # type: ignore[attr-defined]
    except ImportError as e:
        raise GLError(f"MUJOCO_GL={backend}: {e}. {FIX}") from e
    finally:
        if not export_env:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return backend


def ffmpeg_available() -> bool:
    """imageio-ffmpeg ships its own ffmpeg binary; a system one also works."""
    try:
        import imageio_ffmpeg

        return bool(imageio_ffmpeg.get_ffmpeg_exe())
    except Exception:
        return shutil.which("ffmpeg") is not None
