"""The training-free RGB-D model (``model="geometric"``) on real depth: LM-O image 3 (Kinect, 8 objects,
heavy occlusion) against the BOP MSSD and a random-rotation baseline measured here, the YCB-V cracker
box of image 629, the bundled example (estimate + tracking), and its input errors."""
import json
import shutil

import numpy as np
import pytest

import bop_scenes
from megapose_core.evaluation.pose_errors import mssd
from megapose_core.evaluation.symmetries import symmetry_transformations
from megapose_core.examples import bundled_example
from megapose_core.estimation.results import Detection
from megapose_core.estimators import create_estimator
from megapose_core.estimation.errors import DepthRequired
from megapose_core.geometric import GeometricPoseEstimator

MSSD_FRACTION = 0.2   # of the diameter: in the stricter half of BOP's MSSD thresholds (0.05 ... 0.5)


def rotation_error_deg(R_a, R_b) -> float:
    cos = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


@pytest.fixture(scope="module")
def lmo_image3(lmo_dir):
    """(rgb, depth metres, K, [(label, visible box, TCO_gt [4, 4] metres, visib_fract)]) of LM-O image 3."""
    rgb, depth, K, objects = bop_scenes.lmo_image3(lmo_dir)
    boxed = [o for o in objects if o.box_visib[2] > o.box_visib[0] and o.box_visib[3] > o.box_visib[1]]
    return rgb, depth, K, [(o.label, o.box_visib, o.TCO, o.visib_fract) for o in boxed]


@pytest.fixture(scope="module")
def lmo_estimator(lmo_dir):
    return create_estimator(lmo_dir / "models", model="geometric", use_depth=True)


@pytest.fixture(scope="module")
def bundled():
    ex = bundled_example()
    est = GeometricPoseEstimator.create(ex.meshes_dir, so3_grid_size=72)
    return ex, est


def _mssd_within(lmo_dir, objects, poses) -> list[bool]:
    """Per object: MSSD (symmetry-aware, models_eval points) below MSSD_FRACTION of the diameter."""
    from megapose_core.evaluation.bop_io import read_ply_vertices
    infos = json.loads((lmo_dir / "models_eval" / "models_info.json").read_text())
    ok = []
    for (label, _, T_gt, _), T in zip(objects, poses):
        obj_id = str(int(label.split("_")[1]))
        pts = read_ply_vertices(lmo_dir / "models_eval" / f"{label}.ply")
        sym_R, sym_t = symmetry_transformations(infos[obj_id])
        e = mssd(T[:3, :3], T[:3, 3] * 1000, T_gt[:3, :3], T_gt[:3, 3] * 1000, pts, sym_R, sym_t)[0]
        ok.append(bool(e < MSSD_FRACTION * infos[obj_id]["diameter"]))
    return ok


def test_lmo_image3_real_depth_beats_random_rotations(lmo_dir, lmo_image3, lmo_estimator):
    rgb, depth, K, objects = lmo_image3
    assert len(objects) == 8
    results = lmo_estimator.estimate(rgb, K, [Detection(l, b) for l, b, _, _ in objects], depth=depth)
    assert all(r.ok for r in results), [r.error for r in results]
    poses = [r.TCO for r in results]
    within = _mssd_within(lmo_dir, objects, poses)
    # Baseline: the same translations with uniformly random rotations (what a pose without rotation
    # information gets), 20 draws.
    rng = np.random.default_rng(0)
    baseline = []
    for _ in range(20):
        q = rng.normal(size=(len(poses), 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        from scipy.spatial.transform import Rotation
        random_poses = [np.block([[Rotation.from_quat(qi).as_matrix(), T[:3, 3:]], [np.zeros((1, 3)), 1]])
                        for qi, T in zip(q, poses)]
        baseline.append(sum(_mssd_within(lmo_dir, objects, random_poses)))
    print(f"within MSSD < {MSSD_FRACTION} d: {sum(within)} of 8 ({within}); random rotations: {baseline}")
    assert max(baseline) <= 2
    assert sum(within) >= 6 and sum(within) >= max(baseline) + 4
    # The well-visible objects (>= 90 % visible) are all found.
    assert all(w for w, (_, _, _, vis) in zip(within, objects) if vis >= 0.9)
    for r in results:
        assert 0.0 <= r.score <= 1.0 and 0.0 <= r.coarse_score <= 1.0
        assert np.allclose(r.TCO[:3, :3] @ r.TCO[:3, :3].T, np.eye(3), atol=1e-6)


def test_ycbv_629_cracker_box(shared_dir, tmp_path):
    root = shared_dir / "data" / "ycbv_scene50"
    rgb, depth, K, T_gt = bop_scenes.ycbv_image629(shared_dir)
    x, y, w, h = json.loads((root / "gt_as_in_happypose_ros_test_code.json").read_text()
                            )["poses_im629"]["ycbv-obj_000002"]["bbox_visib_xywh"]
    shutil.copy(root / "models_partial" / "obj_000002.ply", tmp_path)
    est = GeometricPoseEstimator.create(tmp_path)
    r = est.estimate(rgb, K, [Detection("obj_000002", (x, y, x + w, y + h))], depth=depth)[0]
    assert r.ok, r.error
    t_err_mm = 1000 * np.linalg.norm(r.TCO[:3, 3] - T_gt[:3, 3])
    # The box is centred and axis-aligned in its frame: depth alone cannot tell its 180° turns apart.
    turns = [np.diag(d) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]
    r_err = min(rotation_error_deg(r.TCO[:3, :3] @ S, T_gt[:3, :3]) for S in turns)
    print(f"cracker box: {t_err_mm:.1f} mm, {rotation_error_deg(r.TCO[:3, :3], T_gt[:3, :3]):.1f} deg "
          f"({r_err:.1f} deg up to the box's shape symmetries), score {r.score:.3f}")
    assert t_err_mm < 10 and r_err < 5 and r.score > 0.5


def test_bundled_example_estimate_and_track(bundled):
    ex, est = bundled
    objs = ex.frames[0]["objects"]
    results = est.estimate(ex.frame_rgb(0), ex.K, [Detection(o["label"], tuple(o["bbox_obj"])) for o in objs],
                           depth=ex.frame_depth(0))
    for o, r in zip(objs, results):
        assert r.ok, r.error
        assert 1000 * np.linalg.norm(r.TCO[:3, 3] - np.asarray(o["TCO"])[:3, 3]) < 3
        assert rotation_error_deg(r.TCO[:3, :3], np.asarray(o["TCO"])[:3, :3]) < 2
        assert r.score > 0.7     # perfect synthetic depth: 0.72-0.81 (the combination tops out at ~0.81)
    previous = [(o["label"], r.TCO) for o, r in zip(objs, results)]
    for i in range(1, 6):
        tracked = est.track(ex.frame_rgb(i), ex.K, previous, depth=ex.frame_depth(i))
        gt = {o["label"]: np.asarray(o["TCO"]) for o in ex.frames[i]["objects"]}
        for r in tracked:
            assert r.ok and r.score > 0.7, (i, r.label, r.score)
            assert 1000 * np.linalg.norm(r.TCO[:3, 3] - gt[r.label][:3, 3]) < 3
            assert rotation_error_deg(r.TCO[:3, :3], gt[r.label][:3, :3]) < 2
            assert r.box is not None and r.box[2] > r.box[0]
        previous = [(r.label, r.TCO) for r in tracked]
    # The object gone (its depth replaced by a wall 3 m away): the tracking score says so.
    gone = est.track(ex.frame_rgb(5), ex.K, previous[:1], depth=np.full(ex.resolution, 3.0, np.float32))[0]
    assert gone.ok and gone.score < 0.3


def test_tracking_converges_from_an_offset(bundled):
    ex, est = bundled
    o = ex.frames[0]["objects"][0]
    T_gt = np.asarray(o["TCO"])
    from scipy.spatial.transform import Rotation
    start = T_gt.copy()
    start[:3, :3] = Rotation.from_rotvec(np.radians([4.0, -3.0, 2.0])).as_matrix() @ start[:3, :3]
    start[:3, 3] += [0.006, -0.004, 0.008]
    T = start
    for _ in range(2):
        T = est.track(ex.frame_rgb(0), ex.K, [(o["label"], T)], depth=ex.frame_depth(0))[0].TCO
    assert 1000 * np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) < 1.5
    assert rotation_error_deg(T[:3, :3], T_gt[:3, :3]) < 1.0


def test_depth_with_holes_nan_and_far_background(bundled):
    ex, est = bundled
    o = max(ex.frames[0]["objects"], key=lambda o: o["visib_fract"])
    depth = ex.frame_depth(0).copy()
    rng = np.random.default_rng(1)
    depth[rng.random(depth.shape) < 0.3] = 0.0          # 30 % holes
    depth[rng.random(depth.shape) < 0.05] = np.nan      # NaN
    depth[rng.random(depth.shape) < 0.02] = -1.0        # invalid negatives
    depth[depth > 1.5] = 50.0                           # far background
    r = est.estimate(ex.frame_rgb(0), ex.K, [Detection(o["label"], tuple(o["bbox_obj"]))], depth=depth)[0]
    assert r.ok, r.error
    assert 1000 * np.linalg.norm(r.TCO[:3, 3] - np.asarray(o["TCO"])[:3, 3]) < 5
    assert rotation_error_deg(r.TCO[:3, :3], np.asarray(o["TCO"])[:3, :3]) < 3


def test_a_box_without_valid_depth_fails_alone(bundled):
    ex, est = bundled
    objs = ex.frames[0]["objects"][:2]
    depth = ex.frame_depth(0).copy()
    x1, y1, x2, y2 = (int(round(v)) for v in objs[0]["bbox_obj"])
    depth[max(0, y1 - 2):y2 + 2, max(0, x1 - 2):x2 + 2] = 0.0
    results = est.estimate(ex.frame_rgb(0), ex.K, [Detection(o["label"], tuple(o["bbox_obj"])) for o in objs],
                           depth=depth)
    assert results[0].error is not None and "no valid depth" in results[0].error and results[0].TCO is None
    assert results[1].ok and 1000 * np.linalg.norm(results[1].TCO[:3, 3] - np.asarray(objs[1]["TCO"])[:3, 3]) < 3


def test_input_errors(bundled, tmp_path):
    ex, est = bundled
    det = [Detection(ex.label, ex.box)]
    with pytest.raises(DepthRequired, match="needs a depth image"):
        est.estimate(ex.rgb, ex.K, det)
    with pytest.raises(DepthRequired):
        est.track(ex.rgb, ex.K, [(ex.label, ex.TCO)])
    with pytest.raises(ValueError, match="depth must be"):
        est.estimate(ex.rgb, ex.K, det, depth=np.ones((240, 320), np.float32))
    with pytest.raises(DepthRequired, match="use_depth"):
        create_estimator(ex.meshes_dir, model="geometric")
    assert est.requires_depth
    unknown = est.estimate(ex.rgb, ex.K, [Detection("nope", ex.box)], depth=ex.frame_depth(0))[0]
    assert unknown.error is not None and "unknown label" in unknown.error


def test_default_model_with_depth_and_no_embedded_model_is_geometric(monkeypatch, tmp_path):
    from megapose_core.models import embedded
    monkeypatch.setattr(embedded, "embedded_run_dirs", lambda: (tmp_path / "c", tmp_path / "r"))
    ex = bundled_example()
    est = create_estimator(ex.meshes_dir, model="default", use_depth=True, so3_grid_size=72)
    assert isinstance(est, GeometricPoseEstimator) and est.model_name == "geometric"
    assert "no trained default model is installed" in est.model_note
    with pytest.raises(embedded.EmbeddedModelMissing, match="geometric"):
        create_estimator(ex.meshes_dir, model="default", use_depth=False)


def test_estimate_and_track_are_batched_and_never_render(bundled, monkeypatch):
    """No renderer on the estimate and tracking paths; the coarse stage scores every grid rotation of
    every detection in one pass, and each ICP round moves all objects (or hypotheses) in one batch."""
    from megapose_core.geometric import estimator as geometric
    ex, est = bundled
    assert est._renderer is None
    observed, aligned, verified = [], [], []
    original_observe, original_align = geometric.score_hypotheses, geometric.align_points_to_depth
    original_verify = geometric.verify

    def verify(samples, *args, **kwargs):
        verified.append(samples.points.shape[0])
        return original_verify(samples, *args, **kwargs)

    def observe(viewpoints, label_idx, TCO, *args, **kwargs):
        observed.append(TCO.shape[0])
        return original_observe(viewpoints, label_idx, TCO, *args, **kwargs)

    def align(points, *args, **kwargs):
        aligned.append(points.shape[0])
        return original_align(points, *args, **kwargs)

    monkeypatch.setattr(geometric, "score_hypotheses", observe)
    monkeypatch.setattr(geometric, "align_points_to_depth", align)
    monkeypatch.setattr(geometric, "verify", verify)
    objs = ex.frames[0]["objects"]
    s = est.settings
    results = est.estimate(ex.frame_rgb(0), ex.K, [Detection(o["label"], tuple(o["bbox_obj"])) for o in objs],
                           depth=ex.frame_depth(0))
    assert all(r.ok for r in results)
    D = len(objs)
    assert observed[0] == D * 72                        # the coarse pass: all hypotheses of all detections
    assert aligned == [D * s.n_pose_hypotheses] + [D * s.n_finalists] * (s.n_refiner_iterations - 1)
    assert verified == [D * s.n_finalists]              # the finalists of all detections, verified together
    observed.clear(), aligned.clear(), verified.clear()
    est.track(ex.frame_rgb(1), ex.K, [(r.label, r.TCO) for r in results], depth=ex.frame_depth(1), n_refiner_iterations=2)
    assert aligned == [D, D] and verified == [D]
    assert est._renderer is None
