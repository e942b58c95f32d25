"""Helpers of the ROS-facing tests: message imports without a sourced workspace, headers, process env."""
from __future__ import annotations

import importlib
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY_VERSION = f"python{sys.version_info.major}.{sys.version_info.minor}"
VISION_MSGS_SITE = REPO / "install" / "vision_msgs" / "lib" / PY_VERSION / "site-packages"


def import_vision_msgs():
    """vision_msgs.msg: the installed one, else the workspace build (pure-Python use only: constructing
    messages works, publishing needs `source scripts/env.sh`)."""
    try:
        return importlib.import_module("vision_msgs.msg")
    except ImportError:
        if not VISION_MSGS_SITE.is_dir():
            raise ImportError("vision_msgs not found: run `bash scripts/setup.sh` and `source scripts/env.sh`")
        sys.path.append(str(VISION_MSGS_SITE))
        return importlib.import_module("vision_msgs.msg")


def header(sec: int = 0, nanosec: int = 0, frame_id: str = "camera"):
    """std_msgs/Header with the given stamp and frame."""
    from std_msgs.msg import Header
    h = Header(frame_id=frame_id)
    h.stamp.sec, h.stamp.nanosec = int(sec), int(nanosec)
    return h


def wait_for_publishers(node, executor, topic: str, count: int = 1, timeout_s: float = 30.0) -> None:
    """Spin ``executor`` until ``node`` has discovered ``count`` publishers of ``topic``: a volatile topic
    (/tf) loses to a subscriber what is published before discovery, which a busy machine makes slow."""
    deadline = time.monotonic() + timeout_s
    while node.count_publishers(topic) < count and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)


def ros_env(domain_id: int | None = None) -> dict[str, str]:
    """Environment for a ROS child process: loopback discovery only, a per-run domain (ROS_DOMAIN_ID from
    the environment, else random in 100-199)."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if domain_id is None:
        domain_id = int(env.get("ROS_DOMAIN_ID") or random.randint(100, 199))
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


# ---------------------------------------------------------------- child processes of the DDS tests
# Run as `python test/ros_helpers.py <role> ...`; each role prints one JSON line and exits 0 on success.

def stop_process(proc, timeout_s: float = 10.0) -> None:
    """SIGINT to a child process still running, then wait up to `timeout_s`; killed if it hangs."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def fresh_shell_command(args: list[str]) -> list[str]:
    """argv that runs `python <args>` in a fresh bash (no inherited environment but HOME, a system PATH and
    ROS_*) after `source scripts/env.sh`, as a user would."""
    import shlex
    line = f"source {shlex.quote(str(REPO / 'scripts' / 'env.sh'))} && exec python " + " ".join(map(shlex.quote, args))
    return ["bash", "--noprofile", "--norc", "-c", line]


def fresh_env(domain_id: int) -> dict[str, str]:
    return {"HOME": os.environ.get("HOME", "/root"),
            "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain_id), "PYTHONUNBUFFERED": "1"}


def _talker(seconds: float) -> dict:
    """Publish a known Detection2DArray and Detection3DArray at 10 Hz until a subscriber saw them or timeout."""
    import rclpy
    from vision_msgs.msg import Detection2D, Detection2DArray, Detection3D, Detection3DArray, ObjectHypothesisWithPose
    rclpy.init()
    try:
        node = rclpy.create_node("vm_talker")
        pub2 = node.create_publisher(Detection2DArray, "vm_test/detections2d", 10)
        pub3 = node.create_publisher(Detection3DArray, "vm_test/detections3d", 10)
        a2 = Detection2DArray(header=header(12, 345, "cam"))
        d = Detection2D(id="track-7")
        d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.center.theta = 320.5, 240.25, 0.125
        d.bbox.size_x, d.bbox.size_y = 40.0, 30.0
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id, h.hypothesis.score = "mug", 0.875
        h.pose.pose.position.z = 1.5
        d.results.append(h)
        a2.detections.append(d)
        a3 = Detection3DArray(header=header(12, 345, "cam"))
        d3 = Detection3D(id="3")
        d3.bbox.size.x, d3.bbox.center.orientation.w = 0.25, 1.0
        d3.results.append(h)
        a3.detections.append(d3)
        sent, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            pub2.publish(a2)
            pub3.publish(a3)
            sent += 1
            rclpy.spin_once(node, timeout_sec=0.1)
            if sent > 5 and pub2.get_subscription_count() == 0 and pub3.get_subscription_count() == 0:
                # the listener has come and gone (it exits after receiving)
                break
        return {"sent": sent}
    finally:
        rclpy.try_shutdown()


def _listener(seconds: float) -> dict:
    """Receive one of each array; report the fields that the talker set."""
    import rclpy
    from vision_msgs.msg import Detection2DArray, Detection3DArray
    rclpy.init()
    got: dict = {}
    try:
        node = rclpy.create_node("vm_listener")
        node.create_subscription(Detection2DArray, "vm_test/detections2d", lambda m: got.setdefault("2d", m), 10)
        node.create_subscription(Detection3DArray, "vm_test/detections3d", lambda m: got.setdefault("3d", m), 10)
        end = time.monotonic() + seconds
        while time.monotonic() < end and len(got) < 2:
            rclpy.spin_once(node, timeout_sec=0.1)
        out = {"received": sorted(got)}
        if "2d" in got:
            m = got["2d"]
            d = m.detections[0]
            hyp = d.results[0]
            out["2d"] = [m.header.frame_id, m.header.stamp.sec, m.header.stamp.nanosec, d.id, d.bbox.center.position.x,
                         d.bbox.center.position.y, d.bbox.center.theta, d.bbox.size_x, d.bbox.size_y,
                         hyp.hypothesis.class_id, hyp.hypothesis.score, hyp.pose.pose.position.z]
        if "3d" in got:
            d3 = got["3d"].detections[0]
            out["3d"] = [d3.id, d3.bbox.size.x, d3.bbox.center.orientation.w, d3.results[0].hypothesis.class_id]
        return out
    finally:
        rclpy.try_shutdown()


def _node_probe(seconds: float) -> dict:
    """Wait for the pose node's /diagnostics, then call its ~/reset service (/megapose/reset)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from std_srvs.srv import Trigger
    rclpy.init()
    got: dict = {}
    try:
        node = rclpy.create_node("pose_node_probe")
        node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: got.__setitem__("diag", m), 10)
        client = node.create_client(Trigger, "/megapose/reset")
        end = time.monotonic() + seconds
        out: dict = {}
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
            if "diag" in got and "state" not in out:
                s = got["diag"].status[0]
                values = {kv.key: kv.value for kv in s.values}
                if values.get("state") in ("failed", "ready"):
                    out.update(name=s.name, level=int.from_bytes(s.level, "little"), message=s.message,
                               state=values["state"], keys=sorted(values))
            if "state" in out and "reset" not in out and client.service_is_ready():
                future = client.call_async(Trigger.Request())
                rclpy.spin_until_future_complete(node, future, timeout_sec=max(0.1, end - time.monotonic()))
                out["reset"] = bool(future.result() and future.result().success)
                break
        return out
    finally:
        rclpy.try_shutdown()


def _fake_node(argv: list[str]) -> None:
    """Run the pose node with a stand-in estimator (one label 'mug', or the comma-separated FAKE_LABELS;
    10 cm cube, the pose back-projected from the box centre at 1 m): exercises the node's wiring without
    networks. With the environment variable FAKE_ESTIMATE_SLEEP_S, estimate() first sleeps that long (a slow estimator); with
    FAKE_TRACK_FLIP, track() turns each pose by 180° about the object's z axis (a symmetric object's
    estimates flipping); with FAKE_TRACK_SCORE_FILE, track() scores its poses with the number in that file,
    read at each call (default 0.8)."""
    import types

    import numpy as np

    class PoseEstimator:   # the interface of megapose_core.estimation.interface.PoseEstimator
        labels = os.environ.get("FAKE_LABELS", "mug").split(",")
        requires_depth = False
        model_name, model_note = "fake", ""

        def __init__(self, meshes_dir, mesh_units):
            """The meshes of the labels that meshes_dir has (markers, collision objects), as the node loads them."""
            from megapose_core.meshes import MeshDatabase, find_mesh_files
            found = find_mesh_files(meshes_dir) if os.path.isdir(meshes_dir) else {}
            self.mesh_db = MeshDatabase.from_folder(meshes_dir, units=mesh_units,
                                                    labels=[l for l in self.labels if l in found]) if found else {}

        def mesh_extents(self, label):
            return np.array([0.1, 0.1, 0.1])

        def mesh_aabb(self, label):
            return np.array([[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]])

        def _pose(self, K, box):
            u, v = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
            T = np.eye(4)
            T[:3, 3] = np.linalg.inv(K) @ np.array([u, v, 1.0])
            return T

        def estimate(self, rgb, K, detections, depth=None, n_refiner_iterations=5):
            time.sleep(float(os.environ.get("FAKE_ESTIMATE_SLEEP_S", "0")))
            return [types.SimpleNamespace(label=d.label, TCO=self._pose(K, d.box), score=0.9, coarse_score=0.9,
                                          box=d.box, timings={}, error=None) for d in detections]

        def track(self, rgb, K, previous, depth=None, n_refiner_iterations=1):
            if os.environ.get("FAKE_TRACK_FLIP"):   # every result turned by 180° about the object z axis
                flip = np.diag([-1.0, -1.0, 1.0, 1.0])
                previous = [(l, T @ flip) for l, T in previous]
            score_file = os.environ.get("FAKE_TRACK_SCORE_FILE")
            score = float(open(score_file).read()) if score_file else 0.8
            return [types.SimpleNamespace(label=l, TCO=T, score=score, coarse_score=score, box=None, timings={},
                                          error=None) for l, T in previous]

    from megapose_core import estimators
    estimators.create_estimator = lambda **kwargs: PoseEstimator(kwargs["meshes_dir"], kwargs["mesh_units"])
    from megapose_ros.pose_node import main
    main(["pose_node", *argv])  # exits the process


def _driver(seconds: float) -> dict:
    """Feed image + camera_info + detections (same stamps) to the pose node, one bad frame included;
    collect what it publishes."""
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from std_srvs.srv import Trigger
    from vision_msgs.msg import Detection2D, Detection2DArray, Detection3DArray, ObjectHypothesisWithPose
    from visualization_msgs.msg import MarkerArray

    from msg_adapters.image import numpy_to_image
    rclpy.init()
    got: dict = {"poses": [], "det3d": [], "markers": [], "overlay": [], "diag": []}
    try:
        node = rclpy.create_node("pose_node_driver")
        pubs = {"image": node.create_publisher(Image, "image", qos_profile_sensor_data),
                "camera_info": node.create_publisher(CameraInfo, "camera_info", qos_profile_sensor_data),
                "detections": node.create_publisher(Detection2DArray, "detections", qos_profile_sensor_data)}
        node.create_subscription(PoseStamped, "/megapose/poses", got["poses"].append, 50)
        node.create_subscription(Detection3DArray, "/megapose/detections", got["det3d"].append, 50)
        node.create_subscription(MarkerArray, "/megapose/markers", got["markers"].append, 50)
        node.create_subscription(Image, "/megapose/overlay", got["overlay"].append, qos_profile_sensor_data)
        node.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 50)
        reset = node.create_client(Trigger, "/megapose/reset")
        rgb = np.full((48, 64, 3), 80, np.uint8)
        sent, bad_sent, reset_done = [], 0, None
        end = time.monotonic() + seconds
        i = 0
        while time.monotonic() < end:
            i += 1
            h = header(100 + i, 5000, "cam_optical")
            img = numpy_to_image(rgb, "rgb8", h)
            if i % 4 == 0:  # a bad frame: unsupported encoding
                img.encoding, bad_sent = "yuv422", bad_sent + 1
            info = CameraInfo(header=h, width=64, height=48)
            info.k = [50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0]
            dets = Detection2DArray(header=h)
            d = Detection2D(header=h)
            d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y = 40.0, 20.0, 10.0, 8.0
            hyp = ObjectHypothesisWithPose()
            hyp.hypothesis.class_id, hyp.hypothesis.score = "mug", 0.9
            d.results.append(hyp)
            dets.detections.append(d)
            for name, m in (("detections", dets), ("camera_info", info), ("image", img)):
                pubs[name].publish(m)
            sent.append(100 + i)
            t_next = time.monotonic() + 0.1
            while time.monotonic() < t_next:
                rclpy.spin_once(node, timeout_sec=0.02)
            if reset_done is None and len(got["poses"]) >= 3 and reset.service_is_ready():
                future = reset.call_async(Trigger.Request())
                rclpy.spin_until_future_complete(node, future, timeout_sec=3.0)
                reset_done = bool(future.result() and future.result().success)
            if reset_done is not None and len(got["poses"]) >= 8 and got["overlay"]:
                break
        last_diag = {kv.key: kv.value for kv in got["diag"][-1].status[0].values} if got["diag"] else {}
        return {
            "sent": len(sent), "bad_sent": bad_sent, "reset": reset_done,
            "pose_stamps": [(p.header.stamp.sec, p.header.stamp.nanosec, p.header.frame_id) for p in got["poses"]],
            "pose_z": [round(p.pose.position.z, 6) for p in got["poses"]],
            "det3d": [(len(a.detections), a.detections[0].id if a.detections else None,
                       a.detections[0].results[0].hypothesis.class_id if a.detections else None) for a in got["det3d"]],
            "marker_types": sorted({m.type for a in got["markers"] for m in a.markers}),
            "overlay": [(o.encoding, o.width, o.height, o.header.stamp.sec) for o in got["overlay"][:1]],
            "diag": last_diag,
        }
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    import argparse
    import json
    sys.path.insert(0, str(REPO))  # this checkout's packages, not the copies built into install/
    if sys.argv[1:2] == ["fake_node"]:
        _fake_node(sys.argv[2:])
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=["talker", "listener", "node_probe", "driver"])
    ap.add_argument("--seconds", type=float, default=15.0)
    a = ap.parse_args()
    result = {"talker": _talker, "listener": _listener, "node_probe": _node_probe, "driver": _driver}[a.role](a.seconds)
    print(json.dumps(result), flush=True)
