"""The textured ground planes: a pool of square meshes with seamless procedural textures.

A floor is a 4 m x 4 m quad at z = 0 (world), UVs = position / tile size (REPEAT wrap), with a 512 px
texture from :func:`.textures.tileable_texture`. The pool (``n`` floors, drawn from
``floor_rng(seed, k)``) is uploaded to the renderer once; each scene picks one floor, rotates and
shifts it in the plane and jitters its colours (per-channel gains, in the compositing step).
"""
from __future__ import annotations

import numpy as np

from megapose_core.meshes import Mesh
from megapose_core.training.synthetic import textures
from megapose_core.training.synthetic.catalog import RENDER_LABEL_PREFIX
from megapose_core.training.synthetic.seeding import floor_rng

FLOOR_SIZE_M = 4.0
FLOOR_PATTERNS = ("noise", "tiles", "marble", "checker", "stripes", "patches")


def floor_mesh(rng: np.random.Generator, label: str, texture_size: int = 512) -> tuple[Mesh, dict]:
    """One floor quad with a random texture and tile size."""
    half = FLOOR_SIZE_M / 2
    vertices = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
    tile = float(rng.uniform(0.15, 1.2))
    kind = str(rng.choice(FLOOR_PATTERNS))
    image, kind = textures.tileable_texture(rng, texture_size, kind)
    uv = (vertices[:, :2] / tile).astype(np.float32)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    mesh = Mesh(label=label, path=None, vertices=vertices, faces=faces, vertex_colors=None, uv=uv,
                texture=image, vertex_normals=normals)
    return mesh, {"pattern": kind, "tile_m": round(tile, 4)}


class FloorPool:
    """``n`` floors of a dataset seed; ``labels[k]`` is the renderer label of floor k."""

    def __init__(self, seed: int, n: int = 32, texture_size: int = 512):
        self.meshes, self.records = [], []
        for k in range(int(n)):
            mesh, record = floor_mesh(floor_rng(seed, k), f"{RENDER_LABEL_PREFIX}floor_s{seed}_{k:03d}", texture_size)
            self.meshes.append(mesh)
            self.records.append(record)
        self.labels = [m.label for m in self.meshes]

    def __len__(self) -> int:
        return len(self.meshes)
