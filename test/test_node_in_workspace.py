"""The node as a robot's workspace runs it, over real DDS (issue 21): two nodes in two namespaces on one
domain, each answering its own camera; a distorted camera's rectified intrinsics; depth problems named
(stamps matching no image, another frame, saturation) and TF skipped without a frame id; and, with the
real geometric model on the bundled RGB-D frame, one object without depth not starving the others."""
import copy
import random
import sys
import time

import numpy as np
import pytest

from megapose_core.examples import bundled_example
from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, ros_process_env
from msg_adapters.image import numpy_to_image
from ros_helpers import REPO, wait_for_publishers

HELPERS = str(REPO / "test" / "ros_helpers.py")
NODE_EXE = REPO / "install" / "megapose_ros" / "lib" / "megapose_ros" / "pose_node"
K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])
RGB = np.full((48, 64, 3), 90, np.uint8)


def fake_node(params, domain, tmp_path, namespace="", name="node"):
    """The node with ros_helpers' stand-in estimator (pose = box centre back-projected at 1 m with K)."""
    return PoseNodeProcess({"meshes_dir": "/nonexistent", "reliable_qos": True, "diagnostics_period_s": 0.2,
                            "warn_throttle_s": 0.2, **params}, ros_process_env(domain),
                           executable=[sys.executable, HELPERS, "fake_node"], namespace=namespace,
                           log_path=tmp_path / f"{name}.log")


def _get_parameter(context, node_name, name):
    import rclpy
    from rcl_interfaces.srv import GetParameters
    from rclpy.executors import SingleThreadedExecutor
    me = rclpy.create_node("param_reader", context=context)
    try:
        client = me.create_client(GetParameters, f"{node_name}/get_parameters")
        assert client.wait_for_service(timeout_sec=20.0), node_name
        future = client.call_async(GetParameters.Request(names=[name]))
        executor = SingleThreadedExecutor(context=context)
        rclpy.spin_until_future_complete(me, future, executor=executor, timeout_sec=10.0)
        executor.shutdown()
        return future.result().values[0].string_value
    finally:
        me.destroy_node()


@pytest.mark.timeout(150)
def test_two_namespaced_nodes_on_one_domain_answer_their_own_camera(tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    domain = random.randint(100, 199)
    nodes = {ns: fake_node({"mode": "estimate"}, domain, tmp_path, namespace=f"/{ns}", name=ns)
             for ns in ("cam1", "cam2")}
    boxes = {"cam1": (10.0, 10.0, 20.0, 20.0), "cam2": (40.0, 30.0, 50.0, 40.0)}
    tf_children: dict[str, set] = {}
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    clients = {}
    try:
        listener = rclpy.create_node("tf_listener", context=context)
        listener.create_subscription(TFMessage, "/tf", lambda m: [tf_children.setdefault(t.header.frame_id, set()).add(
            t.child_frame_id) for t in m.transforms], QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        for ns in nodes:
            clients[ns] = PoseNodeClient(domain, reliable=True, namespace=ns, name=f"camera_{ns}")
        for ns, client in clients.items():
            assert client.wait_ready(60) == "ready", nodes[ns].log_text()[-2000:]
        for ns in nodes:
            assert _get_parameter(context, f"/{ns}/megapose", "tf_prefix") == f"{ns}/megapose/"
        wait_for_publishers(listener, executor, "/tf", count=2)
        stamps = {"cam1": 1_700_000_000_100_000_000, "cam2": 1_700_000_000_200_000_000}
        for ns, client in clients.items():
            client.publish(frame_messages(stamps[ns], RGB, K, [("mug", boxes[ns], 0.9)], frame_id=f"{ns}_optical"))
        results = {ns: clients[ns].wait_frame(stamps[ns], 30) for ns in clients}
        deadline = time.monotonic() + 10
        while len(tf_children) < 2 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        listener.destroy_node()
    finally:
        for client in clients.values():
            client.close()
        rclpy.try_shutdown(context=context)
        codes = {ns: node.stop()[0] for ns, node in nodes.items()}
    for ns, result in results.items():
        other = "cam2" if ns == "cam1" else "cam1"
        assert result is not None, (ns, nodes[ns].log_text()[-2000:])
        # Each camera's client saw only its own node's output: its stamp, its box, nothing of the other.
        assert stamps[other] not in clients[ns].frames
        (obj,) = result.objects
        x1, y1, x2, y2 = boxes[ns]
        np.testing.assert_allclose(obj["TCO"][:3, 3], np.linalg.inv(K) @ [(x1 + x2) / 2, (y1 + y2) / 2, 1.0], atol=1e-6)
        assert result.detections.header.frame_id == f"{ns}_optical"
        assert clients[ns].diagnostics["state"] == "ready"
        assert tf_children.get(f"{ns}_optical") == {f"{ns}/megapose/mug"}
        assert codes[ns] == 0, nodes[ns].log_text()[-2000:]


@pytest.mark.timeout(150)
def test_rectified_intrinsics_depth_problems_and_tf_without_frame(tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    domain = random.randint(100, 199)
    node = fake_node({"mode": "estimate", "use_depth": True, "sync_queue_size": 3}, domain, tmp_path)
    depth = np.linspace(0.5, 1.0, 48 * 64, dtype=np.float32).reshape(48, 64)
    box = (30.0, 20.0, 40.0, 30.0)
    stamp = 1_700_000_000_000_000_000
    tf_frames = []
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        listener = rclpy.create_node("tf_listener", context=context)
        listener.create_subscription(TFMessage, "/tf", lambda m: tf_frames.extend(
            (t.header.frame_id, t.child_frame_id) for t in m.transforms),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        with PoseNodeClient(domain, reliable=True, use_depth=True) as client:
            assert client.wait_ready(60) == "ready", node.log_text()[-2000:]
            wait_for_publishers(listener, executor, "/tf")

            def send(mutate=None, frame_id="cam", expect_output=True):
                nonlocal stamp
                stamp += 100_000_000
                msgs = frame_messages(stamp, RGB, K, [("mug", box, 0.9)], depth, frame_id)
                info = msgs["camera_info"]   # a distorted camera: its rectified image has P's intrinsics
                info.d = [-0.25, 0.08, 0.0, 0.0, 0.0]
                info.p = [40.0, 0.0, 30.0, 0.0, 0.0, 40.0, 22.0, 0.0, 0.0, 0.0, 1.0, 0.0]
                if mutate:
                    mutate(msgs)
                client.publish(msgs)
                result = client.wait_frame(stamp, 20 if expect_output else 3)
                assert (result is not None) == expect_output, (stamp, client.diagnostics, node.log_text()[-1500:])
                return result

            def diag(key, at_least=1):
                v = client.wait_diagnostics(lambda v: int(v.get(key, "0")) >= at_least, 10)
                assert v is not None, (key, client.diagnostics)
                return v

            result = send()
            P = np.array([[40.0, 0, 30.0], [0, 40.0, 22.0], [0, 0, 1]])
            np.testing.assert_allclose(result.objects[0]["TCO"][:3, 3], np.linalg.inv(P) @ [35.0, 25.0, 1.0], atol=1e-6)
            assert diag("frames_processed")["intrinsics"] == "p"
            assert "distortion" not in node.log_text()   # the rectified image: nothing to warn about

            def other_frame(msgs):
                msgs["depth"].header = copy.deepcopy(msgs["depth"].header)   # the messages share one header
                msgs["depth"].header.frame_id = "cam_depth_optical"
            send(other_frame)                               # used, with a warning
            assert "depth_frame" in diag("problems_depth_frame")["last_error"]

            def saturated(msgs):
                msgs["depth"] = numpy_to_image(np.full((48, 64), 65535, np.uint16), "16UC1", msgs["image"].header)
            send(saturated, expect_output=False)            # no pose from a saturated depth image
            diag("problems_depth_saturated")

            def millimetres(msgs):                          # 32FC1 written in mm: poses a kilometre away
                msgs["depth"] = numpy_to_image(1000 * depth, "32FC1", msgs["image"].header)
            send(millimetres, expect_output=False)          # no pose, the unit named
            v = diag("problems_depth_units")
            assert "look like millimetres" in v["last_error"] and "median 750" in v["last_error"]

            send(frame_id="")                               # poses, but no TF without a parent frame
            diag("problems_tf_frame")

            def late_depth(msgs):                           # 50 ms off its image (tolerance 10 ms)
                t = stamp + 50_000_000
                msgs["depth"].header = copy.deepcopy(msgs["depth"].header)
                msgs["depth"].header.stamp.sec, msgs["depth"].header.stamp.nanosec = divmod(t, 1_000_000_000)
            for _ in range(5):
                send(late_depth, expect_output=False)
            v = diag("problems_depth_stamp")
            assert "no depth message stamped within sync_tolerance_s" in v["last_error"]
            assert "+0.050 s off" in v["last_error"]
            for _ in range(30):
                executor.spin_once(timeout_sec=0.05)
        listener.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        code, _ = node.stop()
    log = node.log_text()
    assert code == 0, log[-2000:]
    for kind in ("depth_frame", "depth_saturated", "depth_units", "tf_frame", "depth_stamp"):
        assert f"{kind}: " in log, kind                # each warned (throttled) in the node's log
    assert tf_frames and all(parent == "cam" for parent, _ in tf_frames)


@pytest.mark.timeout(300)
def test_object_without_depth_does_not_starve_the_others(tmp_path):
    """The bundled RGB-D frame with a hole in the depth over one of its three objects, that one scored
    highest by the detector: the other two get their poses, it backs off."""
    assert NODE_EXE.is_file(), "run `bash scripts/setup.sh` (colcon build) first"
    ex = bundled_example()
    objects = ex.frames[0]["objects"]
    hole = objects[0]
    depth = ex.frame_depth(0).copy()
    x1, y1, x2, y2 = (int(v) for v in hole["bbox_obj"])
    depth[max(y1 - 4, 0):y2 + 4, max(x1 - 4, 0):x2 + 4] = 0.0   # a margin: depth is sampled bilinearly
    boxes = [(o["label"], tuple(float(v) for v in o["bbox_obj"]), score)
             for o, score in zip(objects, (0.99, 0.8, 0.7))]
    domain = random.randint(100, 199)
    params = {"meshes_dir": str(ex.meshes_dir), "model": "geometric", "use_depth": True, "mode": "track",
              "so3_grid_size": 72, "reliable_qos": True, "diagnostics_period_s": 0.2}   # max_new_objects_per_frame 1
    node = PoseNodeProcess(params, ros_process_env(domain), executable=NODE_EXE, log_path=tmp_path / "node.log")
    found: dict[str, np.ndarray] = {}
    try:
        with PoseNodeClient(domain, reliable=True, use_depth=True) as client:
            assert client.wait_ready(90) == "ready", node.log_text()[-2000:]
            stamp = 1_700_000_000 * 1_000_000_000
            for _ in range(5):
                stamp += 100_000_000
                client.publish(frame_messages(stamp, ex.frame_rgb(0), ex.K, boxes, depth, "camera_optical"))
                result = client.wait_frame(stamp, 120)
                assert result is not None, (client.diagnostics, node.log_text()[-2000:])
                found.update({o["label"]: o["TCO"] for o in result.objects})
                if len(found) == 2:
                    break
            v = client.wait_diagnostics(lambda v: v.get("last_frame_stamp_ns") == str(stamp), 10)
    finally:
        code, _ = node.stop()
    assert sorted(found) == sorted(o["label"] for o in objects[1:]), (found.keys(), node.log_text()[-2000:])
    for o in objects[1:]:
        assert np.linalg.norm(found[o["label"]][:3, 3] - np.asarray(o["TCO"])[:3, 3]) < 0.01, o["label"]
    assert int(v["problems_estimate"]) >= 1 and int(v["events_new_backed_off"]) >= 1, v
    assert "no valid depth in the box" in node.log_text()
    assert code == 0, node.log_text()[-2000:]
