"""The batch renderer: B (label, TCO, K) views → RGB, normals and metric depth, one GL pass per batch.

How a batch is drawn (all GL work is ours, on top of pyrender's headless context: pyrender's scene
machinery re-uploads per scene and its default PBR shader is 3-4x slower than these shaders):

1. the views are split into chunks that fit the atlas framebuffer (``max_atlas_pixels``);
2. a chunk's views are stacked vertically in the atlas, view j of the chunk in rows [j H, (j + 1) H);
   their uniforms (clip matrix squeezed into the band, band clip planes, normal matrix) go into one
   uniform buffer;
3. views of the same mesh are one instanced draw call (instance → view through the uniform buffer);
4. one ``glReadPixels`` per attachment returns [n H, W] rows that are already [n, H, W] images.

Meshes are uploaded once (construction or :meth:`Renderer.add_meshes`); only poses and intrinsics
travel per call.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import torch

from megapose_core.meshes import Mesh, MeshDatabase
from megapose_core.rendering import gl_context  # first: picks PYOPENGL_PLATFORM before OpenGL loads
from megapose_core.rendering.camera import view_uniforms
from megapose_core.rendering.framebuffer import DEPTH, NORMALS, RGB, AtlasFramebuffer
from megapose_core.rendering.gpu_mesh import GpuMesh
from megapose_core.rendering.output import RenderOutput
from megapose_core.rendering.shader_program import VIEWS_BLOCK_BINDING, MeshProgram
from OpenGL import GL

OUTPUTS = ("rgb", "normals", "depth")
VIEW_STRUCT_BYTES = 9 * 16        # std140 size of `View` in shaders/mesh.vert
MAX_VIEWS_PER_DRAW = 256
DEFAULT_MAX_ATLAS_PIXELS = 32 * 240 * 320


class Renderer:
    """Headless OpenGL renderer of the meshes of a database, with the official MegaPose conventions.

    Args:
        meshes: a :class:`MeshDatabase` (or meshes) uploaded now; more with :meth:`add_meshes`.
        max_atlas_pixels: framebuffer budget; larger batches are rendered in several chunks.
        use_mipmaps: trilinear texture minification like the official PRC (``texture-minfilter mipmap``).
    """

    def __init__(self, meshes: MeshDatabase | Iterable[Mesh] | None = None, *,
                 max_atlas_pixels: int = DEFAULT_MAX_ATLAS_PIXELS, use_mipmaps: bool = True):
        self._use_mipmaps = use_mipmaps
        self._max_atlas_pixels = int(max_atlas_pixels)
        self._meshes: dict = {}
        with gl_context.lock:
            self._context = gl_context.get_context()
            self._context.make_current()
            try:
                self._max_views = min(MAX_VIEWS_PER_DRAW, self._context.max_uniform_block_size // VIEW_STRUCT_BYTES)
                self._program = MeshProgram(self._max_views, depth_only=False)
                self._depth_program = MeshProgram(self._max_views, depth_only=True)
                self._framebuffer = AtlasFramebuffer()
                self._views_ubo = GL.glGenBuffers(1)
                GL.glBindBuffer(GL.GL_UNIFORM_BUFFER, self._views_ubo)
                GL.glBufferData(GL.GL_UNIFORM_BUFFER, self._max_views * VIEW_STRUCT_BYTES, None, GL.GL_DYNAMIC_DRAW)
                GL.glBindBufferBase(GL.GL_UNIFORM_BUFFER, VIEWS_BLOCK_BINDING, self._views_ubo)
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
        """Upload meshes whose labels are new (labels already uploaded are kept as they are)."""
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
               outputs: Sequence[str] = OUTPUTS) -> RenderOutput:
        """Render view b of mesh ``labels[b]`` at pose ``TCO[b]`` with intrinsics ``K[b]``.

        Args:
            labels: B labels of uploaded meshes.
            TCO: [B, 4, 4] object → camera (OpenCV axes), metres.
            K: [B, 3, 3] pinhole intrinsics in pixels of the (H, W) output.
            resolution: (H, W).
            outputs: any of "rgb", "normals", "depth"; depth alone uses a cheaper shader.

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
        device = TCO.device
        result = {name: torch.zeros((batch, 1 if name == "depth" else 3, height, width), dtype=torch.float32)
                  for name in outputs}
        views_per_chunk = max(1, min(self._max_views, self._context.max_viewport_height // height,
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
        for name in ("rgb", "normals"):
            if name in result:
                result[name].div_(255.0)  # uint8 / 255 like the official renderer
        if device.type != "cpu":
            result = {name: t.to(device) for name, t in result.items()}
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
        # Group views by mesh: uniform slot i holds view order[i], drawn in atlas band order[i].
        order = np.array(sorted(range(n), key=lambda i: labels[i]), dtype=np.int64)
        uniforms = view_uniforms(TCO[order], K[order], order, n, height, width)
        depth_only = set(out) == {"depth"}
        program = self._depth_program if depth_only else self._program

        fb = self._framebuffer
        fb.ensure_size(width, rows)
        fb.begin(width, rows, depth_only)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDisable(GL.GL_CULL_FACE)  # official: set_two_sided(True)
        GL.glDisable(GL.GL_BLEND)
        GL.glEnable(GL.GL_CLIP_DISTANCE0)
        GL.glEnable(GL.GL_CLIP_DISTANCE1)
        GL.glUseProgram(program.program)
        GL.glBindBuffer(GL.GL_UNIFORM_BUFFER, self._views_ubo)
        GL.glBufferSubData(GL.GL_UNIFORM_BUFFER, 0, uniforms.nbytes, uniforms)
        first = 0
        sorted_labels = [labels[i] for i in order]
        while first < n:
            label = sorted_labels[first]
            count = 1
            while first + count < n and sorted_labels[first + count] == label:
                count += 1
            mesh = self._meshes[label]
            GL.glUniform1i(program.first_view, first)
            if not depth_only:
                GL.glUniform1i(program.use_texture, int(mesh.texture is not None))
                GL.glActiveTexture(GL.GL_TEXTURE0)
                GL.glBindTexture(GL.GL_TEXTURE_2D, mesh.texture or 0)
            mesh.draw(count)
            first += count
        GL.glBindVertexArray(0)

        # Band j of the atlas is view j: [n H, W, ...] rows reshape to [n, H, W, ...] images.
        for name, index in (("rgb", RGB), ("normals", NORMALS)):
            if name in out:
                pixels = torch.from_numpy(fb.read(index, width, rows)).view(n, height, width, 4)
                out[name].copy_(pixels[..., :3].permute(0, 3, 1, 2))
        if "depth" in out:
            out["depth"].copy_(torch.from_numpy(fb.read(DEPTH, width, rows)).view(n, 1, height, width))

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
                self._program.delete()
                self._depth_program.delete()
                self._framebuffer.delete()
                GL.glDeleteBuffers(1, [self._views_ubo])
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
