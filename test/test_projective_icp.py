"""Projective point-to-plane ICP: a rendered surface moved off its observed pose comes back, on a depth
image rendered by our renderer (exact geometry) and with sensor-like noise and holes."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from megapose_core.examples import bundled_example
from megapose_core.inference.projective_icp import align_to_depth, observed_at, surface_from_depth
from megapose_core.meshes import MeshDatabase
from megapose_core.rendering import Renderer


@pytest.fixture(scope="module")
def scene():
    ex = bundled_example()
    db = MeshDatabase.from_folder(ex.meshes_dir, labels=[ex.label])
    renderer = Renderer(db)
    K = torch.as_tensor(ex.K, dtype=torch.float32)
    observed = renderer.render_depth([ex.label], torch.as_tensor(ex.TCO[None], dtype=torch.float32), K[None],
                                     ex.resolution)[0, 0].numpy()
    return ex, renderer, K, observed


def _offset(T, deg, mm):
    out = T.copy()
    out[:3, :3] = Rotation.from_rotvec(np.radians(deg)).as_matrix() @ out[:3, :3]
    out[:3, 3] += np.asarray(mm) / 1000
    return out


@pytest.mark.parametrize("noise", [False, True])
def test_moved_surface_comes_back(scene, noise):
    ex, renderer, K, observed = scene
    depth = observed.astype(np.float64).copy()
    if noise:
        rng = np.random.default_rng(0)
        depth = np.where(depth > 0, depth + rng.normal(0, 0.002, depth.shape), 0)
        depth[rng.random(depth.shape) < 0.2] = 0
        depth[depth == 0] = np.where(rng.random(depth.shape) < 0.5, 2.5, 0)[depth == 0]   # wall behind
    start = _offset(ex.TCO, [3.0, -4.0, 2.0], [6.0, -5.0, 8.0])
    rendered = renderer.render_depth([ex.label], torch.as_tensor(start[None], dtype=torch.float32), K[None],
                                     ex.resolution)[0, 0].numpy()
    samples = surface_from_depth(rendered, ex.K)
    assert samples.has_normal.mean() > 0.8
    assert np.allclose(np.linalg.norm(samples.normals[samples.has_normal], axis=1), 1, atol=1e-6)
    result = align_to_depth(samples, depth, ex.K, gate_start=0.03, gate_end=0.005, n_iterations=15)
    T = result.T @ start
    t_err = 1000 * np.linalg.norm(T[:3, 3] - ex.TCO[:3, 3])
    r_err = np.degrees(Rotation.from_matrix(T[:3, :3] @ ex.TCO[:3, :3].T).magnitude())
    start_t = 1000 * np.linalg.norm(start[:3, 3] - ex.TCO[:3, 3])
    assert t_err < (0.5 if not noise else 1.5) < start_t
    assert r_err < (0.3 if not noise else 1.0)
    assert result.n_matches > 500 and np.isfinite(result.rms)


def test_observed_at_reads_the_pixel_under_each_point():
    depth = np.zeros((4, 5))
    depth[2, 3] = 1.25
    K = np.array([[100.0, 0, 2], [0, 100.0, 1.5], [0, 0, 1]])
    pts = np.array([[0.01, 0.005, 1.0],     # u = 3, v = 2
                    [0.0, 0.0, -1.0],       # behind the camera
                    [1.0, 0.0, 1.0]])       # outside the image
    o, u, v = observed_at(pts, depth, K)
    assert o.tolist() == [1.25, 0.0, 0.0] and (u[0], v[0]) == (3, 2)


def test_too_few_matches_leave_the_pose_unchanged(scene):
    ex, renderer, K, observed = scene
    rendered = renderer.render_depth([ex.label], torch.as_tensor(ex.TCO[None], dtype=torch.float32), K[None],
                                     ex.resolution)[0, 0].numpy()
    result = align_to_depth(surface_from_depth(rendered, ex.K), np.zeros_like(observed, dtype=np.float64), ex.K,
                            0.03, 0.005)
    assert np.array_equal(result.T, np.eye(4)) and result.n_matches == 0
