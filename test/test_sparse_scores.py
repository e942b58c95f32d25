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


def test_compiled_hypothesis_scores_equal_the_torch_reference(scene):
    """score_hypotheses (one compiled loop, what the estimator runs) against the functions of this module it
    stands for — nearest viewpoints, depth under the points, depth shift, agreement × box IoU — on hundreds of
    hypotheses around the true poses, a third of them far off."""
    from megapose_core.geometric.depth_agreement import depth_shift
    from megapose_core.geometric.sparse_scores import score_hypotheses
    from scipy.spatial.transform import Rotation
    ex, vs, idx, T, boxes = scene
    rng = np.random.default_rng(0)
    n = 200
    TCO = T.repeat(n, 1, 1).clone()
    spread = np.where(np.arange(len(TCO)) % 3 == 0, 1.0, 0.05)[:, None]          # a third far off, the rest near
    TCO[:, :3, :3] = torch.from_numpy(Rotation.from_rotvec(rng.normal(0, 1, (len(TCO), 3)) * spread).as_matrix()) @ TCO[:, :3, :3]
    TCO[:, :3, 3] += torch.from_numpy(rng.normal(0, 0.005, (len(TCO), 3)) * (1 + 4 * spread))
    label_idx, bx = idx.repeat(n), boxes.repeat(n, 1)
    tau = torch.full((len(TCO),), 0.012)
    depth = torch.from_numpy(ex.frame_depth(0).astype(np.float32))
    K = torch.tensor(ex.K, dtype=torch.float32)
    obs = observe_view_points(vs.view_points(label_idx, TCO.float()), depth, K)
    shift = depth_shift(obs.z, obs.observed, window=(2 * tau).clamp_min(0.02))
    reference = coarse_scores(obs.shifted(shift), tau, bx).double()
    scores, shifts = score_hypotheses(vs, label_idx, TCO, bx, tau, depth, K, with_shift=True)
    assert (reference > 0.5).sum() > 50 and (reference < 0.1).sum() > 50       # both kinds are there
    assert torch.allclose(scores, reference, atol=1e-4) and torch.allclose(shifts, shift.double(), atol=1e-5)
    plain, _ = score_hypotheses(vs, label_idx, TCO, bx, tau, depth, K, with_shift=False)
    assert torch.allclose(plain, coarse_scores(obs, tau, bx).double(), atol=1e-4)
