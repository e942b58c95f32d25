"""Compile the GLSL programs of ``shaders/`` (GLSL 3.30 core, so OSMesa's 3.3 contexts work too)."""
from __future__ import annotations

from pathlib import Path

from OpenGL import GL

SHADER_DIR = Path(__file__).resolve().parent / "shaders"
VIEWS_BLOCK_BINDING = 0


def _compile(stage: int, source: str, name: str) -> int:
    shader = GL.glCreateShader(stage)
    GL.glShaderSource(shader, source)
    GL.glCompileShader(shader)
    if not GL.glGetShaderiv(shader, GL.GL_COMPILE_STATUS):
        log = GL.glGetShaderInfoLog(shader).decode(errors="replace")
        GL.glDeleteShader(shader)
        raise RuntimeError(f"GLSL compile error in {name}:\n{log}")
    return shader


class MeshProgram:
    """The mesh program, full (RGB + normals + depth) or depth-only, with its uniform locations."""

    def __init__(self, max_views: int, depth_only: bool):
        header = "#version 330 core\n" f"#define MAX_VIEWS {max_views}\n"
        if depth_only:
            header += "#define DEPTH_ONLY\n"
        stages = [(GL.GL_VERTEX_SHADER, "mesh.vert"), (GL.GL_FRAGMENT_SHADER, "mesh.frag")]
        shaders = [_compile(stage, header + (SHADER_DIR / name).read_text(), name) for stage, name in stages]
        self.program = GL.glCreateProgram()
        for shader in shaders:
            GL.glAttachShader(self.program, shader)
        GL.glLinkProgram(self.program)
        for shader in shaders:
            GL.glDetachShader(self.program, shader)
            GL.glDeleteShader(shader)
        if not GL.glGetProgramiv(self.program, GL.GL_LINK_STATUS):
            raise RuntimeError("GLSL link error:\n" + GL.glGetProgramInfoLog(self.program).decode(errors="replace"))
        block = GL.glGetUniformBlockIndex(self.program, "Views")
        GL.glUniformBlockBinding(self.program, block, VIEWS_BLOCK_BINDING)
        self.first_view = GL.glGetUniformLocation(self.program, "u_first_view")
        self.use_texture = GL.glGetUniformLocation(self.program, "u_use_texture")
        GL.glUseProgram(self.program)
        if not depth_only:
            GL.glUniform1i(GL.glGetUniformLocation(self.program, "u_texture"), 0)
        GL.glUseProgram(0)

    def delete(self) -> None:
        GL.glDeleteProgram(self.program)
