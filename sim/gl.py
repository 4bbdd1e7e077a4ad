"""Choosing MuJoCo's OpenGL backend, and telling whether offscreen rendering works.

MuJoCo reads ``MUJOCO_GL`` when it is first imported, and ``import mujoco`` FAILS when
that variable names a backend that cannot load.  So a process that wants rendering calls
:func:`import_mujoco` ``(rendering=True)`` BEFORE anything else imports mujoco: it tries
``MUJOCO_GL=egl`` (headless, software Mesa works) unless the user chose a backend, and
if that import fails it falls back to importing mujoco without GL (the analytic camera
still works) and remembers why.  :func:`rendering_available` then answers with a reason.
"""

from __future__ import annotations

import os
import sys
import threading

from hal.errors import VservoError

DEFAULT_GL_BACKEND = "egl"
#: the simulated camera of every program given no ``--camera`` (vservo demo, hal, reproduce):
#: the dots projected, the same run on every machine, no GL needed; ``rendered`` (MuJoCo's
#: images through the detector) and ``auto`` (rendered where offscreen GL works) on request
DEFAULT_CAMERA_MODE = "analytic"

_lock = threading.Lock()
_import_failure: str | None = None
_probe: tuple[bool, str] | None = None


def import_mujoco(rendering: bool = False):
    """Import and return the ``mujoco`` module, with an offscreen GL backend if ``rendering``.

    Has no effect on the backend when mujoco is already imported (MuJoCo cannot switch)."""
    global _import_failure
    with _lock:
        if "mujoco" in sys.modules:
            return sys.modules["mujoco"]
        if rendering and "MUJOCO_GL" not in os.environ:
            os.environ["MUJOCO_GL"] = DEFAULT_GL_BACKEND
        try:
            import mujoco
        except Exception as exc:  # the GL backend named by MUJOCO_GL cannot load
            backend = os.environ.pop("MUJOCO_GL", None)
            _import_failure = f"import mujoco with MUJOCO_GL={backend} failed ({type(exc).__name__}: {exc})"
            for name in [m for m in sys.modules if m == "mujoco" or m.startswith(("mujoco.", "OpenGL"))]:
                del sys.modules[name]
            import mujoco
        return mujoco


def rendering_available() -> tuple[bool, str]:
    """(ok, reason): can this process render offscreen with MuJoCo? Probed once, cached.

    The probe creates a tiny Renderer; ``reason`` names the GL backend or says what failed."""
    global _probe
    mujoco = import_mujoco(rendering=True)
    with _lock:
        if _probe is not None:
            return _probe
        backend = os.environ.get("MUJOCO_GL")
        if backend is None:
            _probe = (False, _import_failure or "MUJOCO_GL was not set when mujoco was imported (no offscreen GL)")
            return _probe
        try:
            model = mujoco.MjModel.from_xml_string(
                '<mujoco><worldbody><geom type="sphere" size="0.1"/></worldbody></mujoco>'
            )
            renderer = mujoco.Renderer(model, 8, 8)
            renderer.close()
            _probe = (True, f"MUJOCO_GL={backend}")
        except Exception as exc:
            _probe = (False, f"MUJOCO_GL={backend}: cannot create a Renderer ({type(exc).__name__}: {exc})")
        return _probe


class RenderingUnavailable(VservoError):
    """Offscreen rendering cannot be used in this process: ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"offscreen rendering unavailable: {reason}")
