"""Pipeline speed: one tracking step, a full estimate (coarse grid + refiner), peak memory; with the
geometric model on LM-O, also one tracking step of the 7 objects of the image together.

Scene: a real LM-O image and mesh (image 3 of scene 2, object 5) when the shared data folder exists
(``--data``, ``$MEGAPOSE_SHARED_DIR`` or ``../shared`` beside the checkout), else the example bundled
with the package.
"""
from __future__ import annotations

import json
import resource
import statistics
import time
from pathlib import Path

import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--model", default="auto",
                        help="'auto' (embedded default if installed, else random ResNet-34), 'default', 'random', "
                             "'geometric' (training-free RGB-D, uses the scene's depth) or an official name with "
                             "--models-dir")
    parser.add_argument("--models-dir", default=None)
    parser.add_argument("--coarse-run-dir", default=None, help="time these training runs instead of --model")
    parser.add_argument("--refiner-run-dir", default=None)
    parser.add_argument("--data", default=None, help="a shared/ folder holding data/lmo")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--so3-grid-size", type=int, default=576)
    parser.add_argument("--n-refiner-iterations", type=int, default=None,
                        help="refiner iterations (geometric: sparse ICP rounds) of the full estimate (default: "
                             "the model's, 5 for the networks)")
    parser.add_argument("--track-steps", type=int, default=30)
    parser.add_argument("--skip-estimate", action="store_true", help="only time the tracking step")
    parser.add_argument("--compile", action="store_true", help="torch.compile the backbones")


def _lmo_scene(data: str | None):
    from .node import shared_dir_candidates
    candidates = shared_dir_candidates(data)
    for c in candidates:
        if c and (Path(c) / "data/lmo/test/000002/rgb/000003.png").is_file():
            root = Path(c) / "data/lmo"
            import cv2
            rgb = cv2.imread(str(root / "test/000002/rgb/000003.png"))[:, :, ::-1].copy()
            cam = json.loads((root / "test/000002/scene_camera.json").read_text())["3"]
            gt = json.loads((root / "test/000002/scene_gt.json").read_text())["3"]
            info = json.loads((root / "test/000002/scene_gt_info.json").read_text())["3"]
            k = next(i for i, g in enumerate(gt) if g["obj_id"] == 5)
            x, y, w, h = info[k]["bbox_obj"]
            T = np.eye(4)
            T[:3, :3] = np.array(gt[k]["cam_R_m2c"]).reshape(3, 3)
            T[:3, 3] = np.array(gt[k]["cam_t_m2c"]) / 1000
            depth = (cv2.imread(str(root / "test/000002/depth/000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
                     * float(cam.get("depth_scale", 1.0)) / 1000)
            return (root / "models", "obj_000005", rgb, depth, np.array(cam["cam_K"]).reshape(3, 3),
                    (x, y, x + w, y + h), T, "lmo")
    from ..examples import bundled_example
    ex = bundled_example()
    return ex.meshes_dir, ex.label, ex.rgb, ex.frame_depth(0), ex.K, ex.box, ex.TCO, "bundled"


def _track_all_objects(meshes_dir: Path, args, threads: int) -> dict:
    """Geometric model: one tracking step of every object of LM-O image 3 that is at least 30 % visible (7),
    all in one call, from their GT poses moved by a few millimetres: ``track_objects_ms`` (median) and
    ``track_ms_per_object``."""
    from ..inference.estimator import PoseEstimator
    from .node import _lmo_frame, lmo_image3_poses
    _, rgb, depth, K, boxes = _lmo_frame(args.data)
    labels = [label for label, _ in boxes]
    previous = []
    for label, T in lmo_image3_poses(meshes_dir, labels).items():
        T[:3, 3] += [0.003, -0.002, 0.004]
        previous.append((label, T))
    est = PoseEstimator.create(meshes_dir, model="geometric", use_depth=True, labels=labels, num_threads=threads)
    times = []
    for i in range(args.track_steps + 3):
        t = time.perf_counter()
        est.track(rgb, K, previous, depth=depth, n_refiner_iterations=1)
        if i >= 3:
            times.append(time.perf_counter() - t)
    ms = 1000 * statistics.median(times)
    return {"track_objects": len(previous), "track_objects_ms": round(ms, 2),
            "track_ms_per_object": round(ms / len(previous), 2)}


def cpu_flags() -> str:
    """"avx512_bf16", "avx2" or "" (which of these the CPU has, from /proc/cpuinfo): numbers differ by CPU."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    return "avx512_bf16" if "avx512_bf16" in text else ("avx2" if "avx2" in text else "")


def run(args) -> dict:
    from ..inference.estimator import Detection, PoseEstimator
    from ..inference.runtime import configure_runtime, resolve_dtype
    from ..models.embedded import GEOMETRIC_NAME, embedded_model_installed

    threads = configure_runtime(args.threads)
    meshes_dir, label, rgb, depth, K, box, TCO_gt, scene = _lmo_scene(args.data)
    model = args.model
    if model == "auto":
        model = "default" if embedded_model_installed() else "random"
    settings = {} if args.n_refiner_iterations is None else {"n_refiner_iterations": args.n_refiner_iterations}
    est = PoseEstimator.create(meshes_dir, model=model, models_dir=args.models_dir, device=args.device,
                               labels=[label], dtype=args.dtype, num_threads=threads,
                               so3_grid_size=args.so3_grid_size, compile=args.compile,
                               coarse_run_dir=args.coarse_run_dir, refiner_run_dir=args.refiner_run_dir,
                               use_depth=model == GEOMETRIC_NAME, **settings)
    if not est.requires_depth:
        depth = None   # the networks of an RGB model would not read it
    refiner = getattr(est, "refiner_model", None)
    result = {"benchmark": "pipeline", "device": args.device, "scene": scene, "model": est.model_name,
              "backbone": refiner.backbone_str if refiner is not None else None, "threads": threads,
              "cpu": cpu_flags(),
              "dtype": ("bf16" if resolve_dtype(args.dtype, args.device) is not None else "fp32")
              if refiner is not None else None,
              "so3_grid_size": args.so3_grid_size, "compiled": bool(args.compile)}
    # Tracking: 1 refiner iteration (4 renders) + the coarse score (1 render), from a pose near GT.
    start = TCO_gt.copy()
    start[:3, 3] += [0.005, -0.004, 0.01]
    times = []
    for i in range(args.track_steps + 3):
        t = time.perf_counter()
        r = est.track(rgb, K, [(label, start)], depth=depth, n_refiner_iterations=1)[0]
        if i >= 3:   # warm-up: first calls create the oneDNN kernels and GL buffers
            times.append(time.perf_counter() - t)
    result["track_iter_ms"] = round(1000 * statistics.median(times), 2)
    result["track_iter_ms_p90"] = round(1000 * float(np.percentile(times, 90)), 2)
    result["track_hz"] = round(1.0 / statistics.median(times), 1)
    if scene == "lmo" and model == GEOMETRIC_NAME:
        result.update(_track_all_objects(meshes_dir, args, threads))
    if not args.skip_estimate:
        est.estimate(rgb, K, [Detection(label, box)], depth=depth, n_refiner_iterations=1)   # warm-up
        t = time.perf_counter()
        r = est.estimate(rgb, K, [Detection(label, box)], depth=depth)[0]
        result["estimate_s"] = round(time.perf_counter() - t, 3)
        result["coarse_s"] = round(r.timings["coarse"], 3)
        result["refiner_s"] = round(r.timings["refiner"], 3)
        if "scoring" in r.timings:
            result["scoring_s"] = round(r.timings["scoring"], 3)
        err = np.linalg.norm(r.TCO[:3, 3] - TCO_gt[:3, 3])
        result["estimate_translation_error_m"] = round(float(err), 4)
        cos = (np.trace(r.TCO[:3, :3].T @ TCO_gt[:3, :3]) - 1) / 2
        result["estimate_rotation_error_deg"] = round(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), 2)
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return result
