"""The catalogue of synthetic training objects: which mesh each ``obj_id`` is, and the held-out split.

Objects (never the evaluation objects: nothing here reads a BOP dataset):

* ``obj_id`` 1..1000: the visual meshes of ``pybullet_data/random_urdfs/NNN/NNN.urdf`` (``.obj`` file,
  URDF ``<mesh scale>`` and ``<origin>`` applied), stretched per axis by a random factor in
  [0.75, 1.33];
* ``obj_id`` 1001..1000+n_procedural: procedural shapes (:mod:`.shapes`).

Every object is then centred on its bounding-box centre, scaled to a random diameter (log-uniform in
:data:`DIAMETER_RANGE_M`) and given a random appearance (:mod:`.appearance`). All of it is drawn from
``object_rng(obj_id)``: an ``obj_id`` is the same mesh in every dataset, whatever the dataset seed.

Held-out objects: ``stable_unit_hash(key) < holdout_fraction`` (key e.g. ``"pybullet_random_urdfs/042"``
or ``"procedural/0042"``), so the split is fixed by the key alone; training scenes (``split="train"``)
never contain a held-out object and ``split="holdout"`` scenes only contain held-out objects.
"""
from __future__ import annotations

import dataclasses
import functools
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh

from megapose_core.meshes import Mesh
from megapose_core.training.synthetic import appearance, shapes
from megapose_core.training.synthetic.seeding import object_rng, stable_unit_hash

DIAMETER_RANGE_M = (0.05, 0.35)
N_URDFS = 1000
PROCEDURAL_ID_OFFSET = 1000
MAX_COLLISION_POINTS = 200
SPLITS = ("train", "holdout")
RENDER_LABEL_PREFIX = "synt_"


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One catalogue entry: ``source`` "pybullet_random_urdfs" (``index`` = NNN) or "procedural"."""

    obj_id: int
    key: str
    source: str
    index: int
    split: str


@dataclasses.dataclass(frozen=True)
class SyntheticObject:
    """A built object.

    Attributes:
        spec: its catalogue entry.
        mesh: the mesh (metres, centred) with its appearance; ``mesh.label`` is the renderer label
            ``synt_obj_XXXXXX`` (prefixed so it never clashes with evaluation labels ``obj_XXXXXX``).
        hull: [K, 3] float64 convex-hull vertices (metres): their projection bounds the silhouette.
        collision: [<= 200, 3] float64 points whose convex hull is the physics collision shape.
        record: JSON-able provenance (source path, scale, offset, shape parameters, appearance).
    """

    spec: ObjectSpec
    mesh: Mesh
    hull: np.ndarray
    collision: np.ndarray
    record: dict

    @property
    def obj_id(self) -> int:
        return self.spec.obj_id


def default_urdf_root() -> Path | None:
    """``pybullet_data/random_urdfs`` of the installed pybullet, or None when pybullet is missing."""
    try:
        import pybullet_data
    except ImportError:
        return None
    root = Path(pybullet_data.getDataPath()) / "random_urdfs"
    return root if root.is_dir() else None


def parse_urdf_visual(urdf_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """(mesh file, scale [3], 4x4 visual origin) of the first ``<visual><geometry><mesh>`` of a URDF."""
    root = ET.parse(urdf_path).getroot()
    visual = root.find(".//visual")
    mesh = visual.find("geometry/mesh") if visual is not None else None
    if mesh is None or not mesh.get("filename"):
        raise ValueError(f"URDF {urdf_path} has no <visual><geometry><mesh filename=...>")
    scale = np.array([float(s) for s in mesh.get("scale", "1 1 1").split()], np.float64)
    if scale.size == 1:
        scale = np.repeat(scale, 3)
    origin = np.eye(4)
    node = visual.find("origin")
    if node is not None:
        xyz = [float(s) for s in node.get("xyz", "0 0 0").split()]
        rpy = [float(s) for s in node.get("rpy", "0 0 0").split()]
        origin = trimesh.transformations.euler_matrix(*rpy, axes="sxyz")  # URDF: Rz(y) Ry(p) Rx(r)
        origin[:3, 3] = xyz
    return urdf_path.parent / mesh.get("filename"), scale, origin


class ObjectCatalog:
    """Catalogue of training objects (see module doc); ``build(obj_id)`` makes the mesh (cached).

    Args:
        n_procedural: number of procedural objects (ids 1001..1000 + n).
        holdout_fraction: fraction of keys held out for evaluation.
        urdf_root: folder of ``NNN/NNN.urdf`` files (default: pybullet_data/random_urdfs; None or a
            missing folder leaves only procedural objects).
        texture_size: side of the procedural object textures (power of two).
    """

    def __init__(self, n_procedural: int = 1000, holdout_fraction: float = 0.1,
                 urdf_root: Path | str | None = "default", texture_size: int = 128, cache_size: int = 256):
        if not 0.0 < holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
        self.holdout_fraction = float(holdout_fraction)
        self.texture_size = int(texture_size)
        self.urdf_root = default_urdf_root() if urdf_root == "default" else (Path(urdf_root) if urdf_root else None)
        specs = []
        if self.urdf_root is not None and self.urdf_root.is_dir():
            for i in range(N_URDFS):
                if (self.urdf_root / f"{i:03d}" / f"{i:03d}.urdf").is_file():
                    specs.append(self._spec(i + 1, f"pybullet_random_urdfs/{i:03d}", "pybullet_random_urdfs", i))
        for k in range(int(n_procedural)):
            specs.append(self._spec(PROCEDURAL_ID_OFFSET + 1 + k, f"procedural/{k:04d}", "procedural", k))
        if not specs:
            raise ValueError("the object catalogue is empty (no pybullet_data and n_procedural = 0)")
        self.specs: dict[int, ObjectSpec] = {s.obj_id: s for s in specs}
        self.build = functools.lru_cache(maxsize=cache_size)(self._build)

    def _spec(self, obj_id: int, key: str, source: str, index: int) -> ObjectSpec:
        split = "holdout" if stable_unit_hash(key) < self.holdout_fraction else "train"
        return ObjectSpec(obj_id, key, source, index, split)

    def ids(self, split: str) -> list[int]:
        """Sorted obj_ids of a split ("train" or "holdout")."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return [i for i, s in sorted(self.specs.items()) if s.split == split]

    def split_of(self, obj_id: int) -> str:
        return self.specs[obj_id].split

    def _raw_geometry(self, spec: ObjectSpec, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict, np.ndarray]:
        """Geometry in source units, its record, and the per-axis factor from the source file to metres."""
        if spec.source == "pybullet_random_urdfs":
            urdf = self.urdf_root / f"{spec.index:03d}" / f"{spec.index:03d}.urdf"
            mesh_path, urdf_scale, origin = parse_urdf_visual(urdf)
            mesh = trimesh.load(mesh_path, force="mesh")
            if not len(mesh.faces):
                raise ValueError(f"visual mesh {mesh_path} of {urdf} is empty")
            mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * urdf_scale, np.asarray(mesh.faces), process=True)
            mesh.apply_transform(origin)
            stretch = rng.uniform(0.75, 1.33, 3)
            mesh.vertices = mesh.vertices * stretch
            record = {"source": "pybullet_data", "path": str(mesh_path.relative_to(self.urdf_root.parent)),
                      "urdf": str(urdf.relative_to(self.urdf_root.parent)),
                      "urdf_scale": urdf_scale.round(9).tolist(),
                      "urdf_origin": origin[:3].round(9).tolist(), "stretch": stretch.round(6).tolist()}
            return mesh, record, urdf_scale * stretch
        mesh, shape = shapes.random_shape(rng)
        return mesh, {"source": "procedural", "shape": shape}, np.ones(3)

    def _build(self, obj_id: int) -> SyntheticObject:
        if obj_id not in self.specs:
            raise ValueError(f"obj_id {obj_id} is not in the catalogue")
        spec = self.specs[obj_id]
        rng = object_rng(obj_id)
        mesh, record, file_scale = self._raw_geometry(spec, rng)
        centre = mesh.bounds.mean(0)
        mesh.vertices = mesh.vertices - centre
        diameter = float(np.exp(rng.uniform(*np.log(DIAMETER_RANGE_M))))
        hull0 = trimesh.convex.convex_hull(mesh.vertices)
        current = max_distance(np.asarray(hull0.vertices))
        factor = diameter / current
        mesh.vertices = mesh.vertices * factor
        fields, look = appearance.colorize(mesh, rng, texture_size=self.texture_size)
        hull = np.asarray(hull0.vertices, np.float64) * factor
        collision = hull
        if len(collision) > MAX_COLLISION_POINTS:  # pybullet hull: a deterministic subset of hull vertices
            collision = collision[np.random.default_rng(obj_id).choice(len(collision), MAX_COLLISION_POINTS,
                                                                       replace=False)]
        record.update({"obj_id": obj_id, "key": spec.key, "split": spec.split,
                       # v_metres = v_source * scale - offset_m (URDF objects: the URDF origin, identity for
                       # all of random_urdfs, applies to v_source * urdf_scale before the stretch)
                       "scale": (file_scale * factor).round(9).tolist(),
                       "offset_m": (centre * factor).round(9).tolist(),
                       "diameter_m": round(diameter, 6), "appearance": look})
        label = f"{RENDER_LABEL_PREFIX}obj_{obj_id:06d}"
        built = Mesh(label=label, path=None, vertices=fields["vertices"], faces=fields["faces"],
                     vertex_colors=fields["vertex_colors"], uv=fields["uv"], texture=fields["texture"],
                     vertex_normals=fields["vertex_normals"])
        return SyntheticObject(spec=spec, mesh=built, hull=hull, collision=collision, record=record)


def max_distance(points: np.ndarray) -> float:
    """Largest distance between two of the points (metres); use on convex-hull vertices."""
    pts = np.asarray(points, np.float64)
    best = 0.0
    for start in range(0, len(pts), 512):
        d = ((pts[start:start + 512, None, :] - pts[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d.max()))
    return float(np.sqrt(best))
