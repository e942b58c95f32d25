"""What a grasp stack reads from the node, over real DDS with the node in its own process (ros_helpers'
stand-in estimator, no networks): per-instance pose topics, label_map, symmetric objects that do not
flip, and MoveIt collision objects (ADD, MOVE, REMOVE on loss and on ~/reset). Plus the pure parts:
instance topic names, the collision adapter and the ADD/MOVE/REMOVE bookkeeping."""
from __future__ import annotations

import math
import random
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import ros_helpers
from megapose_ros.collision_scene import CollisionScene
from megapose_ros.instance_topics import instance_topic
from ros_helpers import REPO

HELPERS = str(REPO / "test" / "ros_helpers.py")


def test_instance_topic_names():
    assert instance_topic("mug") == "~/objects/mug/pose"
    assert instance_topic("mug_2") == "~/objects/mug_2/pose"
    assert instance_topic("obj-05.a") == "~/objects/obj_05_a/pose"
    assert instance_topic("5") == "~/objects/_5/pose"


def test_collision_scene_add_move_remove():
    scene = CollisionScene()
    assert scene.update([("o/mug", "mug", 1), ("o/mug_2", "mug", 2)]) == [
        ("add", "o/mug", "mug", 1), ("add", "o/mug_2", "mug", 2)]
    assert scene.update([("o/mug", "mug", 3), ("o/mug_2", "mug", 4)]) == [
        ("move", "o/mug", "mug", 3), ("move", "o/mug_2", "mug", 4)]
    assert scene.update([("o/mug", "mug", 5)]) == [("remove", "o/mug_2", "mug", None), ("move", "o/mug", "mug", 5)]
    assert scene.update([("o/mug", "box", 6)]) == [("remove", "o/mug", "mug", None), ("add", "o/mug", "box", 6)]
    assert scene.clear() == [("remove", "o/mug", "box", None)] and scene.ids == [] and scene.clear() == []


def test_collision_object_adapter():
    from moveit_msgs.msg import CollisionObject

    from msg_adapters.collision_objects import collision_object, mesh_to_shape_msg
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.7)
    mesh = mesh_to_shape_msg(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]), np.array([[0, 1, 2]]))
    add = collision_object("megapose/mug", "add", ros_helpers.header(3, 4, "cam"), T, mesh)
    assert (add.id, add.operation, add.header.frame_id, add.header.stamp.sec) == ("megapose/mug", CollisionObject.ADD,
                                                                                  "cam", 3)
    assert (add.pose.position.x, add.pose.position.z, add.pose.orientation.w) == (0.1, 0.7, 1.0)
    assert len(add.meshes) == 1 and len(add.mesh_poses) == 1 and add.mesh_poses[0].orientation.w == 1.0
    assert list(add.meshes[0].triangles[0].vertex_indices) == [0, 1, 2] and add.meshes[0].vertices[1].x == 0.1
    move = collision_object("megapose/mug", "move", ros_helpers.header(), T)
    assert move.operation == CollisionObject.MOVE and not move.meshes and not move.primitives
    remove = collision_object("megapose/mug", "remove", ros_helpers.header())
    assert remove.operation == CollisionObject.REMOVE and not remove.meshes
    with pytest.raises(ValueError, match="mesh"):
        collision_object("x", "add", ros_helpers.header(), T)
    with pytest.raises(ValueError, match="out of range"):
        mesh_to_shape_msg(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def _write_meshes(folder):
    import trimesh
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=4, radius=50.0).export(folder / "mug.ply")   # 5120 faces, mm
    trimesh.creation.box(extents=(80.0, 60.0, 40.0)).export(folder / "plate.ply")
    # The mug turns into itself by 180° about its z axis; the plate has no symmetry.
    (folder / "symmetries.yaml").write_text(
        "mug: {symmetries_discrete: [[-1, 0, 0, 0,  0, -1, 0, 0,  0, 0, 1, 0,  0, 0, 0, 1]]}\n")


class _Recorder:
    """Messages of one topic, by arrival."""

    def __init__(self):
        self.msgs, self.lock = [], threading.Lock()

    def __call__(self, msg):
        with self.lock:
            self.msgs.append(msg)

    def snapshot(self):
        with self.lock:
            return list(self.msgs)


def _wait(predicate, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def _start_fake_node(tmp_path, env, params):
    """The pose node with the stand-in estimator of ros_helpers (`params`: "name:=value" strings), its log
    in tmp_path; returns (process, log file, a function giving the log's tail)."""
    argv = [sys.executable, HELPERS, "fake_node", "--ros-args"] + [a for p in params for a in ("-p", p)]
    log = open(tmp_path / "node.log", "w")
    node = subprocess.Popen(argv, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)

    def node_log():
        log.flush()
        return (tmp_path / "node.log").read_text()[-3000:]
    return node, log, node_log


@pytest.mark.timeout(120)
def test_grasp_outputs_over_dds(tmp_path):
    from geometry_msgs.msg import PoseStamped
    from moveit_msgs.msg import CollisionObject
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_srvs.srv import Trigger

    from megapose_ros.client import PoseNodeClient, frame_messages, ros_process_env
    meshes = tmp_path / "meshes"
    _write_meshes(meshes)
    domain = random.randint(100, 199)
    env = {**ros_process_env(domain), "FAKE_LABELS": "mug,plate", "FAKE_TRACK_FLIP": "1"}
    params = ["meshes_dir:=" + str(meshes), "mode:=track", "reliable_qos:=true", "tf_prefix:=obj/",
              # a YAML map as a string parameter: quoted once more, as a user writes it after -p
              "label_map:='{\"41\": mug, 61: plate}'", "publish_collision_objects:=true", "score_threshold:=0.0",
              "reinit_iou_threshold:=0.0", "max_new_objects_per_frame:=0", "lost_after_frames:=2",
              "diagnostics_period_s:=0.5", "track_without_detections:=false"]
    node, log, node_log = _start_fake_node(tmp_path, env, params)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    rgb = np.full((480, 640, 3), 90, np.uint8)
    box_a, box_b, box_c = (100, 100, 160, 160), (400, 120, 460, 180), (250, 300, 330, 360)
    try:
        with PoseNodeClient(domain, reliable=True) as client:
            topics = {name: _Recorder() for name in ("mug", "mug_2", "plate")}
            for name, rec in topics.items():
                client.node.create_subscription(PoseStamped, f"/megapose/objects/{name}/pose", rec, 50)
            scene = _Recorder()
            client.node.create_subscription(CollisionObject, "/collision_object", scene,
                                            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            reset = client.node.create_client(Trigger, "/megapose/reset")
            assert client.wait_ready(60) == "ready", node_log()
            assert _wait(lambda: client.node.count_publishers("/collision_object") == 1, 10), node_log()

            def frame(i, boxes):
                stamp = (1_700_000_000 + i) * 1_000_000_000
                client.publish(frame_messages(stamp, rgb, K, boxes, frame_id="cam_optical"))
                result = client.wait_frame(stamp, 30)
                assert result is not None, node_log()
                return stamp, result

            all_three = [("41", box_a, 0.9), ("41", box_b, 0.8), ("61", box_c, 0.9), ("99", box_a, 0.5)]
            stamps = []
            for i in range(5):   # one estimate, then four tracked frames whose raw poses flip
                stamp, result = frame(i, all_three)
                stamps.append(stamp)
                assert sorted(o["label"] for o in result.objects) == ["mug", "mug", "plate"]   # mapped; 99 ignored
            assert _wait(lambda: all(len(r.snapshot()) >= 5 for r in topics.values()), 5), node_log()

            # One topic per instance, the image's header, each its own object (box centres apart).
            positions = {}
            for name, rec in topics.items():
                msgs = rec.snapshot()[:5]
                assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs] == stamps
                assert all(m.header.frame_id == "cam_optical" for m in msgs)
                positions[name] = np.array([[m.pose.position.x, m.pose.position.y] for m in msgs])
                assert np.ptp(positions[name], axis=0).max() < 1e-9   # the same object throughout
            centres = {"mug": box_a, "mug_2": box_b, "plate": box_c}
            for name, (x1, y1, x2, y2) in centres.items():   # the stand-in puts the object at its box centre
                assert positions[name][0] == pytest.approx([((x1 + x2) / 2 - 320) / 500, ((y1 + y2) / 2 - 240) / 500])

            # The stand-in's tracked poses flip by 180° each frame: the symmetric mug's published ones do
            # not, the plate's (no symmetry) do.
            def angles(name):
                q = [rec.orientation for rec in (m.pose for m in topics[name].snapshot()[:5])]
                return [math.degrees(2 * math.acos(min(1.0, abs(a.x * b.x + a.y * b.y + a.z * b.z + a.w * b.w))))
                        for a, b in zip(q[:-1], q[1:])]
            assert max(angles("mug") + angles("mug_2")) < 1e-6
            assert min(angles("plate")) == pytest.approx(180.0)
            assert "symmetric labels" in node_log() and "['mug']" in node_log()

            # Planning scene: ADD once per instance (mesh, metres, decimated), then MOVE.
            assert _wait(lambda: len(scene.snapshot()) >= 15, 5), (len(scene.snapshot()), node_log())
            msgs = scene.snapshot()
            adds = [m for m in msgs if m.operation == CollisionObject.ADD]
            assert sorted(m.id for m in adds) == ["obj/mug", "obj/mug_2", "obj/plate"]
            for m in adds:
                assert m.header.frame_id == "cam_optical" and len(m.meshes) == 1
                v = np.array([[p.x, p.y, p.z] for p in m.meshes[0].vertices])
                if m.id.startswith("obj/mug"):
                    assert 100 < len(m.meshes[0].triangles) <= 1000   # 5120 faces decimated
                    assert np.linalg.norm(v, axis=1) == pytest.approx(0.05, abs=0.005)   # metres
                else:
                    assert len(m.meshes[0].triangles) == 12 and np.ptp(v, axis=0) == pytest.approx([0.08, 0.06, 0.04])
            moves = [m for m in msgs if m.operation == CollisionObject.MOVE]
            assert len(moves) == 12 and all(not m.meshes for m in moves)
            assert msgs.index(adds[-1]) < msgs.index(moves[0])

            # The plate is no longer detected: lost after 2 frames -> REMOVE.
            for i in range(5, 8):
                frame(i, all_three[:2])
            assert _wait(lambda: any(m.operation == CollisionObject.REMOVE for m in scene.snapshot()), 5), node_log()
            removed = [m.id for m in scene.snapshot() if m.operation == CollisionObject.REMOVE]
            assert removed == ["obj/plate"]

            # ~/reset: everything still in the scene is removed.
            assert reset.wait_for_service(5)
            future = reset.call_async(Trigger.Request())
            assert _wait(lambda: future.done(), 5) and future.result().success
            frame(8, [])   # the reset happens before this frame
            assert _wait(lambda: len([m for m in scene.snapshot() if m.operation == CollisionObject.REMOVE]) == 3, 5)
            removed = [m.id for m in scene.snapshot() if m.operation == CollisionObject.REMOVE]
            assert sorted(removed[1:]) == ["obj/mug", "obj/mug_2"]
            diag = client.wait_diagnostics(lambda v: int(v.get("problems_label", 0)) >= 1, 5)
            assert diag is not None, client.diagnostics
            assert "unknown label '99'" in node_log()   # the unmapped class id: ignored, with a warning
    finally:
        ros_helpers.stop_process(node)
        log.close()
    assert node.returncode == 0, node_log()


@pytest.mark.timeout(120)
def test_held_track_keeps_its_planning_scene_object_over_dds(tmp_path):
    """A tracked object whose score dips below score_threshold for a frame (no detection) is held: no pose
    for that frame, but its collision object stays (no REMOVE / ADD) and it comes back under the same
    instance topic; after more than low_score_frames such frames in a row it is dropped (REMOVE)."""
    from geometry_msgs.msg import PoseStamped
    from moveit_msgs.msg import CollisionObject
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from megapose_ros.client import PoseNodeClient, frame_messages, ros_process_env
    meshes = tmp_path / "meshes"
    _write_meshes(meshes)
    score = tmp_path / "score.txt"
    score.write_text("0.8")
    domain = random.randint(100, 199)
    env = {**ros_process_env(domain), "FAKE_LABELS": "plate", "FAKE_TRACK_SCORE_FILE": str(score)}
    params = ["meshes_dir:=" + str(meshes), "mode:=track", "reliable_qos:=true", "tf_prefix:=obj/",
              "publish_collision_objects:=true", "low_score_frames:=2", "track_without_detections:=false",
              "diagnostics_period_s:=0.5"]
    node, log, node_log = _start_fake_node(tmp_path, env, params)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    rgb = np.full((480, 640, 3), 90, np.uint8)
    try:
        with PoseNodeClient(domain, reliable=True) as client:
            poses, scene = _Recorder(), _Recorder()
            client.node.create_subscription(PoseStamped, "/megapose/objects/plate/pose", poses, 50)
            client.node.create_subscription(CollisionObject, "/collision_object", scene,
                                            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            assert client.wait_ready(60) == "ready", node_log()
            assert _wait(lambda: client.node.count_publishers("/collision_object") == 1, 10), node_log()

            def frame(i, boxes, track_score):
                score.write_text(str(track_score))
                stamp = (1_700_000_000 + i) * 1_000_000_000
                client.publish(frame_messages(stamp, rgb, K, boxes, frame_id="cam_optical"))
                result = client.wait_frame(stamp, 30)
                assert result is not None, node_log()
                return [o["label"] for o in result.objects]

            assert frame(0, [("plate", (250, 300, 330, 360), 0.9)], 0.8) == ["plate"]   # estimated
            assert frame(1, [], 0.8) == ["plate"]                                       # tracked
            assert frame(2, [], 0.1) == []                                              # held: no pose
            assert frame(3, [], 0.8) == ["plate"]                                       # back
            assert _wait(lambda: len(poses.snapshot()) == 3 and len(scene.snapshot()) >= 4, 5), node_log()
            ops = [m.operation for m in scene.snapshot()]
            assert ops == [CollisionObject.ADD, CollisionObject.MOVE, CollisionObject.MOVE, CollisionObject.MOVE]
            for i in (4, 5, 6):   # low three times in a row: held twice, then dropped
                frame(i, [], 0.1)
            assert _wait(lambda: scene.snapshot()[-1].operation == CollisionObject.REMOVE, 5), node_log()
            assert [m.operation for m in scene.snapshot()][4:] == [CollisionObject.MOVE, CollisionObject.MOVE,
                                                                    CollisionObject.REMOVE]
            diag = client.wait_diagnostics(lambda v: int(v.get("events_held_low_score", 0)) >= 3, 5)
            assert diag is not None and int(diag["events_lost_low_score"]) == 1, client.diagnostics
    finally:
        ros_helpers.stop_process(node)
        log.close()
    assert node.returncode == 0, node_log()
