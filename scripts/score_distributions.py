"""Scores of the ``geometric`` model for right and wrong poses, per verification term: the plot
``docs/score_distributions.png`` and one JSON line (per case: group, name, right, score, terms).

    .venv/bin/python scripts/score_distributions.py [--shared ../shared] [--out docs/score_distributions.png]

Cases (real depth unless said):
* LM-O image 3: the 8 GT boxes and the 24 wrong detections of ``test/data/lmo_image3_wrong_detections.json``
  (right = ADD-S < 0.1 diameter against the GT of the label); tracking steps from the GT poses in place
  (right), slid 12 cm sideways (wrong) and with the holepuncher removed (its pixels replaced by the board's
  plane; wrong).
* YCB-V image 629: the cracker box from its GT box (right), and the cracker label on five other boxes
  (board, mustard bottle, banana, drill, a black box; wrong). Not used to choose the settings.
* The bundled example (synthetic): frame 0 estimated, frames 1-5 tracked (right).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from megapose_core.evaluation.bop_io import read_ply_vertices  # noqa: E402
from megapose_core.examples import bundled_example  # noqa: E402
from megapose_core.estimation.results import Detection  # noqa: E402
from megapose_core.geometric import GeometricPoseEstimator  # noqa: E402

TERMS = ("score", "depth", "outline", "color", "coverage", "hidden")
HELD_OUT = ("YCB-V 629 (held out)",)       # groups not used to fit the combination
UNCONFIRMED = ("GT box obj_000001: obj_000001",)   # right but 20 % visible: neither side of the fit
# Cases given by their terms (depth, coverage, outline, colour, hidden; NaN colour: a mesh without colours):
# what the combination must do by construction, fitted together with the measured cases.
INTENT_CASES = [
    ("right face, every term confirming", True, (1.0, 1.0, 1.0, 1.0, 0.0)),
    ("piece of a wall of the same colour: the surface continues all around", False, (1.0, 1.0, 0.0, 1.0, 0.0)),
    ("piece of a wall, mesh without colours", False, (1.0, 1.0, 0.0, float("nan"), 0.0)),
    ("right shape, colours that match nowhere", False, (1.0, 1.0, 1.0, 0.0, 0.0)),
    ("right box ~75 % visible beside neighbours at its depth (a real frame: outline 0.19)", True,
     (0.92, 0.93, 0.19, float("nan"), 0.0)),
]
YCBV_WRONG_BOXES = {"board": (450, 220, 580, 460), "mustard": (395, 105, 478, 350), "banana": (205, 298, 400, 398),
                    "drill": (65, 205, 325, 350), "black_box": (25, 30, 190, 225)}


def adds(points: np.ndarray, T: np.ndarray, T_gt: np.ndarray) -> float:
    """Symmetric ADD (metres) of model points [N, 3] at T against T_gt."""
    return float(cKDTree(points @ T_gt[:3, :3].T + T_gt[:3, 3]).query(points @ T[:3, :3].T + T[:3, 3])[0].mean())


def pose(R, t_mm) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t_mm, dtype=np.float64) / 1000.0
    return T


def support_plane_fill(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``depth`` with the pixels of ``mask`` replaced by the plane (affine in 1/z) of the ring around them."""
    ring = cv2.dilate(mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool) & ~mask & (depth > 0)
    v, u = np.nonzero(ring)
    coef = np.linalg.lstsq(np.stack((u, v, np.ones_like(u)), -1).astype(np.float64), 1.0 / depth[v, u], rcond=None)[0]
    vm, um = np.nonzero(mask)
    out = depth.copy()
    out[vm, um] = 1.0 / (np.stack((um, vm, np.ones_like(um)), -1) @ coef)
    return out


def case(group, name, right, r) -> dict:
    terms = r.verification or {}
    return dict(group=group, name=name, right=bool(right), score=float(r.score),
                **{k: float(terms.get(k, float("nan"))) for k in TERMS[1:]})


def lmo_cases(shared: Path) -> list[dict]:
    lmo = shared / "data" / "lmo"
    scene = lmo / "test" / "000002"
    cam = json.loads((scene / "scene_camera.json").read_text())["3"]
    rgb = cv2.imread(str(scene / "rgb" / "000003.png"))[:, :, ::-1].copy()
    depth = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
    infos = json.loads((lmo / "models_eval" / "models_info.json").read_text())
    gt, dets = {}, []
    for g, info in zip(json.loads((scene / "scene_gt.json").read_text())["3"],
                       json.loads((scene / "scene_gt_info.json").read_text())["3"]):
        label = f"obj_{g['obj_id']:06d}"
        gt[label] = pose(g["cam_R_m2c"], g["cam_t_m2c"])
        x, y, w, h = info["bbox_visib"]
        dets.append((f"GT box {label}", label, (x, y, x + w, y + h)))
    for d in json.loads((REPO / "test" / "data" / "lmo_image3_wrong_detections.json").read_text()):
        x, y, w, h = d["bbox"]
        dets.append((d["region"], f"obj_{d['category_id']:06d}", (x, y, x + w, y + h)))
    gt_boxes = [(label, box) for name, label, box in dets if name.startswith("GT box")]
    wrong_labels = [(f"GT box {owner} under {other}", other, box) for owner, box in gt_boxes for other, _ in gt_boxes
                    if other != owner]
    est = GeometricPoseEstimator.create(lmo / "models")
    points = {label: read_ply_vertices(lmo / "models_eval" / f"{label}.ply") / 1000.0 for label in gt}
    out = []
    for group, batch in (("LM-O 3 estimate", dets), ("LM-O 3 wrong label", wrong_labels)):
        for (name, label, box), r in zip(batch, est.estimate(rgb, K, [Detection(l, b) for _, l, b in batch], depth=depth)):
            if r.ok:
                right = adds(points[label], r.TCO, gt[label]) < 0.1 * infos[str(int(label[4:]))]["diameter"] / 1000.0
                out.append(case(group, f"{name}: {label}" if group == "LM-O 3 estimate" else name, right, r))
    labels = [label for label in gt if label != "obj_000001"]      # the ape: 20 % visible, not found
    timings = []
    for r in est.track(rgb, K, [(label, gt[label]) for label in labels], depth=depth):
        out.append(case("LM-O 3 track", f"in place: {r.label}", True, r))
        timings.append(r.timings["scoring"] / len(labels))
    slid = []
    for label in labels:
        T = gt[label].copy()
        T[0, 3] += 0.12          # 12 cm to the right, parallel to the image
        slid.append((label, T))
    for _ in range(2):
        res = est.track(rgb, K, slid, depth=depth)
        slid = [(r.label, r.TCO) for r in res]
    out += [case("LM-O 3 track", f"slid 12 cm: {r.label}", False, r) for r in res]
    label = "obj_000012"
    rendered = est.renderer.render_depth([label], torch.from_numpy(gt[label])[None].float(),
                                         torch.from_numpy(K)[None].float(), depth.shape)[0, 0].numpy()
    removed = support_plane_fill(depth, cv2.dilate((rendered > 0).astype(np.uint8), np.ones((5, 5))).astype(bool))
    track = [(label, gt[label])]
    for _ in range(2):
        r = est.track(rgb, K, track, depth=removed)[0]
        track = [(label, r.TCO)]
    out.append(case("LM-O 3 track", f"removed: {label}", False, r))
    print(f"tracking: verification {1000 * np.mean(timings):.1f} ms per object per step", file=sys.stderr)
    return out


def ycbv_cases(shared: Path) -> list[dict]:
    root = shared / "data" / "ycbv_scene50"
    rgb = cv2.imread(str(root / "test/000050/rgb/000629.png"))[:, :, ::-1].copy()
    cam = json.loads((root / "test/000050/scene_camera_transcribed.json").read_text())["629"]
    depth = cv2.imread(str(root / "test/000050/depth/000629.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth *= cam["depth_scale"] / 1000.0
    K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
    g = next(g for g in json.loads((root / "test/000050/scene_gt_629_partial_transcribed.json").read_text())["629"]
             if g["obj_id"] == 2)
    T_gt = pose(g["cam_R_m2c"], g["cam_t_m2c"])
    x, y, w, h = json.loads((root / "gt_as_in_happypose_ros_test_code.json").read_text()
                            )["poses_im629"]["ycbv-obj_000002"]["bbox_visib_xywh"]
    boxes = {"GT box": (x, y, x + w, y + h), **YCBV_WRONG_BOXES}
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy(root / "models_partial" / "obj_000002.ply", tmp)
        est = GeometricPoseEstimator.create(tmp)
        points = est.mesh_db["obj_000002"].vertices
        results = est.estimate(rgb, K, [Detection("obj_000002", b) for b in boxes.values()], depth=depth)
    diameter = est.mesh_db["obj_000002"].diameter
    return [case("YCB-V 629 (held out)", f"{name}: cracker box", adds(points, r.TCO, T_gt) < 0.1 * diameter, r)
            for name, r in zip(boxes, results) if r.ok]


def bundled_cases() -> list[dict]:
    ex = bundled_example()
    est = GeometricPoseEstimator.create(ex.meshes_dir, so3_grid_size=72)
    objs = ex.frames[0]["objects"]
    res = est.estimate(ex.frame_rgb(0), ex.K, [Detection(o["label"], tuple(o["bbox_obj"])) for o in objs],
                       depth=ex.frame_depth(0))
    out = [case("bundled (synthetic)", f"frame 0: {r.label}", True, r) for r in res if r.ok]
    previous = [(r.label, r.TCO) for r in res if r.ok]
    for i in range(1, ex.n_frames):
        res = est.track(ex.frame_rgb(i), ex.K, previous, depth=ex.frame_depth(i))
        out += [case("bundled (synthetic)", f"frame {i} track: {r.label}", True, r) for r in res]
        previous = [(r.label, r.TCO) for r in res]
    return out


def plot(cases: list[dict], path: Path, threshold: float = 0.3) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups = list(dict.fromkeys(c["group"] for c in cases))
    fig, axes = plt.subplots(1, len(TERMS), figsize=(3.2 * len(TERMS), 0.9 + 0.55 * len(groups) * 2), sharey=True)
    rng = np.random.default_rng(0)
    rows = [(g, ok) for g in groups for ok in (True, False) if any(c["group"] == g and c["right"] == ok for c in cases)]
    for ax, term in zip(axes, TERMS):
        for y, (g, ok) in enumerate(rows):
            vals = np.array([c[term] for c in cases if c["group"] == g and c["right"] == ok], dtype=float)
            vals = vals[np.isfinite(vals)]
            ax.scatter(vals, y + rng.uniform(-0.18, 0.18, len(vals)), s=14, alpha=0.8,
                       color="tab:green" if ok else "tab:red", edgecolors="none")
        if term == "score":
            ax.axvline(threshold, color="k", lw=1, ls="--")
            ax.text(threshold + 0.01, len(rows) - 0.6, "score_threshold 0.3", fontsize=7)
        ax.set_xlim(-0.03, 1.03)
        titles = {"color": "color (meshes with colours)", "coverage": "coverage (estimates; 1 when tracking)",
                  "hidden": "hidden (counts against)", "score": "score (the combination)"}
        ax.set_title(titles.get(term, term), fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(rows)))
    axes[0].set_yticklabels([f"{g}: {'right' if ok else 'wrong'} ({sum(c['group'] == g and c['right'] == ok for c in cases)})"
                             for g, ok in rows], fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle("geometric model: verification score and its terms, right (green) vs wrong (red) poses", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def fit_weights(cases: list[dict], l2: float = 0.3, threshold: float = 0.3) -> dict:
    """The combination's weights (``VerificationSettings.weights``) from the cases: a logistic regression of
    right vs wrong on the features of ``combination_features`` with non-negative weights (each term can
    only count the way it means), then the intercept moved so that ``threshold`` sits in the middle of
    the gap (in logit) between the lowest right and the highest wrong case. Held-out groups and the
    unconfirmed case are left out."""
    from scipy.optimize import minimize
    from megapose_core.geometric.verification import VerificationSettings, combination_features
    s = VerificationSettings()
    used = [c for c in cases if c["group"] not in HELD_OUT and not any(c["name"].startswith(u) for u in UNCONFIRMED)]
    used += [dict(zip(("depth", "coverage", "outline", "color", "hidden"), terms), right=right)
             for _, right, terms in INTENT_CASES]
    X = combination_features(*(np.array([c[k] for c in used]) for k in ("depth", "coverage", "outline", "color", "hidden")), s)
    y = np.array([c["right"] for c in used], dtype=np.float64)

    def loss(w):
        z = X @ w[1:] + w[0]
        return float(np.sum(np.logaddexp(0, z) - y * z) + l2 * np.sum(w[1:] ** 2))
    w = minimize(loss, np.zeros(6), method="L-BFGS-B", bounds=[(None, None)] + [(0, None)] * 5).x
    z = X @ w[1:] + w[0]
    low_right, high_wrong = float(z[y == 1].min()), float(z[y == 0].max())
    w[0] += np.log(threshold / (1 - threshold)) - (low_right + high_wrong) / 2
    return dict(weights=[round(float(v), 2) for v in w], gap_logit=round(low_right - high_wrong, 2),
                n_right=int(y.sum()), n_wrong=int((1 - y).sum()))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shared", type=Path, default=REPO.parent / "shared", help="the shared/ folder with data/")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "score_distributions.png")
    p.add_argument("--fit", action="store_true", help="also fit the combination's weights (printed in the JSON)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cases = lmo_cases(args.shared) + ycbv_cases(args.shared) + bundled_cases()
    plot(cases, args.out)
    right = [c["score"] for c in cases if c["right"]]
    wrong = [c["score"] for c in cases if not c["right"]]
    summary = dict(n_right=len(right), n_wrong=len(wrong), right_min=min(right), wrong_max=max(wrong),
                   n_right_below_0_3=sum(s < 0.3 for s in right), n_wrong_at_or_above_0_3=sum(s >= 0.3 for s in wrong),
                   seconds=round(time.perf_counter() - t0, 1), plot=str(args.out), cases=cases)
    if args.fit:
        summary["fit"] = fit_weights(cases)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
