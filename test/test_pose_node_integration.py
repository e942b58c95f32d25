"""The installed pose node with real networks (small random ResNet-18 runs) on real LM-O images, as its
own process, over real DDS on loopback; this test process plays the camera and the detector.

One node run covers: estimate then refiner-only tracking, a frame without detections (tracked objects
only), an object lost after lost_after_frames, its re-initialisation, ~/reset, every kind of bad input
(each followed by good frames), and a clean SIGINT exit. A second node with a missing meshes folder runs
beside it (own domain) and must stay up and answer. Bounded: about a minute on a loaded 2-core CPU.
"""
import json
import math
import random
import signal
import time

import cv2
import numpy as np
import pytest

from ros_helpers import REPO

from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, ros_process_env

NODE_EXE = REPO / "install" / "megapose_ros" / "lib" / "megapose_ros" / "pose_node"
SCENE = ("test", "000002")
A, B = "obj_000005", "obj_000008"
FRAME_ID = "lmo_camera"
WAIT_S = 90.0  # per frame: a full estimate of 72 hypotheses takes ~5-10 s here, more under load


def lmo_frames(lmo_dir, n):
    """The first n images of LM-O test scene 2: (rgb, K, depth metres, {label: (x1, y1, x2, y2)} of A and B)."""
    scene = lmo_dir.joinpath(*SCENE)
    cams = json.loads((scene / "scene_camera.json").read_text())
    gts = json.loads((scene / "scene_gt.json").read_text())
    infos = json.loads((scene / "scene_gt_info.json").read_text())
    ids = sorted(int(p.stem) for p in (scene / "rgb").glob("*.png"))[:n]
    # The shared copy holds one depth image (of image 3); the RGB networks do not read depth, the node
    # only checks it (use_depth), so every frame gets that one.
    depth_id = min(int(p.stem) for p in (scene / "depth").glob("*.png"))
    depth = cv2.imread(str(scene / "depth" / f"{depth_id:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth *= cams[str(depth_id)].get("depth_scale", 1.0) / 1000.0
    frames = []
    for i in ids:
        rgb = cv2.imread(str(scene / "rgb" / f"{i:06d}.png"))[:, :, ::-1].copy()
        cam = cams[str(i)]
        boxes = {}
        for gt, info in zip(gts[str(i)], infos[str(i)]):
            label = f"obj_{gt['obj_id']:06d}"
            if label in (A, B):
                x, y, w, h = info["bbox_obj"]
                boxes[label] = (float(x), float(y), float(x + w), float(y + h))
        assert set(boxes) == {A, B}, (i, boxes)
        frames.append((rgb, np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3), depth, boxes))
    return frames


def node_params(meshes_dir, runs, **extra):
    return {"meshes_dir": str(meshes_dir), "coarse_run_dir": str(runs[0]), "refiner_run_dir": str(runs[1]),
            "mode": "track", "use_depth": True, "reliable_qos": True, "so3_grid_size": 72,
            "n_refiner_iterations": 1, "track_refiner_iterations": 1, "lost_after_frames": 2,
            # random networks: keep every track (no re-initialisation from a low score or a box mismatch)
            "score_threshold": 0.0, "reinit_iou_threshold": 0.0,
            "max_new_objects_per_frame": 0,   # both objects estimated on the first frame
            "diagnostics_period_s": 0.2, "warn_throttle_s": 0.5, **extra}


def check_frame(result, stamp_ns, labels):
    """One unit-quaternion finite pose per expected label, every message with the input header."""
    assert result is not None, f"no output for the frame stamped {stamp_ns}"
    det = result.detections
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    assert (det.header.stamp.sec, det.header.stamp.nanosec, det.header.frame_id) == (sec, nsec, FRAME_ID)
    assert sorted(d.results[0].hypothesis.class_id for d in det.detections) == sorted(labels)
    assert len(result.poses) == len(labels), [p.header for p in result.poses]
    for p in result.poses:
        assert (p.header.stamp.sec, p.header.stamp.nanosec, p.header.frame_id) == (sec, nsec, FRAME_ID)
        q = p.pose.orientation
        xyz = (p.pose.position.x, p.pose.position.y, p.pose.position.z)
        assert all(math.isfinite(v) for v in (*xyz, q.x, q.y, q.z, q.w))
        assert math.isclose(math.sqrt(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2), 1.0, abs_tol=1e-6)
        assert xyz[2] > 0
    for obj in result.objects:
        assert np.isfinite(obj["TCO"]).all() and 0.0 <= obj["score"] <= 1.0
    return {o["label"]: o["id"] for o in result.objects}


@pytest.mark.timeout(300)
def test_installed_node_on_lmo(lmo_dir, small_runs, tmp_path):
    assert NODE_EXE.is_file(), "run `bash scripts/setup.sh` (colcon build) first"
    frames = lmo_frames(lmo_dir, 7)
    domain = random.randint(100, 149)
    broken_domain = domain + 50
    node = PoseNodeProcess(node_params(lmo_dir / "models", small_runs), ros_process_env(domain),
                           executable=NODE_EXE, log_path=tmp_path / "node.log")
    broken = PoseNodeProcess(node_params(tmp_path / "no_meshes_here", small_runs), ros_process_env(broken_domain),
                             executable=NODE_EXE, log_path=tmp_path / "broken.log")
    client = bclient = None
    try:
        client = PoseNodeClient(domain, reliable=True, use_depth=True)
        bclient = PoseNodeClient(broken_domain, reliable=True, use_depth=True, name="megapose_client_broken")
        T0 = time.monotonic()
        state = client.wait_ready(WAIT_S)
        print(f"[{time.monotonic() - T0:6.2f} s] node ready", flush=True)
        assert state == "ready", (state, client.diagnostics, node.log_text()[-3000:])
        base = 1_700_000_000 * 1_000_000_000
        stamps = iter(base + k * 1_000_000_000 for k in range(100))   # one second apart
        good: dict[int, list[str]] = {}

        def send(i, labels, **tamper):
            """Publish LM-O frame i with detections of `labels` (None: no detections message); returns its stamp."""
            rgb, K, depth, boxes = frames[i]
            t = next(stamps)
            dets = None if labels is None else [(l, boxes[l], 0.9) for l in labels]
            msgs = frame_messages(t, rgb, K, dets, depth, FRAME_ID)
            for fix in tamper.values():
                fix(msgs)
            client.publish(msgs)
            print(f"[{time.monotonic() - T0:6.2f} s] sent LM-O frame {i} {list(tamper)}", flush=True)
            return t

        def diag_of(t):
            v = client.wait_diagnostics(lambda v: v.get("last_frame_stamp_ns") == str(t), 10.0)
            assert v is not None, client.diagnostics
            return v

        # 1. first frame: full estimate of both objects
        t = send(0, [A, B])
        ids = check_frame(client.wait_frame(t, WAIT_S), t, [A, B])
        v = diag_of(t)
        assert (v["last_stage"], v["estimate_steps"], v["track_steps"]) == ("estimate", "1", "0"), v
        good[t] = [A, B]

        # 2. refiner only from now on; an unknown label and a degenerate box ride along and are skipped
        def extra_detections(msgs):
            from msg_adapters.detections import boxes_to_detections
            more = boxes_to_detections([("obj_000099", (100.0, 100.0, 150.0, 150.0), 0.8),
                                        (A, (200.0, 200.0, 200.4, 260.0), 0.8)], msgs["image"].header)
            msgs["detections"].detections.extend(more.detections)
        t = send(1, [A, B], extra=extra_detections)
        assert check_frame(client.wait_frame(t, WAIT_S), t, [A, B]) == ids
        v = diag_of(t)
        assert (v["last_stage"], v["estimate_steps"], v["track_steps"]) == ("track", "1", "1"), v
        assert int(v["problems_label"]) >= 1 and int(v["problems_detection"]) >= 1, v
        good[t] = [A, B]

        # 3. a frame whose detections never come: processed for the tracked objects once stream time moves
        #    on (here: the detector's message for the next frame arrives)
        t = send(2, None)
        rgb, K, depth, boxes = frames[3]
        t_next = next(stamps)
        next_msgs = frame_messages(t_next, rgb, K, [(A, boxes[A], 0.9)], depth, FRAME_ID)  # B is gone
        client.publish({"detections": next_msgs["detections"]})
        assert check_frame(client.wait_frame(t, WAIT_S), t, [A, B]) == ids
        v = diag_of(t)
        assert (v["last_stage"], v["frames_without_detections"], v["estimate_steps"]) == ("track", "1", "1"), v
        good[t] = [A, B]

        # 4. B missing from the detections: kept for lost_after_frames - 1 = 1 frame, then dropped
        client.publish(next_msgs)
        assert check_frame(client.wait_frame(t_next, WAIT_S), t_next, [A, B]) == ids
        good[t_next] = [A, B]
        t = send(4, [A])
        assert check_frame(client.wait_frame(t, WAIT_S), t, [A]) == {A: ids[A]}
        v = diag_of(t)
        assert v["events_lost_no_detection"] == "1" and v["objects"] == "1", v
        good[t] = [A]

        # 5. bad inputs: each frame is skipped and counted, the node goes on
        def encoding_32fc3(msgs):
            img = msgs["image"]
            img.encoding, img.step = "32FC3", img.width * 12
            img.data = bytes(img.step * img.height)

        def size_mismatch(msgs):
            msgs["camera_info"].width, msgs["camera_info"].height = 320, 240

        def zero_k(msgs):
            msgs["camera_info"].k = [0.0] * 9

        def nan_k(msgs):
            k = list(msgs["camera_info"].k)
            k[0] = float("nan")
            msgs["camera_info"].k = k

        def nan_depth(msgs):
            from msg_adapters.image import numpy_to_image
            d = msgs["depth"]
            msgs["depth"] = numpy_to_image(np.full((d.height, d.width), np.nan, np.float32), "32FC1", d.header)

        def tiny_image(msgs):   # 2x2 image and camera_info, the camera's usual K (principal point outside)
            from msg_adapters.image import numpy_to_image
            h = msgs["image"].header
            msgs["image"] = numpy_to_image(np.zeros((2, 2, 3), np.uint8), "rgb8", h)
            msgs["depth"] = numpy_to_image(np.ones((2, 2), np.float32), "32FC1", h)
            msgs["camera_info"].width, msgs["camera_info"].height = 2, 2

        def principal_point_outside(msgs):   # K of another image size
            k = list(msgs["camera_info"].k)
            k[2] = 3 * msgs["camera_info"].width
            msgs["camera_info"].k = k

        bad = [(encoding_32fc3, "problems_image", 1), (size_mismatch, "problems_size_mismatch", 1),
               (zero_k, "problems_camera_info", 1), (nan_k, "problems_camera_info", 2),
               (nan_depth, "problems_depth", 1), (tiny_image, "problems_frame_geometry", 1),
               (principal_point_outside, "problems_frame_geometry", 2)]
        bad_stamps = []
        for fix, key, count in bad:
            bad_stamps.append(send(5, [A, B], bad=fix))
            v = client.wait_diagnostics(lambda v: int(v.get(key, "0")) >= count, 20.0)
            print(f"[{time.monotonic() - T0:6.2f} s] {key} counted", flush=True)
            assert v is not None, (fix.__name__, client.diagnostics)
        assert node.alive()

        # 6. the following good frame: A tracked, B back and re-initialised (a new track, full estimate)
        t = send(5, [A, B])
        ids2 = check_frame(client.wait_frame(t, WAIT_S), t, [A, B])
        assert ids2[A] == ids[A] and ids2[B] not in ids.values()
        v = diag_of(t)
        assert (v["last_stage"], v["estimate_steps"]) == ("track+estimate", "2"), v
        assert v["events_new"] == "3" and v["state"] == "ready", v
        for key in ("problems_image", "problems_size_mismatch", "problems_camera_info", "problems_depth",
                    "problems_frame_geometry"):
            assert int(v[key]) >= 1, (key, v)
        good[t] = [A, B]

        # 7. ~/reset: the next frame starts again from its detections
        assert client.reset()
        t = send(6, [A])
        ids3 = check_frame(client.wait_frame(t, WAIT_S), t, [A])
        assert ids3[A] not in set(ids.values()) | set(ids2.values())
        v = diag_of(t)
        assert (v["last_stage"], v["estimate_steps"]) == ("estimate", "3"), v
        good[t] = [A]

        # Nothing was published for the bad frames, exactly one pose per object for the good ones.
        assert all(s not in client.frames for s in bad_stamps)
        assert {s: len(f.poses) for s, f in client.frames.items()} == {s: len(l) for s, l in good.items()}

        # The node with a missing meshes folder: up, saying so, answering ~/reset, publishing nothing.
        assert bclient.wait_ready(30.0) == "failed"
        assert bclient.diagnostics_level == 2 and int(bclient.diagnostics.get("problems_estimator_setup", 0)) == 1
        assert bclient.reset()
        rgb, K, depth, boxes = frames[0]
        bclient.publish_frame(base, rgb, K, [(A, boxes[A], 0.9)], depth, FRAME_ID)
        assert bclient.wait_frame(base, 1.0) is None and broken.alive()
    finally:
        for c in (client, bclient):
            if c is not None:
                c.close()
        results = {name: p.stop(signal.SIGINT) for name, p in (("node", node), ("broken", broken))}
    log = node.log_text()
    for name, (code, elapsed) in results.items():
        assert code == 0 and elapsed < 2.0, (name, code, elapsed, log[-3000:])
    assert "Traceback" not in log and "Traceback" not in broken.log_text(), log
    assert "unsupported image encoding '32FC3'" in log
    assert "estimator setup failed" in broken.log_text()
