"""Batched point-to-plane ICP of sparse viewpoint points (``megapose_core.geometric.sparse_icp``):
recovery of known offsets on the bundled example's depth, batching that changes nothing, and the no-match
case."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from megapose_core.examples import bundled_example
from megapose_core.geometric.sparse_icp import align_points_to_depth
from megapose_core.geometric.sparse_viewpoints import SparseViewpointSet, ViewpointSettings
from megapose_core.meshes import MeshDatabase


def rotation_error_deg(R_a, R_b) -> float:
    return float(np.degrees(Rotation.from_matrix(np.asarray(R_a).T @ np.asarray(R_b)).magnitude()))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    ex = bundled_example()
    db = MeshDatabase.from_folder(ex.meshes_dir)
    vs = SparseViewpointSet.for_meshes([db[l] for l in db.labels], ViewpointSettings(),
                                       cache_dir=tmp_path_factory.mktemp("viewpoint_cache"))
    objs = ex.frames[0]["objects"]
    labels = [o["label"] for o in objs]
    T_gt = np.stack([np.asarray(o["TCO"]) for o in objs])
    return ex, vs, labels, T_gt


def _perturbed(T_gt: np.ndarray, seed: int) -> np.ndarray:
    """Poses [B, 4, 4] moved by up to ±3° about each axis and ±5 mm along each (a fast inter-frame motion)."""
    rng = np.random.default_rng(seed)
    out = T_gt.copy()
    for b in range(len(out)):
        out[b, :3, :3] = Rotation.from_rotvec(np.radians(rng.uniform(-3, 3, 3))).as_matrix() @ out[b, :3, :3]
        out[b, :3, 3] += rng.uniform(-0.005, 0.005, 3)
    return out


def _run(vs, labels, T_start, depth, K, rounds=2):
    idx = vs.label_indices(labels)
    T = torch.from_numpy(T_start)
    for _ in range(rounds):
        vp = vs.view_points(idx, T)
        res = align_points_to_depth(vp.points, vp.normals, vp.valid, depth, K, gate_start=0.03, gate_end=0.005,
                                    n_iterations=15)
        T = res.T @ T
    return T.numpy(), res


def test_recovers_offsets_of_all_objects_in_one_batch(scene):
    ex, vs, labels, T_gt = scene
    depth = torch.from_numpy(ex.frame_depth(0).astype(np.float32))
    K = torch.tensor(ex.K, dtype=torch.float32)
    for seed in (1, 2, 3):
        start = _perturbed(T_gt, seed)
        T, res = _run(vs, labels, start, depth, K)
        for b in range(len(labels)):
            start_err = 1000 * np.linalg.norm(start[b, :3, 3] - T_gt[b, :3, 3])
            err = 1000 * np.linalg.norm(T[b, :3, 3] - T_gt[b, :3, 3])
            assert start_err > 2 and err < 1.5, (seed, labels[b], start_err, err)
            assert rotation_error_deg(T[b, :3, :3], T_gt[b, :3, :3]) < 1.0
        assert (res.n_matches >= 100).all()


def test_batching_changes_nothing(scene):
    ex, vs, labels, T_gt = scene
    depth = torch.from_numpy(ex.frame_depth(0).astype(np.float32))
    K = torch.tensor(ex.K, dtype=torch.float32)
    start = _perturbed(T_gt, 2)
    together, _ = _run(vs, labels, start, depth, K)
    for b in range(len(labels)):
        alone, _ = _run(vs, labels[b:b + 1], start[b:b + 1], depth, K)
        assert np.allclose(alone[0], together[b], atol=1e-9)


def test_no_depth_no_motion(scene):
    ex, vs, labels, T_gt = scene
    K = torch.tensor(ex.K, dtype=torch.float32)
    vp = vs.view_points(vs.label_indices(labels), torch.from_numpy(T_gt))
    res = align_points_to_depth(vp.points, vp.normals, vp.valid, torch.zeros(ex.resolution), K, 0.02, 0.005)
    assert np.allclose(res.T.numpy(), np.eye(4)) and (res.n_matches == 0).all() and res.iterations == 1
