"""``megapose-demo``: the main job. The pose node, in its own process, tracks the objects of the bundled
example (16 frames of a camera orbit around held-out synthetic objects, with ground truth) over real ROS
topics; this process plays the camera and the detector (the ground-truth boxes of every frame) and
collects the poses.

Writes to ``--out`` (default ``./megapose_demo_out``): ``poses.json`` (per frame: stamp, and per object
label, track id, TCO, score and, against the ground truth, the translation error in mm and the rotation
error in degrees), ``overlay_<frame>.png`` (input with the boxes | pose contours | rendered objects) and
``node.log``; prints a short summary. Needs nothing outside the package.

ROS: the node and this process discover each other on loopback only, in domain ``--domain-id``
(default: a random one in 100-199, so the demo never talks to another ROS graph).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_OUT = "./megapose_demo_out"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="megapose-demo", description=__doc__.splitlines()[0].strip("`"))
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--model", default="default",
                   help="'default' (the embedded model; while it is not installed, the training-free RGB-D model "
                        "'geometric' on the example's depth, with a notice), 'geometric', 'random' / "
                        "'random:<backbone>' (random weights, smoke test) or an official name with --models-dir")
    p.add_argument("--models-dir", default=None, help="folder of the official megapose-1.0-* run folders")
    p.add_argument("--coarse-run-dir", default=None, help="own coarse training run (with --refiner-run-dir)")
    p.add_argument("--refiner-run-dir", default=None, help="own refiner training run (with --coarse-run-dir)")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames (default: all)")
    p.add_argument("--labels", nargs="+", default=None, help="only these objects (default: all of frame 0)")
    p.add_argument("--so3-grid-size", type=int, default=576, choices=[72, 576, 4608])
    p.add_argument("--n-refiner-iterations", type=int, default=5, help="refiner iterations of a full estimate")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16"])
    p.add_argument("--num-threads", type=int, default=0, help="torch threads of the node (0 = all cores)")
    p.add_argument("--timeout-s", type=float, default=600.0, help="longest wait for the node, per frame")
    p.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: random in 100-199)")
    p.add_argument("--no-overlays", action="store_true", help="do not write the overlay images")
    p.add_argument("--depth", action="store_true",
                   help="also send the example's depth images (always on for 'geometric')")
    p.add_argument("--no-detector", action="store_true",
                   help="send no detections: the node finds the objects in the depth image itself "
                        "(detections_source depth; the geometric model)")
    p.add_argument("--json", action="store_true",
                   help="print the summary as one JSON object on the last line (median_err_mm, median_err_deg, "
                        "track_hz, first_frame_s, ...)")
    return p


def resolve_model(model: str) -> tuple[str, str | None]:
    """(model to run, notice or None): 'default' becomes 'geometric' (the bundled example has depth) while
    no trained default model is installed."""
    from megapose_core.estimators import resolve_model as resolve
    choice = resolve(model, use_depth=True)
    if not choice.note:
        return model, None
    return choice.name, f"NOTICE: {choice.note}; it uses the example's depth images."


def pose_errors(TCO: np.ndarray, TCO_gt: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) of one pose against the ground truth (no symmetries)."""
    from megapose_core.evaluation.pose_errors import re, te
    return (float(te(TCO[:3, 3] * 1000, TCO_gt[:3, 3] * 1000)[0]),
            float(re(TCO[:3, :3], TCO_gt[:3, :3])[0]))


def _median(values):
    return round(float(statistics.median(values)), 2) if values else None


def write_overlays(out: Path, ex, records: list[dict], rgbs: dict[int, np.ndarray]) -> int:
    """overlay_<frame>.png per frame with poses: input + GT boxes | contours | rendered objects."""
    import cv2

    from megapose_core.meshes import MeshDatabase
    from megapose_core.rendering import Renderer
    from megapose_core.visualization import pose_overlay_panel
    labels = sorted({o["label"] for r in records for o in r["objects"]})
    if not labels:
        return 0
    renderer = Renderer(MeshDatabase.from_folder(ex.meshes_dir, labels=labels))
    n = 0
    for r in records:
        objs = r["objects"]
        i = r["frame"]
        gt = {o["label"]: o for o in ex.frames[i]["objects"]}
        panel = pose_overlay_panel(
            rgbs[i], renderer, [o["label"] for o in objs],
            np.stack([np.asarray(o["TCO"]) for o in objs]) if objs else np.zeros((0, 4, 4)), ex.K,
            boxes=[gt[o["label"]]["bbox_obj"] if o["label"] in gt else None for o in objs],
            captions=[f"{o['label']} {o['score']:.2f}" for o in objs])
        cv2.imwrite(str(out / f"overlay_{i:06d}.png"), np.ascontiguousarray(panel[:, :, ::-1]))
        n += 1
    return n


def run(args) -> int:
    from megapose_core.examples import bundled_example
    from megapose_ros.client import PoseNodeClient, PoseNodeProcess, environment_problem, ros_process_env

    problem = environment_problem()
    if problem:
        print(f"megapose-demo: {problem}", file=sys.stderr)
        return 2

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ex = bundled_example()
    n_frames = ex.n_frames if args.frames is None else max(1, min(args.frames, ex.n_frames))
    labels = args.labels or [o["label"] for o in ex.frames[0]["objects"]]
    own_runs = bool(args.coarse_run_dir or args.refiner_run_dir)
    if own_runs and not (args.coarse_run_dir and args.refiner_run_dir):
        print("give both --coarse-run-dir and --refiner-run-dir", file=sys.stderr)
        return 2
    model, notice = (args.model, None) if own_runs else resolve_model(args.model)
    if notice:
        print(notice, flush=True)
    if args.no_detector and model != "geometric":
        print("--no-detector: the node finds the objects with the geometric model (--model geometric or default)",
              file=sys.stderr)
        return 2
    use_depth = bool(args.depth or model == "geometric")
    domain = args.domain_id if args.domain_id is not None else random.randint(100, 199)
    params = {"meshes_dir": str(ex.meshes_dir), "mesh_units": "mm", "mode": "track", "model": model,
              "models_dir": args.models_dir, "coarse_run_dir": args.coarse_run_dir,
              "refiner_run_dir": args.refiner_run_dir, "labels": labels, "so3_grid_size": args.so3_grid_size,
              "n_refiner_iterations": args.n_refiner_iterations, "device": args.device, "dtype": args.dtype,
              "num_threads": args.num_threads, "reliable_qos": True, "diagnostics_period_s": 0.5,
              "use_depth": use_depth,
              # every object of frame 0 at once: the demo waits for each frame's poses before the next
              "max_new_objects_per_frame": 0,
              "detections_source": "depth" if args.no_detector else "topic"}
    if model.startswith("random"):  # random weights give meaningless scores: keep the tracks instead of re-estimating
        params.update(score_threshold=0.0, reinit_iou_threshold=0.0)
    print(f"megapose-demo: {n_frames} frames of the bundled example, objects {', '.join(labels)}, "
          f"model {model if not own_runs else 'from run folders'}, ROS domain {domain} (loopback)", flush=True)

    node = PoseNodeProcess(params, ros_process_env(domain), log_path=out / "node.log")
    records, rgbs = [], {}
    t_first = t_track_start = t_end = None
    diag: dict = {}
    try:
        client = PoseNodeClient(domain, reliable=True, use_depth=use_depth, name="megapose_demo_player",
                                detections=not args.no_detector)
        try:
            state = client.wait_ready(args.timeout_s)
            if state != "ready":
                print(f"the node is not ready ({state}): {client.diagnostics.get('last_error', '')}; "
                      f"see {out / 'node.log'}", file=sys.stderr)
                return 1
            for i in range(n_frames):
                rgb = ex.frame_rgb(i)
                rgbs[i] = rgb
                boxes = [(o["label"], tuple(float(v) for v in o["bbox_obj"]), 1.0)
                         for o in ex.frames[i]["objects"] if o["label"] in labels]
                if args.no_detector:
                    boxes = None
                if i == 0:
                    print("frame  0: " + ("no detections: the node searches the depth image for the meshes"
                                          if args.no_detector else
                                          f"full estimate of {len(boxes)} object(s), {args.so3_grid_size} coarse "
                                          "hypotheses each") + " (the slow step; the later frames are tracked)...",
                          flush=True)
                t_send = time.monotonic()
                stamp = time.time_ns()
                client.publish_frame(stamp, rgb, ex.K, boxes, depth=ex.frame_depth(i) if use_depth else None,
                                     frame_id="camera_optical")
                result = client.wait_frame(stamp, args.timeout_s)
                if args.no_detector and i == 0:
                    # Frame 0 goes to the node's background search: wait for it, then send frame 0 again.
                    client.wait_diagnostics(lambda v: int(v.get("search_runs", 0)) >= 1, args.timeout_s)
                    stamp = time.time_ns()
                    client.publish_frame(stamp, rgb, ex.K, None, depth=ex.frame_depth(i), frame_id="camera_optical")
                    result = client.wait_frame(stamp, args.timeout_s)
                now = time.monotonic()
                if i == 0:
                    t_first = now - t_send
                    t_track_start = now
                t_end = now
                if result is None:
                    print(f"frame {i}: no output within {args.timeout_s:.0f} s", file=sys.stderr)
                    continue
                gt = {o["label"]: np.asarray(o["TCO"], dtype=np.float64) for o in ex.frames[i]["objects"]}
                objs = []
                for o in result.objects:
                    rec = {"label": o["label"], "id": o["id"], "score": round(o["score"], 4),
                           "TCO": np.round(o["TCO"], 6).tolist()}
                    if o["label"] in gt:
                        e_t, e_r = pose_errors(o["TCO"], gt[o["label"]])
                        rec["translation_error_mm"], rec["rotation_error_deg"] = round(e_t, 2), round(e_r, 2)
                    objs.append(rec)
                records.append({"frame": i, "stamp": {"sec": stamp // 1_000_000_000,
                                                      "nanosec": stamp % 1_000_000_000},
                                "latency_ms": round((result.received_ns - stamp) / 1e6, 1), "objects": objs})
                print(f"frame {i:2d}: " + ", ".join(
                    f"{o['label']} score {o['score']:.2f}" + (f" err {o['translation_error_mm']:.0f} mm "
                                                             f"{o['rotation_error_deg']:.0f} deg"
                                                             if "translation_error_mm" in o else "")
                    for o in objs), flush=True)
            if records:  # the diagnostics of the last processed frame
                last = records[-1]["stamp"]
                last_ns = str(last["sec"] * 1_000_000_000 + last["nanosec"])
                client.wait_diagnostics(lambda v: v.get("last_frame_stamp_ns") == last_ns, 5.0)
            diag = dict(client.diagnostics)
        finally:
            client.close()
    finally:
        code, stop_s = node.stop()
    if code != 0:
        print(f"the node exited with code {code}; see {out / 'node.log'}", file=sys.stderr)

    errors_t = [o["translation_error_mm"] for r in records for o in r["objects"] if "translation_error_mm" in o]
    errors_r = [o["rotation_error_deg"] for r in records for o in r["objects"] if "rotation_error_deg" in o]
    n_tracked = len(records) - (1 if records and records[0]["frame"] == 0 else 0)
    track_hz = n_tracked / (t_end - t_track_start) if n_tracked and t_end > t_track_start else None
    summary = {
        "model": diag.get("model", model), "labels": labels, "frames_sent": n_frames, "frames_with_poses": len(records),
        "poses": sum(len(r["objects"]) for r in records),
        "median_translation_error_mm": _median(errors_t), "median_rotation_error_deg": _median(errors_r),
        "first_frame_s": round(t_first, 3) if t_first is not None else None,
        "track_hz": round(track_hz, 2) if track_hz else None,
        "estimate_steps": int(diag.get("estimate_steps", 0) or 0), "track_steps": int(diag.get("track_steps", 0) or 0),
        "node_exit_code": code, "node_stop_s": round(stop_s, 2), "notice": notice, "use_depth": use_depth,
    }
    (out / "poses.json").write_text(json.dumps({"summary": summary, "K": ex.K.tolist(), "frames": records},
                                               indent=1))
    n_overlays = 0 if args.no_overlays else write_overlays(out, ex, records, rgbs)
    print(f"\n{summary['frames_with_poses']}/{n_frames} frames, {summary['poses']} poses; median error "
          f"{summary['median_translation_error_mm']} mm, {summary['median_rotation_error_deg']} deg; first frame "
          f"(full estimate) {summary['first_frame_s']} s, then {summary['track_hz']} Hz "
          f"({summary['estimate_steps']} estimate / {summary['track_steps']} track steps)"
          + (" [random weights: errors are not meaningful]" if model.startswith("random") else ""))
    print(f"wrote {out / 'poses.json'}" + (f" and {n_overlays} overlays" if n_overlays else ""))
    if args.json:
        print(json.dumps({"median_err_mm": summary["median_translation_error_mm"],
                          "median_err_deg": summary["median_rotation_error_deg"], **summary}))
    return 0 if len(records) == n_frames and code == 0 else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
