"""Rendering of object meshes with the official MegaPose (Panda3D) conventions, headless OpenGL.

    renderer = Renderer(mesh_db)
    out = renderer.render(labels, TCO, K, resolution=(H, W))   # out.rgb, out.normals, out.depth
    depth = renderer.render_depth(labels, TCO, K, (H, W))       # [B, 1, H, W], depth only (faster)

Modules: ``camera`` (K → clip matrices, atlas bands), ``normals_encoding`` (NumPy reference of the
official normals colours), ``gl_context`` (pyrender EGL/OSMesa context), ``gpu_mesh``, ``framebuffer``,
``shader_program`` (GL objects), ``renderer`` (the batch renderer), ``shaders/`` (GLSL).
"""
from megapose_core.rendering.output import RenderOutput
from megapose_core.rendering.renderer import Renderer

__all__ = ["Renderer", "RenderOutput"]
