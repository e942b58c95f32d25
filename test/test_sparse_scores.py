"""Scores from sparse viewpoint points on the bundled example (the coarse score of
``megapose_core.geometric.sparse_scores`` and the tracking step's verification of the same points):
high at the true poses, low for a lost object (free space), an occluded one (a wall in front) or a pose
off by a few centimetres; the box factor of the coarse score."""
import numpy as np
import pytest
import torch

from megapose_core.examples import bundled_example
from megapose_core.geometric.pose_samples import samples_from_view_points
from megapose_core.geometric.sparse_scores import coarse_scores, observe_view_points, visible_boxes
from megapose_core.geometric.sparse_viewpoints import SparseViewpointSet
from megapose_core.geometric.verification import VerificationSettings, frame_of, verify
from megapose_core.meshes import MeshDatabase


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    ex = bundled_example()
    db = MeshDatabase.from_folder(ex.meshes_dir)
    vs = SparseViewpointSet.for_meshes([db[l] for l in db.labels], cache_dir=tmp_path_factory.mktemp("vp"))
    objs = [o for o in ex.frames[0]["objects"] if o["visib_fract"] > 0.9]
    idx = vs.label_indices([o["label"] for o in objs])
    T = torch.tensor(np.stack([np.asarray(o["TCO"]) for o in objs]))
    H, W = ex.resolution
    # Detection boxes clipped to the image (as the estimator compares them): one object leaves the image.
    boxes = torch.tensor([o["bbox_obj"] for o in objs], dtype=torch.float32)
    boxes = torch.stack((boxes[:, 0].clamp(0, W), boxes[:, 1].clamp(0, H), boxes[:, 2].clamp(0, W),
                         boxes[:, 3].clamp(0, H)), 1)
    return ex, vs, idx, T, boxes


def _observe(scene, T, depth):
    ex, vs, idx, _, _ = scene
    return observe_view_points(vs.view_points(idx, T), torch.from_numpy(depth.astype(np.float32)),
                               torch.tensor(ex.K, dtype=torch.float32))


def _track_scores(scene, T, depth):
    """[B] the tracking step's score (verification, no box term) of poses T in the frame's colours and ``depth``."""
    ex, vs, idx, _, _ = scene
    K = torch.tensor(ex.K, dtype=torch.float32)
    samples = samples_from_view_points(vs.view_points(idx, T), K, vs.label_has_colors(idx))
    return verify(samples, frame_of(depth, ex.frame_rgb(0), ex.K), None, VerificationSettings(depth_tau=0.01)).score


def test_true_poses_score_high_and_their_boxes_match(scene):
    ex, _, _, T, boxes = scene
    obs = _observe(scene, T, ex.frame_depth(0))
    assert (_track_scores(scene, T, ex.frame_depth(0)) > 0.6).all()
    assert (coarse_scores(obs, 0.01, boxes) > 0.85).all()
    assert (visible_boxes(obs, 0.01) - boxes).abs().max() <= 3.0        # pixels


def test_lost_occluded_or_offset_objects_score_low(scene):
    ex, _, _, T, boxes = scene
    depth = ex.frame_depth(0)
    far = np.full_like(depth, 3.0)                                      # the objects gone: a wall behind
    assert (_track_scores(scene, T, far) < 0.05).all()
    wall = np.full_like(depth, float(T[:, 2, 3].min()) - 0.15)          # a wall in front of them
    assert (_track_scores(scene, T, wall) < 0.01).all()
    moved = T.clone()
    moved[:, 2, 3] -= 0.03                                              # 3 cm towards the camera
    assert (_track_scores(scene, moved, depth) < 0.2).all()


def test_coarse_score_falls_with_the_box(scene):
    ex, _, _, T, boxes = scene
    obs = _observe(scene, T, ex.frame_depth(0))
    shifted = boxes + torch.tensor([40.0, 0.0, 40.0, 0.0])
    right, wrong = coarse_scores(obs, 0.01, boxes), coarse_scores(obs, 0.01, shifted)
    assert (wrong < 0.7 * right).all()
