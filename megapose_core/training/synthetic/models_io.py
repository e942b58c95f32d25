"""The dataset's ``models/`` folder: every object used by a scene, as the exact mesh that was rendered.

    models/obj_XXXXXX.ply        binary PLY in millimetres (BOP convention): x y z nx ny nz and either
                                 texture_u texture_v (+ ``comment TextureFile obj_XXXXXX.png``) or
                                 red green blue alpha; loads with ``load_mesh(path, units="mm")`` /
                                 ``MeshDatabase.from_folder(models, units="mm")``
    models/obj_XXXXXX.png        its texture (textured objects only)
    models/models_info.json      BOP: {obj_id: {diameter, min_x, min_y, min_z, size_x, size_y, size_z}} (mm)
    models/models_source.json    {obj_id: provenance}: catalogue key, split, source file (relative to
                                 pybullet_data) or procedural shape parameters, scale and offset to
                                 metres, appearance parameters

The JSON files are merged with what is already there and rewritten atomically; entries of an obj_id
never change (objects are fixed by their id).
"""
from __future__ import annotations

import fcntl
import json
from pathlib import Path

import numpy as np

from megapose_core.meshes import Mesh
from megapose_core.training.synthetic.bop_scene import atomic_write_bytes, atomic_write_json, encode_image
from megapose_core.training.synthetic.catalog import SyntheticObject, max_distance

INFO_FILE = "models_info.json"
SOURCE_FILE = "models_source.json"


def model_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}"


def ply_bytes(mesh: Mesh, texture_file: str | None) -> bytes:
    """Binary little-endian PLY of a mesh in millimetres (with normals, UVs or colours)."""
    v = np.asarray(mesh.vertices, np.float64) * 1000.0
    n = np.asarray(mesh.vertex_normals, np.float64)
    props = ["x", "y", "z", "nx", "ny", "nz"]
    fields = [(p, "<f4") for p in props]
    textured = mesh.uv is not None and mesh.texture is not None
    if textured:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    elif mesh.vertex_colors is not None:
        fields += [(c, "u1") for c in ("red", "green", "blue", "alpha")]
    data = np.zeros(len(v), dtype=fields)
    for i, p in enumerate(props):
        data[p] = (v if i < 3 else n)[:, i % 3]
    if textured:
        data["texture_u"], data["texture_v"] = mesh.uv[:, 0], mesh.uv[:, 1]
    elif mesh.vertex_colors is not None:
        for i, c in enumerate(("red", "green", "blue", "alpha")):
            data[c] = mesh.vertex_colors[:, i]
    faces = np.zeros(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", "comment megapose_ros synthetic object, millimetres"]
    if textured:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {len(v)}")
    header += [f"property {'float' if t == '<f4' else 'uchar'} {name}" for name, t in fields]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + data.tobytes() + faces.tobytes()


def write_model(models_dir: Path, obj: SyntheticObject) -> Path:
    """Write ``obj_XXXXXX.ply`` (+ texture) unless present; returns the PLY path."""
    models_dir = Path(models_dir)
    name = model_name(obj.obj_id)
    ply = models_dir / f"{name}.ply"
    if ply.is_file():
        return ply
    texture_file = None
    if obj.mesh.texture is not None and obj.mesh.uv is not None:
        texture_file = f"{name}.png"
        atomic_write_bytes(models_dir / texture_file, encode_image(obj.mesh.texture, "png"))
    atomic_write_bytes(ply, ply_bytes(obj.mesh, texture_file))
    return ply


def model_info(obj: SyntheticObject) -> dict:
    """BOP models_info entry (mm); the diameter is the largest distance between convex-hull vertices."""
    lo, hi = obj.mesh.aabb * 1000.0
    size = hi - lo
    return {"diameter": max_distance(obj.hull) * 1000.0, "min_x": float(lo[0]), "min_y": float(lo[1]),
            "min_z": float(lo[2]), "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2])}


def _read(path: Path) -> dict:
    if not path.is_file():
        return {}
    with open(path) as f:
        return json.load(f)


def update_models_json(models_dir: Path, objects: list[SyntheticObject]) -> None:
    """Merge the objects' entries into models_info.json and models_source.json (sorted by obj_id).

    The read-merge-write runs under an exclusive ``fcntl`` lock on ``models/.lock``, so processes
    generating shards of one dataset (``--first-scene``) into the same folder do not lose entries.
    """
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    with open(models_dir / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            info, source = _read(models_dir / INFO_FILE), _read(models_dir / SOURCE_FILE)
            new = [o for o in objects if str(o.obj_id) not in info or str(o.obj_id) not in source]
            if not new:
                return
            for obj in new:
                info[str(obj.obj_id)] = model_info(obj)
                source[str(obj.obj_id)] = dict(obj.record, file=f"{model_name(obj.obj_id)}.ply")
            atomic_write_json(models_dir / INFO_FILE, {k: info[k] for k in sorted(info, key=int)})
            atomic_write_json(models_dir / SOURCE_FILE, {k: source[k] for k in sorted(source, key=int)})
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
