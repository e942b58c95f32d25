"""The pose node as a managed node: lifecycle transitions called from another process over real DDS, as a
grasp state machine or a lifecycle manager calls them (ros_helpers' stand-in estimator, no networks)."""
from __future__ import annotations

import random
import subprocess
import sys
import time

import numpy as np
import pytest

from ros_helpers import REPO, stop_process

HELPERS = str(REPO / "test" / "ros_helpers.py")


def _call(node, client, request, timeout_s=30.0):
    future = client.call_async(request)
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert future.done(), f"no answer from {client.srv_name}"
    return future.result()


@pytest.mark.timeout(120)
def test_lifecycle_transitions_over_dds(tmp_path):
    import trimesh
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from moveit_msgs.msg import CollisionObject
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from megapose_ros.client import PoseNodeClient, frame_messages, ros_process_env
    domain = random.randint(100, 199)
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box(extents=(60.0, 60.0, 60.0)).export(meshes / "mug.ply")
    params = ["meshes_dir:=" + str(meshes), "mode:=track", "reliable_qos:=true", "autostart:=false",
              "diagnostics_period_s:=0.3", "track_without_detections:=false", "publish_collision_objects:=true"]
    argv = [sys.executable, HELPERS, "fake_node", "--ros-args"] + [a for p in params for a in ("-p", p)]
    log_path = tmp_path / "node.log"
    log = open(log_path, "w")
    node = subprocess.Popen(argv, env=ros_process_env(domain), cwd=REPO, stdout=log, stderr=subprocess.STDOUT)

    def node_log():
        log.flush()
        return log_path.read_text()[-3000:]
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    rgb = np.full((480, 640, 3), 90, np.uint8)
    boxes = [("mug", (100, 100, 160, 160), 0.9)]
    try:
        with PoseNodeClient(domain, reliable=True) as client:
            get_state = client.node.create_client(GetState, "/megapose/get_state")
            change_state = client.node.create_client(ChangeState, "/megapose/change_state")
            scene = []
            client.node.create_subscription(CollisionObject, "/collision_object", scene.append,
                                            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            assert get_state.wait_for_service(30) and change_state.wait_for_service(30), node_log()

            def state():
                return _call(client.node, get_state, GetState.Request()).current_state.label

            def transition(transition_id):
                return _call(client.node, change_state, ChangeState.Request(transition=Transition(id=transition_id))).success

            def subscribed():
                return sum(p.get_subscription_count() for p in client.publishers.values())

            def frame(i, expect_output):
                stamp = (1_700_000_000 + i) * 1_000_000_000
                client.publish(frame_messages(stamp, rgb, K, boxes, frame_id="cam"))
                return client.wait_frame(stamp, 10 if expect_output else 1.5)

            # unconfigured: no model, no subscriptions; activate is not a transition from here.
            assert state() == "unconfigured"
            diag = client.wait_diagnostics(lambda v: v.get("lifecycle_state") == "unconfigured", 10)
            assert diag is not None and diag["state"] == "unconfigured", client.diagnostics
            assert subscribed() == 0
            assert transition(Transition.TRANSITION_ACTIVATE) is False
            assert state() == "unconfigured"

            # configure: meshes and model loaded, still not subscribed.
            assert transition(Transition.TRANSITION_CONFIGURE) is True, node_log()
            assert state() == "inactive"
            assert client.wait_diagnostics(lambda v: v.get("state") == "ready" and v["lifecycle_state"] == "inactive", 10)
            assert subscribed() == 0 and frame(0, False) is None

            # activate: frames are processed.
            assert transition(Transition.TRANSITION_ACTIVATE) is True
            assert state() == "active"
            client.wait_for(lambda: subscribed() == 3, 10)
            first = [frame(i, True) for i in range(1, 4)]
            assert all(f is not None and len(f.objects) == 1 for f in first), node_log()
            track_id = first[0].objects[0]["id"]

            # deactivate (the arm moves): unsubscribed, nothing processed, the track kept.
            assert transition(Transition.TRANSITION_DEACTIVATE) is True
            assert state() == "inactive"
            assert client.wait_for(lambda: subscribed() == 0, 10), "the node still subscribes while inactive"
            n = client.n_diagnostics
            assert client.wait_for(lambda: client.n_diagnostics >= n + 2, 5)   # a report made after the transition
            assert client.diagnostics["lifecycle_state"] == "inactive"
            assert all(frame(i, False) is None for i in range(4, 7))
            n = client.n_diagnostics
            assert client.wait_for(lambda: client.n_diagnostics >= n + 2, 5)
            later = dict(client.diagnostics)
            assert later["lifecycle_state"] == "inactive" and later["frames_processed"] == "3", later
            assert later["objects"] == "1" and later["state"] == "ready"
            ops = [m.operation for m in scene]
            assert ops == [CollisionObject.ADD, CollisionObject.MOVE, CollisionObject.MOVE], ops   # kept while inactive

            # activate again: processing resumes with the same track.
            assert transition(Transition.TRANSITION_ACTIVATE) is True
            client.wait_for(lambda: subscribed() == 3, 10)
            again = frame(7, True)
            assert again is not None and [o["id"] for o in again.objects] == [track_id], node_log()

            # deactivate, cleanup (model and tracks released), configure again, shutdown.
            assert transition(Transition.TRANSITION_DEACTIVATE) and transition(Transition.TRANSITION_CLEANUP)
            assert state() == "unconfigured"
            assert client.wait_diagnostics(lambda v: v["state"] == "unconfigured", 5)
            assert client.wait_for(lambda: scene[-1].operation == CollisionObject.REMOVE, 5), [m.operation for m in scene]
            assert scene[-1].id == "megapose/mug" and len(scene) == 5   # + the MOVE of frame 7, the REMOVE
            assert transition(Transition.TRANSITION_CONFIGURE) is True and state() == "inactive"
            assert transition(Transition.TRANSITION_INACTIVE_SHUTDOWN) is True
            assert state() == "finalized"
            assert node.poll() is None   # finalized, still answering until stopped
    finally:
        stop_process(node)
        log.close()
    assert node.returncode == 0, node_log()
    assert "Traceback" not in log_path.read_text()
