"""The object search of the geometric model without detections (``geometric/search.py``) on real RGB-D:
LM-O image 3 (Kinect, 8 objects, heavy occlusion) through ``megapose-eval run --detections none``, the same
search with a mesh that is not in the scene, YCB-V image 629's cracker box; and scenes holding none of the
objects (an empty table, the bundled example's other objects)."""
import csv
import json
import os
import shutil

import numpy as np
import pytest

from bop_scenes import adds_over_diameter, lmo_image3, ycbv_image629
from megapose_core.cli.evaluate import main as eval_main
from megapose_core.examples import bundled_example
from megapose_core.estimators import create_estimator

SCORE_THRESHOLD = 0.3


@pytest.mark.timeout(300)
def test_lmo_image3_without_detections(tmp_path, lmo_dir, capsys):
    """The issue's command: every accepted pose is right (ADD-S < 0.1 d), at least 6 of the 8 objects found,
    AR ≥ 0.60 (with the GT boxes: 0.80)."""
    out = tmp_path / "search"
    rc = eval_main(["run", "--bop-dir", str(lmo_dir), "--scene", "2", "--images", "3", "--detections", "none",
                    "--model", "geometric", "--depth", "--out", str(out), "--json", "--no-overlays"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    print(summary)
    gt = {o.obj_id: o.TCO for o in lmo_image3(lmo_dir)[3]}
    rows = list(csv.DictReader(open(out / "results.csv")))
    errors = {}
    for row in rows:
        T = np.eye(4)
        T[:3, :3] = np.asarray(row["R"].split(), dtype=np.float64).reshape(3, 3)
        T[:3, 3] = np.asarray(row["t"].split(), dtype=np.float64) / 1000.0
        errors[int(row["obj_id"])] = (adds_over_diameter(lmo_dir, int(row["obj_id"]), T, gt[int(row["obj_id"])]),
                                      float(row["score"]))
    print(errors)
    assert all(score >= SCORE_THRESHOLD for _, score in errors.values())
    assert [obj for obj, (e, _) in errors.items() if e >= 0.1] == []          # no wrong pose at or above 0.3
    assert len(errors) == len(rows) >= 6
    assert summary["ar"] >= 0.60 and summary["n_targets"] == 8


@pytest.mark.timeout(300)
def test_a_mesh_that_is_not_in_the_scene_is_not_found(tmp_path, lmo_dir, shared_dir):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for f in (lmo_dir / "models").glob("obj_*.ply"):
        os.symlink(f, meshes / f.name)
    shutil.copy(shared_dir / "data" / "ycbv_scene50" / "models_partial" / "obj_000002.ply", meshes / "ycbv_cracker_box.ply")
    est = create_estimator(meshes, model="geometric", use_depth=True)
    rgb, depth, K, objects = lmo_image3(lmo_dir)
    found = est.search(rgb, K, depth)
    print([(p.label, round(p.score, 3)) for p in found.poses], found.timings)
    assert "ycbv_cracker_box" not in [p.label for p in found.poses]
    assert max((p.score for p in found.proposals if p.label == "ycbv_cracker_box" and p.accepted), default=0) == 0
    assert len(found.poses) >= 6
    gt = {o.obj_id: o.TCO for o in objects}
    assert all(adds_over_diameter(lmo_dir, int(p.label[4:]), p.TCO, gt[int(p.label[4:])]) < 0.1 for p in found.poses)


@pytest.mark.timeout(120)
def test_ycbv_629_cracker_box_found_without_a_detection(tmp_path, shared_dir):
    rgb, depth, K, T_gt = ycbv_image629(shared_dir)
    shutil.copy(shared_dir / "data" / "ycbv_scene50" / "models_partial" / "obj_000002.ply", tmp_path)
    est = create_estimator(tmp_path, model="geometric", use_depth=True)
    found = est.search(rgb, K, depth)
    assert [p.label for p in found.poses] == ["obj_000002"]
    assert found.poses[0].score >= SCORE_THRESHOLD
    assert 1000 * np.linalg.norm(found.poses[0].TCO[:3, 3] - T_gt[:3, 3]) < 10


@pytest.mark.timeout(120)
def test_scenes_without_the_objects_give_no_confident_pose(lmo_dir):
    est = create_estimator(lmo_dir / "models", model="geometric", use_depth=True)
    # An empty table: a plane 80 cm away seen from 60° above, 1 mm of noise.
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    v, u = np.mgrid[:480, :640]
    normal = np.array([0.0, -np.sin(np.radians(60)), -np.cos(np.radians(60))])
    rays = np.stack(((u - 320) / 600, (v - 240) / 600, np.ones(u.shape)), -1)
    z = 0.8 / -(rays @ normal)
    depth = np.where((z > 0) & (z < 3), z, 0).astype(np.float32)
    depth += np.random.default_rng(0).normal(0, 0.001, depth.shape).astype(np.float32) * (depth > 0)
    empty = est.search(np.full((480, 640, 3), 140, np.uint8), K, depth)
    assert empty.poses == [] and max((p.score for p in empty.proposals), default=0) < SCORE_THRESHOLD
    # The bundled example: three other objects on a floor.
    ex = bundled_example()
    other = est.search(ex.frame_rgb(0), ex.K, ex.frame_depth(0))
    assert other.poses == []
