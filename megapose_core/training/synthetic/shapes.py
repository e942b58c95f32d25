"""Procedural object geometry with trimesh (no shapely, no boolean engine needed).

``random_shape(rng)`` returns ``(trimesh.Trimesh, record)``: the mesh in arbitrary units (the catalogue
centres it and scales it to a real object size) and a JSON-able ``record`` of the shape kind and its
parameters. Kinds: box, cylinder, cone, capsule, torus, ellipsoid, convex hull of random points,
extruded star polygon (prism), surface of revolution (bottles, cups, bowls, vases), and unions
(2-3 of the others, overlapping; concatenated, which renders like a union).
"""
from __future__ import annotations

import numpy as np
import trimesh

SIMPLE_KINDS = ("box", "cylinder", "cone", "capsule", "torus", "ellipsoid", "hull", "prism", "revolve")
KINDS = SIMPLE_KINDS + ("union",)


def _r(x: float) -> float:
    return round(float(x), 6)


def _box(rng):
    ext = rng.uniform(0.15, 1.0, 3)
    return trimesh.creation.box(extents=ext), {"extents": [_r(e) for e in ext]}


def _cylinder(rng):
    h = rng.uniform(0.1, 4.0)
    return trimesh.creation.cylinder(radius=1.0, height=h, sections=40), {"radius": 1.0, "height": _r(h)}


def _cone(rng):
    h = rng.uniform(0.4, 3.0)
    return trimesh.creation.cone(radius=1.0, height=h, sections=40), {"radius": 1.0, "height": _r(h)}


def _capsule(rng):
    h = rng.uniform(0.1, 3.0)
    return trimesh.creation.capsule(height=h, radius=1.0, count=[24, 24]), {"radius": 1.0, "height": _r(h)}


def _torus(rng):
    minor = rng.uniform(0.12, 0.5)
    return (trimesh.creation.torus(major_radius=1.0, minor_radius=minor, major_sections=40, minor_sections=20),
            {"major_radius": 1.0, "minor_radius": _r(minor)})


def _ellipsoid(rng):
    axes = rng.uniform(0.25, 1.0, 3)
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.vertices = mesh.vertices * axes
    return mesh, {"axes": [_r(a) for a in axes]}


def _hull(rng):
    n = int(rng.integers(6, 40))
    axes = rng.uniform(0.3, 1.0, 3)
    pts = rng.normal(size=(n, 3)) * axes
    return trimesh.convex.convex_hull(pts), {"n_points": n, "axes": [_r(a) for a in axes]}


def extruded_polygon(polygon: np.ndarray, height: float) -> trimesh.Trimesh:
    """Prism of a polygon [n, 2] that is star-shaped around the origin (fan-triangulated caps)."""
    n = len(polygon)
    bottom = np.c_[polygon, np.zeros(n)]
    top = np.c_[polygon, np.full(n, height)]
    vertices = np.vstack([bottom, top, [[0, 0, 0]], [[0, 0, height]]])
    cb, ct = 2 * n, 2 * n + 1
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, n + j], [i, n + j, n + i],        # side quad (outward for CCW polygons)
                  [cb, j, i], [ct, n + i, n + j]]         # caps
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def _prism(rng):
    n = int(rng.integers(3, 10))
    star = rng.random() < 0.5
    m = 2 * n if star else n
    angles = rng.uniform(0, 2 * np.pi) + np.arange(m) * 2 * np.pi / m
    radii = rng.uniform(0.6, 1.0, len(angles))
    if star:
        radii[1::2] *= rng.uniform(0.35, 0.8)
    poly = np.c_[np.cos(angles) * radii, np.sin(angles) * radii]
    h = rng.uniform(0.1, 1.5)
    return extruded_polygon(poly, h), {"n_corners": int(len(poly)), "star": bool(star), "height": _r(h)}


def _revolve(rng):
    """Closed surface of revolution from a random (radius, height) profile: bottles, cups, vases, bowls."""
    k = int(rng.integers(3, 8))
    heights = np.sort(rng.uniform(0, 1, k - 2))
    heights = np.concatenate([[0.0], heights, [1.0]]) * rng.uniform(0.3, 3.0)
    radii = np.clip(rng.uniform(0.2, 1.0, k) + np.linspace(0, rng.normal(0, 0.4), k), 0.08, 1.2)
    profile = np.concatenate([[[0.0, heights[0]]], np.c_[radii, heights], [[0.0, heights[-1]]]])
    mesh = trimesh.creation.revolve(profile, sections=40)
    return mesh, {"profile": [[_r(a), _r(b)] for a, b in profile]}


_BUILDERS = {"box": _box, "cylinder": _cylinder, "cone": _cone, "capsule": _capsule, "torus": _torus,
             "ellipsoid": _ellipsoid, "hull": _hull, "prism": _prism, "revolve": _revolve}


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)


def _normalised(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.vertices = mesh.vertices - mesh.bounds.mean(0)
    mesh.vertices = mesh.vertices / max(float(np.linalg.norm(mesh.extents)), 1e-9)
    return mesh


def _union(rng):
    parts, records = [], []
    for _ in range(int(rng.integers(2, 4))):
        kind = str(rng.choice(SIMPLE_KINDS))
        part, rec = _BUILDERS[kind](rng)
        part = _normalised(part)
        scale = rng.uniform(0.4, 1.0)
        T = _random_rotation(rng)
        T[:3, :3] *= scale
        T[:3, 3] = rng.uniform(-0.3, 0.3, 3) if parts else 0.0
        part.apply_transform(T)
        parts.append(part)
        records.append({"kind": kind, "params": rec, "scale": _r(scale),
                        "transform": [[_r(v) for v in row] for row in T[:3]]})
    return trimesh.util.concatenate(parts), {"parts": records}


_BUILDERS["union"] = _union
_KIND_WEIGHTS = np.array([1.0] * len(SIMPLE_KINDS) + [2.0])


def random_shape(rng: np.random.Generator, kind: str | None = None) -> tuple[trimesh.Trimesh, dict]:
    """A procedural mesh and ``{"kind": ..., "params": ...}``; ``kind`` forces one of :data:`KINDS`."""
    if kind is None:
        kind = str(rng.choice(KINDS, p=_KIND_WEIGHTS / _KIND_WEIGHTS.sum()))
    if kind not in _BUILDERS:
        raise ValueError(f"unknown shape kind {kind!r}; known: {KINDS}")
    mesh, params = _BUILDERS[kind](rng)
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), process=True)
    trimesh.repair.fix_normals(mesh, multibody=True)  # outward normals (parts of unions separately)
    return mesh, {"kind": kind, "params": params}
