"""The offscreen atlas framebuffer: RGB, normals and metric depth attachments, read back into NumPy.

Attachments: 0 = RGBA8 colour, 1 = RGBA8 normals colour, 2 = R32F metric z (0 = background), plus a
32-bit float depth buffer for the depth test. The framebuffer only grows (re-allocated when a call
needs a larger one); each call uses its lower-left (width, rows) corner. Read-back goes straight into
pre-allocated NumPy buffers through the raw ``glReadPixels`` (no per-call allocation).
"""
from __future__ import annotations

import ctypes

import numpy as np
from OpenGL import GL
from OpenGL.raw.GL.VERSION.GL_1_0 import glReadPixels as _raw_read_pixels

RGB, NORMALS, DEPTH = 0, 1, 2
DRAW_ALL = (GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1, GL.GL_COLOR_ATTACHMENT2)
DRAW_DEPTH_ONLY = (GL.GL_NONE, GL.GL_NONE, GL.GL_COLOR_ATTACHMENT2)


class AtlasFramebuffer:
    def __init__(self):
        self.fbo = GL.glGenFramebuffers(1)
        self.width = self.height = 0
        self._color_textures: list[int] = []
        self._depth_buffer = None
        # Flat read-back buffers, viewed as [rows, width, 4] (uint8) or [rows, width] (float32) per call.
        self._rgb = np.zeros(0, np.uint8)
        self._normals = np.zeros(0, np.uint8)
        self._depth = np.zeros(0, np.float32)

    def ensure_size(self, width: int, height: int) -> None:
        """Grow the attachments to at least (width, height) pixels; never shrinks."""
        if width <= self.width and height <= self.height:
            return
        width, height = max(width, self.width), max(height, self.height)
        self._free_attachments()
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        self._color_textures = list(GL.glGenTextures(3))
        for index, (internal, fmt, gl_type) in enumerate(((GL.GL_RGBA8, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE),
                                                          (GL.GL_RGBA8, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE),
                                                          (GL.GL_R32F, GL.GL_RED, GL.GL_FLOAT))):
            GL.glBindTexture(GL.GL_TEXTURE_2D, self._color_textures[index])
            GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, internal, width, height, 0, fmt, gl_type, None)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
            GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST)
            GL.glFramebufferTexture2D(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0 + index, GL.GL_TEXTURE_2D,
                                      self._color_textures[index], 0)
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
        self._rgb = np.zeros(height * width * 4, np.uint8)
        self._normals = np.zeros(height * width * 4, np.uint8)
        self._depth = np.zeros(height * width, np.float32)

    def begin(self, width: int, rows: int, depth_only: bool) -> None:
        """Bind, set the viewport to the used corner and clear it (background 0 everywhere)."""
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        GL.glDrawBuffers(3, DRAW_DEPTH_ONLY if depth_only else DRAW_ALL)
        GL.glViewport(0, 0, width, rows)
        GL.glScissor(0, 0, width, rows)
        GL.glEnable(GL.GL_SCISSOR_TEST)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClearDepth(1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)

    def read(self, index: int, width: int, rows: int) -> np.ndarray:
        """Read the (width, rows) corner of one attachment: [rows, width, 4] uint8 (RGB, NORMALS) or
        [rows, width] float32 (DEPTH). Row 0 is window row 0. The array is a view of a buffer reused by
        the next read of the same attachment."""
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0 + index)
        if index == DEPTH:
            target, shape, fmt, gl_type = self._depth, (rows, width), GL.GL_RED, GL.GL_FLOAT
        else:
            target = self._rgb if index == RGB else self._normals
            shape, fmt, gl_type = (rows, width, 4), GL.GL_RGBA, GL.GL_UNSIGNED_BYTE
        _raw_read_pixels(0, 0, width, rows, fmt, gl_type, ctypes.c_void_p(target.ctypes.data))
        return target[:int(np.prod(shape))].reshape(shape)

    def _free_attachments(self) -> None:
        if self._color_textures:
            GL.glDeleteTextures(self._color_textures)
            self._color_textures = []
        if self._depth_buffer is not None:
            GL.glDeleteRenderbuffers(1, [self._depth_buffer])
            self._depth_buffer = None

    def delete(self) -> None:
        self._free_attachments()
        GL.glDeleteFramebuffers(1, [self.fbo])
