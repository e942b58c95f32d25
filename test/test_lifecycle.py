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


@pytest.mark.timeout(150)
def test_lifecycle_transitions_over_dds(tmp_path):
    import trimesh
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from moveit_msgs.msg import CollisionObject
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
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
            set_parameters = client.node.create_client(SetParameters, "/megapose/set_parameters")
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

            def set_live(name, value):
                request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
                return _call(client.node, set_parameters, request).results[0].successful

            def scene_ops(n):
                assert client.wait_for(lambda: len(scene) >= n, 5), [(m.operation, m.id) for m in scene]
                return [m.operation for m in scene]
            ADD, MOVE, REMOVE = CollisionObject.ADD, CollisionObject.MOVE, CollisionObject.REMOVE
            assert scene_ops(4) == [ADD, MOVE, MOVE, MOVE]

            # With remove_collision_objects_on_deactivate (live): deactivate REMOVEs, the next frame ADDs again.
            assert set_live("remove_collision_objects_on_deactivate", True)
            assert transition(Transition.TRANSITION_DEACTIVATE) is True
            assert scene_ops(5)[-1] == REMOVE and scene[-1].id == "megapose/mug"
            assert transition(Transition.TRANSITION_ACTIVATE) is True
            client.wait_for(lambda: subscribed() == 3, 10)
            assert frame(8, True) is not None and scene_ops(6)[-1] == ADD
            assert set_live("remove_collision_objects_on_deactivate", False)

            # deactivate (objects kept), cleanup (model and tracks released: REMOVE), configure again.
            assert transition(Transition.TRANSITION_DEACTIVATE) and transition(Transition.TRANSITION_CLEANUP)
            assert state() == "unconfigured"
            assert client.wait_diagnostics(lambda v: v["state"] == "unconfigured", 5)
            assert scene_ops(7)[-1] == REMOVE and scene[-1].id == "megapose/mug"
            assert transition(Transition.TRANSITION_CONFIGURE) is True and state() == "inactive"
            # shutdown while active, an object in the scene: REMOVE.
            assert transition(Transition.TRANSITION_ACTIVATE) is True
            client.wait_for(lambda: subscribed() == 3, 10)
            assert frame(9, True) is not None and scene_ops(8)[-1] == ADD
            assert transition(Transition.TRANSITION_ACTIVE_SHUTDOWN) is True
            assert state() == "finalized"
            assert scene_ops(9)[-1] == REMOVE and scene[-1].id == "megapose/mug"
            time.sleep(0.5)
            assert len(scene) == 9, [m.operation for m in scene]   # nothing added back by a late frame
            assert node.poll() is None   # finalized, still answering until stopped
    finally:
        stop_process(node)
        log.close()
    assert node.returncode == 0, node_log()
    assert "Traceback" not in log_path.read_text()
