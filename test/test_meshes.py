"""Mesh loading, units, the official point sampling and its multi-object padding rule."""
import json

import numpy as np
import pytest
import trimesh

from megapose_core.meshes import MeshDatabase, find_mesh_files, load_mesh


def _half_last_digit(value: float) -> float:
    """Half a unit of the last decimal a JSON number was written with (its rounding)."""
    text = repr(float(value))
    decimals = len(text.split(".")[1]) if "." in text and "e" not in text else 0
    return 0.5 * 10.0 ** -decimals


def test_lmo_mesh_units_and_points(golden, lmo_dir):
    g = golden("crops")
    obj_id = int(g["rgb_obj_id"])
    path = lmo_dir / "models" / f"obj_{obj_id:06d}.ply"
    mesh = load_mesh(path, units="mm")
    assert len(mesh.vertices) == int(g["rgb_n_mesh_vertices"])
    assert mesh.vertex_colors is not None and mesh.vertex_colors.shape == (len(mesh.vertices), 4)
    # BOP models_info (mm, rounded when written): the diameter (largest vertex distance) and the x size.
    # Bound: that rounding + the float32 vertices' own rounding at their magnitude (PLY stores float32).
    info = json.loads((lmo_dir / "models" / "models_info.json").read_text())[str(obj_id)]
    vertex_rounding = float(np.finfo(np.float32).eps) * np.abs(mesh.vertices).max() * 1000   # 2 × half an ulp
    for ours, key in ((mesh.diameter, "diameter"), (mesh.extents[0], "size_x")):
        assert abs(ours * 1000 - info[key]) <= _half_last_digit(info[key]) + vertex_rounding, key
    in_metres = load_mesh(path, units="m")
    assert np.allclose(in_metres.vertices * 0.001, mesh.vertices, rtol=1e-15, atol=0)
    db = MeshDatabase([mesh])
    idx = g["rgb_points_2000_idx"]
    assert np.array_equal(db.sample_points([mesh.label], 2000)[0].numpy(), (mesh.vertices[idx]).astype(np.float32))


def test_auto_depth_points_are_all_vertices(golden, lmo_dir):
    g = golden("init")
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=[f"obj_{int(g['obj_id']):06d}"])
    assert np.array_equal(db.all_points(db.labels)[0].numpy(), g["mesh_points"])


def test_multi_object_padding_depends_on_database_order(golden, lmo_dir):
    g = golden("crops")
    labels_db = [f"obj_{i:06d}" for i in g["mo_db_obj_ids"]]
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=labels_db)
    assert db.labels == labels_db
    pts = db.sample_points([f"obj_{i:06d}" for i in g["mo_obj_ids"]], 2000).numpy()
    assert np.array_equal(pts, g["mo_points_2000"])
    # An object's points change with the object set, except for the largest mesh (nothing to pad): the
    # single-object sample of the rgb block's object equals its multi-object sample only if it is the largest.
    label = f"obj_{int(g['rgb_obj_id']):06d}"
    assert np.array_equal(g["rgb_points_2000"], MeshDatabase.from_folder(lmo_dir / "models", labels=[label])
                          .sample_points([label])[0].numpy())
    i = list(g["mo_obj_ids"]).index(int(g["rgb_obj_id"]))
    largest = max(labels_db, key=lambda l: len(db[l].vertices))
    assert (largest == label) == np.array_equal(pts[i], g["rgb_points_2000"])


def test_folder_layouts(tmp_path, lmo_dir):
    flat = find_mesh_files(lmo_dir / "models")
    assert sorted(flat)[:2] == ["obj_000001", "obj_000005"]
    nested = tmp_path / "meshes"
    (nested / "box").mkdir(parents=True)
    trimesh.creation.box(extents=(100, 50, 20)).export(nested / "box" / "box.obj")
    db = MeshDatabase.from_folder(nested, units="mm")
    assert db.labels == ["box"]
    assert np.allclose(db["box"].extents, [0.1, 0.05, 0.02])
    # Small meshes (8 vertices) still give 2000 deterministic points (with replacement).
    assert db.sample_points(["box"], 2000).shape == (1, 2000, 3)


def test_textured_glb_keeps_texture(tmp_path):
    mesh = trimesh.creation.box(extents=(1, 1, 1))
    uv = np.random.RandomState(0).rand(len(mesh.vertices), 2)
    image = np.zeros((8, 8, 3), np.uint8)
    image[..., 0] = 200
    from PIL import Image
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    path = tmp_path / "tex.glb"
    mesh.export(path)
    loaded = load_mesh(path, units="m")
    assert loaded.texture is not None and loaded.uv is not None and loaded.texture[0, 0, 0] == 200


def test_bad_meshes_raise(tmp_path, lmo_dir):
    with pytest.raises(ValueError, match="not found"):
        load_mesh(tmp_path / "missing.ply")
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    with pytest.raises(ValueError, match="broken.ply"):
        load_mesh(broken)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="empty|no triangle"):
        load_mesh(empty)
    with pytest.raises(ValueError, match="units"):
        load_mesh(lmo_dir / "models/obj_000005.ply", units="inch")
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=["obj_000001"])
    with pytest.raises(ValueError, match="unknown object label"):
        db.sample_points(["obj_999999"])
    with pytest.raises(ValueError, match="no mesh for label"):
        MeshDatabase.from_folder(lmo_dir / "models", labels=["nope"])
    with pytest.raises(ValueError, match="not found"):
        MeshDatabase.from_folder(tmp_path / "none")
