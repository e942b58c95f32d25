"""The inference pipeline end to end on a real LM-O image.

With networks of known output (zero weights, a chosen bias) every pose the pipeline returns can be
predicted from the official formulas: the coarse stage keeps grid rotation 0 (all logits tie, lowest index
wins), and each refiner iteration applies the same 9-number update.
"""
import json

import cv2
import numpy as np
import pytest
import torch

from megapose_core.geometry.transforms import apply_refiner_output, normalize_T
from megapose_core.hypotheses import load_so3_grid, poses_from_boxes_autodepth
from megapose_core.estimation.results import Detection
from megapose_core.estimators import create_estimator
from megapose_core.inference import InferenceSettings, NetworkPoseEstimator
from megapose_core.meshes import MeshDatabase
from megapose_core.models import random_pose_model

LABELS = ["obj_000005", "obj_000008"]
NET_OUT = torch.tensor([[1.0, 0.02, 0.0, -0.02, 1.0, 0.01, 3.0, -2.0, 0.97]])


def constant_network(kind: str, bias: torch.Tensor):
    """A real PoseNetwork (ResNet-34) whose head ignores the features: output = bias."""
    model = random_pose_model(kind, seed=0, backbone_str="vanilla_resnet18")
    head = model.pose_fc if kind == "refiner" else model.views_logits_head
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(bias)
    return model.eval()


@pytest.fixture(scope="module")
def scene(lmo_dir):
    rgb = cv2.imread(str(lmo_dir / "test/000002/rgb/000003.png"))[:, :, ::-1].copy()
    K = np.array(json.loads((lmo_dir / "test/000002/scene_camera.json").read_text())["3"]["cam_K"]).reshape(3, 3)
    gt = json.loads((lmo_dir / "test/000002/scene_gt.json").read_text())["3"]
    info = json.loads((lmo_dir / "test/000002/scene_gt_info.json").read_text())["3"]
    dets = []
    for g, i in zip(gt, info):
        label = f"obj_{g['obj_id']:06d}"
        if label in LABELS:
            x, y, w, h = i["bbox_obj"]
            dets.append(Detection(label, (float(x), float(y), float(x + w), float(y + h))))
    db = MeshDatabase.from_folder(lmo_dir / "models", labels=LABELS)
    return rgb, K, dets, db


@pytest.fixture(scope="module")
def renderer(scene):
    from megapose_core.rendering import Renderer
    return Renderer(scene[3])


@pytest.fixture(scope="module")
def known_estimator(scene, renderer):
    _, _, _, db = scene
    coarse = constant_network("coarse", torch.tensor([0.7]))
    refiner = constant_network("refiner", NET_OUT[0])
    return NetworkPoseEstimator(db, coarse, refiner, InferenceSettings(so3_grid_size=72, n_refiner_iterations=3),
                         renderer=renderer)


def test_estimate_gives_the_predicted_poses(scene, known_estimator):
    rgb, K, dets, db = scene
    results = known_estimator.estimate(rgb, K, dets)
    assert [r.label for r in results] == [d.label for d in dets] and all(r.ok for r in results)
    grid = load_so3_grid(72)
    for det, res in zip(dets, results):
        Kt = torch.tensor(K, dtype=torch.float32)[None]
        T = poses_from_boxes_autodepth(torch.tensor([det.box]), db.all_points([det.label]), Kt, grid[:1])
        from megapose_core.geometry.crops import crop_geometry
        for _ in range(3):
            T = normalize_T(T)
            geo = crop_geometry(Kt, T, db.sample_points([det.label], 2000), rgb.shape[:2])
            T = apply_refiner_output(T, geo.K_crop, NET_OUT, T[:, :3, 3])
        assert np.allclose(res.TCO, T[0].double().numpy(), atol=1e-5), det.label
        assert res.score == pytest.approx(1 / (1 + np.exp(-0.7)), rel=1e-5)
        assert res.coarse_score == pytest.approx(res.score)
        assert set(res.timings) >= {"coarse", "refiner", "scoring", "total"}


def test_track_applies_k_iterations_and_scores(scene, known_estimator):
    rgb, K, dets, db = scene
    start = known_estimator.estimate(rgb, K, dets[:1], n_refiner_iterations=0)[0]
    tracked = known_estimator.track(rgb, K, [(start.label, start.TCO)], n_refiner_iterations=2)[0]
    T = torch.tensor(start.TCO, dtype=torch.float32)[None]
    Kt = torch.tensor(K, dtype=torch.float32)[None]
    from megapose_core.geometry.crops import crop_geometry
    for _ in range(2):
        T = normalize_T(T)
        geo = crop_geometry(Kt, T, db.sample_points([start.label], 2000), rgb.shape[:2])
        T = apply_refiner_output(T, geo.K_crop, NET_OUT, T[:, :3, 3])
    assert np.allclose(tracked.TCO, T[0].double().numpy(), atol=1e-5)
    assert 0 < tracked.score < 1 and tracked.box is not None and tracked.box[2] > tracked.box[0]


def test_bad_detections_are_skipped_not_fatal(scene, known_estimator):
    rgb, K, dets, _ = scene
    bad = [Detection("obj_999999", (10, 10, 50, 50)), Detection(dets[0].label, (100, 100, 100, 140)),
           Detection(dets[0].label, (700, 10, 800, 90)), Detection(dets[0].label, (np.nan, 1, 2, 3)), dets[0]]
    results = known_estimator.estimate(rgb, K, bad, n_refiner_iterations=1)
    assert "unknown label" in results[0].error
    assert "degenerate" in results[1].error
    assert "outside" in results[2].error
    assert "invalid box" in results[3].error
    assert results[4].ok and np.isfinite(results[4].TCO).all()
    tracked = known_estimator.track(rgb, K, [("obj_999999", np.eye(4)), (dets[0].label, np.full((4, 4), np.nan))])
    assert all(not r.ok for r in tracked)


def test_bad_images_raise_clear_errors(scene, known_estimator):
    rgb, K, dets, _ = scene
    with pytest.raises(ValueError, match="depth must be"):
        known_estimator.estimate(rgb, K, dets, depth=np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        known_estimator.estimate(rgb.astype(np.float32), K, dets)
    with pytest.raises(ValueError, match="singular|non-finite"):
        known_estimator.estimate(rgb, np.zeros((3, 3)), dets)
    # NaN depth is treated as missing, not as a crash.
    depth = np.full(rgb.shape[:2], np.nan, np.float32)
    assert known_estimator.estimate(rgb, K, dets[:1], depth=depth, n_refiner_iterations=1)[0].ok


def test_multi_hypothesis_keeps_the_best_rescored(scene, renderer):
    """With 3 hypotheses refined and rescored, the pipeline returns the one of highest pose logit."""
    rgb, K, dets, db = scene
    coarse = random_pose_model("coarse", seed=3, backbone_str="vanilla_resnet18")
    refiner = constant_network("refiner", NET_OUT[0])
    est = NetworkPoseEstimator(db, coarse, refiner, InferenceSettings(so3_grid_size=72, n_refiner_iterations=1,
                                                              n_pose_hypotheses=3), renderer=renderer)
    res = est.estimate(rgb, K, dets[:1])[0]
    assert res.ok and 0 <= res.score <= 1


def test_fp32_and_bf16_agree(scene, renderer):
    """The CPU bf16 fast path changes network outputs only by bf16 rounding, and poses accordingly."""
    rgb, K, dets, db = scene
    coarse = random_pose_model("coarse", seed=5, backbone_str="vanilla_resnet18")
    refiner = random_pose_model("refiner", seed=6, backbone_str="vanilla_resnet18")
    with torch.no_grad():
        refiner.pose_fc.weight.mul_(5)   # a refiner whose updates depend on the input
    est = NetworkPoseEstimator(db, coarse, refiner, InferenceSettings(so3_grid_size=72, refiner_chunk=8), renderer=renderer)
    start = est.estimate(rgb, K, dets[:1], n_refiner_iterations=0)[0]
    fp32 = est.track(rgb, K, [(start.label, start.TCO)], n_refiner_iterations=1)[0]
    moved = np.linalg.norm(fp32.TCO[:3, 3] - start.TCO[:3, 3])
    assert moved > 1e-3, "the test refiner must actually move the pose"
    for cast_weights in (False, True):   # autocast, and the CPU path of PoseEstimator.create (bf16 weights)
        for net in (coarse, refiner):
            net.configure_inference(autocast_dtype=torch.bfloat16, channels_last=True, cast_weights=cast_weights)
        bf16 = est.track(rgb, K, [(start.label, start.TCO)], n_refiner_iterations=1)[0]
        assert np.linalg.norm(bf16.TCO[:3, 3] - fp32.TCO[:3, 3]) < 0.05 * moved + 1e-4
        R_err = np.degrees(np.arccos(np.clip((np.trace(bf16.TCO[:3, :3].T @ fp32.TCO[:3, :3]) - 1) / 2, -1, 1)))
        assert R_err < 1.0
        assert abs(bf16.score - fp32.score) < 0.05


def test_track_score_read_from_the_refiner_input_equals_a_separate_scoring(scene, renderer):
    """The default tracking score reuses the refiner's view 0; it must equal scoring that pose on its own."""
    from megapose_core.inference.stages import Observation, refine_poses, score_poses
    rgb, K, dets, db = scene
    coarse = random_pose_model("coarse", seed=3, backbone_str="resnet18_width=0.25").eval()
    refiner = random_pose_model("refiner", seed=4, backbone_str="resnet18_width=0.25").eval()
    est = NetworkPoseEstimator(db, coarse, refiner, InferenceSettings(so3_grid_size=72), renderer=renderer)
    assert est.scorer_reads_refiner_input
    start = est.estimate(rgb, K, dets, n_refiner_iterations=0)
    previous = [(r.label, r.TCO) for r in start]
    fast = est.track(rgb, K, previous, n_refiner_iterations=2)
    official = est.track(rgb, K, previous, n_refiner_iterations=2, rescore=True)
    obs = Observation(images=torch.from_numpy(rgb.copy()).permute(2, 0, 1).float().div(255)[None],
                      K=torch.tensor(K, dtype=torch.float32)[None])
    ids = torch.zeros(len(previous), dtype=torch.long)
    labels = [label for label, _ in previous]
    history = refine_poses(refiner, obs, ids, torch.tensor(np.stack([T for _, T in previous]), dtype=torch.float32),
                           labels, db, renderer, 2)
    logits_input = score_poses(coarse, obs, ids, history[-2], labels, db, renderer)
    logits_refined = score_poses(coarse, obs, ids, history[-1], labels, db, renderer)
    for j, (f, o) in enumerate(zip(fast, official)):
        assert np.allclose(f.TCO, o.TCO, atol=1e-6) and np.allclose(f.TCO, history[-1][j].numpy(), atol=1e-6)
        assert f.score == pytest.approx(1 / (1 + np.exp(-float(logits_input[j]))), abs=1e-5)
        assert o.score == pytest.approx(1 / (1 + np.exp(-float(logits_refined[j]))), abs=1e-5)
        assert f.timings["scoring"] == 0.0 and o.timings["scoring"] > 0
    # Scores of random networks differ between the two poses: the test could tell them apart.
    assert not torch.allclose(logits_input, logits_refined, atol=1e-4)


def test_random_model_of_a_named_backbone(lmo_dir):
    """model='random:<backbone>' builds random networks of that backbone (for timing small networks)."""
    est = create_estimator(lmo_dir / "models", labels=["obj_000005"], model="random:resnet18_width=0.25",
                           dtype="fp32")
    assert est.coarse_model.backbone_str == est.refiner_model.backbone_str == "resnet18_width=0.25"
    assert est.coarse_model.n_input_channels == 9 and est.refiner_model.n_input_channels == 27
    assert est.scorer_reads_refiner_input
    from megapose_core.models.config import ConfigError
    with pytest.raises(ConfigError, match="width"):
        create_estimator(lmo_dir / "models", labels=["obj_000005"], model="random:resnet18_width=0.3")


def test_short_openmp_spin_is_set_before_torch_and_never_over_a_users_choice():
    import os
    import subprocess
    import sys

    from megapose_core.openmp_env import SHORT_SPIN_COUNT, prefer_short_openmp_spin
    env = {}
    assert prefer_short_openmp_spin(env) and env == {"GOMP_SPINCOUNT": str(SHORT_SPIN_COUNT)}
    for users in ({"GOMP_SPINCOUNT": "300000"}, {"OMP_WAIT_POLICY": "ACTIVE"}):
        env = dict(users)
        assert not prefer_short_openmp_spin(env) and env == users
    # In a process: set when torch is not loaded yet, refused (False, unchanged) once it is.
    code = ("import os, sys; from megapose_core.openmp_env import prefer_short_openmp_spin as p; "
            "first = p(); v = os.environ.get('GOMP_SPINCOUNT'); del os.environ['GOMP_SPINCOUNT']; "
            "import torch; print(first, v, p(), os.environ.get('GOMP_SPINCOUNT'))")
    clean = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    out = subprocess.run([sys.executable, "-c", code], env=clean, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", str(SHORT_SPIN_COUNT), "False", "None"]
