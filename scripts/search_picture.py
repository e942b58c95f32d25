"""The picture of the object search without a detector in ``docs/geometric_model.md``: LM-O image 3 (real
Kinect RGB-D) searched for its 8 objects — left, the regions the search tried (support plane darkened,
each region's box), right, the poses it accepted (mesh contours, label and score).

    .venv/bin/python scripts/search_picture.py [--shared ../shared] [--out docs/search_lmo.png]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from megapose_core.estimators import create_estimator  # noqa: E402
from megapose_core.geometric.segmentation import propose_regions  # noqa: E402
from megapose_core.visualization import contour_overlay, render_full  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shared", type=Path, default=REPO.parent / "shared")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "search_lmo.png")
    args = p.parse_args(argv)
    lmo = args.shared / "data" / "lmo"
    scene = lmo / "test" / "000002"
    cam = json.loads((scene / "scene_camera.json").read_text())["3"]
    rgb = cv2.imread(str(scene / "rgb" / "000003.png"))[:, :, ::-1].copy()
    depth = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth *= cam["depth_scale"] / 1000.0
    K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
    est = create_estimator(lmo / "models", model="geometric", use_depth=True)
    found = est.search(rgb, K, depth)
    H, W = depth.shape

    seg = propose_regions(depth, K, est.search_settings.segmentation if est.search_settings else None)
    left = rgb.copy()
    support = cv2.resize(seg.support.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
    left[support] = (left[support] * 0.35).astype(np.uint8)
    tried = {tuple(p.box) for p in found.proposals}
    rng = np.random.default_rng(3)
    for region in seg.regions:
        color = tuple(int(c) for c in rng.integers(80, 256, 3))
        mask = region.image_mask((H, W))
        left[mask] = (0.55 * left[mask] + 0.45 * np.array(color)).astype(np.uint8)
        x1, y1, x2, y2 = (int(v) for v in region.box)
        cv2.rectangle(left, (x1, y1), (x2 - 1, y2 - 1), color if tuple(region.box) in tried else (90, 90, 90), 1)
    cv2.putText(left, f"{len(seg.regions)} regions, {found.n_pairs} (region, mesh) pairs tried", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)

    right = rgb.copy()
    if found.poses:
        labels = [pose.label for pose in found.poses]
        _, _, index = render_full(est.renderer, labels, np.stack([pose.TCO for pose in found.poses]), K, (H, W))
        right = contour_overlay(rgb, index)
        for k, pose in enumerate(found.poses):
            ys, xs = np.nonzero(index == k)
            if len(xs):
                cv2.putText(right, f"{pose.label[-2:]} {pose.score:.2f}", (int(xs.min()), max(12, int(ys.min()) - 3)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(right, f"{len(found.poses)} accepted (score >= 0.3) in {found.timings['total']:.1f} s", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    panel = np.concatenate((left, np.full((H, 6, 3), 255, np.uint8), right), 1)
    cv2.imwrite(str(args.out), np.ascontiguousarray(panel[:, :, ::-1]))
    print(json.dumps({"out": str(args.out), "found": [(p.label, round(p.score, 3)) for p in found.poses],
                      "timings": {k: round(v, 2) for k, v in found.timings.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
