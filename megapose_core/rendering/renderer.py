"""The batch renderer: B (label, TCO, K) views → RGB, normals and metric depth, in one GL pass.

How a batch is drawn (all GL work is ours, on top of pyrender's headless context: pyrender's scene
machinery rebuilds per scene and its default PBR shader is 3-4x slower than these shaders):

1. the views are split into chunks that fit the atlas framebuffer (``max_atlas_pixels``);
2. view j of a chunk is drawn into window rows [j H, (j + 1) H) of the atlas (viewport + scissor),
   RGB, normals and depth at once, one channel per colour attachment (``shaders/``, ``framebuffer.py``);
3. every ``views_per_flush`` views a ``glFlush`` hands the binned triangles to llvmpipe's rasteriser
   threads, so they rasterise while this thread bins the next views;
4. one ``glReadPixels`` per channel returns a [n H, W] plane that is already [n, H, W] images.

Meshes are uploaded once (construction or :meth:`Renderer.add_meshes`); only poses and intrinsics
travel per call. Back faces are culled where that gives the official two-sided image (closed meshes
seen from outside, ``orientation.py``), which halves llvmpipe's rasterisation work. No MSAA: the
official App asks for 4x, but its llvmpipe read-back showed none (sample 0 only, golden README note 2).
"""
from __future__ import annotations

import ctypes
from typing import Iterable, Sequence

import numpy as np
import torch

from megapose_core.meshes import Mesh, MeshDatabase
from megapose_core.rendering import gl_context  # first: picks PYOPENGL_PLATFORM before OpenGL loads
from megapose_core.rendering.camera import Z_NEAR, view_matrices
from megapose_core.rendering.framebuffer import DEPTH, NORMAL_PLANES, RGB_PLANES, AtlasFramebuffer
from megapose_core.rendering.gpu_mesh import GpuMesh
from megapose_core.rendering.output import RenderOutput
from megapose_core.rendering.shader_program import MeshProgram
from OpenGL import GL
from OpenGL.raw.GL.VERSION.GL_2_0 import glUniformMatrix3fv as _raw_uniform_matrix3
from OpenGL.raw.GL.VERSION.GL_2_0 import glUniformMatrix4fv as _raw_uniform_matrix4

OUTPUTS = ("rgb", "normals", "depth")
DEFAULT_MAX_ATLAS_PIXELS = 32 * 240 * 320
DEFAULT_VIEWS_PER_FLUSH = 8


class Renderer:
    """Headless OpenGL renderer of the meshes of a database, with the official MegaPose conventions.

    Args:
        meshes: a :class:`MeshDatabase` (or meshes) uploaded now; more with :meth:`add_meshes`.
        max_atlas_pixels: framebuffer budget; larger batches are rendered in several chunks.
        views_per_flush: views binned before the rasteriser threads are started on them.
        use_mipmaps: trilinear texture minification like the official PRC (``texture-minfilter mipmap``).
        cull_back_faces: cull back faces where that gives the two-sided image (closed meshes seen
            from outside); about 2x faster. False: always two-sided, like the official renderer.
    """

    def __init__(self, meshes: MeshDatabase | Iterable[Mesh] | None = None, *,
                 max_atlas_pixels: int = DEFAULT_MAX_ATLAS_PIXELS,
                 views_per_flush: int = DEFAULT_VIEWS_PER_FLUSH, use_mipmaps: bool = True,
                 cull_back_faces: bool = True):
        self._max_atlas_pixels = int(max_atlas_pixels)
        self._views_per_flush = max(1, int(views_per_flush))
        self._use_mipmaps = use_mipmaps
        self._cull_back_faces = bool(cull_back_faces)
        self._meshes: dict[str, GpuMesh] = {}
        with gl_context.lock:
            self._context = gl_context.get_context()
            self._context.make_current()
            try:
                self._programs = {variant: MeshProgram(variant) for variant in ("depth", "colored", "textured")}
                self._framebuffer = AtlasFramebuffer()
                if meshes is not None:
                    self._upload(meshes)
            finally:
                self._context.release()

    # ------------------------------------------------------------------ meshes
    @property
    def labels(self) -> list[str]:
        return list(self._meshes)

    @property
    def backend(self) -> str:
        """e.g. "egl (llvmpipe (LLVM 15.0.6, 256 bits), 4.5 (Core Profile) Mesa 22.3.6)"."""
        return self._context.description

    def add_meshes(self, meshes: MeshDatabase | Iterable[Mesh]) -> None:
        """Upload meshes whose labels are new (labels already uploaded keep their mesh)."""
        with gl_context.lock:
            self._context.make_current()
            try:
                self._upload(meshes)
            finally:
                self._context.release()

    def _upload(self, meshes: MeshDatabase | Iterable[Mesh]) -> None:
        if isinstance(meshes, MeshDatabase):
            meshes = [meshes[label] for label in meshes.labels]
        for mesh in meshes:
            if mesh.label not in self._meshes:
                self._meshes[mesh.label] = GpuMesh(mesh, use_mipmaps=self._use_mipmaps)

    # ------------------------------------------------------------------ rendering
    def render(self, labels: Sequence[str], TCO: torch.Tensor, K: torch.Tensor,
               resolution: tuple[int, int] = (240, 320),
               outputs: Sequence[str] = OUTPUTS, out: dict[str, torch.Tensor] | None = None) -> RenderOutput:
        """Render view b of mesh ``labels[b]`` at pose ``TCO[b]`` with intrinsics ``K[b]``.

        Args:
            labels: B labels of uploaded meshes.
            TCO: [B, 4, 4] object → camera (OpenCV axes), metres.
            K: [B, 3, 3] pinhole intrinsics in pixels of the (H, W) output.
            resolution: (H, W).
            outputs: any of "rgb", "normals", "depth"; depth alone uses a cheaper shader.
            out: optional destinations {output name: [B, C, H, W] tensor of any dtype, strides and device},
                e.g. the channels of a network input, filled in place (no intermediate float32 images).

        Returns:
            :class:`RenderOutput` on the device of ``TCO`` (None for outputs not asked for). Parts of a
            mesh nearer than 0.1 m or farther than 10 m are clipped (a pose behind the camera renders empty).

        Raises:
            ValueError: unknown label, wrong shapes, non-finite or degenerate TCO, non-finite K or
                fx, fy <= 0, bad resolution or output name.
        """
        outputs = _check_outputs(outputs)
        height, width = _check_resolution(resolution, self._context)
        TCO_np, K_np = _check_poses(labels, TCO, K)
        unknown = sorted({label for label in labels if label not in self._meshes})
        if unknown:
            raise ValueError(f"unknown object label(s) {unknown}; the renderer has {self.labels}")
        batch = len(labels)
        shapes = {name: (batch, 1 if name == "depth" else 3, height, width) for name in outputs}
        out = dict(out or {})
        for name, t in out.items():
            if name not in shapes or tuple(t.shape) != shapes[name]:
                raise ValueError(f"out[{name!r}] must be one of the outputs asked for, shaped "
                                 f"{shapes.get(name)}, got {tuple(t.shape)}")
        result = {name: out[name] if name in out else torch.empty(shape, dtype=torch.float32)
                  for name, shape in shapes.items()}
        views_per_chunk = max(1, min(self._context.max_viewport_height // height,
                                     self._context.max_texture_size // height,
                                     self._max_atlas_pixels // (height * width)))
        with gl_context.lock:
            self._context.make_current()
            try:
                for start in range(0, batch, views_per_chunk):
                    stop = min(batch, start + views_per_chunk)
                    self._render_chunk(list(labels[start:stop]), TCO_np[start:stop], K_np[start:stop],
                                       height, width, {name: t[start:stop] for name, t in result.items()})
            finally:
                self._context.release()
        if TCO.device.type != "cpu":
            result = {name: t if name in out else t.to(TCO.device) for name, t in result.items()}
        return RenderOutput(rgb=result.get("rgb"), normals=result.get("normals"), depth=result.get("depth"))

    def render_depth(self, labels: Sequence[str], TCO: torch.Tensor, K: torch.Tensor,
                     resolution: tuple[int, int]) -> torch.Tensor:
        """[B, 1, H, W] float32 metric depth only (0 = background), e.g. for ICP and the VSD metric."""
        return self.render(labels, TCO, K, resolution, outputs=("depth",)).depth

    def _render_chunk(self, labels: list[str], TCO: np.ndarray, K: np.ndarray, height: int, width: int,
                      out: dict[str, torch.Tensor]) -> None:
        """Draw n views into the atlas and copy them into ``out`` ([n, C, H, W] slices of the result)."""
        n = len(labels)
        rows = n * height
        depth_only = set(out) == {"depth"}
        clip_from_object, normal_matrix = view_matrices(TCO, K, height, width)
        cull = self._may_cull(labels, TCO)

        fb = self._framebuffer
        fb.ensure_size(width, rows)
        fb.begin(width, rows, draw_depth="depth" in out, draw_colors=not depth_only)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDisable(GL.GL_BLEND)
        # Outward counter-clockwise faces look clockwise in our window (image v down = window y up).
        GL.glFrontFace(GL.GL_CW)
        GL.glCullFace(GL.GL_BACK)
        program = mesh = culling = None
        # Views of the same mesh one after the other (fewer state changes); band j stays view j.
        for count, j in enumerate(sorted(range(n), key=lambda i: (labels[i], bool(cull[i])))):
            if mesh is not self._meshes[labels[j]]:
                mesh = self._meshes[labels[j]]
                variant = "depth" if depth_only else ("colored" if mesh.texture is None else "textured")
                if program is not self._programs[variant]:
                    program = self._programs[variant]
                    GL.glUseProgram(program.program)
                mesh.bind()
            if culling is not bool(cull[j]):
                # Official renders are two-sided; culling gives the same image for closed meshes seen from outside.
                culling = bool(cull[j])
                (GL.glEnable if culling else GL.glDisable)(GL.GL_CULL_FACE)
            GL.glViewport(0, j * height, width, height)
            GL.glScissor(0, j * height, width, height)
            _raw_uniform_matrix4(program.clip_from_object, 1, GL.GL_TRUE,
                                 ctypes.c_void_p(clip_from_object[j].ctypes.data))
            if program.normal_matrix >= 0:
                _raw_uniform_matrix3(program.normal_matrix, 1, GL.GL_TRUE,
                                     ctypes.c_void_p(normal_matrix[j].ctypes.data))
            mesh.draw()
            if (count + 1) % self._views_per_flush == 0:
                GL.glFlush()  # start rasterising these views while the next ones are binned
        GL.glBindVertexArray(0)

        # Band j of the atlas is view j: a [n H, W] plane is [n, H, W] images of one channel.
        for name, planes in (("rgb", RGB_PLANES), ("normals", NORMAL_PLANES)):
            if name in out:
                for channel, index in enumerate(planes):
                    plane = torch.from_numpy(fb.read(index, width, rows)).view(n, height, width)
                    torch.div(plane, 255.0, out=out[name][:, channel])
        if "depth" in out:
            out["depth"].copy_(torch.from_numpy(fb.read(DEPTH, width, rows)).view(n, 1, height, width))

    def _may_cull(self, labels: list[str], TCO: np.ndarray) -> np.ndarray:
        """[n] bool: back faces may be culled (closed mesh whose bounding box is beyond the near plane)."""
        if not self._cull_back_faces:
            return np.zeros(len(labels), bool)
        lo = np.stack([self._meshes[label].aabb[0] for label in labels])
        hi = np.stack([self._meshes[label].aabb[1] for label in labels])
        closed = np.array([self._meshes[label].closed for label in labels])
        row_z = TCO[:, 2, :3]
        z_min = TCO[:, 2, 3] + np.minimum(row_z * lo, row_z * hi).sum(axis=1)
        return closed & (z_min > Z_NEAR * (1.0 + 1e-3))

    def close(self) -> None:
        """Free this renderer's GL objects (the process's context stays for other renderers)."""
        if not hasattr(self, "_framebuffer"):
            return
        with gl_context.lock:
            self._context.make_current()
            try:
                for mesh in self._meshes.values():
                    mesh.delete()
                self._meshes.clear()
                for program in self._programs.values():
                    program.delete()
                self._framebuffer.delete()
            finally:
                self._context.release()
        del self._framebuffer

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- input checks
def _check_outputs(outputs: Sequence[str]) -> tuple[str, ...]:
    if isinstance(outputs, str):
        outputs = (outputs,)
    outputs = tuple(outputs)
    bad = [name for name in outputs if name not in OUTPUTS]
    if bad or not outputs:
        raise ValueError(f"outputs must be a non-empty subset of {OUTPUTS}, got {outputs}")
    return tuple(name for name in OUTPUTS if name in outputs)


def _check_resolution(resolution, context) -> tuple[int, int]:
    try:
        height, width = (int(x) for x in resolution)
    except (TypeError, ValueError):
        raise ValueError(f"resolution must be (H, W), got {resolution!r}") from None
    if height <= 0 or width <= 0 or height > context.max_viewport_height or width > context.max_texture_size:
        raise ValueError(f"resolution (H, W) = {(height, width)} must be positive and at most "
                         f"{context.max_viewport_height} x {context.max_texture_size}")
    return height, width


def _check_poses(labels: Sequence[str], TCO: torch.Tensor, K: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Validate shapes and values; returns float64 NumPy copies of TCO [B, 4, 4] and K [B, 3, 3]."""
    if isinstance(labels, str):
        raise ValueError("labels must be a sequence of labels, not a single string")
    if not isinstance(TCO, torch.Tensor) or not isinstance(K, torch.Tensor):
        raise ValueError(f"TCO and K must be torch tensors, got {type(TCO).__name__} and {type(K).__name__}")
    batch = len(labels)
    if TCO.shape != (batch, 4, 4):
        raise ValueError(f"TCO must be [B, 4, 4] with B = len(labels) = {batch}, got {list(TCO.shape)}")
    if K.shape != (batch, 3, 3):
        raise ValueError(f"K must be [B, 3, 3] with B = len(labels) = {batch}, got {list(K.shape)}")
    TCO_np = TCO.detach().to("cpu", torch.float64).numpy()
    K_np = K.detach().to("cpu", torch.float64).numpy()
    bad = np.flatnonzero(~np.isfinite(TCO_np).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"TCO has non-finite values in view(s) {bad.tolist()}")
    bad = np.flatnonzero(np.abs(np.linalg.det(TCO_np[:, :3, :3])) < 1e-9)
    if bad.size:
        raise ValueError(f"TCO rotation block is singular in view(s) {bad.tolist()}")
    bad = np.flatnonzero(~np.isfinite(K_np).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"K has non-finite values in view(s) {bad.tolist()}")
    bad = np.flatnonzero((K_np[:, 0, 0] <= 0) | (K_np[:, 1, 1] <= 0))
    if bad.size:
        raise ValueError(f"K is singular (fx or fy <= 0) in view(s) {bad.tolist()}")
    return TCO_np, K_np
