"""The offscreen atlas framebuffer: one single-channel attachment per output channel, read back planar.

Attachments 0-2 = R, G, B (R8), 3-5 = the three normals channels (R8), 6 = metric z (R32F, 0 =
background), plus a 32-bit float depth buffer for the depth test. One channel per attachment makes
each read-back a plane, [rows, W] = [n, H, W], which converts to the [n, C, H, W] float outputs with
contiguous copies instead of a channel transpose (about 3x cheaper on the CPU).

The framebuffer only grows (re-allocated when a call needs a larger one); each call uses its lower-left
(width, rows) corner. Read-back goes into pre-allocated NumPy buffers through the raw ``glReadPixels``.
"""
from __future__ import annotations

import ctypes

import numpy as np
from OpenGL import GL
from OpenGL.raw.GL.VERSION.GL_1_0 import glReadPixels as _raw_read_pixels

RGB_PLANES = (0, 1, 2)
NORMAL_PLANES = (3, 4, 5)
DEPTH = 6
N_ATTACHMENTS = 7
ATTACHMENTS = tuple(GL.GL_COLOR_ATTACHMENT0 + i for i in range(N_ATTACHMENTS))
DRAW_ALL = ATTACHMENTS
DRAW_DEPTH_ONLY = (GL.GL_NONE,) * DEPTH + (ATTACHMENTS[DEPTH],)
DRAW_COLORS_ONLY = ATTACHMENTS[:DEPTH] + (GL.GL_NONE,)  # no metric-z store per fragment when not asked


class AtlasFramebuffer:
    def __init__(self):
        self.fbo = GL.glGenFramebuffers(1)
        self.width = self.height = 0
        self._textures: list[int] = []
        self._depth_buffer = None
        self._planes: list[np.ndarray] = []  # flat read-back buffers, one per attachment

    def ensure_size(self, width: int, height: int) -> None:
        """Grow the attachments to at least (width, height) pixels; never shrinks."""
        if width <= self.width and height <= self.height:
            return
        width, height = max(width, self.width), max(height, self.height)
        self._free_attachments()
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        self._textures = list(GL.glGenTextures(N_ATTACHMENTS))
        for index, texture in enumerate(self._textures):
            internal, fmt, gl_type = ((GL.GL_R32F, GL.GL_RED, GL.GL_FLOAT) if index == DEPTH
                                      else (GL.GL_R8, GL.GL_RED, GL.GL_UNSIGNED_BYTE))
            GL.glBindTexture(GL.GL_TEXTURE_2D, texture)
            GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, internal, width, height, 0, fmt, gl_type, None)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST)
            GL.glFramebufferTexture2D(GL.GL_FRAMEBUFFER, ATTACHMENTS[index], GL.GL_TEXTURE_2D, texture, 0)
        GL.glBindTexture(GL.GL_TEXTURE_2D, 0)
        self._depth_buffer = GL.glGenRenderbuffers(1)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._depth_buffer)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT32F, width, height)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER,
                                     self._depth_buffer)
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"offscreen framebuffer {width}x{height} incomplete (status 0x{status:x})")
        self.width, self.height = width, height
        self._planes = [np.zeros(width * height, np.float32 if i == DEPTH else np.uint8)
                        for i in range(N_ATTACHMENTS)]

    def begin(self, width: int, rows: int, draw_depth: bool = True, draw_colors: bool = True) -> None:
        """Bind and clear the used (width, rows) corner (background 0 everywhere); the fragments write the
        RGB + normals attachments with ``draw_colors`` and the metric-z one with ``draw_depth``."""
        if not (draw_depth or draw_colors):
            raise ValueError("nothing to draw: draw_depth and draw_colors are both False")
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        draw = DRAW_ALL if draw_depth and draw_colors else (DRAW_COLORS_ONLY if draw_colors else DRAW_DEPTH_ONLY)
        GL.glDrawBuffers(len(draw), draw)
        GL.glEnable(GL.GL_SCISSOR_TEST)
        GL.glScissor(0, 0, width, rows)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)

    def read(self, index: int, width: int, rows: int) -> np.ndarray:
        """[rows, width] plane of one attachment (uint8, or float32 for DEPTH); row 0 = window row 0.

        The array is a view of a buffer that the next read of the same attachment overwrites."""
        plane = self._planes[index]
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glReadBuffer(ATTACHMENTS[index])
        gl_type = GL.GL_FLOAT if index == DEPTH else GL.GL_UNSIGNED_BYTE
        _raw_read_pixels(0, 0, width, rows, GL.GL_RED, gl_type, ctypes.c_void_p(plane.ctypes.data))
        return plane[:rows * width].reshape(rows, width)

    def _free_attachments(self) -> None:
        if self._textures:
            GL.glDeleteTextures(self._textures)
            self._textures = []
        if self._depth_buffer is not None:
            GL.glDeleteRenderbuffers(1, [self._depth_buffer])
            self._depth_buffer = None

    def delete(self) -> None:
        self._free_attachments()
        GL.glDeleteFramebuffers(1, [self.fbo])
