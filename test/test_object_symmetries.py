"""Symmetries of meshes and the equivalent pose nearest the previous one, on LM-O's real ground truth."""
import json
import math

import numpy as np
import pytest

from megapose_core.object_symmetries import (ObjectSymmetries, SymmetricPoseFilter, load_symmetries,
                                             nearest_equivalent_pose, rotation_angle, symmetries_from_model_info)



def _rot(axis, angle):
    from megapose_core.object_symmetries import _axis_rotation
    a = np.asarray(axis, float)
    return _axis_rotation(a / np.linalg.norm(a), angle)


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _lmo_gt(lmo_dir, obj_id, max_step_deg=5.0):
    """[N, 4, 4] ground-truth poses (metres) of `obj_id` over LM-O scene 2, in image order, made a dense
    trajectory (as a 30 Hz camera sees it) by interpolating between annotated images (slerp, linear
    translation) so that no step turns more than `max_step_deg`: the annotated images are up to 170° apart."""
    from scipy.spatial.transform import Rotation, Slerp
    gt = json.loads((lmo_dir / "test" / "000002" / "scene_gt.json").read_text())
    poses = []
    for im in sorted(gt, key=int):
        for o in gt[im]:
            if o["obj_id"] == obj_id:
                poses.append(_pose(np.asarray(o["cam_R_m2c"]).reshape(3, 3), np.asarray(o["cam_t_m2c"]) / 1000))
    dense = [poses[0]]
    for a, b in zip(poses[:-1], poses[1:]):
        U, _, Vt = np.linalg.svd(b[:3, :3])   # annotations hold 8 digits: exact rotations for scipy
        b = _pose(U @ Vt, b[:3, 3])
        n = max(1, math.ceil(math.degrees(rotation_angle(a[:3, :3], b[:3, :3])) / max_step_deg))
        slerp = Slerp([0, 1], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))
        for k in range(1, n + 1):
            f = k / n
            dense.append(_pose(slerp(f).as_matrix(), (1 - f) * a[:3, 3] + f * b[:3, 3]))
    return np.stack(dense)


def test_loads_bop_symmetries_beside_the_meshes(lmo_dir):
    syms = load_symmetries(lmo_dir / "models", [f"obj_{i:06d}" for i in (1, 5, 6, 8, 9, 10, 11, 12)])
    assert sorted(syms) == ["obj_000010", "obj_000011"]   # eggbox and glue: one 180° turn each
    S = syms["obj_000011"].discrete
    assert S.shape == (2, 4, 4) and np.allclose(S[0], np.eye(4))   # identity and the half turn (its own inverse)
    assert np.allclose(S[1] @ S[1], np.eye(4), atol=1e-12)   # 178.5° as measured, made exact
    measured = np.asarray(json.loads((lmo_dir / "models" / "models_info.json").read_text())["11"]["symmetries_discrete"][0])
    assert rotation_angle(measured.reshape(4, 4)[:3, :3], S[1][:3, :3]) < math.radians(1.6)
    assert np.allclose(S[1][:3, :3].T @ S[1][:3, :3], np.eye(3), atol=1e-12)
    assert S[1][:3, 3] == pytest.approx([-0.262139e-3, -0.197966e-3, 0.0], abs=2e-6)   # mm -> m


def test_symmetries_yaml_wins_and_names_continuous_axes(tmp_path):
    (tmp_path / "models_info.json").write_text(json.dumps({"3": {"symmetries_discrete": [
        [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}))
    (tmp_path / "symmetries.yaml").write_text("obj_000003: {symmetries_continuous: [{axis: [0, 0, 2], offset: [0, 0, 10]}]}\n"
                                              "plain: {}\n")
    syms = load_symmetries(tmp_path, ["obj_000003", "plain", "other"])
    assert list(syms) == ["obj_000003"]
    assert len(syms["obj_000003"].discrete) == 1
    assert syms["obj_000003"].axes.tolist() == [[0, 0, 1]] and syms["obj_000003"].offsets.tolist() == [[0, 0, 0.01]]
    (tmp_path / "symmetries.yaml").write_text("obj_000003: {symmetries_discrete: [[1, 2, 3]]}\n")
    with pytest.raises(ValueError, match="obj_000003"):
        load_symmetries(tmp_path, ["obj_000003"])


def test_nearest_pose_undoes_a_discrete_flip_and_keeps_a_plain_one():
    rng = np.random.default_rng(0)
    sym = symmetries_from_model_info({"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]})
    T = _pose(_rot(rng.normal(size=3), 1.1), [0.1, 0.0, 0.8])
    flipped = T @ sym.discrete[1]
    assert np.allclose(nearest_equivalent_pose(flipped, T, sym), T, atol=1e-12)
    assert np.allclose(nearest_equivalent_pose(T, T, sym), T)
    assert np.allclose(nearest_equivalent_pose(flipped, T, ObjectSymmetries()), flipped)   # no symmetry: as is


def test_continuous_axis_in_closed_form_with_offset():
    rng = np.random.default_rng(1)
    sym = symmetries_from_model_info({"symmetries_continuous": [{"axis": [0, 1, 0], "offset": [5, 0, 3]}]})
    ref = _pose(_rot(rng.normal(size=3), 0.7), [0.0, 0.1, 0.6])
    small = _pose(_rot(rng.normal(size=3), 0.02), [0, 0, 0])
    truth = ref @ small   # the object moved a little
    from megapose_core.object_symmetries import _about_axis
    raw = truth @ _about_axis(sym.axes[0], sym.offsets[0], 2.3)   # the estimate turned about its axis
    got = nearest_equivalent_pose(raw, ref, sym)
    # Equivalent to raw (the same object points)...
    pts = rng.normal(size=(50, 3)) * 0.05
    on_axis = sym.offsets[0] + np.outer(rng.normal(size=50), sym.axes[0])
    for P in (on_axis,):
        assert np.allclose(P @ got[:3, :3].T + got[:3, 3], P @ raw[:3, :3].T + raw[:3, 3], atol=1e-9)
    # ...and no farther from the reference than the true motion; a brute-force search agrees.
    assert rotation_angle(got[:3, :3], ref[:3, :3]) <= rotation_angle(truth[:3, :3], ref[:3, :3]) + 1e-9
    brute = min(rotation_angle((raw @ _about_axis(sym.axes[0], sym.offsets[0], a))[:3, :3], ref[:3, :3])
                for a in np.linspace(-math.pi, math.pi, 20001))
    assert rotation_angle(got[:3, :3], ref[:3, :3]) <= brute + 1e-6
    del pts


@pytest.mark.parametrize("obj_id", [10, 11])
def test_flipping_estimates_of_a_symmetric_object_give_a_pose_without_jumps(lmo_dir, obj_id):
    """LM-O scene 2 ground truth of the eggbox / glue (200 annotated images of a moving camera, densified)
    as the estimates of a tracker, each turned by the object's 180° symmetry at random (what a render-and-compare estimate
    may return), plus 0.5° of noise: the published poses follow the truth, none jumps."""
    label = f"obj_{obj_id:06d}"
    sym = load_symmetries(lmo_dir / "models", [label])[label]
    truth = _lmo_gt(lmo_dir, obj_id)
    rng = np.random.default_rng(obj_id)
    flips = rng.random(len(truth)) < 0.5
    flips[0] = False
    raw = np.stack([T @ (sym.discrete[1] if f else np.eye(4)) @ _pose(_rot(rng.normal(size=3), math.radians(0.5)), 0)
                    for T, f in zip(truth, flips)])
    assert flips.sum() > 60
    raw_steps = [rotation_angle(a[:3, :3], b[:3, :3]) for a, b in zip(raw[:-1], raw[1:])]
    assert max(raw_steps) > math.radians(170)   # the raw stream jumps

    filt = SymmetricPoseFilter({label: sym})
    published = np.stack([filt.publishable([(7, label, T)])[0] for T in raw])
    true_steps = [rotation_angle(a[:3, :3], b[:3, :3]) for a, b in zip(truth[:-1], truth[1:])]
    steps = [rotation_angle(a[:3, :3], b[:3, :3]) for a, b in zip(published[:-1], published[1:])]
    assert max(steps) <= max(true_steps) + math.radians(2)
    errors = [math.degrees(rotation_angle(p[:3, :3], t[:3, :3])) for p, t in zip(published, truth)]
    assert max(errors) < 2.0   # the first (unflipped) estimate fixed the branch: the truth throughout
    assert np.abs(published[:, :3, 3] - truth[:, :3, 3]).max() < 0.001   # the offset of the symmetry, < 1 mm


def test_filter_forgets_lost_tracks_and_passes_plain_labels():
    sym = symmetries_from_model_info({"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]})
    filt = SymmetricPoseFilter({"box": sym})
    T = _pose(np.eye(3), [0, 0, 1])
    F = T @ sym.discrete[1]
    assert np.allclose(filt.publishable([(1, "box", T), (2, "mug", T)])[0], T)
    out = filt.publishable([(1, "box", F), (2, "mug", F)])
    assert np.allclose(out[0], T) and np.allclose(out[1], F)
    assert np.allclose(filt.publishable([(3, "box", F)])[0], F)   # a new track starts from its estimate
    assert np.allclose(filt.publishable([(1, "box", F)])[0], F)   # track 1 was forgotten


def test_score_and_icp_see_equivalent_poses_alike(tmp_path):
    """The render-and-compare score and the ICP read only renders of the mesh, identical in equivalent
    poses: for a box (a half turn about z maps it onto itself) the network scores T and T @ S alike, and
    the rendered depth that the ICP registers is the same; a pose that is not equivalent scores otherwise."""
    import torch
    import trimesh

    from megapose_core.estimators import create_estimator
    from megapose_core.inference.stages import Observation, score_poses
    box = trimesh.creation.box(extents=(80.0, 60.0, 40.0))
    box.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(box.vertices), 1))
    box.export(tmp_path / "box.ply")
    (tmp_path / "symmetries.yaml").write_text(
        "box: {symmetries_discrete: [[-1, 0, 0, 0,  0, -1, 0, 0,  0, 0, 1, 0,  0, 0, 0, 1]]}\n")
    half_turn = load_symmetries(tmp_path, ["box"])["box"].discrete[1]
    est = create_estimator(tmp_path, model="random:resnet18_width=0.25", so3_grid_size=72)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    T = _pose(_rot([0.3, 1.0, 0.2], 0.8), [0.02, -0.01, 0.5])
    other = T @ _pose(_rot([1, 0, 0], math.pi / 2), [0, 0, 0])   # not a symmetry of the box
    poses = torch.as_tensor(np.stack([T, T @ half_turn, other]), dtype=torch.float32)
    rng = np.random.default_rng(3)
    image = torch.as_tensor(rng.random((1, 3, 480, 640)), dtype=torch.float32)
    obs = Observation(images=image, K=torch.as_tensor(K[None], dtype=torch.float32))
    logits = score_poses(est.coarse_model, obs, torch.zeros(3, dtype=torch.long), poses, ["box"] * 3, est.mesh_db,
                         est.renderer).numpy()
    assert abs(logits[0] - logits[1]) < 1e-3 * max(1.0, abs(logits[0] - logits[2]))
    assert abs(logits[0] - logits[2]) > 1e-3
    depth = est.renderer.render(["box"] * 3, poses, torch.as_tensor(np.stack([K] * 3), dtype=torch.float32),
                                resolution=(480, 640), outputs=("depth",)).depth.numpy()
    area = (depth[0] > 0).sum()
    assert area > 1000
    assert (np.abs(depth[0] - depth[1]) > 1e-4).sum() < 0.01 * area   # the same depth image, up to edge pixels
    assert (np.abs(depth[0] - depth[2]) > 1e-4).sum() > 0.2 * area
