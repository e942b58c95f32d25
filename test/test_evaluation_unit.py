"""Unit tests of the BOP19 evaluation on a tiny synthetic BOP dataset (no shared data needed).

Covers: CSV round trip and malformed rows, NaN poses, unknown object ids, missing files, n_top and
greedy matching rules, GT validity (visib_gt_min), symmetries (discrete + continuous) against
brute-force loops written like the toolkit's, the sphere early-outs, VSD on synthetic depth and the CLI
error paths.
"""
import json
import math

import numpy as np
import pytest

from megapose_core.evaluation import (Bop19Results, BopDataError, BopDataset, EvalConfig, evaluate_bop19,
                                      read_bop19_csv, read_ply_vertices, write_bop19_csv)
from megapose_core.evaluation import pose_errors
from megapose_core.evaluation.scoring import gt_validity
from megapose_core.evaluation.symmetries import axis_angle_matrix, is_symmetric, symmetry_transformations
from megapose_core.evaluation.vsd import depth_to_distance, vsd_errors

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _rot(axis, deg):
    return axis_angle_matrix(axis, math.radians(deg))


def _box_points(size=(40.0, 60.0, 80.0), n=6):
    """Points on the surface of an origin-centred box (mm)."""
    hx, hy, hz = (s / 2 for s in size)
    g = np.linspace(-1, 1, n)
    pts = set()
    for a in g:
        for b in g:
            for s in (-1, 1):
                pts.add((s * hx, a * hy, b * hz))
                pts.add((a * hx, s * hy, b * hz))
                pts.add((a * hx, b * hy, s * hz))
    return np.array(sorted(pts))


def _write_ply_ascii(path, pts):
    lines = ["ply", "format ascii 1.0", "comment synthetic", f"element vertex {len(pts)}", "property float x",
             "property float y", "property float z", "property uchar red", "element face 1",
             "property list uchar int vertex_indices", "end_header"]
    lines += [f"{x} {y} {z} 128" for x, y, z in pts]
    lines += ["3 0 1 2"]
    path.write_text("\n".join(lines) + "\n")


def _write_ply_binary(path, pts):
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pts)}\nproperty double x\nproperty double y\nproperty double z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              "element face 0\nproperty list uchar int vertex_indices\nend_header\n").encode()
    dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")])
    arr = np.zeros(len(pts), dt)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    path.write_bytes(header + arr.tobytes())


GT = {  # (scene 1) image -> list of (obj_id, R, t)
    1: [(1, np.eye(3), np.array([0.0, 0.0, 500.0])),
        (1, _rot([1, 0, 0], 30), np.array([100.0, 0.0, 600.0])),
        (2, _rot([0, 1, 0], 20), np.array([-100.0, 50.0, 550.0]))],
    2: [(1, _rot([0, 0, 1], 45), np.array([0.0, 0.0, 700.0]))],
}
VISIB = {1: [0.9, 0.5, 0.8], 2: [0.05]}


@pytest.fixture()
def synth(tmp_path):
    root = tmp_path / "synth"
    (root / "models_eval").mkdir(parents=True)
    pts1 = _box_points()
    pts2 = _box_points((50.0, 30.0, 20.0), n=5)
    _write_ply_ascii(root / "models_eval" / "obj_000001.ply", pts1)
    _write_ply_binary(root / "models_eval" / "obj_000002.ply", pts2)
    diam = lambda p: float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))
    info = {"1": {"diameter": diam(pts1)},
            "2": {"diameter": diam(pts2),
                  "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}
    (root / "models_eval" / "models_info.json").write_text(json.dumps(info))
    sd = root / "test" / "000001"
    sd.mkdir(parents=True)
    (sd / "scene_gt.json").write_text(json.dumps({
        str(im): [{"obj_id": o, "cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist()} for o, R, t in gts]
        for im, gts in GT.items()}))
    (sd / "scene_gt_info.json").write_text(json.dumps({
        str(im): [{"visib_fract": v} for v in vs] for im, vs in VISIB.items()}))
    (sd / "scene_camera.json").write_text(json.dumps({
        str(im): {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0} for im in GT}))
    (root / "camera.json").write_text(json.dumps({"width": 640, "height": 480}))
    (root / "test_targets_bop19.json").write_text(json.dumps([
        {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
        {"scene_id": 1, "im_id": 1, "obj_id": 2, "inst_count": 1},
        {"scene_id": 1, "im_id": 2, "obj_id": 1, "inst_count": 1}]))
    return root


def _est(im, obj, R, t, score=1.0):
    return {"scene_id": 1, "im_id": im, "obj_id": obj, "score": score, "R": R, "t": t, "time": 0.5}


def _perfect():
    return [_est(im, o, R, t) for im, gts in GT.items() for o, R, t in gts]


def _score(root, rows, **cfg):
    return evaluate_bop19(BopDataset(root), Bop19Results.from_rows(rows), EvalConfig(**cfg), renderer=None)


# ------------------------------------------------------------------------------------------ I/O
def test_csv_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rows = [_est(int(i), int(o), _rot(rng.normal(size=3), rng.uniform(0, 180)), rng.normal(size=3) * 100,
                 float(rng.uniform())) for i, o in [(3, 1), (3, 5), (8, 12)]]
    res = Bop19Results.from_rows(rows)
    path = write_bop19_csv(tmp_path / "res.csv", res)
    assert path.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    back = read_bop19_csv(path, strict=True)
    assert len(back) == 3 and not back.skipped
    for name in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time"):
        assert np.array_equal(getattr(back, name), getattr(res, name)), name
    assert list(back.line) == [2, 3, 4]


def test_malformed_rows_are_reported_or_raise(tmp_path):
    good = "1,2,3,0.5," + " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"]) + ",10 20 300,0.1"
    text = "\n".join([
        "scene_id,im_id,obj_id,score,R,t,time",
        good,
        "1,2,3,0.5,1 0 0 0 1 0 0 0,10 20 300,0.1",            # 8 rotation numbers
        "1,2,3,0.5,1 0 0 0 1 0 0 0 1,10 20,0.1",              # 2 translation numbers
        "1,2,x,0.5,1 0 0 0 1 0 0 0 1,10 20 300,0.1",          # non-integer id
        "1,2,3,0.5,1 0 0 0 1 0 0 0 1,10 20 300",              # 6 fields
        "1,2,3,nan,1 0 0 0 1 0 0 0 1,10 20 300,0.1",          # NaN score
        "",
        "1,2,3,0.5,1 0 0 0 1 0 0 0 1,10 20 abc,0.1",          # non-numeric t
        good.replace("10 20 300", "nan 20 300"),              # NaN pose: kept (a miss)
    ])
    path = tmp_path / "bad.csv"
    path.write_text(text)
    res = read_bop19_csv(path)
    assert len(res) == 2
    assert [s.line for s in res.skipped] == [3, 4, 5, 6, 7, 9]
    assert "9 numbers" in res.skipped[0].reason and "3 numbers" in res.skipped[1].reason
    assert "7 comma-separated" in res.skipped[3].reason and "score" in res.skipped[4].reason
    assert list(res.finite_pose) == [True, False]
    with pytest.raises(BopDataError, match=r"bad.csv:3"):
        read_bop19_csv(path, strict=True)
    with pytest.raises(BopDataError, match="not found"):
        read_bop19_csv(tmp_path / "missing.csv")


def test_ply_reader_ascii_and_binary(synth):
    p1 = read_ply_vertices(synth / "models_eval" / "obj_000001.ply")
    p2 = read_ply_vertices(synth / "models_eval" / "obj_000002.ply")
    assert np.allclose(p1, _box_points(), atol=1e-4)
    assert np.array_equal(p2, _box_points((50.0, 30.0, 20.0), n=5))


def test_missing_dataset_files(tmp_path, synth):
    with pytest.raises(BopDataError, match="not found"):
        BopDataset(tmp_path / "nope")
    (synth / "test" / "000001" / "scene_gt_info.json").unlink()
    with pytest.raises(BopDataError, match="scene_gt_info.json"):
        _score(synth, _perfect())


def test_targets_with_unknown_object_are_rejected(synth):
    t = json.loads((synth / "test_targets_bop19.json").read_text())
    t.append({"scene_id": 1, "im_id": 2, "obj_id": 99, "inst_count": 1})
    (synth / "test_targets_bop19.json").write_text(json.dumps(t))
    with pytest.raises(BopDataError, match="99"):
        BopDataset(synth)


# ------------------------------------------------------------------------------------------ scoring rules
def test_perfect_estimates_score_one(synth):
    rep = _score(synth, _perfect())
    s = rep.summary()
    assert s["n_targets"] == 4
    for key in ("ar", "ar_mssd", "ar_mspd", "add_s_0.1d", "add_0.1d", "adi_0.1d", "proj2d_5px", "rete_5deg_5cm"):
        assert s[key] == 1.0, key
    matched = [e for e in rep.estimate_errors("mssd")]
    assert len(matched) == 4
    assert rep.per_object()[1]["n_targets"] == 3 and rep.per_object()[2]["n_targets"] == 1


def test_missing_estimate_is_a_miss(synth):
    rows = _perfect()[:-1]                                    # image 2 has no estimate
    s = _score(synth, rows).summary()
    assert s["ar_mssd"] == pytest.approx(0.75) and s["ar_mspd"] == pytest.approx(0.75)
    assert s["n_targets_without_estimate"] == 1


def test_n_top_and_greedy_matching(synth):
    (_, Ra, ta), (_, Rb, tb), _ = GT[1]
    rows = [_est(1, 1, Rb, tb, 0.9), _est(1, 1, Rb, tb + 1.0, 0.8), _est(1, 1, Ra, ta, 0.7)]
    rep = _score(synth, rows)
    # inst_count 2: the 0.9 and 0.8 estimates are kept, both fit GT B only -> one TP; the perfect 0.7 one is dropped
    assert rep.counts["n_selected"] == 2
    assert int(rep.metrics["mssd"].tp[-1]) == 1
    # n_top = 0 keeps every estimate: now GT A is found too
    rep0 = _score(synth, rows, n_top=0)
    assert int(rep0.metrics["mssd"].tp[-1]) == 2
    # n_top = 1: one estimate per target and one target counted per (image, object)
    rep1 = _score(synth, rows, n_top=1)
    assert rep1.counts["n_targets"] == 3 and int(rep1.metrics["mssd"].tp[-1]) == 1


def test_score_ties_keep_file_order(synth):
    far = np.array([0.0, 0.0, 1000.0])          # 300 mm from the GT of image 2: beyond the diameter
    rows = [_est(2, 1, np.eye(3), far, 0.5), _est(2, 1, *GT[2][0][1:], score=0.5)]
    rep = _score(synth, rows)
    sel = rep.estimate_errors("mssd")
    assert [e["est_id"] for e in sel if e["im_id"] == 2] == [0]   # the first of the tied estimates is evaluated
    assert math.isinf(sel[-1]["errors"][0][0])


def test_nan_pose_takes_its_rank_and_counts_as_miss(synth):
    rows = _perfect()
    rows[-1] = _est(2, 1, np.full((3, 3), np.nan), np.array([0.0, 0.0, 700.0]), 0.99)
    rows.append(_est(2, 1, *GT[2][0][1:], score=0.5))             # a good but lower-scored estimate
    rep = _score(synth, rows)
    s = rep.summary()
    assert s["n_nonfinite_pose"] == 1
    assert s["ar_mssd"] == pytest.approx(0.75) and s["add_s_0.1d"] == pytest.approx(0.75)
    assert any("NaN" in n for n in rep.notes)


def test_unknown_object_and_non_target_estimates_are_counted(synth):
    rows = _perfect() + [_est(1, 77, np.eye(3), np.array([0, 0, 500.0])), _est(2, 2, np.eye(3), np.array([0, 0, 500.0]))]
    rep = _score(synth, rows)
    s = rep.summary()
    assert s["n_unknown_obj"] == 1 and rep.counts["unknown_obj_ids"] == [77]
    assert s["n_not_target"] == 1
    assert s["ar_mssd"] == 1.0
    assert any("77" in n for n in rep.notes)


def test_gt_validity_rules():
    objs, visib = [1, 1, 2, 3], np.array([0.3, 0.9, 0.05, 0.8])
    assert list(gt_validity(objs, visib, {1: 1, 2: 1}, -1)) == [False, True, True, False]
    assert list(gt_validity(objs, visib, {1: 2, 2: 1}, 0.1)) == [True, True, False, False]


def test_visib_gt_min_drops_barely_visible_targets(synth):
    rep = _score(synth, _perfect(), visib_gt_min=0.1)              # image 2's GT is 5 % visible
    assert rep.counts["n_targets"] == 3 and rep.summary()["ar_mssd"] == 1.0


def test_symmetric_estimate_is_correct_for_symmetry_aware_errors(synth):
    rows = _perfect()
    o, Rc, tc = GT[1][2]
    flip = np.diag([-1.0, -1.0, 1.0])                            # the annotated symmetry of object 2
    rows[2] = _est(1, 2, Rc @ flip, tc)
    rep = _score(synth, rows)
    q = int(np.flatnonzero(rep.selection["obj_id"] == 2)[0])
    pair = int(np.flatnonzero(rep.pairs["sel"] == q)[0])
    assert rep.errors["mssd"][pair] == pytest.approx(0.0, abs=1e-9)
    assert rep.errors["mspd"][pair] == pytest.approx(0.0, abs=1e-9)
    assert rep.errors["adi"][pair] == pytest.approx(0.0, abs=1e-9)
    assert rep.errors["add"][pair] > 10.0
    per_obj = rep.per_object()[2]
    assert per_obj["add_s_0.1d"] == 1.0 and per_obj["adi_0.1d"] == 1.0 and per_obj["add_0.1d"] == 0.0
    assert per_obj["ar_mssd"] == 1.0
    assert is_symmetric(BopDataset(synth).models_info[2]) and not is_symmetric(BopDataset(synth).models_info[1])


def test_far_estimate_sphere_early_out(synth):
    rows = _perfect()
    rows[0] = _est(1, 1, np.eye(3), np.array([0.0, 0.0, 2000.0]))
    rep = _score(synth, rows)
    errs = {(e["im_id"], e["obj_id"]): e for e in rep.estimate_errors("mssd")}
    assert math.isinf(errs[(1, 1)]["errors"][0][0])               # ||t_e - t_g|| >= diameter -> inf
    assert all(math.isfinite(v[0]) for v in rep.estimate_errors("mspd")[0]["errors"].values())


def test_mspd_scaled_by_image_width(synth):
    rows = _perfect()
    R, t = GT[2][0][1:]
    rows[-1] = _est(2, 1, R, t + np.array([6.0, 0.0, 0.0]))        # about 5 px shift at z = 700 mm
    base = _score(synth, rows).metrics["mspd"].tp.copy()
    (synth / "camera.json").write_text(json.dumps({"width": 1280, "height": 960}))
    scaled = _score(synth, rows).metrics["mspd"].tp
    assert base[0] == 3 and scaled[0] == 4                         # 640 / 1280 halves the pixel error


# ------------------------------------------------------------------------------------------ error functions
def _mssd_loop(R_e, t_e, R_g, t_g, pts, syms):
    """Written like the toolkit: one symmetry at a time."""
    pe = (R_e @ pts.T + t_e[:, None]).T
    es = []
    for Rs, ts in syms:
        pg = ((R_g @ Rs) @ pts.T + (R_g @ ts + t_g)[:, None]).T
        es.append(np.linalg.norm(pe - pg, axis=1).max())
    return min(es)


def _project(R, t, pts):
    x = K @ (R @ pts.T + t[:, None])
    return (x[:2] / x[2]).T


def _mspd_loop(R_e, t_e, R_g, t_g, K_, pts, syms):
    pe = _project(R_e, t_e, pts)
    return min(np.linalg.norm(pe - _project(R_g @ Rs, R_g @ ts + t_g, pts), axis=1).max() for Rs, ts in syms)


def test_continuous_symmetry_sampling():
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    R, t = symmetry_transformations(info, 0.01)
    assert R.shape == (315, 3, 3)                                  # ceil(pi / 0.01)
    assert np.allclose(R[1], _rot([0, 0, 1], 360.0 / 315))
    info["symmetries_discrete"] = [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]
    info["symmetries_continuous"][0]["offset"] = [0, 0, 5.0]
    R, t = symmetry_transformations(info, 0.05)
    assert R.shape == (2 * 63, 3, 3)
    # discrete (outer) x continuous (inner): entry 63 + k = R_c(k) @ R_d, t = R_c(k) t_d + t_c(k)
    Rc = _rot([0, 0, 1], 3 * 360.0 / 63)
    Rd = np.diag([1.0, -1.0, -1.0])
    assert np.allclose(R[63 + 3], Rc @ Rd)
    assert np.allclose(t[63 + 3], Rc @ np.zeros(3) + (np.array([0, 0, 5.0]) - Rc @ np.array([0, 0, 5.0])))
    assert np.allclose(np.einsum("sij,sik->sjk", R, R), np.eye(3))


def test_batched_errors_match_toolkit_style_loops():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3)) * 30
    info = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]],
            "symmetries_continuous": [{"axis": [0.2, 0.1, 1.0], "offset": [1.0, -2.0, 0.0]}]}
    sym_R, sym_t = symmetry_transformations(info, 0.05)
    syms = list(zip(sym_R, sym_t))
    P = 7
    R_e = np.stack([_rot(rng.normal(size=3), rng.uniform(0, 40)) for _ in range(P)])
    R_g = np.stack([_rot(rng.normal(size=3), rng.uniform(0, 40)) for _ in range(P)])
    t_g = rng.normal(size=(P, 3)) * 20 + np.array([0, 0, 600.0])
    t_e = t_g + rng.normal(size=(P, 3)) * 10
    got_s = pose_errors.mssd(R_e, t_e, R_g, t_g, pts, sym_R, sym_t, chunk_elems=5000)
    got_p = pose_errors.mspd(R_e, t_e, R_g, t_g, K, pts, sym_R, sym_t, chunk_elems=5000)
    for i in range(P):
        assert got_s[i] == pytest.approx(_mssd_loop(R_e[i], t_e[i], R_g[i], t_g[i], pts, syms), rel=1e-12)
        assert got_p[i] == pytest.approx(_mspd_loop(R_e[i], t_e[i], R_g[i], t_g[i], K, pts, syms), rel=1e-12)
    from scipy.spatial import cKDTree
    adi = pose_errors.adi(R_e, t_e, R_g, t_g, pts)
    add = pose_errors.add(R_e, t_e, R_g, t_g, pts)
    prj = pose_errors.proj(R_e, t_e, R_g, t_g, K, pts)
    for i in range(P):
        pe, pg = pts @ R_e[i].T + t_e[i], pts @ R_g[i].T + t_g[i]
        assert adi[i] == pytest.approx(cKDTree(pe).query(pg)[0].mean(), rel=1e-9)
        assert add[i] == pytest.approx(np.linalg.norm(pe - pg, axis=1).mean(), rel=1e-12)
        assert prj[i] == pytest.approx(np.linalg.norm(_project(R_e[i], t_e[i], pts) - _project(R_g[i], t_g[i], pts),
                                                      axis=1).mean(), rel=1e-12)
    # non-orthonormal estimate rotation: exact fallback
    R_bad = R_e.copy()
    R_bad[0] *= 1.01
    pe, pg = pts @ R_bad[0].T + t_e[0], pts @ R_g[0].T + t_g[0]
    assert pose_errors.adi(R_bad[:1], t_e[:1], R_g[:1], t_g[:1], pts)[0] == pytest.approx(
        cKDTree(pe).query(pg)[0].mean(), rel=1e-12)
    assert pose_errors.re(R_g, R_g) == pytest.approx(np.zeros(P), abs=1e-5)
    assert pose_errors.re(_rot([0, 0, 1], 30)[None], np.eye(3)[None])[0] == pytest.approx(30.0)


def test_sphere_projection_overlap_rule():
    te = np.array([[0.0, 0.0, 500.0], [0.0, 0.0, 0.0], [200.0, 0.0, 500.0]])
    tg = np.array([[10.0, 0.0, 500.0], [0.0, 0.0, 500.0], [0.0, 0.0, 500.0]])
    assert list(pose_errors.sphere_projections_overlap(te, tg, 50.0)) == [True, False, False]


# ------------------------------------------------------------------------------------------ VSD
def test_depth_to_distance_uses_integer_pixel_coordinates():
    d = np.full((3, 4), 100.0, np.float32)
    Kc = np.array([[50.0, 0, 1.0], [0, 50.0, 1.0], [0, 0, 1]])
    dist = depth_to_distance(d, Kc)
    assert dist[1, 1] == pytest.approx(100.0)
    assert dist[1, 3] == pytest.approx(100.0 * math.sqrt(1 + (2 / 50.0) ** 2))


def test_vsd_errors_synthetic():
    H, W = 40, 50
    Kc = np.array([[100.0, 0, 25], [0, 100.0, 20], [0, 0, 1]])
    gt = np.zeros((H, W)); gt[10:30, 10:30] = 500.0               # 400 px
    test = gt.copy()
    taus = [0.05, 0.2]
    assert vsd_errors(gt, gt, test, Kc, 15.0, taus, 100.0) == pytest.approx([0.0, 0.0])
    assert vsd_errors(np.zeros((H, W)), gt, test, Kc, 15.0, taus, 100.0) == pytest.approx([1.0, 1.0])
    assert vsd_errors(np.zeros((H, W)), np.zeros((H, W)), test, Kc, 15.0, taus, 100.0) == pytest.approx([1.0, 1.0])
    shifted = np.zeros((H, W)); shifted[10:30, 20:40] = 500.0      # overlap 200 px, union 600 px
    assert vsd_errors(shifted, gt, test, Kc, 15.0, taus, 100.0) == pytest.approx([400 / 600, 400 / 600])
    deeper = np.where(gt > 0, 510.0, 0.0)                         # 10 mm behind: visible (delta 15), err 0.1 d
    e = vsd_errors(deeper, gt, test, Kc, 15.0, taus, 100.0)
    assert e[0] == pytest.approx(1.0) and e[1] == pytest.approx(0.0)
    occluded = test.copy(); occluded[10:30, 10:20] = 300.0        # half the GT hidden by an occluder
    assert vsd_errors(gt, gt, occluded, Kc, 15.0, taus, 100.0) == pytest.approx([0.0, 0.0])
    missing = test.copy(); missing[10:20, 10:30] = 0.0            # no depth = visible (bop19 mode)
    assert vsd_errors(shifted, gt, missing, Kc, 15.0, taus, 100.0) == pytest.approx([400 / 600, 400 / 600])


# ------------------------------------------------------------------------------------------ CLI
def test_cli_bad_input_exit_codes(synth, tmp_path, capsys):
    from megapose_core.cli.evaluate import main
    rc = main(["score", "--bop-dir", str(synth), "--results", str(tmp_path / "none.csv"), "--no-plots",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "results file not found" in capsys.readouterr().err
    rows = _perfect() + [_est(1, 77, np.eye(3), np.array([0, 0, 500.0]))]
    csv = write_bop19_csv(tmp_path / "r.csv", Bop19Results.from_rows(rows))
    with open(csv, "a") as f:
        f.write("1,1,1,0.3,garbage,1 2 3,0.5\n")
    rc = main(["score", "--bop-dir", str(synth), "--results", str(csv), "--json", "--no-plots",
               "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    s = json.loads(out[-1])
    assert s["n_unknown_obj"] == 1 and s["n_skipped_rows"] == 1 and s["ar_mssd"] == 1.0
    assert s["ar_vsd"] is None and s["n_targets_vsd"] == 0
    assert any("77" in line for line in out) and any("malformed" in line for line in out)
    rc = main(["score", "--bop-dir", str(synth), "--results", str(csv), "--strict", "--no-plots",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "malformed" in capsys.readouterr().err
    csv2 = write_bop19_csv(tmp_path / "r2.csv", Bop19Results.from_rows(rows))   # well-formed, unknown object 77
    rc = main(["score", "--bop-dir", str(synth), "--results", str(csv2), "--strict", "--no-plots",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "[77]" in capsys.readouterr().err
    rc = main(["score", "--bop-dir", str(tmp_path / "no_such_dataset"), "--results", str(csv2), "--no-plots",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "not found" in capsys.readouterr().err
