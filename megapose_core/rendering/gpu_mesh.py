"""A :class:`~megapose_core.meshes.Mesh` uploaded once to GL: one vertex array, one index buffer, a texture.

Vertex layout (interleaved, 36 bytes): position vec3 f32 (metres, object frame) | normal vec3 f32 |
colour RGBA u8 normalised | uv vec2 f32. Attribute locations 0-3 as in ``shaders/mesh.vert``.
Colour rule of the official RGB pass under white ambient light: texture colour if the mesh has one,
else the vertex colours, else white (Panda3D's default colour for uncoloured geometry).
"""
from __future__ import annotations

import ctypes

import numpy as np
from OpenGL import GL

from megapose_core.meshes import Mesh
from megapose_core.rendering.draw_order import cache_friendly_order
from megapose_core.rendering.orientation import orient_closed_mesh

VERTEX_DTYPE = np.dtype([("position", np.float32, 3), ("normal", np.float32, 3),
                         ("color", np.uint8, 4), ("uv", np.float32, 2)])


def interleave_vertices(mesh: Mesh) -> np.ndarray:
    """[N] structured array of :data:`VERTEX_DTYPE` for the mesh (white when it has no colours)."""
    n = len(mesh.vertices)
    vertices = np.zeros(n, VERTEX_DTYPE)
    vertices["position"] = mesh.vertices
    vertices["normal"] = mesh.vertex_normals
    if mesh.vertex_colors is not None:
        colors = np.asarray(mesh.vertex_colors, dtype=np.uint8)
        vertices["color"][:, :colors.shape[1]] = colors[:, :4]
        if colors.shape[1] == 3:
            vertices["color"][:, 3] = 255
    else:
        vertices["color"] = 255
    if mesh.uv is not None:
        vertices["uv"] = mesh.uv
    return vertices


class GpuMesh:
    """GL objects of one mesh; ``bind()`` then ``draw()`` draws it with the current program and uniforms.

    Attributes:
        closed: True when the faces were wound consistently outward (counter-clockwise seen from
            outside), so back faces may be culled for views that see the mesh from outside.
        aabb: [2, 3] float64 min / max corners in the object frame (metres).
    """

    def __init__(self, mesh: Mesh, use_mipmaps: bool = True):
        faces = np.asarray(mesh.faces, dtype=np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(mesh.vertices)):
            raise ValueError(f"mesh {mesh.label!r} has face indices outside its {len(mesh.vertices)} vertices")
        # Two-sided images do not depend on winding, so re-winding closed meshes changes nothing
        # but lets the renderer cull back faces (see orientation.py).
        oriented = orient_closed_mesh(mesh.vertices, faces)
        self.closed = oriented is not None
        if oriented is not None:
            faces = oriented
        vertex_order, faces = cache_friendly_order(np.asarray(mesh.vertices), faces)
        self.aabb = np.stack([mesh.vertices[vertex_order].min(0), mesh.vertices[vertex_order].max(0)])
        vertices = interleave_vertices(mesh)[vertex_order]
        indices = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1)
        self.label = mesh.label
        self.n_indices = int(indices.size)
        self.vao = GL.glGenVertexArrays(1)
        GL.glBindVertexArray(self.vao)
        self.vbo, self.ibo = GL.glGenBuffers(2)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self.vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, vertices.nbytes, vertices, GL.GL_STATIC_DRAW)
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, self.ibo)
        GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, indices.nbytes, indices, GL.GL_STATIC_DRAW)
        stride = VERTEX_DTYPE.itemsize
        for location, name, size, gl_type, normalized in ((0, "position", 3, GL.GL_FLOAT, False),
                                                          (1, "normal", 3, GL.GL_FLOAT, False),
                                                          (2, "color", 4, GL.GL_UNSIGNED_BYTE, True),
                                                          (3, "uv", 2, GL.GL_FLOAT, False)):
            GL.glEnableVertexAttribArray(location)
            GL.glVertexAttribPointer(location, size, gl_type, normalized, stride,
                                     ctypes.c_void_p(VERTEX_DTYPE.fields[name][1]))
        GL.glBindVertexArray(0)
        self.texture = None
        if mesh.texture is not None and mesh.uv is not None:
            self.texture = _upload_texture(mesh.texture, use_mipmaps)

    def bind(self) -> None:
        GL.glBindVertexArray(self.vao)
        if self.texture is not None:
            GL.glActiveTexture(GL.GL_TEXTURE0)
            GL.glBindTexture(GL.GL_TEXTURE_2D, self.texture)

    def draw(self) -> None:
        GL.glDrawElements(GL.GL_TRIANGLES, self.n_indices, GL.GL_UNSIGNED_INT, None)

    def delete(self) -> None:
        GL.glDeleteVertexArrays(1, [self.vao])
        GL.glDeleteBuffers(2, [self.vbo, self.ibo])
        if self.texture is not None:
            GL.glDeleteTextures([self.texture])


TEXTURE_MAX_ANISOTROPY = 0x84FE  # GL 4.6 / EXT_texture_filter_anisotropic


def _has_anisotropic_filtering() -> bool:
    names = (GL.glGetStringi(GL.GL_EXTENSIONS, i) for i in range(GL.glGetIntegerv(GL.GL_NUM_EXTENSIONS)))
    return any(name in (b"GL_EXT_texture_filter_anisotropic", b"GL_ARB_texture_filter_anisotropic")
               for name in names)


def _upload_texture(image: np.ndarray, use_mipmaps: bool) -> int:
    """[H, W, 3|4] uint8 image → GL texture; rows flipped because GL's t = 0 is the image bottom."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    rgb = np.ascontiguousarray(image[::-1, :, :3])
    texture = GL.glGenTextures(1)
    GL.glBindTexture(GL.GL_TEXTURE_2D, texture)
    GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
    GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_RGB8, rgb.shape[1], rgb.shape[0], 0, GL.GL_RGB,
                    GL.GL_UNSIGNED_BYTE, rgb)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_S, GL.GL_REPEAT)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_T, GL.GL_REPEAT)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
    if use_mipmaps:  # official PRC: texture-minfilter mipmap (trilinear), texture-anisotropic-degree 16
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR_MIPMAP_LINEAR)
        GL.glGenerateMipmap(GL.GL_TEXTURE_2D)
        if _has_anisotropic_filtering():
            GL.glTexParameterf(GL.GL_TEXTURE_2D, TEXTURE_MAX_ANISOTROPY, 16.0)
    else:
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR)
    GL.glBindTexture(GL.GL_TEXTURE_2D, 0)
    return texture
