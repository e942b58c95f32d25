"""msg_adapters: conversions between ROS messages and arrays, on message objects built here (no DDS)."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image

from ros_helpers import header, import_vision_msgs

vm = import_vision_msgs()

from msg_adapters.camera_info import camera_info_has_distortion, camera_info_to_K  # noqa: E402
from msg_adapters.detections import detection_to_box, detections_to_boxes, detections_to_boxes_checked  # noqa: E402
from msg_adapters.diagnostics import make_diagnostic_array, make_diagnostic_status  # noqa: E402
from msg_adapters.image import depth_to_numpy, image_to_numpy, numpy_to_image  # noqa: E402
from msg_adapters.markers import MeshResource, poses_to_marker_array  # noqa: E402
from msg_adapters.poses import ObjectPose, pose_to_msg, poses_to_detection3d_array, rotmat_to_quat_xyzw  # noqa: E402

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)


# ---------------------------------------------------------------- images
@pytest.mark.parametrize("encoding, pixels", [
    ("rgb8", RGB),
    ("bgr8", RGB[..., ::-1]),
    ("rgba8", np.concatenate([RGB, np.full((5, 7, 1), 9, np.uint8)], axis=2)),
    ("bgra8", np.concatenate([RGB[..., ::-1], np.full((5, 7, 1), 9, np.uint8)], axis=2)),
])
@pytest.mark.parametrize("pad", [0, 3])
def test_color_encodings_give_rgb(encoding, pixels, pad):
    msg = numpy_to_image(pixels, encoding, header(1, 2), step=7 * pixels.shape[2] + pad)
    assert msg.step == 7 * pixels.shape[2] + pad and len(msg.data) == msg.step * 5
    out = image_to_numpy(msg)
    assert out.dtype == np.uint8 and out.shape == (5, 7, 3) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, RGB)


def test_mono8_is_replicated():
    grey = RGB[..., 0]
    out = image_to_numpy(numpy_to_image(grey, "mono8", step=9))
    np.testing.assert_array_equal(out, np.repeat(grey[..., None], 3, axis=2))


def test_image_does_not_alias_message_buffer():
    msg = numpy_to_image(RGB, "rgb8")
    out = image_to_numpy(msg)
    msg.data[0] = (int(msg.data[0]) + 1) % 256
    assert out[0, 0, 0] == RGB[0, 0, 0]


def test_is_bigendian_ignored_for_8_bit():
    msg = numpy_to_image(RGB, "rgb8")
    msg.is_bigendian = 1
    np.testing.assert_array_equal(image_to_numpy(msg), RGB)


@pytest.mark.parametrize("mutate, match", [
    (lambda m: setattr(m, "encoding", "yuv422"), "unsupported image encoding 'yuv422'"),
    (lambda m: setattr(m, "encoding", "16UC1"), "unsupported image encoding '16UC1'"),
    (lambda m: setattr(m, "height", 6), "expected step \\* height"),
    (lambda m: setattr(m, "step", 20), "step 20 < width"),
    (lambda m: setattr(m, "width", 0), "empty image"),
    (lambda m: setattr(m, "data", bytes(m.data)[:-1]), "expected step \\* height"),
])
def test_bad_images_raise(mutate, match):
    msg = numpy_to_image(RGB, "rgb8")
    mutate(msg)
    with pytest.raises(ValueError, match=match):
        image_to_numpy(msg)


def test_depth_16uc1_millimetres_both_byte_orders():
    mm = np.array([[0, 1, 1000], [65535, 250, 7]], dtype=np.uint16)
    little = numpy_to_image(mm, "16UC1", step=8)
    np.testing.assert_allclose(depth_to_numpy(little), mm.astype(np.float32) / 1000, rtol=1e-6)
    big = Image(height=2, width=3, encoding="16UC1", is_bigendian=1, step=6)
    big.data = mm.astype(">u2").tobytes()
    out = depth_to_numpy(big)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    np.testing.assert_allclose(out, mm.astype(np.float32) / 1000, rtol=1e-6)


def test_depth_32fc1_invalid_values_become_zero():
    m = np.array([[1.5, np.nan, np.inf], [-np.inf, -2.0, 0.25]], dtype=np.float32)
    out = depth_to_numpy(numpy_to_image(m, "32FC1"))
    np.testing.assert_array_equal(out, np.array([[1.5, 0, 0], [0, 0, 0.25]], dtype=np.float32))
    big = Image(height=2, width=3, encoding="32FC1", is_bigendian=1, step=16)
    big.data = np.pad(m.astype(">f4").view(np.uint8).reshape(2, 12), ((0, 0), (0, 4))).tobytes()
    np.testing.assert_array_equal(depth_to_numpy(big), out)


def test_depth_rejects_colour_encoding():
    with pytest.raises(ValueError, match="unsupported image encoding 'rgb8'"):
        depth_to_numpy(numpy_to_image(RGB, "rgb8"))


def test_numpy_to_image_checks_shape_and_keeps_header():
    with pytest.raises(ValueError, match=r"rgb8 needs an \[H, W, 3\]"):
        numpy_to_image(RGB[..., :2], "rgb8")
    with pytest.raises(ValueError, match="unsupported image encoding"):
        numpy_to_image(RGB, "jpeg")
    with pytest.raises(ValueError, match="step 5 <"):
        numpy_to_image(RGB, "rgb8", step=5)
    msg = numpy_to_image(RGB, "rgb8", header(12, 34, "cam"))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (12, 34, "cam")
    assert (msg.height, msg.width, msg.is_bigendian) == (5, 7, 0)


# ---------------------------------------------------------------- camera_info
def camera_info(k=(500.0, 0, 320, 0, 510.0, 240, 0, 0, 1), w=640, h=480):
    msg = CameraInfo(width=w, height=h)
    msg.k = [float(v) for v in k]
    return msg


def test_camera_info_to_K():
    K, hw = camera_info_to_K(camera_info())
    assert K.dtype == np.float64 and K.shape == (3, 3) and hw == (480, 640)
    np.testing.assert_array_equal(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])


@pytest.mark.parametrize("k, match", [
    ((0.0,) * 9, "focal lengths"),
    ((500, 0, 320, 0, math.nan, 240, 0, 0, 1), "not finite"),
    ((500, 0, 320, 0, math.inf, 240, 0, 0, 1), "not finite"),
    ((-500, 0, 320, 0, 500, 240, 0, 0, 1), "focal lengths"),
    ((500, 0, 320, 0, 500, 240, 0, 0, 0), "last row"),
])
def test_camera_info_bad_K(k, match):
    with pytest.raises(ValueError, match=match):
        camera_info_to_K(camera_info(k))


def test_camera_info_bad_size_binning_roi():
    with pytest.raises(ValueError, match="image size is 0x0"):
        camera_info_to_K(camera_info(w=0, h=0))
    msg = camera_info()
    msg.binning_x = 2
    with pytest.raises(ValueError, match="binning"):
        camera_info_to_K(msg)
    msg = camera_info()
    msg.roi.width, msg.roi.height, msg.roi.x_offset = 100, 100, 10
    with pytest.raises(ValueError, match="region of interest"):
        camera_info_to_K(msg)
    msg.roi.width, msg.roi.height, msg.roi.x_offset = 640, 480, 0  # full-image ROI is fine
    camera_info_to_K(msg)


def test_camera_info_distortion():
    msg = camera_info()
    assert not camera_info_has_distortion(msg)
    msg.d = [0.0] * 5
    assert not camera_info_has_distortion(msg)
    msg.d = [0.1, 0, 0, 0, 0]
    assert camera_info_has_distortion(msg)


# ---------------------------------------------------------------- detections
def detection(label="mug", cx=100.0, cy=50.0, sx=20.0, sy=10.0, theta=0.0, score=0.8):
    det = vm.Detection2D()
    det.bbox.center.position.x, det.bbox.center.position.y, det.bbox.center.theta = cx, cy, theta
    det.bbox.size_x, det.bbox.size_y = sx, sy
    if label is not None:
        hyp = vm.ObjectHypothesisWithPose()
        hyp.hypothesis.class_id, hyp.hypothesis.score = label, score
        det.results.append(hyp)
    return det


def test_detection_to_box():
    b = detection_to_box(detection())
    assert b.label == "mug" and b.box == (90.0, 45.0, 110.0, 55.0) and b.score == pytest.approx(0.8)
    label, box, score = b  # a plain (label, box, score) tuple too
    assert label == "mug"


def test_detection_best_hypothesis_and_nan_score():
    det = detection(score=math.nan)
    b = detection_to_box(det)
    assert b.label == "mug" and b.score is None
    extra = vm.ObjectHypothesisWithPose()
    extra.hypothesis.class_id, extra.hypothesis.score = "other", 0.99
    det.results.append(extra)
    b = detection_to_box(det)   # the highest score, not results[0] (vision_msgs does not order them)
    assert b.label == "other" and b.score == pytest.approx(0.99)


def test_rotated_box_becomes_enclosing_box():
    b = detection_to_box(detection(sx=20, sy=10, theta=math.pi / 2))
    np.testing.assert_allclose(b.box, (95, 40, 105, 60), atol=1e-9)
    b = detection_to_box(detection(sx=10, sy=10, theta=math.pi / 4))
    half = 5 * math.sqrt(2)
    np.testing.assert_allclose(b.box, (100 - half, 50 - half, 100 + half, 50 + half), atol=1e-9)


def test_box_clipped_to_image():
    b = detection_to_box(detection(cx=5, cy=5, sx=20, sy=20), image_size=(480, 640))
    assert b.box == (0.0, 0.0, 15.0, 15.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(label=None), "no class hypothesis"),
    (dict(label=""), "empty class_id"),
    (dict(sx=0.0), "degenerate box"),
    (dict(sy=-3.0), "degenerate box"),
    (dict(cx=math.nan), "non-finite"),
    (dict(sx=math.inf), "non-finite"),
    (dict(cx=1000.0), "outside the 640x480 image"),
    (dict(cx=-10.5, sx=20.0), "outside the 640x480 image"),  # only 0.5 px inside
])
def test_degenerate_detections_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        detection_to_box(detection(**kwargs), image_size=(480, 640))


def test_detections_to_boxes_keeps_order_and_reasons():
    msg = vm.Detection2DArray(header=header(3, 4))
    msg.detections = [detection("a"), detection("b", sx=0.0), detection("c", cx=300.0)]
    boxes, rejected = detections_to_boxes_checked(msg, (480, 640))
    assert [b.label for b in boxes] == ["a", "c"]
    assert len(rejected) == 1 and rejected[0].startswith("detection 1:") and "degenerate" in rejected[0]
    assert detections_to_boxes(msg, (480, 640)) == boxes
    assert detections_to_boxes(vm.Detection2DArray()) == []


# ---------------------------------------------------------------- poses
def quat_close(q, ref):
    q, ref = np.asarray(q), np.asarray(ref)
    return min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9


@pytest.mark.parametrize("R", [
    np.eye(3),
    Rotation.from_rotvec([math.pi, 0, 0]).as_matrix(),
    Rotation.from_rotvec([0, math.pi, 0]).as_matrix(),
    Rotation.from_rotvec([0, 0, math.pi]).as_matrix(),
    Rotation.from_rotvec(math.pi * np.array([1, 1, 1]) / math.sqrt(3)).as_matrix(),
    Rotation.from_rotvec([1e-9, -2e-9, 0]).as_matrix(),
    *Rotation.random(20, random_state=1).as_matrix(),
])
def test_rotmat_to_quat_matches_scipy(R):
    q = rotmat_to_quat_xyzw(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
    assert quat_close(q, Rotation.from_matrix(R).as_quat())
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-9)


def test_rotmat_to_quat_normalises_noisy_rotation():
    R = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix() * 1.001 + 1e-4
    q = rotmat_to_quat_xyzw(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    assert (Rotation.from_quat(q).inv() * Rotation.from_rotvec([0.3, -0.2, 0.1])).magnitude() < 1e-3


def test_pose_to_msg():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    T[:3, 3] = (0.1, -0.2, 0.75)
    h = header(5, 6, "cam_optical")
    msg = pose_to_msg(T, h)
    assert msg.header.frame_id == "cam_optical" and msg.header.stamp.sec == 5
    p, o = msg.pose.position, msg.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((0.1, -0.2, 0.75))
    assert quat_close((o.x, o.y, o.z, o.w), Rotation.from_matrix(T[:3, :3]).as_quat())


@pytest.mark.parametrize("T, match", [
    (np.eye(3), "must be \\[4, 4\\]"),
    (np.full((4, 4), np.nan), "non-finite"),
    (np.diag([1.0, 1.0, 1.0, 2.0]), "last row"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rotation"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "not a rotation"),
])
def test_pose_to_msg_rejects_non_rigid(T, match):
    with pytest.raises(ValueError, match=match):
        pose_to_msg(T, header())


def pose_at(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def test_poses_to_detection3d_array():
    h = header(7, 8, "cam")
    objs = [ObjectPose("mug", pose_at(0, 0, 1), 0.75, np.array([0.1, 0.2, 0.3]), 4),
            ObjectPose("box", pose_at(0.1, 0, 2), None, None, 9)]
    msg = poses_to_detection3d_array(objs, h)
    assert msg.header.frame_id == "cam" and len(msg.detections) == 2
    d0, d1 = msg.detections
    assert d0.header.stamp.sec == 7 and d0.id == "4" and d1.id == "9"
    assert d0.results[0].hypothesis.class_id == "mug" and d0.results[0].hypothesis.score == pytest.approx(0.75)
    assert d0.results[0].pose.pose.position.z == pytest.approx(1.0)
    assert d0.bbox.center.position.z == pytest.approx(1.0) and d0.bbox.center.orientation.w == pytest.approx(1.0)
    assert (d0.bbox.size.x, d0.bbox.size.y, d0.bbox.size.z) == pytest.approx((0.1, 0.2, 0.3))
    assert d1.results[0].hypothesis.score == 0.0 and d1.bbox.size.x == 0.0
    assert poses_to_detection3d_array([], h).detections == []


# ---------------------------------------------------------------- markers
def test_markers_cube_mesh_and_deletes():
    from visualization_msgs.msg import Marker
    h = header(1, 0, "cam")
    objs = [ObjectPose("mug", pose_at(0, 0, 1), 0.9, np.array([0.1, 0.2, 0.3]), 1),
            ObjectPose("duck", pose_at(0, 0, 2), 0.8, np.array([0.05, 0.05, 0.05]), 2)]
    meshes = {"duck": MeshResource("file:///meshes/duck.ply", 0.001)}
    arr, ids = poses_to_marker_array(objs, h, (), meshes)
    assert ids == {1, 2} and [m.id for m in arr.markers] == [1, 2]
    cube, mesh = arr.markers
    assert cube.type == Marker.CUBE and cube.action == Marker.ADD and cube.header.frame_id == "cam"
    assert (cube.scale.x, cube.scale.y, cube.scale.z) == pytest.approx((0.1, 0.2, 0.3))
    assert cube.pose.position.z == pytest.approx(1.0) and 0 < cube.color.a <= 1 and cube.ns == "megapose"
    assert mesh.type == Marker.MESH_RESOURCE and mesh.mesh_resource == "file:///meshes/duck.ply"
    assert mesh.scale.x == pytest.approx(0.001)
    # object 1 vanishes: a DELETE for it, then the remaining object.
    arr, ids = poses_to_marker_array(objs[1:], h, ids, meshes)
    assert ids == {2}
    assert [(m.action, m.id) for m in arr.markers] == [(Marker.DELETE, 1), (Marker.ADD, 2)]
    # everything vanishes: one DELETEALL; then nothing to say.
    arr, ids = poses_to_marker_array([], h, ids)
    assert ids == set() and [m.action for m in arr.markers] == [Marker.DELETEALL]
    assert arr.markers[0].header.frame_id == "cam"
    arr, ids = poses_to_marker_array([], h, ids)
    assert arr.markers == [] and ids == set()


def test_markers_reject_duplicate_ids():
    objs = [ObjectPose("a", np.eye(4), None, None, 3), ObjectPose("b", np.eye(4), None, None, 3)]
    with pytest.raises(ValueError, match="not unique"):
        poses_to_marker_array(objs, header())


def test_markers_default_cube_size():
    arr, _ = poses_to_marker_array([ObjectPose("a", np.eye(4))], header())
    assert arr.markers[0].scale.x == pytest.approx(0.02)


# ---------------------------------------------------------------- diagnostics
def test_diagnostic_array():
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticStatus
    arr = make_diagnostic_array([
        {"name": "megapose: pose estimation", "level": "warn", "message": "slow", "hardware_id": "cpu",
         "values": {"rate_hz": 2.34567, "frames": 3, "last_error": None, "use_depth": False, "lat": math.nan}},
        {"name": "other"},
    ], Time(sec=3, nanosec=4))
    assert arr.header.stamp.sec == 3 and len(arr.status) == 2
    s = arr.status[0]
    assert s.level == DiagnosticStatus.WARN and s.name == "megapose: pose estimation" and s.hardware_id == "cpu"
    assert {kv.key: kv.value for kv in s.values} == {"rate_hz": "2.346", "frames": "3", "last_error": "",
                                                     "use_depth": "false", "lat": "nan"}
    assert arr.status[1].level == DiagnosticStatus.OK
    assert make_diagnostic_status("x", 2).level == DiagnosticStatus.ERROR
    with pytest.raises(ValueError, match="unknown diagnostic level"):
        make_diagnostic_status("x", "fatal")
