"""Node benchmark, multi-object tracking run: the node (mode track) follows the objects of LM-O image 3 of
scene 2 that are at least 30 % visible (7) through a moving-camera sequence made from that real RGB-D frame
(:mod:`megapose_core.benchmarks.moving_camera`), sent at ``--rate-hz`` for ``--multi-track-s`` seconds. The GT boxes come with the
first frame only; the node estimates every object on it (``max_new_objects_per_frame`` 0) and tracks them
all from the second frame on.

Reported: ``multi_track_hz`` (object poses received per second / number of objects), ``multi_latency_ms``
(median input stamp → poses, frames sent after the first poses), ``multi_frames_incomplete`` (frames after
the first with fewer poses than objects), and the median / 90th percentile tracking error against the
sequence's ground truth (symmetry-aware: the object's BOP symmetry nearest to the estimate): that error
holds the first full estimate's error and the offset between LM-O's GT poses and its depth (a few mm). The
tracking drift alone: ``multi_drift_*``, the error against the first poses moved by the known camera
motion since their frame.
"""
from __future__ import annotations

import json
import random
import statistics
import time

import numpy as np

NS = 1_000_000_000


def add_multi_track_arguments(parser) -> None:
    parser.add_argument("--multi-track-s", type=float, default=12.0,
                        help="multi-object tracking run: input duration (s); 0 leaves it out")
    parser.add_argument("--multi-track-period-s", type=float, default=2.0,
                        help="period of the camera's sway in the multi-object sequence (s)")
    parser.add_argument("--multi-track-search", action="store_true",
                        help="no boxes at all: the node finds the objects itself (detections_source depth) and "
                             "searches again in the background all along (search_period_s 0.5): the tracking "
                             "rate while a search runs")


def _pose_error(TCO: np.ndarray, T_gt: np.ndarray, sym_R: np.ndarray, sym_t_m: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) against the symmetric copy of T_gt nearest in rotation."""
    R_gt = T_gt[:3, :3] @ sym_R                                       # [S, 3, 3]
    t_gt = T_gt[:3, 3] + sym_t_m @ T_gt[:3, :3].T                     # [S, 3]
    cos = (np.einsum("ij,sij->s", TCO[:3, :3], R_gt) - 1) / 2
    angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    s = int(np.argmin(angles))
    return float(1000 * np.linalg.norm(TCO[:3, 3] - t_gt[s])), float(angles[s])


def multi_track_phase(args, model: str, use_depth: bool, local: bool) -> dict:
    """The run of the module docstring; {"multi_track_skipped": why} when it cannot run."""
    if getattr(args, "multi_track_s", 0) <= 0:
        return {}
    if not use_depth:
        return {"multi_track_skipped": "needs a depth model (--model geometric): the sequence's motion is "
                                       "made from the depth"}
    from megapose_core.benchmarks.lmo_scene import lmo_frame, lmo_image3_poses
    from megapose_core.benchmarks.moving_camera import moving_camera_sequence
    from megapose_core.evaluation.symmetries import symmetry_transformations
    from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, restamp, ros_process_env
    scene = lmo_frame(args.data)
    if scene is None:
        return {"multi_track_skipped": "no LM-O data (--data, $MEGAPOSE_SHARED_DIR or ../shared)"}
    meshes_dir, rgb, depth, K, boxes = scene
    labels = [label for label, _ in boxes]
    if len(set(labels)) != len(labels):
        return {"multi_track_skipped": "a label appears twice in the frame"}
    poses = lmo_image3_poses(meshes_dir, labels)
    infos = json.loads((meshes_dir / "models_info.json").read_text())
    symmetries = {}
    for label in labels:
        sym_R, sym_t = symmetry_transformations(infos[str(int(label.split("_")[1]))])
        symmetries[label] = (sym_R, np.asarray(sym_t).reshape(-1, 3) / 1000)

    rate = args.rate_hz
    period = args.multi_track_period_s
    n_seq = max(2, int(round(period * rate)))                        # one period, looped
    t = time.monotonic()
    frames = moving_camera_sequence(rgb, depth, K, poses, n_seq, rate, period_s=period)
    out = {"multi_scene": "lmo scene 2 image 3, moving camera", "multi_n_objects": len(labels),
           "multi_rate_hz": rate, "multi_duration_s": args.multi_track_s, "multi_sway_period_s": period,
           "multi_sequence_build_s": round(time.monotonic() - t, 1)}
    search = bool(getattr(args, "multi_track_search", False))
    dets = None if search else [(label, box, 1.0) for label, box in boxes]
    messages = [frame_messages(0, f.rgb, K, dets if i == 0 else None, f.depth, "camera_optical")
                for i, f in enumerate(frames)]
    domain = (args.domain_id if args.domain_id is not None else random.randint(100, 199)) + 2
    params = {"meshes_dir": str(meshes_dir), "mode": "track", "model": model, "labels": sorted(labels),
              "so3_grid_size": args.so3_grid_size, "n_refiner_iterations": args.n_refiner_iterations,
              "device": args.device, "num_threads": args.threads, "use_depth": True,
              "reliable_qos": bool(args.reliable), "track_without_detections": True, "max_new_objects_per_frame": 0,
              "detections_timeout_s": args.detections_timeout_s,
              "detections_wall_timeout_s": args.detections_wall_timeout_s, "diagnostics_period_s": 0.5,
              "skip_stale_frames": not args.no_skip_stale_frames}
    if search:
        params.update(detections_source="depth", search_period_s=0.5)
        out["multi_detections_source"] = "depth"
    if args.score_threshold is not None:
        params["score_threshold"] = float(args.score_threshold)
    node = PoseNodeProcess(params, ros_process_env(domain, local_transport=local))
    sent: dict[int, int] = {}                                        # stamp → sequence index
    try:
        with PoseNodeClient(domain, reliable=bool(args.reliable), use_depth=True, name="megapose_bench_multi",
                            local_transport=local, detections=not search) as client:
            if client.wait_ready(args.startup_timeout_s) != "ready":
                raise RuntimeError(f"multi-track node not ready: {client.diagnostics.get('last_error')}")
            # Frame 0 carries the boxes: resend it (best effort may lose it) until the node has them.
            for _ in range(0 if search else 20):
                stamp = time.time_ns()
                restamp(messages[0], stamp)
                client.publish(messages[0])
                sent[stamp] = 0
                if client.wait_diagnostics(lambda v: int(v.get("messages_received_detections", "0")) >= 1, 1.0):
                    break
            t0 = time.monotonic()
            k = 1
            while time.monotonic() - t0 < args.multi_track_s:
                delay = t0 + k / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                i = k % n_seq
                stamp = time.time_ns()
                msgs = {key: m for key, m in messages[i].items() if key != "detections"}
                restamp(msgs, stamp)
                client.publish(msgs)
                sent[stamp] = i
                k += 1
            quiet_s, n_seen = 2.0, -1
            while len(client.frames) != n_seen:
                n_seen = len(client.frames)
                client.wait_for(lambda: len(client.frames) != n_seen, quiet_s)
            client.wait_diagnostics(lambda v: True, 1.0)
            diag = dict(client.diagnostics)
            results = {s: f for s, f in client.frames.items() if f.detections is not None and s in sent}
    finally:
        code, _ = node.stop()

    with_poses = sorted((f for f in results.values() if f.detections.detections), key=lambda f: f.received_ns)
    out["multi_frames_sent"] = len(sent)
    out["multi_node_exit_code"] = code
    if not with_poses:
        out.update(multi_track_hz=0.0, multi_latency_ms=None, multi_error="no poses")
        return out
    first = with_poses[0]
    out["multi_first_poses_latency_ms"] = round((first.received_ns - first.stamp_ns) / 1e6, 1)
    out["multi_first_poses_objects"] = len(first.objects)
    later = [f for f in with_poses[1:] if f.stamp_ns > first.stamp_ns]
    steady = [f for f in later if f.stamp_ns >= first.received_ns] or later
    n_poses = sum(len(f.objects) for f in later)
    span = (later[-1].received_ns - first.received_ns) / NS if later else 0.0
    tracked = {o["label"] for f in later for o in f.objects} or set(labels)
    out["multi_objects_tracked"] = len(tracked)
    out["multi_track_hz"] = round(n_poses / span / len(tracked), 2) if span > 0 else 0.0
    out["multi_frames_hz"] = round(len(later) / span, 2) if span > 0 else 0.0
    lat = [(f.received_ns - f.stamp_ns) / 1e6 for f in steady]
    out["multi_latency_ms"] = round(statistics.median(lat), 1) if lat else None
    out["multi_latency_ms_p90"] = round(float(np.percentile(lat, 90)), 1) if lat else None
    out["multi_frames_incomplete"] = sum(1 for f in later if len({o["label"] for o in f.objects}) < len(tracked))
    out["multi_frames_tracked"] = len(later)
    t_err, r_err, t_drift, r_drift = [], [], [], []
    per_object: dict[str, list[float]] = {label: [] for label in labels}
    start = {o["label"]: np.asarray(o["TCO"]) for o in first.objects}
    start_motion_inv = np.linalg.inv(frames[sent[first.stamp_ns]].camera_motion)
    identity = (np.eye(3)[None], np.zeros((1, 3)))
    for f in later:
        frame = frames[sent[f.stamp_ns]]
        for o in f.objects:
            if o["label"] in frame.poses:
                te, re = _pose_error(np.asarray(o["TCO"]), frame.poses[o["label"]], *symmetries[o["label"]])
                t_err.append(te)
                r_err.append(re)
                per_object[o["label"]].append(te)
            if o["label"] in start:
                expected = frame.camera_motion @ start_motion_inv @ start[o["label"]]
                td, rd = _pose_error(np.asarray(o["TCO"]), expected, *identity)
                t_drift.append(td)
                r_drift.append(rd)
    if t_drift:
        out["multi_drift_mm_median"] = round(statistics.median(t_drift), 2)
        out["multi_drift_deg_median"] = round(statistics.median(r_drift), 2)
        out["multi_drift_mm_p90"] = round(float(np.percentile(t_drift, 90)), 2)
    if t_err:
        out["multi_error_mm_median"] = round(statistics.median(t_err), 2)
        out["multi_error_deg_median"] = round(statistics.median(r_err), 2)
        out["multi_error_mm_p90"] = round(float(np.percentile(t_err, 90)), 2)
        out["multi_error_deg_p90"] = round(float(np.percentile(r_err, 90)), 2)
        out["multi_error_mm_median_per_object"] = {l: round(statistics.median(v), 1) for l, v in per_object.items() if v}
    for key in ("track_steps", "estimate_steps", "frames_skipped_stale", "frames_dropped_stale", "search_runs"):
        out[f"multi_node_{key}"] = int(float(diag.get(key, 0) or 0))
    return out
