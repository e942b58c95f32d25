"""The verification score of the ``geometric`` model (``geometric/verification.py``, ``pose_samples.py``):
its terms and their combination on synthetic scenes with known answers, and on LM-O image 3 (real Kinect
depth): 24 detections that cannot give a right pose (8 regions picked by looking at the image, each under
two LM-O labels, and every GT box under another object's label: ``test/data``) and every GT box under each
of the 7 other labels (56) must all score below the node's ``score_threshold`` 0.3, the right poses of the
GT boxes above it; a track that slides off its object, or whose object is removed, drops below 0.3; a box
beside neighbours at its depth keeps its score."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import bop_scenes
from megapose_core.estimation.results import Detection
from megapose_core.estimators import create_estimator
from megapose_core.geometric.pose_samples import samples_from_view_points
from megapose_core.geometric.verification import (Frame, PoseSamples, VerificationSettings, combined_score, frame_of,
                                                  verify)
from render_samples import outline_of_render, samples_from_renders

SCORE_THRESHOLD = 0.3       # the node's default score_threshold
WRONG_DETECTIONS = Path(__file__).parent / "data" / "lmo_image3_wrong_detections.json"
MOSTLY_HIDDEN = "obj_000001"   # the ape of LM-O image 3: 20 % visible (scene_gt_info visib_fract 0.20)

# -- synthetic: a 10 cm square face 5 cm in front of a wall -----------------------------------------------
H, W = 240, 320
K_SYN = np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]])
WALL_Z, FACE_Z, HALF = 1.0, 0.95, 0.05
RED, GREEN, GREY = (0.8, 0.15, 0.15), (0.15, 0.8, 0.15), (0.5, 0.5, 0.5)


def _scene(occluder: bool = False) -> Frame:
    """Wall at 1 m, the red face at 0.95 m centred on the optical axis; optionally a grey bar at 0.8 m
    over the face's left edge."""
    depth = np.full((H, W), WALL_Z, np.float32)
    rgb = np.full((H, W, 3), 128, np.uint8)
    half_px = int(round(500 * HALF / FACE_Z))
    depth[120 - half_px:120 + half_px, 160 - half_px:160 + half_px] = FACE_Z
    rgb[120 - half_px:120 + half_px, 160 - half_px:160 + half_px] = (np.array(RED) * 255).astype(np.uint8)
    if occluder:
        depth[:, 160 - half_px - 8:160 - half_px + 8] = 0.8
    return frame_of(depth, rgb, K_SYN)


def _square_samples(centre_xy, z, color, has_color=True) -> PoseSamples:
    """Samples of a square face of half size HALF at depth z around camera-frame (x, y): surface grid,
    outline on its four edges (1 mm inside) with outward directions."""
    cx, cy = centre_xy
    g = np.linspace(-HALF + 0.002, HALF - 0.002, 30)
    X, Y = np.meshgrid(g, g)
    points = np.stack((X.ravel() + cx, Y.ravel() + cy, np.full(X.size, z)), -1)
    e = np.linspace(-HALF + 0.005, HALF - 0.005, 25)
    edge = HALF - 0.001
    contour, dirs = [], []
    for (x, y, d) in [(e, np.full_like(e, -edge), (0, -1)), (e, np.full_like(e, edge), (0, 1)),
                      (np.full_like(e, -edge), e, (-1, 0)), (np.full_like(e, edge), e, (1, 0))]:
        contour.append(np.stack((x + cx, y + cy, np.full_like(x, z)), -1))
        dirs.append(np.tile(np.asarray(d, float), (len(e), 1)))
    contour, dirs = np.concatenate(contour), np.concatenate(dirs)
    t = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float64))[None]  # noqa: E731
    return PoseSamples(points=t(points), valid=torch.ones(1, len(points), dtype=torch.bool),
                       colors=t(np.tile(color, (len(points), 1))), has_color=torch.tensor([has_color]),
                       contour_points=t(contour), contour_dirs=t(dirs),
                       contour_valid=torch.ones(1, len(contour), dtype=torch.bool))


def test_right_pose_is_confirmed_by_outline_and_colour():
    v = verify(_square_samples((0, 0), FACE_Z, RED), _scene())
    assert v.depth[0] > 0.95 and v.outline[0] > 0.95 and v.color[0] > 0.95 and v.hidden[0] == 0
    assert v.score[0] > 0.8 and v.n_contour[0] == 100


def test_piece_of_the_wall_is_refuted_by_its_outline():
    """The same face placed on the wall (grey like the wall, so colour agrees too): depth agrees, but the
    wall continues past the outline."""
    v = verify(_square_samples((0.2, 0.0), WALL_Z, GREY), _scene())
    assert v.depth[0] > 0.95 and v.outline[0] < 0.05 and v.color[0] > 0.95
    assert v.score[0] < 0.2


def test_wrong_colour_is_refuted_and_uncoloured_meshes_skip_the_term():
    v = verify(_square_samples((0, 0), FACE_Z, GREEN), _scene())
    assert v.depth[0] > 0.95 and v.outline[0] > 0.95 and v.color[0] < 0.05 and v.score[0] < 0.25
    v = verify(_square_samples((0, 0), FACE_Z, GREEN, has_color=False), _scene())
    assert torch.isnan(v.color[0]) and v.score[0] > 0.8


def test_occluded_outline_counts_neither_way():
    v = verify(_square_samples((0, 0), FACE_Z, RED), _scene(occluder=True))
    assert v.n_contour[0] < 100 and v.outline[0] > 0.95 and v.score[0] > 0.5


def test_outline_cut_by_the_image_border_is_not_counted():
    """A face at the left border: its left edge is outside the image, the three others are measured."""
    x = -160 / 500 * FACE_Z            # the face's centre on the image's left column
    depth = np.full((H, W), WALL_Z, np.float32)
    depth[94:147, :27] = FACE_Z
    v = verify(_square_samples((x, 0), FACE_Z, RED, has_color=False), frame_of(depth, np.zeros((H, W, 3), np.uint8), K_SYN))
    assert 40 <= v.n_contour[0] <= 75 and v.outline[0] > 0.9


def test_a_face_sunk_behind_a_surface_is_hidden_and_one_occluded_from_outside_is_not():
    """The face 3 cm behind the wall of a frame where the wall covers its middle (an object inside an observed
    surface: hidden among its own visible points), against the face with a bar over its left edge (hidden
    part outside the visible part's box)."""
    depth = np.full((H, W), WALL_Z, np.float32)
    half_px = int(round(500 * HALF / FACE_Z))
    depth[120 - half_px:120 + half_px, 160 - half_px:160 + half_px] = FACE_Z
    depth[120 - half_px // 2:120 + half_px // 2, 160 - half_px // 2:160 + half_px // 2] = FACE_Z - 0.03
    sunk = verify(_square_samples((0, 0), FACE_Z, RED), frame_of(depth, np.full((H, W, 3), 128, np.uint8), K_SYN))
    side = verify(_square_samples((0, 0), FACE_Z, RED), _scene(occluder=True))
    assert 0.2 < sunk.hidden[0] < 0.3 and side.hidden[0] == 0       # a quarter of the face's area is behind
    assert sunk.score[0] < side.score[0]


def test_combination_lets_strong_terms_outweigh_a_weak_one_but_not_a_refuting_one():
    """The issue's frame: a right box ~75 % visible beside neighbours at its depth, depth 0.92, coverage 0.93,
    outline 0.19 (no colours): confirmed. A piece of a larger surface (outline 0) or the right shape in colours
    that match nowhere (colour 0), every other term perfect: not confirmed."""
    s = VerificationSettings()
    score = lambda *t: float(combined_score(*(np.array([v], dtype=np.float64) for v in t), s)[0])  # noqa: E731
    assert score(0.92, 0.93, 0.19, np.nan, 0.0) >= SCORE_THRESHOLD
    assert score(0.92, 0.93, 0.19, np.nan, 0.0) < score(0.92, 0.93, 0.45, np.nan, 0.0)
    assert score(1.0, 1.0, 0.0, 1.0, 0.0) < SCORE_THRESHOLD and score(1.0, 1.0, 0.0, np.nan, 0.0) < SCORE_THRESHOLD
    assert score(1.0, 1.0, 1.0, 0.0, 0.0) < SCORE_THRESHOLD
    assert score(1.0, 1.0, 1.0, 1.0, 0.0) > 0.8 and score(0.0, 1.0, 1.0, 1.0, 0.0) < 0.01
    # Above outline_full and color_full, more of them adds nothing to the score (it orders poses: rank).
    assert score(0.9, 0.9, 0.45, 0.6, 0.0) == pytest.approx(score(0.9, 0.9, 1.0, 1.0, 0.0))


def test_coverage_is_the_box_iou_of_the_visible_surface():
    half_px = 500 * HALF / FACE_Z
    box = torch.tensor([[160 - half_px, 120 - half_px, 160 + half_px, 120 + half_px]])
    assert verify(_square_samples((0, 0), FACE_Z, RED), _scene(), box).coverage[0] > 0.9
    assert verify(_square_samples((0, 0), FACE_Z, RED), _scene(), box * 2).coverage[0] < 0.2


def test_shapes_are_checked():
    s = _square_samples((0, 0), FACE_Z, RED)
    with pytest.raises(AssertionError, match="contour_dirs"):
        PoseSamples(s.points, s.valid, s.colors, s.has_color, s.contour_points, s.contour_dirs[..., :1], s.contour_valid)
    with pytest.raises(AssertionError, match="valid"):
        PoseSamples(s.points, s.valid[:, :5], s.colors, s.has_color, s.contour_points, s.contour_dirs, s.contour_valid)


def test_outline_of_a_rendered_disc_points_outward():
    K = np.array([[100.0, 0, 32], [0, 100, 32], [0, 0, 1]])
    vv, uu = np.mgrid[:64, :64]
    depth = np.where((uu - 32) ** 2 + (vv - 32) ** 2 <= 20 ** 2, 0.5, 0).astype(np.float32)
    points, dirs = outline_of_render(depth, K)
    u = K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2]
    v = K[1, 1] * points[:, 1] / points[:, 2] + K[1, 2]
    radial = np.stack((u - 32, v - 32), -1)
    r = np.linalg.norm(radial, axis=1)
    assert len(points) > 80 and np.all(np.abs(r - 20) < 1.5) and np.allclose(points[:, 2], 0.5)
    assert np.all((dirs * radial / r[:, None]).sum(1) > 0.85)
    samples = samples_from_renders(depth[None], K[None], None, [False])
    assert samples.points.shape == (1, int((depth > 0).sum()), 3) and samples.colors is None


# -- a crowded shelf ------------------------------------------------------------------------------------------
def _shelf_scene(tmp_path):
    """A 12 × 8 × 6 cm box on a shelf floor 80 cm away, a back wall 15 cm behind it, a box flush against its
    right side and a smaller one on its top (their fronts 5 mm behind its front: a third of its outline runs
    along neighbours at about its depth), a 2 cm post 15 cm in front of it; Kinect-like depth noise.
    Returns (estimator of the box alone, depth [H, W], the same depth without the box, K, the box's pose,
    its visible fraction)."""
    import trimesh
    from megapose_core.geometric import GeometricPoseEstimator
    from megapose_core.meshes import Mesh
    trimesh.creation.box(extents=(120.0, 80.0, 60.0)).export(tmp_path / "box.ply")
    est = GeometricPoseEstimator.create(tmp_path, viewpoint_cache_dir=False)
    floor_y, z = 0.12, 0.8

    def at(t):
        T = np.eye(4)
        T[:3, 3] = t
        return T
    parts = {"right": ((0.12, 0.08, 0.06), (0.1205, floor_y - 0.04, z + 0.005)),
             "top": ((0.06, 0.06, 0.06), (0.03, floor_y - 0.1105, z + 0.005)),
             "floor": ((1.5, 0.02, 1.5), (0.0, floor_y + 0.01, z + 0.4)),
             "wall": ((1.5, 1.0, 0.02), (0.0, floor_y - 0.5, z + 0.18)),
             "post": ((0.02, 0.4, 0.02), (-0.02, floor_y - 0.2, z - 0.15))}
    meshes = []
    for name, (extents, _) in parts.items():
        m = trimesh.creation.box(extents=extents)
        meshes.append(Mesh(name, None, np.asarray(m.vertices), np.asarray(m.faces), None, None, None,
                           np.asarray(m.vertex_normals)))
    est.renderer.add_meshes(meshes)
    T = at((0.0, floor_y - 0.04, z))
    H, W = 480, 640
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    labels = ["box", *parts]
    poses = torch.from_numpy(np.stack([T] + [at(c) for _, c in parts.values()])).float()
    rendered = est.renderer.render_depth(labels, poses, torch.from_numpy(K).float()[None].expand(len(labels), 3, 3),
                                         (H, W))[:, 0].numpy()
    rendered = np.where(rendered > 0, rendered, np.inf)
    scene = rendered.min(0)
    own = np.isfinite(rendered[0])
    visible = own & (rendered[0] <= scene + 1e-6)
    noise = np.random.default_rng(0).normal(0, 1.5e-3, scene.shape)
    empty = rendered[1:].min(0)
    return (est, (scene + noise * scene ** 2).astype(np.float32), (empty + noise * empty ** 2).astype(np.float32), K, T,
            visible.sum() / own.sum())


def test_a_box_beside_neighbours_at_its_depth_keeps_its_score_at_its_right_pose(tmp_path):
    est, depth, empty, K, T, visible = _shelf_scene(tmp_path)
    rgb = np.full(depth.shape + (3,), 120, np.uint8)
    r = est.track(rgb, K, [("box", T)], depth=depth, n_refiner_iterations=0)[0]
    print("visible", round(float(visible), 2), {k: round(v, 2) for k, v in r.verification.items()})
    assert 0.7 <= visible <= 0.85
    assert r.verification["outline"] < 0.8 and r.verification["depth"] > 0.9     # the neighbours cost outline
    assert r.score >= SCORE_THRESHOLD
    # The same shelf without the box: its neighbours alone do not confirm it (a pose straddling the box and
    # its same-sized neighbour would be confirmed: geometry alone cannot tell them apart, docs/geometric_model.md).
    assert est.track(rgb, K, [("box", T)], depth=empty, n_refiner_iterations=0)[0].score < 0.1


# -- LM-O image 3 -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lmo_image3(lmo_dir):
    """(rgb, depth metres, K, label -> (TCO_gt [4, 4], visible box)) of LM-O image 3."""
    rgb, depth, K, objects = bop_scenes.lmo_image3(lmo_dir)
    return rgb, depth, K, {o.label: (o.TCO, o.box_visib) for o in objects}


@pytest.fixture(scope="module")
def lmo_estimator(lmo_dir):
    return create_estimator(lmo_dir / "models", model="geometric", use_depth=True)


@pytest.fixture(scope="module")
def lmo_scored(lmo_dir, lmo_image3, lmo_estimator):
    """[(name, label, right, score, terms)] of the 8 GT boxes and the 24 wrong detections."""
    rgb, depth, K, gt = lmo_image3
    dets = [(f"gt {label}", label, box) for label, (_, box) in gt.items()]
    for d in json.loads(WRONG_DETECTIONS.read_text()):
        x, y, w, h = d["bbox"]
        dets.append((d["region"], f"obj_{d['category_id']:06d}", (x, y, x + w, y + h)))
    results = lmo_estimator.estimate(rgb, K, [Detection(label, box) for _, label, box in dets], depth=depth)
    out = []
    for (name, label, _), r in zip(dets, results):
        if not r.ok:
            out.append((name, label, False, 0.0, None))
            continue
        right = bop_scenes.adds_over_diameter(lmo_dir, int(label[4:]), r.TCO, gt[label][0]) < 0.1
        out.append((name, label, right, r.score, r.verification))
    for row in out:
        print(row[:4], {k: round(v, 2) for k, v in (row[4] or {}).items()})
    return out, results


def test_lmo_image3_wrong_detections_score_below_threshold(lmo_scored):
    rows, _ = lmo_scored
    assert len(rows) == 32 and len(json.loads(WRONG_DETECTIONS.read_text())) == 24
    right = [r for r in rows if r[2]]
    wrong = [r for r in rows if not r[2]]
    assert all(r[0].startswith("gt ") for r in right)       # no wrong box gives a right pose
    assert len(right) >= 7, [r[:4] for r in rows if r[0].startswith("gt ")]
    assert len(wrong) >= 24
    # The numbers: no wrong pose at or above 0.3 (before the verification: 15), every right pose of
    # an object at least 30 % visible above it, with margin on both sides.
    assert [r[:4] for r in wrong if r[3] >= SCORE_THRESHOLD] == []
    seen = [r for r in right if r[1] != MOSTLY_HIDDEN]
    assert len(seen) == 7 and all(r[3] >= SCORE_THRESHOLD for r in seen), [r[:4] for r in right]
    assert max(r[3] for r in wrong) < 0.2 and min(r[3] for r in seen) > 0.38
    # The ape, 20 % visible behind the others: when its pose comes out right, the little of it that shows
    # confirms it only weakly (0.05 today): below the threshold, an unconfirmed pose rather than a wrong one.
    assert all(r[3] < max(r[3] for r in seen) for r in right if r[1] == MOSTLY_HIDDEN)
    for r in rows:
        assert 0.0 <= r[3] <= 1.0


def test_lmo_image3_every_gt_box_under_every_other_label_scores_below_threshold(lmo_dir, lmo_image3, lmo_estimator):
    """The most common detector error: an object seen, named wrong. Each of the 8 GT boxes under each of the
    7 other labels (56 pairs): no confident pose — among them the driller's mesh fitted into the cat and the
    glue's into the egg box, which scored 0.40 and 0.42 before the hidden term and the combination."""
    rgb, depth, K, gt = lmo_image3
    pairs = [(owner, other) for owner in gt for other in gt if other != owner]
    results = lmo_estimator.estimate(rgb, K, [Detection(other, gt[owner][1]) for owner, other in pairs], depth=depth)
    scores = {pair: r.score for pair, r in zip(pairs, results) if r.ok}
    for (owner, other), r in zip(pairs, results):
        print(f"{owner} box as {other}: {r.score:.3f}", {k: round(v, 2) for k, v in (r.verification or {}).items()})
    assert len(scores) >= 50
    assert {pair: round(v, 3) for pair, v in scores.items() if v >= SCORE_THRESHOLD} == {}
    assert max(scores.values()) < 0.25
    assert scores[("obj_000006", "obj_000008")] < 0.2 and scores[("obj_000010", "obj_000011")] < 0.2


def test_lmo_image3_outline_term_separates_a_piece_of_the_board(lmo_scored):
    """The term that carries the weight for surfaces of the right size: the board continues past the
    outline of a pose placed on it, an object's surroundings do not."""
    rows, _ = lmo_scored
    board = [r for r in rows if r[0].startswith("board")]
    right = [r for r in rows if r[2] and r[1] != MOSTLY_HIDDEN]
    assert len(board) == 4 and max(r[4]["outline"] for r in board) < 0.3   # outline factor <= 0.4 (ramp 0.2-0.45)
    assert min(r[4]["outline"] for r in right) > 0.35
    # Depth agreement alone cannot tell them apart: the board agrees as well as the objects do.
    assert max(r[4]["depth"] for r in board) > min(r[4]["depth"] for r in right)


def test_lmo_image3_bop_ar_of_the_gt_boxes(lmo_dir, lmo_scored):
    """BOP19 AR of the GT-box estimates: the verification changes scores, not poses, so the AR stays what it
    was (0.779 by ``megapose-eval run ... --detections gt``, the issue's "0.78"; 0.7788 here)."""
    from megapose_core.evaluation import BopDataset, EvalConfig, evaluate_bop19
    from megapose_core.evaluation.bop_io import Bop19Results
    rows, results = lmo_scored
    est = [r for row, r in zip(rows, results) if row[0].startswith("gt ") and r.ok]
    dataset = BopDataset(lmo_dir)
    dataset.targets = [t for t in dataset.targets if (t.scene_id, t.im_id) == (2, 3)]
    table = Bop19Results.from_rows([dict(scene_id=2, im_id=3, obj_id=int(r.label.split("_")[1]), score=r.score,
                                         R=r.TCO[:3, :3], t=r.TCO[:3, 3] * 1000.0, time=1.0) for r in est])
    ar = evaluate_bop19(dataset, table, EvalConfig(), renderer="auto").summary()["ar"]
    print("AR", ar)
    assert ar >= 0.775


def _support_plane_fill(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``depth`` with the pixels of ``mask`` replaced by the plane fitted (least squares in 1/z, which is
    affine in u, v for a plane) to the ring of pixels around them: the object removed, its support behind."""
    ring = cv2.dilate(mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool) & ~mask & (depth > 0)
    v, u = np.nonzero(ring)
    A = np.stack((u, v, np.ones_like(u)), -1).astype(np.float64)
    coef = np.linalg.lstsq(A, 1.0 / depth[v, u], rcond=None)[0]
    vm, um = np.nonzero(mask)
    out = depth.copy()
    out[vm, um] = 1.0 / (np.stack((um, vm, np.ones_like(um)), -1) @ coef)
    return out


def test_lmo_image3_track_in_place_slid_and_removed(lmo_image3, lmo_estimator):
    rgb, depth, K, gt = lmo_image3
    labels = [label for label in gt if label != "obj_000001"]       # the ape is 20 % visible
    previous = [(label, gt[label][0]) for label in labels]
    in_place = lmo_estimator.track(rgb, K, previous, depth=depth)
    assert all(r.ok and r.score >= SCORE_THRESHOLD for r in in_place), [(r.label, r.score) for r in in_place]
    # Slid 12 cm sideways: the ICP holds each pose on whatever surface is there (board, other objects).
    slid = []
    for label, T in previous:
        S = T.copy()
        S[0, 3] += 0.12
        slid.append((label, S))
    for _ in range(2):
        out = lmo_estimator.track(rgb, K, slid, depth=depth)
        slid = [(r.label, r.TCO) for r in out]
    assert all(r.score < SCORE_THRESHOLD for r in out), [(r.label, r.score) for r in out]
    # The holepuncher removed: its pixels replaced by the board's plane behind it.
    label = "obj_000012"
    T = gt[label][0]
    rendered = lmo_estimator.renderer.render_depth([label], torch.from_numpy(T)[None].float(),
                                                   torch.from_numpy(K)[None].float(), depth.shape)[0, 0].numpy()
    removed = _support_plane_fill(depth, cv2.dilate((rendered > 0).astype(np.uint8), np.ones((5, 5))).astype(bool))
    track = [(label, T)]
    for _ in range(2):
        r = lmo_estimator.track(rgb, K, track, depth=removed)[0]
        track = [(label, r.TCO)]
    assert r.ok and r.score < SCORE_THRESHOLD, r.verification
    assert lmo_estimator.track(rgb, K, [(label, T)], depth=depth)[0].score >= SCORE_THRESHOLD


def test_view_point_samples_confirm_a_rendered_object(lmo_image3, lmo_estimator):
    """The samples the estimate and the tracker verify (the nearest viewpoint's points, no render) against a
    synthetic frame made by rendering the duck at its GT pose in front of a wall 30 cm behind it: the
    depth, outline and colour terms confirm the pose; moved 3 cm sideways, the outline and depth refute it."""
    _, _, K, gt = lmo_image3
    label = "obj_000009"
    T = gt[label][0]
    H, W = 480, 640
    Kt = torch.from_numpy(K).float()
    rendered = lmo_estimator.renderer.render([label], torch.from_numpy(T)[None].float(), Kt[None], (H, W),
                                             outputs=("rgb", "depth"))
    z = rendered.depth[0, 0].numpy()
    depth = np.where(z > 0, z, T[2, 3] + 0.3).astype(np.float32)
    rgb = np.full((H, W, 3), 90, np.uint8)
    mask = z > 0
    rgb[mask] = (rendered.rgb[0].permute(1, 2, 0).numpy()[mask] * 255).astype(np.uint8)
    obs = frame_of(depth, rgb, K)
    vps = lmo_estimator.viewpoints
    idx = vps.label_indices([label, label])
    S = T.copy()
    S[0, 3] += 0.03
    TCO = torch.from_numpy(np.stack((T, S))).float()
    samples = samples_from_view_points(vps.view_points(idx, TCO), Kt, vps.label_has_colors(idx))
    assert bool(samples.has_color.all()) and int(samples.contour_valid[0].sum()) >= 40
    # The outline directions point away from the object's projected centre.
    u, v = (samples.contour_points[0, :, :2] / samples.contour_points[0, :, 2:]).T.numpy() * [[K[0, 0]], [K[1, 1]]]
    centre = np.array([K[0, 0] * T[0, 3] / T[2, 3], K[1, 1] * T[1, 3] / T[2, 3]])
    radial = np.stack((u, v), -1) - centre
    ok = samples.contour_valid[0].numpy()
    assert np.mean((samples.contour_dirs[0].numpy()[ok] * radial[ok]).sum(1) > 0) > 0.85
    v = verify(samples, obs)
    assert v.depth[0] > 0.9 and v.outline[0] > 0.8 and v.color[0] > 0.8 and v.score[0] > 0.6, v.terms(0)
    assert v.score[1] < 0.3, v.terms(1)


def test_compiled_terms_equal_the_numpy_reference_on_lmo(lmo_image3, lmo_estimator):
    """verify() computes its terms in one compiled loop (kernels.verification_terms); its numpy twin is the
    reference: on LM-O image 3, for the 8 GT poses, turned and shifted ones, each also under another
    object's mesh (96 poses), with and without boxes and with holes (0 and NaN) in the depth, every term,
    the score and the rank agree to 1e-12 and the visible samples exactly."""
    rgb, depth, K, gt = lmo_image3
    rng = np.random.default_rng(3)
    labels = sorted(gt)
    poses, pose_labels, boxes = [], [], []
    for i, label in enumerate(labels):
        for k in range(6):
            T = gt[label][0].copy()
            if k:
                angle = rng.normal(size=3)
                T[:3, :3] = cv2.Rodrigues(angle / np.linalg.norm(angle) * 0.15 * k)[0] @ T[:3, :3]
                T[:3, 3] += rng.normal(size=3) * 0.004 * k
            for mesh in (label, labels[(i + 1 + k) % len(labels)]):
                poses.append(T)
                pose_labels.append(mesh)
                boxes.append(gt[label][1])
    vps = lmo_estimator.viewpoints
    idx = vps.label_indices(pose_labels)
    samples = samples_from_view_points(vps.view_points(idx, torch.as_tensor(np.stack(poses), dtype=torch.float32)),
                                       torch.as_tensor(K), vps.label_has_colors(idx))
    holed = depth.copy()
    holed[200:260, 250:330] = np.nan
    holed[300:310] = 0
    s = lmo_estimator.verification_settings
    box_t = torch.as_tensor(np.asarray(boxes, dtype=np.float64))
    n_confirmed = 0
    for d in (depth, holed):
        frame = frame_of(d, rgb, K)
        for b in (box_t, None):
            fast, ref = verify(samples, frame, b, s, compiled=True), verify(samples, frame, b, s, compiled=False)
            for name in fast.TERMS + ("rank",):
                x, y = getattr(fast, name).double().numpy(), getattr(ref, name).double().numpy()
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=name)   # NaN colour terms alike
            assert torch.equal(fast.visible, ref.visible)
            n_confirmed += int((fast.score >= SCORE_THRESHOLD).sum())
    assert len(poses) == 96 and n_confirmed >= 8   # the comparison covers confirmed poses too
