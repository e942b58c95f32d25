"""The package against ROS conventions, without DDS (issue 21): camera model of rectified images, the 3D
box centre, the best hypothesis, the namespaced TF prefix, depth problems, the stream whose stamps match
no image, detections whose estimate fails backing off, the launch arguments, the CLI tools without the
package's environment."""
import os
import subprocess
import types

import numpy as np
import pytest

from ros_helpers import REPO, header, import_vision_msgs

import_vision_msgs()
from sensor_msgs.msg import CameraInfo  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from megapose_ros.detection_backoff import DetectionBackoff  # noqa: E402
from megapose_ros.frame_names import node_frame_prefix  # noqa: E402
from megapose_ros.time_sync import ApproximateTimeSync  # noqa: E402
from megapose_ros.tracking import PoseTracker, box_iou, projected_box  # noqa: E402
from msg_adapters.camera_info import camera_info_intrinsics, camera_info_to_K  # noqa: E402
from msg_adapters.depth_checks import depth_problems  # noqa: E402
from msg_adapters.detections import boxes_to_detections, detection_to_box  # noqa: E402
from msg_adapters.image import depth_to_numpy, numpy_to_image  # noqa: E402
from msg_adapters.markers import poses_to_marker_array  # noqa: E402
from msg_adapters.poses import ObjectPose, pose_msg_to_matrix, poses_to_detection3d_array  # noqa: E402


# ---------------------------------------------------------------- camera model
def _camera_info(d):
    """A camera as a calibrated driver publishes it: K of the raw image, P of the rectified one (another
    focal length and principal point, as cv2.getOptimalNewCameraMatrix gives)."""
    msg = CameraInfo(width=640, height=480, distortion_model="plumb_bob")
    msg.k = [600.0, 0.0, 320.0, 0.0, 605.0, 240.0, 0.0, 0.0, 1.0]
    msg.d = list(d)
    msg.p = [550.0, 0.0, 310.5, 0.0, 0.0, 552.0, 236.25, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def test_distorted_camera_uses_the_rectified_projection_matrix():
    K, size, used = camera_info_intrinsics(_camera_info([-0.3, 0.1, 0.001, 0.0, 0.0]))
    assert used == "p" and size == (480, 640)
    np.testing.assert_array_equal(K, [[550, 0, 310.5], [0, 552, 236.25], [0, 0, 1]])
    # Forced k: the raw camera (the node then warns that the image is distorted).
    K, _, used = camera_info_intrinsics(_camera_info([-0.3, 0.1, 0.001, 0.0, 0.0]), "k")
    assert used == "k" and K[0, 0] == 600.0
    # camera_info_to_K keeps meaning `k`.
    assert camera_info_to_K(_camera_info([-0.3, 0, 0, 0, 0]))[0][0, 0] == 600.0


def test_undistorted_camera_uses_k_unless_p_is_forced():
    for d in ([], [0.0] * 5):
        K, _, used = camera_info_intrinsics(_camera_info(d))
        assert used == "k" and K[0, 0] == 600.0 and K[1, 2] == 240.0
    K, _, used = camera_info_intrinsics(_camera_info([]), "p")
    assert used == "p" and K[0, 2] == 310.5
    msg = _camera_info([0.1, 0, 0, 0, 0])
    msg.p = [0.0] * 12   # an uncalibrated rectification
    with pytest.raises(ValueError, match="camera_info p has focal lengths"):
        camera_info_intrinsics(msg)
    with pytest.raises(ValueError, match="intrinsics source"):
        camera_info_intrinsics(msg, "K")


# ---------------------------------------------------------------- detections: the best hypothesis
def test_detection_takes_the_highest_score_not_results_0():
    from vision_msgs.msg import ObjectHypothesisWithPose
    det = boxes_to_detections([("mug", (10, 20, 50, 60), 0.2)]).detections[0]
    for label, score in (("bowl", 0.7), ("cup", float("nan")), ("can", 0.65)):
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id, h.hypothesis.score = label, score
        det.results.append(h)
    assert detection_to_box(det) == ("bowl", (10.0, 20.0, 50.0, 60.0), pytest.approx(0.7))
    only_nan = boxes_to_detections([("mug", (10, 20, 50, 60), None), ("x", (0, 0, 5, 5), None)]).detections
    only_nan[0].results.append(only_nan[1].results[0])
    assert detection_to_box(only_nan[0]).label == "mug"   # no finite score: the first


# ---------------------------------------------------------------- 3D box centre
def _off_centre_object():
    """A mesh whose origin is a corner of its box (as many CAD files): box 0.1 x 0.2 x 0.3 m from the origin,
    centre (0.05, 0.1, 0.15) in the object frame; the object turned 90 deg about z, 1 m in front."""
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [0.2, -0.1, 1.0]
    return ObjectPose("part", T, 0.9, np.array([0.1, 0.2, 0.3]), 4, np.array([0.05, 0.1, 0.15])), T


def test_detection3d_bbox_centre_is_the_mesh_box_centre():
    obj, T = _off_centre_object()
    (det,) = poses_to_detection3d_array([obj], header(1, 2, "cam")).detections
    centre = pose_msg_to_matrix(det.bbox.center)
    # R @ (0.05, 0.1, 0.15) = (-0.1, 0.05, 0.15), added to the object position.
    np.testing.assert_allclose(centre[:3, 3], [0.1, -0.05, 1.15], atol=1e-12)
    np.testing.assert_allclose(centre[:3, :3], T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(pose_msg_to_matrix(det.results[0].pose.pose), T, atol=1e-12)  # the pose itself
    assert (det.bbox.size.x, det.bbox.size.y, det.bbox.size.z) == (0.1, 0.2, 0.3)
    # Without a box centre (unknown mesh): the object origin, as before.
    (det,) = poses_to_detection3d_array([obj._replace(box_center=None)], header()).detections
    np.testing.assert_allclose(pose_msg_to_matrix(det.bbox.center), T, atol=1e-12)


def test_cube_marker_at_box_centre_mesh_marker_at_pose():
    from msg_adapters.markers import MeshResource
    obj, T = _off_centre_object()
    markers, _ = poses_to_marker_array([obj], header(1, 2, "cam"))
    (cube,) = markers.markers
    assert cube.type == Marker.CUBE
    np.testing.assert_allclose(pose_msg_to_matrix(cube.pose)[:3, 3], [0.1, -0.05, 1.15], atol=1e-12)
    markers, _ = poses_to_marker_array([obj], header(), mesh_resources={"part": MeshResource("file:///p.ply", 1e-3)})
    np.testing.assert_allclose(pose_msg_to_matrix(markers.markers[0].pose), T, atol=1e-12)


def test_tracker_projects_the_box_around_its_centre():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 1.0
    centred = projected_box(K, T, [0.1, 0.1, 0.1])
    moved = projected_box(K, T, [0.1, 0.1, 0.1], [0.05, 0.05, 0.05])
    # Box from the origin to (0.1, 0.1, 0.1): x from 320 (z 1.0 .. 1.1: 320) to 320 + 500 * 0.1 / 1.0.
    assert moved == pytest.approx((320.0, 240.0, 370.0, 290.0))
    assert centred[0] < 320 < centred[2]


# ---------------------------------------------------------------- TF prefix from the namespace
def test_tf_prefix_follows_namespace_and_name():
    assert node_frame_prefix("/", "megapose") == "megapose/"
    assert node_frame_prefix("/cam1", "megapose") == "cam1/megapose/"
    assert node_frame_prefix("/robot/cam2/", "pose") == "robot/cam2/pose/"


# ---------------------------------------------------------------- depth problems
def _depth_msg(depth_m, frame_id="cam", encoding="32FC1"):
    if encoding == "16UC1":
        return numpy_to_image(np.asarray(depth_m, np.uint16), "16UC1", header(1, 0, frame_id))
    return numpy_to_image(np.asarray(depth_m, np.float32), "32FC1", header(1, 0, frame_id))


def test_depth_problems():
    good = np.linspace(0.5, 1.5, 12, dtype=np.float32).reshape(3, 4)
    msg = _depth_msg(good)
    assert depth_problems(msg, depth_to_numpy(msg), "cam") == []
    # Another frame: a warning, the frame still usable.
    msg = _depth_msg(good, "cam_depth_optical")
    (p,) = depth_problems(msg, depth_to_numpy(msg), "cam")
    assert p.kind == "depth_frame" and not p.unusable and "'cam_depth_optical'" in p.text
    # Saturated: every pixel at 65535 (16UC1), or every valid pixel at one value.
    msg = _depth_msg(np.full((3, 4), 65535), encoding="16UC1")
    (p,) = depth_problems(msg, depth_to_numpy(msg), "cam")
    assert p.kind == "depth_saturated" and p.unusable and "65.535 m" in p.text
    stuck = np.where(np.arange(12).reshape(3, 4) % 3 == 0, 0.0, 4.0)
    msg = _depth_msg(stuck)
    assert [p.kind for p in depth_problems(msg, depth_to_numpy(msg), "cam")] == ["depth_saturated"]
    msg = _depth_msg(np.zeros((3, 4)))
    assert [(p.kind, p.unusable) for p in depth_problems(msg, depth_to_numpy(msg), "cam")] == [("depth", True)]
    # 32FC1 in millimetres (a converter that forgot the 0.001): named, unusable, its values in the text;
    # the same millimetres as 16UC1 are right, and a far but metric 32FC1 scene is not flagged.
    msg = _depth_msg(1000 * good)
    (p,) = depth_problems(msg, depth_to_numpy(msg), "cam")
    assert p.kind == "depth_units" and p.unusable and "millimetres" in p.text and "median 1000" in p.text
    msg = _depth_msg(np.round(1000 * good).astype(np.uint16), encoding="16UC1")
    assert depth_problems(msg, depth_to_numpy(msg), "cam") == []
    msg = _depth_msg(good * 8)
    assert depth_problems(msg, depth_to_numpy(msg), "cam") == []


def test_sync_names_the_stream_whose_stamps_match_no_image():
    sync = ApproximateTimeSync(["image", "camera_info", "depth"], tolerance_s=0.005, queue_size=3,
                               stamp_of=lambda m: m)
    ms = 1_000_000
    for i in range(8):   # depth stamped 20 ms after its image: never within 5 ms
        t = 1000 * ms + i * 100 * ms
        assert sync.push("depth", t + 20 * ms) is None
        assert sync.push("camera_info", t) is None
        assert sync.push("image", t) is None
    assert sync.stats.unmatched == {"depth": 5}   # 8 images, 3 still queued
    assert sync.stats.nearest_offset_s["depth"] == pytest.approx(0.02)
    assert sync.stats.reasons["overflow"] > 0


# ---------------------------------------------------------------- back-off of failed detections
def test_backoff_waits_then_comes_last_and_forgets_on_success():
    D = types.SimpleNamespace
    backoff = DetectionBackoff(box_iou)
    a, b = D(label="a", box=(0, 0, 10, 10), score=0.9), D(label="b", box=(20, 0, 30, 10), score=0.5)
    backoff.next_frame()
    assert backoff.order([a, b]) == ([a, b], 0)
    backoff.record(a, ok=False)
    a_moved = D(label="a", box=(1, 0, 11, 10), score=0.9)   # the same object, the box moved a pixel
    backoff.next_frame()
    assert backoff.order([a_moved, b]) == ([b], 1)          # frame 2: waits
    backoff.next_frame()
    assert backoff.order([a_moved, b]) == ([b, a_moved], 0)  # frame 3: may go again, after the others
    backoff.record(a_moved, ok=False)                        # 2nd failure: waits 2 frames
    for _ in range(2):
        backoff.next_frame()
        assert backoff.order([a_moved]) == ([], 1)
    backoff.next_frame()
    assert backoff.order([a_moved]) == ([a_moved], 0)
    backoff.record(a_moved, ok=True)
    assert backoff.waiting == 0


class _HoleEstimator:
    """Three objects; the estimate of 'a' always fails (no depth in its box), the others succeed."""
    labels = ["a", "b", "c"]

    def __init__(self):
        self.estimated = []

    def mesh_extents(self, label):
        return np.array([0.1, 0.1, 0.1])

    def mesh_aabb(self, label):
        return np.array([[-0.05] * 3, [0.05] * 3])

    def estimate(self, rgb, K, detections, depth=None, n_refiner_iterations=5):
        self.estimated.append([d.label for d in detections])
        out = []
        for d in detections:
            T = np.eye(4)
            T[:3, 3] = np.linalg.inv(K) @ [(d.box[0] + d.box[2]) / 2, (d.box[1] + d.box[3]) / 2, 1.0]
            out.append(types.SimpleNamespace(TCO=T, score=0.9, box=d.box,
                                             error="no valid depth in the box" if d.label == "a" else None))
        return out

    def track(self, rgb, K, previous, depth=None, n_refiner_iterations=1):
        return [types.SimpleNamespace(TCO=T, score=0.9, box=None, error=None) for _, T in previous]


def test_failed_detection_does_not_starve_the_others():
    est = _HoleEstimator()
    tracker = PoseTracker(est, mode="track", max_new_objects_per_frame=1)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    D = types.SimpleNamespace
    dets = [D(label="a", box=(100, 100, 160, 160), score=0.99), D(label="b", box=(300, 100, 360, 160), score=0.8),
            D(label="c", box=(500, 100, 560, 160), score=0.7)]
    seen = []
    for _ in range(4):
        out = tracker.step(np.zeros((480, 640, 3), np.uint8), K, dets)
        seen.append(sorted(o.label for o in out.objects))
    # 'a' (best score) fails on frame 1; b and c get their estimate on frames 2 and 3.
    assert est.estimated[:3] == [["a"], ["b"], ["c"]]
    assert seen[2] == ["b", "c"] and seen[3] == ["b", "c"]
    # Over 30 frames 'a' is retried ever more rarely (back-off 1, 2, 4, 8, 16 frames).
    for _ in range(26):
        tracker.step(np.zeros((480, 640, 3), np.uint8), K, dets)
    assert sum(calls == ["a"] for calls in est.estimated) <= 5


# ---------------------------------------------------------------- launch arguments
def test_launch_file_has_namespace_sim_time_and_log_level(monkeypatch):
    from launch_stand_in import LaunchFile
    launch = LaunchFile(monkeypatch)
    declared = launch.declared
    assert declared["namespace"] == "" and declared["log_level"] == "info" and declared["use_sim_time"] == ""
    node = launch.node(params_file="/p.yaml", namespace="cam1", use_sim_time="true", log_level="debug")
    assert node.kwargs["namespace"] == "cam1" and node.kwargs["name"] == "megapose"
    assert node.kwargs["parameters"] == ["/p.yaml", {"use_sim_time": True}]
    assert node.kwargs["arguments"] == ["--ros-args", "--log-level", "debug"]


# ---------------------------------------------------------------- command-line tools without the environment
def _bare_env():
    """A new shell's environment: no AMENT_PREFIX_PATH, PYTHONPATH, LD_LIBRARY_PATH of the workspace."""
    return {"HOME": os.environ.get("HOME", "/root"), "PATH": "/usr/local/bin:/usr/bin:/bin",
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", "153")}


@pytest.mark.timeout(120)
def test_demo_without_the_environment_says_what_to_source(tmp_path):
    exe = REPO / ".venv" / "bin" / "megapose-demo"
    assert exe.is_file()
    proc = subprocess.run([str(exe), "--out", str(tmp_path), "--frames", "1"], env=_bare_env(),
                          capture_output=True, text=True, timeout=100)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and f"source {REPO / 'scripts' / 'env.sh'}" in lines[0], proc.stderr


def test_bench_node_says_why_first_pose_is_missing(monkeypatch, capsys):
    from megapose_ros.benchmarks import node as bench_node
    monkeypatch.setattr(bench_node, "lmo_frame", lambda data: None)
    out = bench_node.first_pose_phase(types.SimpleNamespace(data="/nowhere"), "geometric", True, True)
    assert out["first_pose_s"] is None and out["all_objects_s"] is None
    assert "no LM-O data" in out["first_pose_skipped"]
    assert "first_pose_s and all_objects_s not measured" in capsys.readouterr().err
