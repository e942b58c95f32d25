"""Sparse viewpoint model of a mesh: for each of ``V`` viewpoints on a geodesic sphere around the object,
the surface points the camera sees from there (with normals and colours) and points on the silhouette
outline (with their outward direction) — so that a tracker or a hypothesis scorer can take the points of
the viewpoint nearest to a pose instead of rendering it (the "sparse viewpoint model" of ICG: Stoiber et
al., "Iterative Corresponding Geometry", CVPR 2022, Sec. 4.1).

Built once per mesh without GL: a dense, even sampling of the surface is splatted into an orthographic
depth buffer for each viewpoint; the front-most sample of each occupied cell is a visible surface point,
and the cells on the outline of the occupied mask give the contour. Cached on disk keyed by a hash of the
mesh content (vertices in metres, faces, colours) and of the build settings.

Conventions: every array is in the object frame (metres); ``view_directions[v]`` is the unit vector from
the object origin towards the camera; normals point outwards from the object (towards the camera for
visible points); contour directions are unit vectors perpendicular to the view direction, pointing out of
the silhouette.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
import trimesh

from ..meshes import Mesh, has_varying_colors

BUILD_VERSION = 4                    # bump when the build changes what it stores
CACHE_ENV = "MEGAPOSE_CACHE_DIR"     # cache folder override (else $XDG_CACHE_HOME/megapose_ros, ~/.cache/...)


@dataclasses.dataclass(frozen=True)
class ViewpointSettings:
    """Build settings.

    Attributes:
        sphere_subdivisions: icosphere subdivisions of the viewpoints (3: 642 views, ~8° apart).
        n_points: surface points per view (256 let a tracked object that the image border cuts slide along
            it on the bundled example; 512 do not). n_contour: contour points per view.
        n_dense: surface samples splatted into the per-view depth buffers (enough to fill the grid).
        grid_size: depth-buffer cells across the object's bounding sphere. The outline term of the score
            (:mod:`.verification`) reads the depth a few pixels either side of the contour points, so they
            must sit on the silhouette: with 64 cells (and 64 contour points) a right pose of the
            half-occluded LM-O egg box and a wrong one on the floor both scored 0.32 on LM-O image 3; with
            96 cells and 128 points the right poses score ≥ 0.58 and the wrong ones ≤ 0.09.
        chunk: views per numpy pass (memory bound).
    """

    sphere_subdivisions: int = 3
    n_points: int = 512
    n_contour: int = 128
    n_dense: int = 90000
    grid_size: int = 96
    chunk: int = 32


@dataclasses.dataclass
class SparseViewpointModel:
    """The sparse viewpoint model of one mesh (module docstring for the frames).

    Attributes:
        view_directions: [V, 3] unit, object origin → camera.
        points: [V, P, 3] visible surface points. normals: [V, P, 3] unit outward normals.
        colors: [V, P, 3] uint8 RGB, or None (the mesh has no colours that vary: ``has_varying_colors``).
        point_valid: [V, P] bool (views that see fewer than P cells repeat points marked invalid).
        contour_points: [V, C, 3] points on the silhouette outline.
        contour_directions: [V, C, 3] unit outward directions in the view's image plane.
        contour_valid: [V, C] bool.
    """

    view_directions: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    point_valid: np.ndarray
    contour_points: np.ndarray
    contour_directions: np.ndarray
    contour_valid: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in dataclasses.astuple(self) if a is not None)

    def save(self, path: Path) -> None:
        arrays = {k: v for k, v in dataclasses.asdict(self).items() if v is not None}
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)      # readers never see a half-written file

    @classmethod
    def load(cls, path: Path) -> "SparseViewpointModel":
        with np.load(path) as f:
            fields = {k: f[k] if k in f.files else None for k in (fl.name for fl in dataclasses.fields(cls))}
        return cls(**fields)


# -- building ---------------------------------------------------------------------------------------
def geodesic_view_directions(subdivisions: int) -> np.ndarray:
    """[V, 3] unit vectors of an icosphere (V = 10·4^s + 2: 42, 162, 642, 2562)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(sphere.vertices, dtype=np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _view_bases(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors e1, e2 [V, 3] completing each direction d [V, 3] to a right-handed frame."""
    helper = np.where(np.abs(directions[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(helper, directions)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(directions, e1)


def _surface_samples(mesh: Mesh, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(points [n, 3], outward unit normals [n, 3], colours [n, 3] in [0, 1] or None): an area-uniform
    sampling of the mesh surface (fixed seed); normals and colours interpolated barycentrically."""
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    rng = np.random.default_rng(0)
    tri = mesh.vertices[mesh.faces]                                          # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack((1 - r1, r1 * (1 - r2), r1 * r2), 1)                     # [n, 3]
    corners = mesh.faces[face]                                               # [n, 3]
    points = (mesh.vertices[corners] * bary[:, :, None]).sum(1)
    normals = (mesh.vertex_normals[corners] * bary[:, :, None]).sum(1)
    face_normals = np.asarray(tm.face_normals)[face]
    # Vertex normals that disagree with their face (flat-shaded files, inverted normals): the face's.
    normals = np.where(((normals * face_normals).sum(1) > 0.3)[:, None], normals, face_normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    colors = None
    if not has_varying_colors(mesh):
        pass
    elif mesh.vertex_colors is not None:
        colors = (mesh.vertex_colors[corners, :3].astype(np.float64) * bary[:, :, None]).sum(1) / 255
    elif mesh.uv is not None and mesh.texture is not None:
        uv = (mesh.uv[corners].astype(np.float64) * bary[:, :, None]).sum(1)
        h, w = mesh.texture.shape[:2]
        col = np.clip(np.rint((uv[:, 0] % 1.0) * (w - 1)), 0, w - 1).astype(np.int64)
        row = np.clip(np.rint((1 - uv[:, 1] % 1.0) * (h - 1)), 0, h - 1).astype(np.int64)
        colors = mesh.texture[row, col, :3].astype(np.float64) / 255
    return points, normals, colors


def _spread(indices: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` of ``indices`` [K] spread evenly over the array (all of them, repeated and flagged invalid,
    when K < n): (chosen [n], valid [n] bool)."""
    k = len(indices)
    if k == 0:
        return np.zeros(n, np.int64), np.zeros(n, bool)
    if k >= n:
        return indices[np.linspace(0, k - 1, n).round().astype(np.int64)], np.ones(n, bool)
    chosen = indices[np.arange(n) % k]
    return chosen, np.arange(n) < k


def build_viewpoint_model(mesh: Mesh, settings: ViewpointSettings = ViewpointSettings()) -> SparseViewpointModel:
    """Build the sparse viewpoint model of ``mesh`` (module docstring); ~3.5 s for an LM-O mesh (2-core AVX2 CPU), 11 MB."""
    s = settings
    dirs = geodesic_view_directions(s.sphere_subdivisions)
    e1, e2 = _view_bases(dirs)
    pts, nrm, col = _surface_samples(mesh, s.n_dense)
    center = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    radius = float(np.linalg.norm(mesh.vertices - center, axis=1).max())
    G = s.grid_size
    cell = 2 * radius / G
    V, P, C = len(dirs), s.n_points, s.n_contour
    out_p = np.zeros((V, P), np.int64)
    out_pv = np.zeros((V, P), bool)
    out_c = np.zeros((V, C), np.int64)
    out_cd = np.zeros((V, C, 3))
    out_cv = np.zeros((V, C), bool)
    rel = pts - center
    for start in range(0, V, s.chunk):
        d, a, b = dirs[start:start + s.chunk], e1[start:start + s.chunk], e2[start:start + s.chunk]
        c = len(d)
        proj = (rel @ np.concatenate((d, a, b)).T).T                          # [3c, n] in one product
        depth = -proj[:c]                                                     # [c, n]: distance away from the camera
        ix = np.clip((proj[c:2 * c] / cell + G / 2).astype(np.int64), 0, G - 1)
        iy = np.clip((proj[2 * c:] / cell + G / 2).astype(np.int64), 0, G - 1)
        facing = (nrm @ d.T).T > 0.05
        for j in range(c):
            v = start + j
            cand = np.flatnonzero(facing[j])
            cells = iy[j, cand] * G + ix[j, cand]
            # Front-most candidate per occupied cell: a depth buffer, then one point at that depth per cell.
            zbuf = np.full(G * G, np.inf)
            np.minimum.at(zbuf, cells, depth[j, cand])
            front = depth[j, cand] <= zbuf[cells]
            owner = np.full(G * G, -1, np.int64)
            owner[cells[front]] = cand[front]
            win_cells = np.flatnonzero(owner >= 0)                            # occupied cells, row-major order
            winners = owner[win_cells]
            # A winner hidden by a surface in the neighbouring cells (a back layer under a grazing front
            # one) is dropped too.
            zimg = zbuf.reshape(G, G)
            zmin = cv2.erode(np.where(np.isfinite(zimg), zimg, 1e9).astype(np.float32), np.ones((3, 3), np.uint8))
            ok = depth[j, winners] <= zmin.reshape(-1)[win_cells] + max(3 * cell, 0.1 * radius)
            winners, win_cells = winners[ok], win_cells[ok]
            out_p[v], out_pv[v] = _spread(winners, P)
            # Contour: outline of the closed occupancy mask, each outline cell's front point.
            mask = np.zeros(G * G, np.uint8)
            mask[win_cells] = 1
            mask = cv2.morphologyEx(mask.reshape(G, G), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            if not contours:
                continue
            outline = np.concatenate([c[:, 0] for c in contours], 0)           # [L, 2] (x, y) cells
            smooth = cv2.GaussianBlur(mask.astype(np.float32), (5, 5), 1.2)
            gy, gx = np.gradient(smooth)
            cell_point = np.full(G * G, -1, np.int64)
            cell_point[win_cells] = winners
            # The outline cell's own point, else (a cell the closing filled) that of a neighbour.
            picks = cell_point[outline[:, 1] * G + outline[:, 0]]
            for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1)):
                yy = np.clip(outline[:, 1] + dy, 0, G - 1)
                xx = np.clip(outline[:, 0] + dx, 0, G - 1)
                picks = np.where(picks < 0, cell_point[yy * G + xx], picks)
            outward = -np.stack((gx[outline[:, 1], outline[:, 0]], gy[outline[:, 1], outline[:, 0]]), 1)
            norm = np.linalg.norm(outward, axis=1)
            usable = np.flatnonzero((picks >= 0) & (norm > 1e-6))
            chosen, out_cv[v] = _spread(usable, C)
            out_c[v] = picks[chosen] if len(usable) else 0
            o2 = outward[chosen] / np.maximum(norm[chosen], 1e-12)[:, None]
            out_cd[v] = o2[:, :1] * a[j] + o2[:, 1:] * b[j]
    f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)  # noqa: E731
    return SparseViewpointModel(
        view_directions=f32(dirs), points=f32(pts[out_p]), normals=f32(nrm[out_p]),
        colors=None if col is None else np.round(col[out_p] * 255).astype(np.uint8), point_valid=out_pv,
        contour_points=f32(pts[out_c]), contour_directions=f32(out_cd), contour_valid=out_cv)


# -- caching ----------------------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """``$MEGAPOSE_CACHE_DIR``, else ``$XDG_CACHE_HOME/megapose_ros``, else ``~/.cache/megapose_ros``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "megapose_ros"


def mesh_key(mesh: Mesh, settings: ViewpointSettings) -> str:
    """Hash of what the model depends on: the mesh content in metres (so units count), its colours and
    texture, the build settings and version."""
    h = hashlib.sha256()
    for a in (mesh.vertices, mesh.faces, mesh.vertex_normals, mesh.vertex_colors, mesh.uv, mesh.texture):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    h.update(repr((BUILD_VERSION, dataclasses.astuple(settings))).encode())
    return h.hexdigest()[:32]


def load_or_build(mesh: Mesh, settings: ViewpointSettings = ViewpointSettings(),
                  cache_dir: Path | None | bool = None) -> SparseViewpointModel:
    """The model of ``mesh`` from the cache (``cache_dir``, default :func:`default_cache_dir`; False: no
    cache), else built and stored there (a cache folder that cannot be written is skipped)."""
    if cache_dir is False:
        return build_viewpoint_model(mesh, settings)
    folder = Path(cache_dir) if cache_dir else default_cache_dir()
    path = folder / "viewpoint_models" / f"{mesh.label.replace(os.sep, '_')}-{mesh_key(mesh, settings)}.npz"
    if path.is_file():
        try:
            return SparseViewpointModel.load(path)
        except (OSError, ValueError, KeyError):
            pass    # a damaged file: build again
    model = build_viewpoint_model(mesh, settings)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
    except OSError:
        pass
    return model


# -- all objects of a database as one set of tensors -------------------------------------------------
class SparseViewpointSet:
    """The sparse viewpoint models of several meshes stacked into arrays, so that the points of any batch
    of (label, pose) pairs are one gather (numpy inside: for a few thousand points the per-operation cost
    of torch would dominate; the results are torch tensors sharing that memory).

    Args:
        models: label → :class:`SparseViewpointModel` (same V, P, C for all).
    """

    def __init__(self, models: dict[str, SparseViewpointModel]):
        self.labels = list(models)
        self._index = {label: i for i, label in enumerate(self.labels)}
        ms = list(models.values())
        stack = lambda name: np.stack([getattr(m, name) for m in ms])  # noqa: E731
        self.view_directions = stack("view_directions")          # [L, V, 3]
        self.points = stack("points")                            # [L, V, P, 3]
        self.normals = stack("normals")
        self.point_valid = stack("point_valid")                  # [L, V, P]
        self.has_colors = np.array([m.colors is not None for m in ms])
        self.colors = np.stack([m.colors if m.colors is not None else np.full(m.points.shape, 128, np.uint8)
                                for m in ms])
        self.contour_points = stack("contour_points")            # [L, V, C, 3]
        self.contour_directions = stack("contour_directions")
        self.contour_valid = stack("contour_valid")              # [L, V, C]

    @classmethod
    def for_meshes(cls, meshes: Sequence[Mesh], settings: ViewpointSettings = ViewpointSettings(),
                   cache_dir: Path | None | bool = None) -> "SparseViewpointSet":
        return cls({m.label: load_or_build(m, settings, cache_dir) for m in meshes})

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.view_directions, self.points, self.normals, self.point_valid, self.colors,
                                      self.contour_points, self.contour_directions, self.contour_valid))

    def label_indices(self, labels: Sequence[str]) -> torch.Tensor:
        return torch.tensor([self._index[label] for label in labels], dtype=torch.long)

    def _nearest(self, li: np.ndarray, T: np.ndarray) -> np.ndarray:
        camera = -np.einsum("bji,bj->bi", T[:, :3, :3], T[:, :3, 3])             # −Rᵀ t [B, 3]
        return np.einsum("bvk,bk->bv", self.view_directions[li], camera).argmax(1)

    def label_has_colors(self, label_idx: torch.Tensor) -> torch.Tensor:
        """[B] bool: whether the mesh of each of ``label_idx`` [B] has colours (else its view points carry grey)."""
        return torch.from_numpy(self.has_colors[label_idx.numpy()])

    def view_points(self, label_idx: torch.Tensor, TCO: torch.Tensor) -> "ViewPoints":
        """The points of the nearest viewpoint of each pose, moved into the camera frame by TCO [B, 4, 4]
        (float32 results; ``colors`` grey for meshes without colours: :meth:`label_has_colors`)."""
        li, T = label_idx.numpy(), TCO.double().numpy()
        view = self._nearest(li, T)
        Rt = T[:, :3, :3].transpose(0, 2, 1).astype(np.float32)
        t = T[:, None, :3, 3].astype(np.float32)
        tensor = torch.from_numpy
        return ViewPoints(
            points=tensor(self.points[li, view] @ Rt + t), normals=tensor(self.normals[li, view] @ Rt),
            valid=tensor(self.point_valid[li, view]),
            colors=tensor(self.colors[li, view].astype(np.float32) / 255),
            contour_points=tensor(self.contour_points[li, view] @ Rt + t),
            contour_directions=tensor(self.contour_directions[li, view] @ Rt),
            contour_valid=tensor(self.contour_valid[li, view]), view=tensor(view))


@dataclasses.dataclass
class ViewPoints:
    """Sparse points of B objects at their poses, camera frame: ``points``, ``normals`` [B, P, 3], ``valid``
    [B, P], ``colors`` [B, P, 3] in [0, 1] (grey where the mesh has none), ``contour_points``,
    ``contour_directions`` [B, C, 3] (the outward image-plane direction is ``contour_directions[..., :2]``
    normalised, near the optical axis), ``contour_valid`` [B, C], ``view`` [B] indices."""

    points: torch.Tensor
    normals: torch.Tensor
    valid: torch.Tensor
    colors: torch.Tensor
    contour_points: torch.Tensor
    contour_directions: torch.Tensor
    contour_valid: torch.Tensor
    view: torch.Tensor
