"""Reorder a mesh's triangles and vertices for Mesa's vertex cache (the image does not change).

Mesa's draw module (used by llvmpipe) splits an indexed draw into segments of 1023 indices and shades
each distinct vertex of a segment once, through a 256-entry direct-mapped cache keyed by
index % 256 (``gallium/auxiliary/draw/draw_pt_vsplit.c``). Scanned meshes such as the LM-O PLYs
list faces in an order with almost no reuse (~2.1 vertex-shader runs per triangle). Sorting the
triangles along a Morton (Z-order) curve of their centroids and renumbering the vertices in order of
first use brings this to ~0.65, close to the ~0.6 a 341-triangle patch allows.
"""
from __future__ import annotations

import numpy as np

MORTON_BITS = 10  # 1024 cells per axis


def morton_codes(points: np.ndarray, bits: int = MORTON_BITS) -> np.ndarray:
    """[N, 3] points → [N] int64 Z-order codes of their cells in the bounding cube (2^bits per axis)."""
    lo = points.min(axis=0)
    size = float(np.ptp(points, axis=0).max()) or 1.0
    cells = np.clip(((points - lo) / size * (2 ** bits - 1)).astype(np.int64), 0, 2 ** bits - 1)
    codes = np.zeros(len(points), np.int64)
    for bit in range(bits):
        for axis in range(3):
            codes |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return codes


def cache_friendly_order(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reorder for vertex reuse.

    Args:
        vertices: [N, 3] positions; faces: [F, 3] vertex indices.

    Returns:
        (vertex_order [M] old indices of the kept vertices in their new order — vertices no face uses
        are dropped —, new_faces [F, 3] indices into ``vertex_order``).
    """
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return np.zeros(0, np.int64), faces.reshape(0, 3)
    faces = faces[np.argsort(morton_codes(vertices[faces].mean(axis=1)), kind="stable")]
    flat = faces.reshape(-1)
    used, first_use = np.unique(flat, return_index=True)
    vertex_order = used[np.argsort(first_use)]
    new_index = np.empty(int(flat.max()) + 1, np.int64)
    new_index[vertex_order] = np.arange(len(vertex_order))
    return vertex_order, new_index[faces]
