"""``megapose-infer EXAMPLE_DIR``: MegaPose on one image laid out like the official examples.

EXAMPLE_DIR holds ``image_rgb.png``, optional ``image_depth.png`` (uint16, mm), ``camera_data.json``
(``{"K": 3x3, "resolution": [h, w]}``), ``inputs/object_data.json`` (``[{"label", "bbox_modal":
[x1, y1, x2, y2]}]``) and ``meshes/<label>/<mesh>.ply|obj`` (or ``meshes/<label>.ply``). It writes
``outputs/object_data.json`` (``[{"label", "TWO": [[qx, qy, qz, qw], [tx, ty, tz]]}]``, metres, the
camera as world frame — the official format) and ``visualizations/{contour_overlay,mesh_overlay,
all_results}.png``. ``--detections none`` needs no ``inputs/object_data.json``: the model searches the image
for every mesh of ``meshes/`` (``--max-instances`` each; needs ``--depth`` and the geometric model).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ..openmp_env import prefer_short_openmp_spin


def read_example(example_dir: Path, use_depth: bool, with_detections: bool = True):
    """(rgb [H, W, 3] uint8, depth [H, W] metres or None, K [3, 3], detections list; [] without them)."""
    from ..estimation.results import Detection
    rgb_path = example_dir / "image_rgb.png"
    if not rgb_path.is_file():
        raise ValueError(f"{rgb_path} not found: EXAMPLE_DIR must hold image_rgb.png (official example layout)")
    bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {rgb_path}")
    rgb = bgr[:, :, ::-1].copy()
    camera = json.loads((example_dir / "camera_data.json").read_text())
    K = np.asarray(camera["K"], dtype=np.float64).reshape(3, 3)
    if "resolution" in camera and tuple(camera["resolution"]) != rgb.shape[:2]:
        raise ValueError(f"camera_data.json resolution {camera['resolution']} != image size {list(rgb.shape[:2])}")
    depth = None
    if use_depth:
        depth_path = example_dir / "image_depth.png"
        if not depth_path.is_file():
            raise ValueError(f"--depth given but {depth_path} does not exist")
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    if not with_detections:
        return rgb, depth, K, []
    objects = json.loads((example_dir / "inputs" / "object_data.json").read_text())
    detections = [Detection(o["label"], tuple(float(v) for v in o["bbox_modal"]), o.get("score")) for o in objects]
    return rgb, depth, K, detections


def pose_to_official(TCO: np.ndarray) -> list:
    """[4, 4] → [[qx, qy, qz, qw], [tx, ty, tz]] (official ``transform_to_list``)."""
    import torch
    from ..geometry.rotations import rotmat_to_quat
    q = rotmat_to_quat(torch.as_tensor(TCO[:3, :3], dtype=torch.float64)).tolist()
    return [q, [float(v) for v in TCO[:3, 3]]]


def main(argv: list[str] | None = None) -> int:
    prefer_short_openmp_spin()  # before torch loads (see megapose_core.openmp_env)
    parser = argparse.ArgumentParser(prog="megapose-infer", description=__doc__.splitlines()[0])
    parser.add_argument("example_dir", type=Path)
    parser.add_argument("--model", default="default",
                        help="'default' (embedded; with --depth and none installed: 'geometric'), 'geometric' "
                             "(training-free RGB-D, needs --depth), 'random' (smoke test), or an official "
                             "megapose-1.0-* name")
    parser.add_argument("--models-dir", type=Path, default=None, help="folder of the official run folders")
    parser.add_argument("--coarse-run-dir", type=Path, default=None, help="a coarse training run folder")
    parser.add_argument("--refiner-run-dir", type=Path, default=None, help="a refiner training run folder")
    parser.add_argument("--depth", action="store_true", help="read image_depth.png (RGB-D models, ICP)")
    parser.add_argument("--detections", default="file", choices=["file", "none"],
                        help="file: inputs/object_data.json; none: no detections, the model finds the meshes itself "
                             "(needs --depth and --model geometric)")
    parser.add_argument("--max-instances", type=int, default=1, help="--detections none: objects per mesh at most")
    parser.add_argument("--mesh-units", default="mm", choices=["mm", "cm", "m"])
    parser.add_argument("--so3-grid-size", type=int, default=None, choices=[72, 512, 576, 4608])
    parser.add_argument("--n-refiner-iterations", type=int, default=None)
    parser.add_argument("--n-pose-hypotheses", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)

    from ..estimators import create_estimator
    from ..visualization import contour_overlay, mesh_overlay, pose_overlay_panel, render_full

    example_dir = args.example_dir
    search = args.detections == "none"
    if search and not args.depth:
        print("megapose-infer: --detections none finds the objects in the depth image: give --depth", file=sys.stderr)
        return 2
    try:
        rgb, depth, K, detections = read_example(example_dir, args.depth, with_detections=not search)
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        print(f"megapose-infer: {exc}", file=sys.stderr)
        return 2
    settings = {k: v for k, v in dict(so3_grid_size=args.so3_grid_size, n_refiner_iterations=args.n_refiner_iterations,
                                      n_pose_hypotheses=args.n_pose_hypotheses).items() if v is not None}
    settings["progress"] = True
    t0 = time.perf_counter()
    if bool(args.coarse_run_dir) != bool(args.refiner_run_dir):
        print("megapose-infer: give both --coarse-run-dir and --refiner-run-dir", file=sys.stderr)
        return 2
    # Run folders, when given, replace --model (create_estimator).
    from ..estimation.errors import DepthRequired
    from ..models.embedded import EmbeddedModelMissing
    try:
        estimator = create_estimator(example_dir / "meshes", mesh_units=args.mesh_units, model=args.model,
                                     models_dir=args.models_dir, device=args.device, use_depth=args.depth,
                                     dtype=args.dtype, num_threads=args.threads,
                                     coarse_run_dir=args.coarse_run_dir, refiner_run_dir=args.refiner_run_dir,
                                     **settings)
    except (DepthRequired, EmbeddedModelMissing) as exc:
        print(f"megapose-infer: {exc}", file=sys.stderr)
        return 2
    if search and not estimator.can_search:
        print(f"megapose-infer: model {estimator.model_name!r} cannot find objects without detections "
              "(use --model geometric)", file=sys.stderr)
        return 2
    print(f"[megapose-infer] model {estimator.model_name}, "
          + ("no detections: searching for " + ", ".join(estimator.labels) if search else
             f"{len(detections)} detection(s)") + f", loaded in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if search:
        found = estimator.search(rgb, K, depth, {label: args.max_instances for label in estimator.labels})
        results = found.poses
        print(f"[megapose-infer] search: {len(results)} found of {found.n_pairs} (region, mesh) pairs tried in "
              f"{found.timings['total']:.1f} s", file=sys.stderr)
    else:
        results = estimator.estimate(rgb, K, detections, depth=depth)
    out_dir = example_dir / "outputs"
    out_dir.mkdir(parents=True, exist_ok=True)
    records = []
    for r in results:
        if r.ok:
            records.append({"label": r.label, "TWO": pose_to_official(r.TCO), "score": r.score,
                            "coarse_score": r.coarse_score})
        else:
            print(f"[megapose-infer] skipped {r.label}: {r.error}", file=sys.stderr)
    (out_dir / "object_data.json").write_text(json.dumps(records, indent=2))
    good = [r for r in results if r.ok]
    vis_dir = example_dir / "visualizations"
    vis_dir.mkdir(exist_ok=True)
    if good:
        labels = [r.label for r in good]
        TCO = np.stack([r.TCO for r in good])
        render_rgb, _, index = render_full(estimator.renderer, labels, TCO, K, rgb.shape[:2])
        cv2.imwrite(str(vis_dir / "contour_overlay.png"), contour_overlay(rgb, index)[:, :, ::-1])
        cv2.imwrite(str(vis_dir / "mesh_overlay.png"), mesh_overlay(rgb, render_rgb, index)[:, :, ::-1])
        panel = pose_overlay_panel(rgb, estimator.renderer, labels, TCO, K, [r.box for r in good],
                                   [f"{r.label} {r.score:.2f}" for r in good])
        cv2.imwrite(str(vis_dir / "all_results.png"), panel[:, :, ::-1])
    timing = good[0].timings if good else {}
    print(f"[megapose-infer] wrote {out_dir / 'object_data.json'} ({len(records)} pose(s)) and {vis_dir}/; "
          + ", ".join(f"{k} {v:.2f} s" for k, v in timing.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
