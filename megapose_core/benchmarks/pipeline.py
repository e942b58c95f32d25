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

from .lmo_scene import lmo_frame, lmo_image3_box, lmo_image3_poses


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
    parser.add_argument("--detections", default="box", choices=["box", "none"],
                        help="none: time the object search without detections instead (geometric model, LM-O image "
                             "3 and its 8 targets): search_s (median of --search-runs) and each stage's share")
    parser.add_argument("--search-runs", type=int, default=3)


def _lmo_scene(data: str | None):
    scene = lmo_frame(data)
    if scene is not None:
        meshes_dir, rgb, depth, K, _ = scene
        label = "obj_000005"
        return (meshes_dir, label, rgb, depth, K, lmo_image3_box(meshes_dir, label),
                lmo_image3_poses(meshes_dir, [label])[label], "lmo")
    from ..examples import bundled_example
    ex = bundled_example()
    return ex.meshes_dir, ex.label, ex.rgb, ex.frame_depth(0), ex.K, ex.box, ex.TCO, "bundled"


def _track_all_objects(meshes_dir: Path, args, threads: int) -> dict:
    """Geometric model: one tracking step of every object of LM-O image 3 that is at least 30 % visible (7),
    all in one call, from their GT poses moved by a few millimetres: ``track_objects_ms`` (median) and
    ``track_ms_per_object``."""
    from ..estimators import create_estimator
    _, rgb, depth, K, boxes = lmo_frame(args.data)
    labels = [label for label, _ in boxes]
    previous = []
    for label, T in lmo_image3_poses(meshes_dir, labels).items():
        T[:3, 3] += [0.003, -0.002, 0.004]
        previous.append((label, T))
    est = create_estimator(meshes_dir, model="geometric", use_depth=True, labels=labels, num_threads=threads)
    times = []
    for i in range(args.track_steps + 3):
        t = time.perf_counter()
        est.track(rgb, K, previous, depth=depth, n_refiner_iterations=1)
        if i >= 3:
            times.append(time.perf_counter() - t)
    ms = 1000 * statistics.median(times)
    return {"track_objects": len(previous), "track_objects_ms": round(ms, 2),
            "track_ms_per_object": round(ms / len(previous), 2)}


def _search(args, threads: int) -> dict:
    """The whole-frame search of LM-O image 3 for its 8 objects (no detections): ``search_s`` (median), the
    stages' seconds and shares, and what it found against the ground truth (ADD-S < 0.1 d: right)."""
    from scipy.spatial import cKDTree

    from ..estimators import create_estimator
    from ..evaluation.bop_io import read_ply_vertices
    scene = lmo_frame(args.data)
    if scene is None:
        return {"search_skipped": "no LM-O data (--data, $MEGAPOSE_SHARED_DIR or ../shared)"}
    meshes_dir, rgb, depth, K, _ = scene
    labels = sorted(p.stem for p in meshes_dir.glob("obj_*.ply"))
    gt = lmo_image3_poses(meshes_dir, labels)
    est = create_estimator(meshes_dir, model="geometric", use_depth=True, labels=list(gt), num_threads=threads)
    est.search(rgb, K, depth)                       # warm-up: the compiled kernels load
    runs = [est.search(rgb, K, depth) for _ in range(max(1, args.search_runs))]
    totals = [r.timings["total"] for r in runs]
    mid = runs[int(np.argsort(totals)[len(totals) // 2])]
    info = json.loads((meshes_dir.parent / "models_eval" / "models_info.json").read_text())
    right = 0
    for pose in mid.poses:
        pts = read_ply_vertices(meshes_dir.parent / "models_eval" / f"{pose.label}.ply") / 1000.0
        T = gt[pose.label]
        adds = cKDTree(pts @ T[:3, :3].T + T[:3, 3]).query(pts @ pose.TCO[:3, :3].T + pose.TCO[:3, 3])[0].mean()
        right += int(adds < 0.1 * info[str(int(pose.label[4:]))]["diameter"] / 1000.0)
    stages = {k: v for k, v in mid.timings.items() if k != "total"}
    out = {"search_s": round(statistics.median(totals), 2), "search_runs": len(runs), "search_found": len(mid.poses),
           "search_right": right, "search_targets": len(gt), "search_regions": mid.n_regions,
           "search_pairs": mid.n_pairs}
    out.update({f"search_{k}_s": round(v, 3) for k, v in stages.items()})
    out.update({f"search_{k}_share": round(v / mid.timings["total"], 2) for k, v in stages.items()})
    return out


def cpu_flags() -> str:
    """"avx512_bf16", "avx2" or "" (which of these the CPU has, from /proc/cpuinfo): numbers differ by CPU."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    return "avx512_bf16" if "avx512_bf16" in text else ("avx2" if "avx2" in text else "")


def run(args) -> dict:
    from ..estimation.results import Detection
    from ..estimators import GEOMETRIC_NAME, create_estimator
    from ..models.embedded import embedded_model_installed
    from ..runtime import configure_runtime

    threads = configure_runtime(args.threads)
    if args.detections == "none":
        return {"benchmark": "pipeline", "model": "geometric", "detections": "none", "threads": threads,
                "cpu": cpu_flags(), **_search(args, threads)}
    meshes_dir, label, rgb, depth, K, box, TCO_gt, scene = _lmo_scene(args.data)
    model = args.model
    if model == "auto":
        model = "default" if embedded_model_installed() else "random"
    settings = {} if args.n_refiner_iterations is None else {"n_refiner_iterations": args.n_refiner_iterations}
    est = create_estimator(meshes_dir, model=model, models_dir=args.models_dir, device=args.device,
                               labels=[label], dtype=args.dtype, num_threads=threads,
                               so3_grid_size=args.so3_grid_size, compile=args.compile,
                               coarse_run_dir=args.coarse_run_dir, refiner_run_dir=args.refiner_run_dir,
                               use_depth=model == GEOMETRIC_NAME, **settings)
    if not est.requires_depth:
        depth = None   # the networks of an RGB model would not read it
    facts = est.describe()
    result = {"benchmark": "pipeline", "device": args.device, "scene": scene, "model": est.model_name,
              "backbone": facts.get("backbone"), "threads": threads, "cpu": cpu_flags(), "dtype": facts.get("dtype"),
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
