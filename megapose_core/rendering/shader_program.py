"""Compile the GLSL programs of ``shaders/`` (GLSL 3.30 core, so OSMesa's 3.3 contexts work too)."""
from __future__ import annotations

from pathlib import Path

from OpenGL import GL

SHADER_DIR = Path(__file__).resolve().parent / "shaders"
VARIANTS = {"depth": "#define DEPTH_ONLY\n", "colored": "", "textured": "#define TEXTURED\n"}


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
    """One variant of the mesh program with its uniform locations.

    Variants: "depth" (metric depth only), "colored" (RGB from vertex colours + normals + depth),
    "textured" (RGB from the texture times the vertex colours + normals + depth).
    """

    def __init__(self, variant: str):
        header = "#version 330 core\n" + VARIANTS[variant]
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
        self.variant = variant
        self.clip_from_object = GL.glGetUniformLocation(self.program, "u_clip_from_object")
        self.normal_matrix = GL.glGetUniformLocation(self.program, "u_normal_matrix")  # -1 for "depth"
        if variant == "textured":
            GL.glUseProgram(self.program)
            GL.glUniform1i(GL.glGetUniformLocation(self.program, "u_texture"), 0)  # texture unit 0
            GL.glUseProgram(0)

    def delete(self) -> None:
        GL.glDeleteProgram(self.program)
