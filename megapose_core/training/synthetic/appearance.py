"""Random appearance of a mesh: procedural textures (cube-projection UVs) or vertex / face colours.

``colorize(mesh, rng)`` turns a trimesh (metres, final size) into the arrays of a
:class:`~megapose_core.meshes.Mesh` plus a JSON-able record of what was chosen. Modes:

* ``texture`` — a tileable procedural texture (:mod:`.textures`) mapped by cube projection: each face
  takes the two coordinates orthogonal to its dominant normal axis, scaled by a random tile size;
  vertices are duplicated only where charts meet;
* ``vertex_pattern`` — colours computed per vertex of a subdivided mesh from 3-D functions of the
  position (stripes, 3-D checker, bands, smooth Fourier blotches, two-tone split) plus per-vertex noise;
* ``face_colors`` — every face its own random palette colour (faces unshared, flat normals);
* ``uniform`` — one colour with per-vertex noise.

Normals: sharp edges (> 35 degrees) are split before colouring so boxes, cylinders and prisms keep
crisp normals; smooth surfaces keep smooth vertex normals.
"""
from __future__ import annotations

import numpy as np
import trimesh

from megapose_core.training.synthetic import textures

MODES = ("texture", "vertex_pattern", "face_colors", "uniform")
MODE_WEIGHTS = np.array([0.45, 0.25, 0.12, 0.18])
VERTEX_PATTERNS = ("stripes", "checker", "bands", "blotches", "two_tone")
MAX_VERTICES = 20000
SHARP_ANGLE = np.radians(35.0)


def _subdivide(mesh: trimesh.Trimesh, diameter: float, target_edge_frac: float = 1 / 30) -> trimesh.Trimesh:
    """Subdivide so vertex colours have resolution, staying under :data:`MAX_VERTICES`."""
    frac = target_edge_frac
    for _ in range(4):
        v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=diameter * frac, max_iter=8)
        if len(v) <= MAX_VERTICES:
            return trimesh.Trimesh(v, f, process=False)
        frac *= 2
    return mesh


def _smooth_shaded(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and vertex normals with vertices split along sharp edges."""
    shaded = trimesh.graph.smooth_shade(mesh, angle=SHARP_ANGLE, facet_minarea=None)
    return (np.asarray(shaded.vertices, np.float64), np.asarray(shaded.faces, np.int64),
            np.asarray(shaded.vertex_normals, np.float64))


def cube_projection_uv(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, tile: float,
                       offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split vertices per projection chart and give each (vertex, chart) its planar UV.

    Returns new vertices [M, 3], faces [F, 3], normals [M, 3] and uv [M, 2] (tile units, wrap REPEAT).
    """
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    axis = np.argmax(np.abs(face_n), axis=1)                      # chart of each face: 0, 1, 2
    keys = faces * 3 + axis[:, None]                               # (vertex, chart) pairs
    unique, inverse = np.unique(keys.reshape(-1), return_inverse=True)
    src = unique // 3
    chart = unique % 3
    new_vertices = vertices[src]
    new_faces = inverse.reshape(-1, 3)
    dims = np.array([[1, 2], [0, 2], [0, 1]])[chart]               # the two coordinates kept per chart
    uv = np.take_along_axis(new_vertices, dims, axis=1) / tile + offset
    return new_vertices, new_faces, normals[src], uv.astype(np.float32)


def _random_direction(rng) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def _vertex_pattern(rng, vertices: np.ndarray, diameter: float) -> tuple[np.ndarray, dict]:
    kind = str(rng.choice(VERTEX_PATTERNS))
    palette = textures.random_palette(rng)
    p = vertices
    sharp = bool(rng.random() < 0.5)
    if kind == "stripes":
        period = diameter * rng.uniform(0.05, 0.4)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * p @ _random_direction(rng) / period + rng.uniform(0, 2 * np.pi))
    elif kind == "checker":
        s = diameter * rng.uniform(0.08, 0.3)
        t = (np.floor(p / s).sum(1) % 2).astype(np.float64)
        sharp = True
    elif kind == "bands":
        h = p @ _random_direction(rng)
        t = (h - h.min()) / max(float(np.ptp(h)), 1e-9)
        sharp = True
    elif kind == "blotches":
        t = np.zeros(len(p))
        for _ in range(6):
            t += np.sin(2 * np.pi * p @ _random_direction(rng) / (diameter * rng.uniform(0.2, 1.0))
                        + rng.uniform(0, 2 * np.pi))
        t = (t - t.min()) / max(float(np.ptp(t)), 1e-9)
    else:  # two_tone
        h = p @ _random_direction(rng)
        t = (h > np.quantile(h, rng.uniform(0.2, 0.8))).astype(np.float64)
        sharp = True
    colors = textures.apply_palette(t, palette, sharp)
    return colors, {"pattern": kind, "sharp": sharp, "n_colors": int(len(palette))}


def _rgba(colors: np.ndarray, rng, noise: float) -> np.ndarray:
    colors = colors + rng.normal(0.0, noise, colors.shape) if noise > 0 else colors
    rgb = textures.to_uint8(colors)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)


def colorize(mesh: trimesh.Trimesh, rng: np.random.Generator, texture_size: int = 128,
             mode: str | None = None) -> tuple[dict, dict]:
    """Random appearance; returns (Mesh fields, record).

    Mesh fields: ``vertices`` [N, 3] float64 metres, ``faces`` [F, 3] int64, ``vertex_normals``,
    ``vertex_colors`` [N, 4] uint8 or None, ``uv`` [N, 2] float32 or None, ``texture`` [S, S, 3] uint8 or None.
    """
    mode = mode or str(rng.choice(MODES, p=MODE_WEIGHTS / MODE_WEIGHTS.sum()))
    diameter = float(np.linalg.norm(mesh.extents))
    fields = {"vertex_colors": None, "uv": None, "texture": None}
    record: dict = {"mode": mode}
    if mode == "texture":
        v, f, n = _smooth_shaded(mesh)
        tile = diameter * rng.uniform(0.15, 1.0)
        v, f, n, uv = cube_projection_uv(v, f, n, tile, rng.random(2))
        image, kind = textures.tileable_texture(rng, texture_size)
        fields.update(uv=uv, texture=image)
        record.update(pattern=kind, tile_m=round(tile, 6), texture_size=texture_size)
    elif mode == "face_colors":
        base = mesh if len(mesh.faces) >= 40 else _subdivide(mesh, diameter, 1 / 4)
        f0 = np.asarray(base.faces, np.int64)
        v = np.asarray(base.vertices, np.float64)[f0.reshape(-1)]
        f = np.arange(len(v), dtype=np.int64).reshape(-1, 3)
        n = np.repeat(np.asarray(base.face_normals, np.float64), 3, axis=0)
        palette = textures.random_palette(rng, int(rng.integers(2, 7)))
        face_colors = palette[rng.integers(0, len(palette), len(f))]
        fields["vertex_colors"] = _rgba(np.repeat(face_colors, 3, axis=0), rng, 0.0)
        record.update(n_colors=int(len(palette)))
    elif mode == "vertex_pattern":
        v, f, n = _smooth_shaded(_subdivide(mesh, diameter))
        colors, rec = _vertex_pattern(rng, v, diameter)
        noise = float(rng.uniform(0.0, 0.05))
        fields["vertex_colors"] = _rgba(colors, rng, noise)
        record.update(rec, noise=round(noise, 4))
    elif mode == "uniform":
        v, f, n = _smooth_shaded(_subdivide(mesh, diameter, 1 / 15))
        noise = float(rng.uniform(0.0, 0.08))
        fields["vertex_colors"] = _rgba(np.tile(textures.random_color(rng), (len(v), 1)), rng, noise)
        record.update(noise=round(noise, 4))
    else:
        raise ValueError(f"unknown appearance mode {mode!r}; known: {MODES}")
    fields.update(vertices=v, faces=f, vertex_normals=n)
    return fields, record
