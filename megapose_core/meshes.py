"""Object meshes: loading (PLY/OBJ/GLB with trimesh), units, and the mesh database keyed by label.

The database also owns the official deterministic point sets that MegaPose uses for crops and for the
auto-depth initialisation (official facts: spec §4.0, golden ``crops.npz`` ``rgb_points_2000`` and
``mo_points_2000``):

* ``all_points(labels)`` — the raw mesh vertices in metres, padded to the largest vertex count of the
  database with ``RandomState(0)`` draws (one generator for the whole database, objects in database
  order, only objects that need padding draw);
* ``sample_points(labels, n)`` — ``RandomState(0).choice(N_padded, n, replace=False)`` rows of that
  padded array, so an object's points depend on the object set, exactly like the official code.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
import trimesh

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}


@dataclasses.dataclass(frozen=True)
class Mesh:
    """One rigid object, vertices in metres in the object frame.

    Attributes:
        label: name the detector and the pipeline use for this object.
        path: the file it was loaded from (None for meshes built in memory).
        vertices: [N, 3] float64 metres, file order (``process=False, maintain_order=True``).
        faces: [F, 3] int64 vertex indices.
        vertex_colors: [N, 4] uint8 RGBA, or None (then ``texture`` or a uniform grey is used).
        uv: [N, 2] float texture coordinates, or None.
        texture: [H, W, 3|4] uint8 image for ``uv``, or None.
        vertex_normals: [N, 3] float unit normals (from the file when present, else computed).
    """

    label: str
    path: Path | None
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None
    uv: np.ndarray | None
    texture: np.ndarray | None
    vertex_normals: np.ndarray

    @property
    def extents(self) -> np.ndarray:
        """[3] size of the axis-aligned bounding box in the object frame (metres)."""
        return self.vertices.max(0) - self.vertices.min(0)

    @property
    def aabb(self) -> np.ndarray:
        """[2, 3] min and max corners of the axis-aligned bounding box (metres)."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices (metres), the BOP definition of the object diameter."""
        return float(_max_pairwise_distance(self.vertices))



def _max_pairwise_distance(points: np.ndarray) -> float:
    """Exact diameter of a point set via its convex hull (all pairs of hull vertices)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) > 4:
        try:
            pts = pts[trimesh.convex.convex_hull(pts).vertices]
        except Exception:  # degenerate (flat) point sets: fall back to all points
            pass
    best = 0.0
    for start in range(0, len(pts), 1024):
        chunk = pts[start:start + 1024]
        d = np.sqrt(((chunk[:, None, :] - pts[None, :, :]) ** 2).sum(-1)).max()
        best = max(best, float(d))
    return best


def _as_single_mesh(loaded, path: Path) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise ValueError(f"mesh file {path} holds no triangle geometry")
        return geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.Trimesh):
        return loaded
    raise ValueError(f"mesh file {path} holds no triangle mesh (got {type(loaded).__name__})")


def load_mesh(path: str | Path, label: str | None = None, units: str = "mm",
              scale: float = 1.0) -> Mesh:
    """Load a mesh file as a :class:`Mesh` in metres.

    Args:
        path: a .ply, .obj, .glb/.gltf (or .stl/.off) file.
        label: object label; defaults to the file stem.
        units: units of the file: "mm" (BOP, official MegaPose default), "cm" or "m".
        scale: extra factor applied after the unit conversion.

    Raises:
        ValueError: missing, unreadable or empty file, unknown units.
    """
    path = Path(path)
    if units not in UNIT_SCALES:
        raise ValueError(f"unknown mesh units {units!r}: use one of {sorted(UNIT_SCALES)}")
    if not path.is_file():
        raise ValueError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types on broken files
        raise ValueError(f"cannot read mesh file {path}: {exc}") from exc
    mesh = _as_single_mesh(loaded, path)
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise ValueError(f"mesh file {path} is empty ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    vertices = np.asarray(mesh.vertices, dtype=np.float64) * (UNIT_SCALES[units] * scale)
    if not np.isfinite(vertices).all():
        raise ValueError(f"mesh file {path} has non-finite vertices")

    vertex_colors = uv = texture = None
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None:
        image = getattr(visual.material, "image", None)
        if image is None:
            image = getattr(visual.material, "baseColorTexture", None)
        if image is not None:
            uv = np.asarray(visual.uv, dtype=np.float32)
            texture = np.asarray(image.convert("RGB"))
        else:
            color = getattr(visual.material, "main_color", None)
            if color is not None:
                vertex_colors = np.tile(np.asarray(color, dtype=np.uint8)[None], (len(vertices), 1))
    elif visual.kind == "vertex":
        vertex_colors = np.asarray(visual.vertex_colors, dtype=np.uint8)
    elif visual.kind == "face":
        # Per-face colours: give each vertex the colour of one face that uses it.
        face_colors = np.asarray(visual.face_colors, dtype=np.uint8)
        vertex_colors = np.full((len(vertices), 4), 255, np.uint8)
        vertex_colors[mesh.faces.reshape(-1)] = np.repeat(face_colors, 3, axis=0)

    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)  # the file's normals when it has them
    return Mesh(label=label or path.stem, path=path, vertices=vertices,
                faces=np.asarray(mesh.faces, dtype=np.int64), vertex_colors=vertex_colors, uv=uv,
                texture=texture, vertex_normals=normals)


MIN_COLOR_STD = 2.0   # uint8 levels: a mesh whose colours vary less has one uniform colour


def has_varying_colors(mesh: Mesh) -> bool:
    """Whether the mesh's colours (vertex colours, or its texture at the vertices' uv) vary over it: a
    mesh without colours, with one uniform colour, or with the uniform placeholder that trimesh gives for
    a texture file it cannot find carries no colour evidence."""
    if mesh.vertex_colors is not None:
        colors = np.asarray(mesh.vertex_colors[:, :3])
    elif mesh.texture is not None and mesh.uv is not None:
        tex = np.asarray(mesh.texture)[..., :3]
        H, W = tex.shape[:2]
        uv = np.mod(np.asarray(mesh.uv, dtype=np.float64), 1.0)
        colors = tex[np.rint((1 - uv[:, 1]) * (H - 1)).astype(np.int64), np.rint(uv[:, 0] * (W - 1)).astype(np.int64)]
    else:
        return False
    return float(colors.astype(np.float64).std(0).max()) >= MIN_COLOR_STD


def simplified_mesh(mesh: Mesh, max_faces: int, label: str | None = None) -> Mesh:
    """A shape-only copy of ``mesh`` with at most ``max_faces`` faces (quadric decimation,
    ``fast-simplification`` through trimesh; no colours or texture): for renders where only the geometry
    matters and per-vertex work dominates (llvmpipe draws a 45 k-face mesh at ~2.5 ms per view).
    The mesh itself is returned, relabelled, when it already has few enough faces or cannot be decimated.
    """
    label = label or mesh.label
    if len(mesh.faces) <= max_faces:
        return dataclasses.replace(mesh, label=label)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    try:
        small = tm.simplify_quadric_decimation(face_count=int(max_faces))
    except Exception:  # decimation backend missing or failing: keep the full mesh
        return dataclasses.replace(mesh, label=label)
    if len(small.faces) == 0:
        return dataclasses.replace(mesh, label=label)
    return Mesh(label=label, path=mesh.path, vertices=np.asarray(small.vertices, dtype=np.float64),
                faces=np.asarray(small.faces, dtype=np.int64), vertex_colors=None, uv=None, texture=None,
                vertex_normals=np.asarray(small.vertex_normals, dtype=np.float64))


def find_mesh_files(folder: str | Path) -> dict[str, Path]:
    """Label → mesh file for a meshes folder in either official layout.

    * flat (BOP, happypose): ``folder/<label>.ply`` — label = file stem;
    * nested (megapose6d examples): ``folder/<label>/<one mesh file>`` — label = sub-folder name.

    Raises:
        ValueError: folder missing, a nested folder with several mesh files, or no mesh at all.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"meshes folder not found: {folder}")
    found: dict[str, Path] = {}
    for entry in sorted(folder.iterdir()):
        if entry.is_file() and entry.suffix.lower() in MESH_SUFFIXES:
            found[entry.stem] = entry
        elif entry.is_dir():
            files = sorted(p for p in entry.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
            if len(files) > 1:
                raise ValueError(f"mesh folder {entry} holds {len(files)} mesh files; expected exactly one")
            if files:
                found[entry.name] = files[0]
    if not found:
        raise ValueError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) in {folder}")
    return found


class MeshDatabase:
    """Meshes keyed by label, in a fixed order (the order matters for the official point padding).

    Shapes: ``all_points`` → [B, N_max, 3], ``sample_points`` → [B, n, 3], float32 metres.
    """

    def __init__(self, meshes: Iterable[Mesh]):
        self._meshes: dict[str, Mesh] = {}
        for mesh in meshes:
            if mesh.label in self._meshes:
                raise ValueError(f"duplicate mesh label {mesh.label!r}")
            self._meshes[mesh.label] = mesh
        if not self._meshes:
            raise ValueError("a mesh database needs at least one mesh")
        self._padded: np.ndarray | None = None
        self._sample_cache: dict[int, np.ndarray] = {}

    @classmethod
    def from_folder(cls, folder: str | Path, units: str = "mm", labels: Sequence[str] | None = None
                    ) -> "MeshDatabase":
        """Load every mesh of a folder (flat or nested layout, see :func:`find_mesh_files`)."""
        files = find_mesh_files(folder)
        if labels is not None:
            missing = [l for l in labels if l not in files]
            if missing:
                raise ValueError(f"no mesh for label(s) {missing} in {folder} (found {sorted(files)})")
            files = {l: files[l] for l in labels}
        return cls(load_mesh(p, label=l, units=units) for l, p in files.items())

    @property
    def labels(self) -> list[str]:
        return list(self._meshes)

    def __len__(self) -> int:
        return len(self._meshes)

    def __contains__(self, label: str) -> bool:
        return label in self._meshes

    def __getitem__(self, label: str) -> Mesh:
        try:
            return self._meshes[label]
        except KeyError:
            raise ValueError(f"unknown object label {label!r}; known labels: {self.labels}") from None

    def _index(self, labels: Sequence[str]) -> list[int]:
        order = {l: i for i, l in enumerate(self._meshes)}
        missing = [l for l in labels if l not in order]
        if missing:
            raise ValueError(f"unknown object label(s) {missing}; known labels: {self.labels}")
        return [order[l] for l in labels]

    def padded_vertices(self) -> np.ndarray:
        """[M, N_max, 3] float32: every mesh's vertices padded with ``RandomState(0)`` draws (official rule)."""
        if self._padded is None:
            n_max = max(len(m.vertices) for m in self._meshes.values())
            rng = np.random.RandomState(0)
            rows = []
            for mesh in self._meshes.values():
                v = mesh.vertices
                n_pad = n_max - len(v)
                if n_pad > 0:
                    v = np.concatenate([v, v[rng.choice(np.arange(len(v)), size=n_pad)]], 0)
                rows.append(v)
            self._padded = np.stack(rows).astype(np.float32)
        return self._padded

    def all_points(self, labels: Sequence[str]) -> torch.Tensor:
        """[B, N_max, 3] float32 metres: padded vertices of each label (used by the auto-depth init)."""
        return torch.from_numpy(self.padded_vertices()[self._index(labels)])

    def sample_points(self, labels: Sequence[str], n_points: int = 2000) -> torch.Tensor:
        """[B, n_points, 3] float32 metres: the official deterministic subset of the padded vertices.

        Meshes with fewer vertices than ``n_points`` (the official code asserts, megapose6d issue #69)
        are sampled with replacement instead, still from ``RandomState(0)``.
        """
        if n_points not in self._sample_cache:
            padded = self.padded_vertices()
            n_avail = padded.shape[1]
            idx = np.random.RandomState(0).choice(n_avail, n_points, replace=n_points > n_avail)
            self._sample_cache[n_points] = padded[:, idx]
        return torch.from_numpy(self._sample_cache[n_points][self._index(labels)])
