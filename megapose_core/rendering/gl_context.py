"""The process-wide headless OpenGL context (pyrender's offscreen platforms: EGL, or OSMesa).

``PYOPENGL_PLATFORM`` picks the platform: "egl" (the default, set here when unset, before OpenGL is
first imported) or "osmesa" (fallback where an OSMesa build is installed). One context serves every
:class:`~megapose_core.rendering.Renderer` of the process; it is made current under a lock for each
render, so renderers may be called from any thread (one at a time).
"""
from __future__ import annotations

import os
import threading

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # must precede the first `import OpenGL`

lock = threading.RLock()  # held while the context is current (one render at a time per process)
_context: "GLContext | None" = None


class GLContext:
    """A pyrender platform (EGL or OSMesa) with a current core-profile context, plus its GL facts."""

    def __init__(self, platform_name: str):
        if platform_name == "osmesa":
            from pyrender.platforms.osmesa import OSMesaPlatform
            self._platform = OSMesaPlatform(1, 1)  # we render into our own framebuffers
        elif platform_name == "egl":
            from pyrender.platforms.egl import EGLPlatform
            self._platform = EGLPlatform(1, 1)
        else:
            raise ValueError(f"PYOPENGL_PLATFORM={platform_name!r} is not supported for headless "
                             "rendering: use 'egl' (default) or 'osmesa'")
        try:
            self._platform.init_context()
            self._platform.make_current()
        except Exception as exc:  # driver-specific errors: say what failed and how to switch
            raise RuntimeError(f"could not create an OpenGL context with {platform_name}: {exc}. "
                               "Set PYOPENGL_PLATFORM=egl or osmesa (before importing OpenGL)") from exc
        from OpenGL import GL
        self.backend = platform_name
        self.gl_version = GL.glGetString(GL.GL_VERSION).decode()
        self.gl_renderer = GL.glGetString(GL.GL_RENDERER).decode()
        self.max_texture_size = int(GL.glGetIntegerv(GL.GL_MAX_TEXTURE_SIZE))
        self.max_viewport_height = int(GL.glGetIntegerv(GL.GL_MAX_VIEWPORT_DIMS)[1])

    def make_current(self) -> None:
        self._platform.make_current()

    def release(self) -> None:
        """Detach the context from the calling thread (EGL), so another thread can make it current."""
        if self.backend == "egl":
            from OpenGL import EGL
            EGL.eglMakeCurrent(self._platform._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                               EGL.EGL_NO_CONTEXT)

    @property
    def description(self) -> str:
        return f"{self.backend} ({self.gl_renderer}, {self.gl_version})"


def get_context() -> GLContext:
    """The process's context, created on first use (call with :data:`lock` held)."""
    global _context
    if _context is None:
        _context = GLContext(os.environ.get("PYOPENGL_PLATFORM", "egl").lower())
    return _context

