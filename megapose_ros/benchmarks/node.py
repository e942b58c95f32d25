"""Pose node over real topics: the node in its own process tracks one object of the bundled example, fed at
30 Hz (frames played back and forth), mode track; poses per second, input stamp -> pose latency, the
first (full estimate) latency, dropped frames and the node's RSS (``--soak-minutes``: RSS over time).

The detector is slow here on purpose: the ground-truth box comes with the first frame only (``--detections-
every N``: also every N-th frame), the other frames are tracked without detections (the node's
track_without_detections). Input QoS is best effort, as from a camera driver (``--reliable`` for reliable),
over the shared-memory transport profile of ``megapose_ros.client`` (``--builtin-transport``: Fast DDS's
defaults, which lose most large best-effort samples between processes here).

Then, with the LM-O data (``--data`` or ``../shared``), a second node on a real multi-object frame (LM-O
image 3 of scene 2, the GT boxes of the objects at least 30 % visible, sent at ``--rate-hz``):
``first_pose_s`` (first image -> first pose) and ``all_objects_s`` (-> a pose of every object); the node
estimates new objects a few per frame (``max_new_objects_per_frame``) while tracking the found ones.
``--skip-first-pose`` leaves it out.

Then, with a depth model and the LM-O data, a multi-object tracking run (:mod:`.multi_track`: the 7
objects of that frame through a moving-camera sequence; ``--multi-track-s 0`` leaves it out).
"""
from __future__ import annotations

import random
import statistics
import sys
import time

import numpy as np

from megapose_core.benchmarks.lmo_scene import lmo_frame

NS = 1_000_000_000


def add_arguments(parser) -> None:
    parser.add_argument("--duration-s", type=float, default=20.0, help="input duration (s), first frame included")
    parser.add_argument("--soak-minutes", type=float, default=0.0,
                        help="soak mode: run this long instead and report the node's RSS at start and end")
    parser.add_argument("--rate-hz", type=float, default=30.0, help="input frame rate")
    parser.add_argument("--model", default="auto",
                        help="'auto' (embedded default if installed, else random), 'default', 'random', or an "
                             "official name with --models-dir, or 'geometric' (the example's depth travels too)")
    parser.add_argument("--models-dir", default=None)
    parser.add_argument("--coarse-run-dir", default=None, help="own coarse run (with --refiner-run-dir)")
    parser.add_argument("--refiner-run-dir", default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads of the node (0 = all cores)")
    parser.add_argument("--so3-grid-size", type=int, default=576, choices=[72, 576, 4608])
    parser.add_argument("--n-refiner-iterations", type=int, default=5, help="of the first (full) estimate")
    parser.add_argument("--detections-every", type=int, default=0,
                        help="also send the box with every N-th frame (0: the first frame only)")
    parser.add_argument("--detections-timeout-s", type=float, default=0.0,
                        help="the node's detections_timeout_s (0: a frame without detections is released by the "
                             "next frame's first message)")
    parser.add_argument("--detections-wall-timeout-s", type=float, default=0.005,
                        help="the node's detections_wall_timeout_s: a tracked frame without detections is processed "
                             "this long after its image arrived (live-camera setting; negative: off, the frame then "
                             "waits for the next frame's messages)")
    parser.add_argument("--score-threshold", type=float, default=None,
                        help="the node's score_threshold (default: the node's own; 'random' weights and early "
                             "training runs score everything low, so time them with 0)")
    parser.add_argument("--no-skip-stale-frames", action="store_true",
                        help="the node's skip_stale_frames off (always process the newest frame)")
    parser.add_argument("--reliable", action="store_true", help="reliable input QoS (default best effort)")
    parser.add_argument("--builtin-transport", action="store_true",
                        help="Fast DDS built-in transports instead of megapose_ros.client's shared-memory profile")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: random in 100-199)")
    parser.add_argument("--startup-timeout-s", type=float, default=600.0)
    parser.add_argument("--data", default=None, help="a shared/ folder holding data/lmo (first-pose phase)")
    parser.add_argument("--first-pose-timeout-s", type=float, default=600.0,
                        help="longest wait for a pose of every object in the first-pose phase")
    parser.add_argument("--skip-first-pose", action="store_true",
                        help="skip the first-pose phase (LM-O image 3, several objects: first_pose_s, "
                             "all_objects_s)")
    from .multi_track import add_multi_track_arguments
    add_multi_track_arguments(parser)


def _memory_sample(node, client) -> dict:
    """The node's resident memory (VmRSS and parts, MiB) with its last reported heap_in_use_mb and
    python_blocks."""
    sample = node.memory_mb()
    for key in ("heap_in_use_mb", "python_blocks"):
        try:
            sample[key] = float(client.diagnostics.get(key, "nan"))
        except ValueError:
            sample[key] = float("nan")
    return sample


def _resolve_model(model: str) -> str:
    if model != "auto":
        return model
    from megapose_core.models.embedded import embedded_run_dirs
    return "default" if all((d / "checkpoint.pth.tar").is_file() for d in embedded_run_dirs()) else "random"


def first_pose_phase(args, model: str, use_depth: bool, local: bool) -> dict:
    """Time from the first image of a multi-object real frame to the first pose and to a pose of every
    object (the node estimating new objects a few per frame while tracking the found ones), the frame sent
    again at ``--rate-hz`` with its boxes. Without the LM-O data both are None and ``first_pose_skipped``
    says why (also on stderr)."""
    from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, restamp, ros_process_env
    scene = lmo_frame(args.data)
    if scene is None:
        reason = ("no LM-O data (data/lmo/test/000002/rgb/000003.png) under --data, $MEGAPOSE_SHARED_DIR or "
                  "../shared: first_pose_s and all_objects_s not measured")
        print(f"megapose-bench node: {reason}", file=sys.stderr)
        return {"first_pose_s": None, "all_objects_s": None, "first_pose_skipped": reason}
    meshes_dir, rgb, depth, K, boxes = scene
    labels = sorted({label for label, _ in boxes})
    domain = (args.domain_id if args.domain_id is not None else random.randint(100, 199)) + 1
    params = {"meshes_dir": str(meshes_dir), "mode": "track", "model": model, "models_dir": args.models_dir,
              "coarse_run_dir": args.coarse_run_dir, "refiner_run_dir": args.refiner_run_dir, "labels": labels,
              "so3_grid_size": args.so3_grid_size, "n_refiner_iterations": args.n_refiner_iterations,
              "device": args.device, "dtype": args.dtype, "num_threads": args.threads, "use_depth": use_depth,
              "reliable_qos": True, "diagnostics_period_s": 0.2}
    if args.score_threshold is not None:
        params["score_threshold"] = float(args.score_threshold)
    node = PoseNodeProcess(params, ros_process_env(domain, local_transport=local))
    out = {"first_pose_scene": "lmo scene 2 image 3", "first_pose_n_objects": len(boxes)}
    try:
        with PoseNodeClient(domain, reliable=True, use_depth=use_depth, name="megapose_bench_first_pose",
                            local_transport=local) as client:
            if client.wait_ready(args.startup_timeout_s) != "ready":
                raise RuntimeError(f"first-pose node not ready: {client.diagnostics.get('last_error')}")
            msgs = frame_messages(0, rgb, K, [(l, b, 1.0) for l, b in boxes], depth if use_depth else None,
                                  "camera_optical")
            t0 = time.monotonic()
            first = every = None
            k = 0
            while time.monotonic() - t0 < args.first_pose_timeout_s and every is None:
                restamp(msgs, time.time_ns())
                client.publish(msgs)
                k += 1
                time.sleep(max(0.0, t0 + k / args.rate_hz - time.monotonic()))
                counts = [(f.received_monotonic, len(f.objects)) for f in list(client.frames.values())
                          if f.detections is not None and f.detections.detections]
                if counts and first is None:
                    first = min(t for t, _ in counts) - t0
                done = [t for t, n in counts if n >= len(boxes)]
                if done:
                    every = min(done) - t0
            out["first_pose_s"] = round(first, 2) if first is not None else None
            out["all_objects_s"] = round(every, 2) if every is not None else None
    finally:
        node.stop()
    return out


def run(args) -> dict:
    from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, restamp, ros_process_env

    from megapose_core.examples import bundled_example

    ex = bundled_example()
    label = ex.label
    order = list(range(ex.n_frames)) + list(range(ex.n_frames - 2, 0, -1))  # back and forth: no jump
    boxes = [[(label, tuple(float(v) for v in o["bbox_obj"]), 1.0)]
             for f in ex.frames for o in f["objects"] if o["label"] == label]
    own_runs = bool(args.coarse_run_dir and args.refiner_run_dir)
    model = "random" if own_runs else _resolve_model(args.model)
    use_depth = model == "geometric"   # the example's depth images travel with the frames
    base = {i: frame_messages(0, ex.frame_rgb(i), ex.K, boxes[i], depth=ex.frame_depth(i) if use_depth else None,
                              frame_id="camera_optical") for i in order}
    soak = args.soak_minutes > 0
    duration_s = args.soak_minutes * 60.0 if soak else args.duration_s
    domain = args.domain_id if args.domain_id is not None else random.randint(100, 199)
    params = {"meshes_dir": str(ex.meshes_dir), "mode": "track", "model": model, "models_dir": args.models_dir,
              "coarse_run_dir": args.coarse_run_dir if own_runs else None,
              "refiner_run_dir": args.refiner_run_dir if own_runs else None, "labels": [label],
              "so3_grid_size": args.so3_grid_size, "n_refiner_iterations": args.n_refiner_iterations,
              "device": args.device, "dtype": args.dtype, "num_threads": args.threads,
              "reliable_qos": bool(args.reliable), "track_without_detections": True,
              "detections_timeout_s": args.detections_timeout_s,
              "detections_wall_timeout_s": args.detections_wall_timeout_s, "diagnostics_period_s": 0.2,
              "skip_stale_frames": not args.no_skip_stale_frames, "use_depth": use_depth}
    if args.score_threshold is not None:
        params["score_threshold"] = float(args.score_threshold)
    result = {"benchmark": "node", "scene": "bundled", "label": label, "device": args.device,
              "rate_hz": args.rate_hz, "duration_s": duration_s, "qos": "reliable" if args.reliable else "best_effort",
              "detections_every": args.detections_every, "detections_timeout_s": args.detections_timeout_s,
              "detections_wall_timeout_s": args.detections_wall_timeout_s,
              "so3_grid_size": args.so3_grid_size, "soak": soak, "score_threshold": params.get("score_threshold"),
              "skip_stale_frames": params["skip_stale_frames"]}

    local = not args.builtin_transport
    result["transport"] = "builtin" if args.builtin_transport else "shm_profile"
    node = PoseNodeProcess(params, ros_process_env(domain, local_transport=local))
    sent: list[int] = []
    rss_samples: list[tuple[float, dict]] = []  # (s since the first tracked frame, node.memory_mb() + diagnostics)
    diag: dict = {}
    try:
        client = PoseNodeClient(domain, reliable=bool(args.reliable), name="megapose_bench_player",
                                local_transport=local, use_depth=use_depth)
        try:
            t_start = time.monotonic()
            state = client.wait_ready(args.startup_timeout_s)
            result["startup_s"] = round(time.monotonic() - t_start, 2)
            if state != "ready":
                raise RuntimeError(f"the node is not ready ({state}): {client.diagnostics.get('last_error')}\n"
                                   f"{node.log_text()[-2000:]}")
            result["model"] = client.diagnostics.get("model", model)
            result["rss_mb_ready"] = round(node.rss_mb(), 1)
            # Frame 0 carries the box: resend it (best effort may lose it) until the node has seen detections.
            for _ in range(20):
                stamp = time.time_ns()
                restamp(base[order[0]], stamp)
                client.publish(base[order[0]])
                seen = client.wait_diagnostics(
                    lambda v: int(v.get("messages_received_detections", "0")) >= 1 and
                    int(v.get("messages_received_image", "0")) >= 1, 1.0)
                sent.append(stamp)
                if seen:
                    break
            period = 1.0 / args.rate_hz
            t0 = time.monotonic()
            k, next_rss = 1, t0
            while time.monotonic() - t0 < duration_s:
                target = t0 + k * period
                delay = target - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                i = order[k % len(order)]
                msgs = dict(base[i])
                if not (args.detections_every > 0 and k % args.detections_every == 0):
                    msgs.pop("detections")
                stamp = time.time_ns()
                restamp(msgs, stamp)
                client.publish(msgs)
                sent.append(stamp)
                k += 1
                if time.monotonic() >= next_rss:
                    rss_samples.append((round(time.monotonic() - t0, 1), _memory_sample(node, client)))
                    next_rss += 10.0 if soak else 1.0
            # The frames still in the node: the first estimate may outlast a short run; then wait until no
            # output came for a while (the last frame itself is never released: nothing is stamped after it).
            client.wait_for(lambda: client.frames, args.startup_timeout_s)
            quiet_s, n_seen = 2.0, -1
            while len(client.frames) != n_seen:
                n_seen = len(client.frames)
                client.wait_for(lambda: len(client.frames) != n_seen, quiet_s)
            rss_samples.append((round(time.monotonic() - t0, 1), _memory_sample(node, client)))
            client.wait_diagnostics(lambda v: True, 1.0)
            diag = dict(client.diagnostics)
            frames = {s: f for s, f in client.frames.items() if f.detections is not None}
        finally:
            client.close()
    finally:
        code, stop_s = node.stop()

    first_stamp = next((s for s in sent if s in frames), None)
    result["frames_sent"] = len(sent)
    result["frames_with_poses"] = len(frames)
    result["dropped_frames"] = len(sent) - len(frames)
    if first_stamp is not None:
        first = frames[first_stamp]
        result["estimate_latency_ms"] = round((first.received_ns - first_stamp) / 1e6, 1)
        later = sorted((f for s, f in frames.items() if s > first_stamp and f.received_ns >= first.received_ns),
                       key=lambda f: f.received_ns)
        poses = [f for f in later if f.detections.detections]
        # latency in steady state: frames sent after the first pose (those queued during the first estimate
        # are as old as it; they are counted in track_hz, not here, unless there is nothing else)
        steady = [f for f in poses if f.stamp_ns >= first.received_ns] or poses
        lat = [(f.received_ns - f.stamp_ns) / 1e6 for f in steady]
        span = (later[-1].received_ns - first.received_ns) / 1e9 if later else 0.0
        result["track_hz"] = round(len(poses) / span, 2) if span > 0 else 0.0
        result["latency_ms_median"] = round(statistics.median(lat), 1) if lat else None
        result["latency_ms_p90"] = round(float(np.percentile(lat, 90)), 1) if lat else None
        result["tracked_frames"] = len(poses)
    else:
        result.update(estimate_latency_ms=None, track_hz=0.0, latency_ms_median=None, latency_ms_p90=None,
                      tracked_frames=0)
    for key in ("estimate_steps", "track_steps", "frames_without_detections", "frames_dropped_stale",
                "frames_skipped_stale", "heap_trims",
                "messages_dropped_sync", "messages_received_image", "messages_received_detections"):
        result[f"node_{key}"] = int(diag.get(key, 0) or 0)
    for key in ("processing_s", "latency_s", "input_delay_s", "queue_wait_s"):   # the node's view of its last frame
        try:
            result[f"node_last_{key[:-2]}_ms"] = round(1000 * float(diag.get(key, "nan")), 1)
        except ValueError:
            result[f"node_last_{key[:-2]}_ms"] = None
    result["rss_mb"] = round(rss_samples[-1][1]["rss"], 1) if rss_samples else None
    if soak and rss_samples:
        # start: the first minute (a quarter of a short soak) once the node has tracked 30 s (or a quarter);
        # end: the last minute; medians of the samples (every 10 s), as the node returns free heap pages
        # every few seconds (flow.HeapTrimmer) and single samples move by a few MB with it.
        # VmRSS and its parts: anonymous (the node's heap) and shared memory (Fast DDS's shared-memory
        # segments, whose pages count once first touched: bounded by the segment sizes, see client.py);
        # and what a leak would grow: the C heap in use and the Python blocks allocated (node diagnostics).
        warm_s, span_s = min(30.0, duration_s / 4), min(60.0, duration_s / 4)
        t_end = rss_samples[-1][0]
        first = [m for t, m in rss_samples if warm_s <= t <= warm_s + span_s] or [rss_samples[0][1]]
        last = [m for t, m in rss_samples if t >= t_end - span_s] or [rss_samples[-1][1]]
        for part, prefix, digits in (("rss", "rss", 1), ("anon", "rss_anon", 1), ("shmem", "rss_shmem", 1),
                                     ("heap_in_use_mb", "heap_in_use", 2), ("python_blocks", "python_blocks", 0)):
            start, end = (statistics.median([m.get(part, float("nan")) for m in ms]) for ms in (first, last))
            name = prefix if part == "python_blocks" else f"{prefix}_mb"
            result[f"{name}_start"], result[f"{name}_end"] = round(start, digits), round(end, digits)
            result[f"{prefix}_growth{'' if part == 'python_blocks' else '_mb'}"] = round(end - start, digits)
        result["rss_samples_mb"] = [round(m["rss"], 1) for _, m in rss_samples]
    result["node_exit_code"], result["node_stop_s"] = code, round(stop_s, 2)
    result["node_log"] = str(node.log_path)
    if not args.skip_first_pose:
        result.update(first_pose_phase(args, model, use_depth, local))
    else:
        result.update(first_pose_s=None, all_objects_s=None, first_pose_skipped="--skip-first-pose")
    from .multi_track import multi_track_phase
    result.update(multi_track_phase(args, model, use_depth, local))
    return result
