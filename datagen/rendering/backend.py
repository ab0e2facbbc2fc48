"""The headless OpenGL platform of the renderer: EGL or OSMesa, pyrender bound to it, and why it fails to start.

PyOpenGL binds one platform per process, at its first import, so one process renders with one backend. A driver that
crashes (a broken OSMesa segfaults in its first draw) is caught by a probe in a child process; every failure becomes
a `RenderBackendError` naming the Debian packages that are missing, or the other backend to try.
"""

from __future__ import annotations

import ctypes.util
import functools
import os
import signal
import subprocess
import sys
from types import ModuleType

# backend -> (shared library name for ctypes.util.find_library, the Debian package that installs it)
BACKENDS: dict[str, tuple[tuple[str, str], ...]] = {
    "egl": (("EGL", "libegl1"), ("EGL_mesa", "libegl-mesa0")),
    "osmesa": (("OSMesa", "libosmesa6"),),
}
PROBE_TIMEOUT_S = 120.0  # a child process that starts the backend once; a broken driver may crash it
# Starts the backend in a child process and draws one empty frame: a driver that segfaults kills only the child.
_PROBE_SCRIPT = """
import os, sys
os.environ["PYOPENGL_PLATFORM"] = sys.argv[1]
import numpy as np, pyrender
renderer = pyrender.OffscreenRenderer(8, 8)
scene = pyrender.Scene()
scene.add(pyrender.PerspectiveCamera(yfov=1.0))
renderer.render(scene)
renderer.delete()
"""


class RenderBackendError(RuntimeError):
    """The requested OpenGL backend cannot be started; the message names the Debian packages it needs."""


def import_pyrender(backend: str) -> ModuleType:
    """Import pyrender bound to `backend`; PyOpenGL picks its platform once per process, at its first import."""
    if backend not in BACKENDS:
        raise RenderBackendError(f"unknown render backend {backend!r}; choose one of {sorted(BACKENDS)}")
    if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM") != backend:
        raise RenderBackendError(
            f"PyOpenGL is already bound to platform {os.environ.get('PYOPENGL_PLATFORM')!r} in this process; "
            f"backend {backend!r} needs a fresh process"
        )
    os.environ["PYOPENGL_PLATFORM"] = backend
    try:
        import pyrender
    except Exception as err:  # PyOpenGL raises ImportError, OSError or its own errors when the library is absent
        raise RenderBackendError(backend_hint(backend, err)) from None
    return pyrender


def backend_hint(backend: str, err: BaseException | str) -> str:
    """What failed, and the Debian packages of the backend's libraries that are not installed (if any)."""
    what = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    missing = [package for library, package in BACKENDS[backend] if ctypes.util.find_library(library) is None]
    if missing:
        return f"cannot start the {backend} render backend ({what}); install {' '.join(missing)}"
    libraries = ", ".join(f"lib{library}" for library, _ in BACKENDS[backend])
    return (
        f"cannot start the {backend} render backend ({what}); its libraries ({libraries}) are installed, so the "
        f"driver itself fails: try the other backend (--backend {'osmesa' if backend == 'egl' else 'egl'})"
    )


@functools.cache
def probe_backend(backend: str) -> None:
    """Start `backend` once in a child process (once per process): a driver that crashes is one clear error here."""
    try:
        result = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT, backend], capture_output=True, text=True, timeout=PROBE_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        raise RenderBackendError(backend_hint(backend, f"a probe did not finish in {PROBE_TIMEOUT_S:.0f} s")) from None
    if result.returncode < 0:
        name = signal.Signals(-result.returncode).name
        raise RenderBackendError(
            backend_hint(backend, f"a probe process crashed with signal {-result.returncode}, {name}")
        )
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines() or [f"exit code {result.returncode}"]
        raise RenderBackendError(backend_hint(backend, f"a probe failed: {lines[-1]}"))


def destroy_egl_context(platform: object) -> None:
    """Destroy only this pyrender EGL platform's context (its own delete_context also terminates the display,
    which every context of the process shares)."""
    from OpenGL.EGL import eglDestroyContext

    if platform._egl_display is not None and platform._egl_context is not None:
        eglDestroyContext(platform._egl_display, platform._egl_context)
        platform._egl_context = None
