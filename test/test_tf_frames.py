"""Objects as TF frames: the naming of instances (unit), the TFMessage adapter, and /tf from the installed
node over real DDS, read by this process as a tf2 listener would (two instances of one label)."""
import math
import random
import time

import numpy as np
import pytest

from megapose_core.examples import bundled_example
from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, ros_process_env
from megapose_ros.frame_names import InstanceFrameNames
from ros_helpers import REPO, header, wait_for_publishers

NODE_EXE = REPO / "install" / "megapose_ros" / "lib" / "megapose_ros" / "pose_node"


def test_instance_names_are_stable_while_tracked_and_reused_after():
    names = InstanceFrameNames("megapose/")
    assert names.names([(1, "mug"), (2, "mug"), (3, "box")]) == ["megapose/mug", "megapose/mug_2", "megapose/box"]
    # Order of the tracks does not matter; a third mug takes the next number.
    assert names.names([(3, "box"), (2, "mug"), (1, "mug"), (7, "mug")]) == [
        "megapose/box", "megapose/mug_2", "megapose/mug", "megapose/mug_3"]
    # Track 1 is lost: track 2 keeps its name, a new mug takes the freed first name.
    assert names.names([(2, "mug"), (7, "mug"), (9, "mug")]) == ["megapose/mug_2", "megapose/mug_3", "megapose/mug"]
    names.reset()
    assert names.names([(9, "mug")]) == ["megapose/mug"]


def test_tf_message_adapter():
    from msg_adapters.poses import ObjectPose
    from msg_adapters.tf import poses_to_tf_message
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [0.1, -0.2, 0.9]
    msg = poses_to_tf_message([ObjectPose("mug", T)], header(5, 6, "cam_optical"), ["megapose/mug"])
    (t,) = msg.transforms
    assert (t.header.frame_id, t.header.stamp.sec, t.header.stamp.nanosec, t.child_frame_id) == (
        "cam_optical", 5, 6, "megapose/mug")
    assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == (0.1, -0.2, 0.9)
    q = t.transform.rotation
    assert (q.x, q.y) == (0, 0) and math.isclose(q.z, math.sqrt(0.5)) and math.isclose(q.w, math.sqrt(0.5))
    with pytest.raises(ValueError, match="child frames"):
        poses_to_tf_message([ObjectPose("mug", T)], header(), [])


@pytest.mark.timeout(180)
def test_node_publishes_object_frames_on_tf(tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    ex = bundled_example()
    label = ex.label
    objs = {o["label"]: o for o in ex.frames[0]["objects"]}
    other = next(l for l in objs if l != label)
    domain = random.randint(100, 199)
    # Two detections of one label (the second box is another object's: any pose will do for naming),
    # tracks kept whatever their score.
    params = {"meshes_dir": str(ex.meshes_dir), "model": "geometric", "use_depth": True, "mode": "track",
              "so3_grid_size": 72, "n_refiner_iterations": 1, "reliable_qos": True, "score_threshold": 0.0,
              "reinit_iou_threshold": 0.0, "tf_prefix": "obj/", "max_new_objects_per_frame": 0}
    node = PoseNodeProcess(params, ros_process_env(domain), executable=NODE_EXE, log_path=tmp_path / "node.log")
    received = []
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    listener = None
    try:
        listener = rclpy.create_node("tf_listener", context=context)
        listener.create_subscription(TFMessage, "/tf", received.append,
                                     QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        with PoseNodeClient(domain, reliable=True, use_depth=True) as client:
            assert client.wait_ready(90) == "ready", node.log_text()[-2000:]
            wait_for_publishers(listener, executor, "/tf")
            stamps = []
            for i in range(2):
                stamp = (1_700_000_000 + i) * 1_000_000_000
                boxes = [(label, tuple(objs[label]["bbox_obj"]), 1.0), (label, tuple(objs[other]["bbox_obj"]), 1.0)]
                client.publish(frame_messages(stamp, ex.frame_rgb(0), ex.K, boxes, ex.frame_depth(0), "cam_optical"))
                assert client.wait_frame(stamp, 90) is not None, node.log_text()[-2000:]
                stamps.append(stamp)
            deadline = time.monotonic() + 10
            while len(received) < 2 and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
    finally:
        if listener is not None:
            listener.destroy_node()
        rclpy.try_shutdown(context=context)
        node.stop()
    assert len(received) >= 2, node.log_text()[-2000:]
    children_per_frame = []
    for msg, stamp in zip(received[:2], stamps):
        assert len(msg.transforms) == 2
        children = []
        for t in msg.transforms:
            assert t.header.frame_id == "cam_optical"
            assert t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec == stamp
            q = t.transform.rotation
            assert math.isclose(math.sqrt(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2), 1.0, abs_tol=1e-9)
            assert t.transform.translation.z > 0
            children.append(t.child_frame_id)
        children_per_frame.append(children)
    assert sorted(children_per_frame[0]) == [f"obj/{label}", f"obj/{label}_2"]
    assert children_per_frame[1] == children_per_frame[0]   # the same instance keeps its name
