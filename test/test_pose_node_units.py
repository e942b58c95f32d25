"""Pose node pieces without networks: optional detections in the stamp sync, the mailbox priority, tracking
frames without detections, the new parameters (checks and what reaches create_estimator), the
message round trips used by the node's clients."""
import random
import time
from types import SimpleNamespace

import numpy as np
import pytest

from megapose_ros.flow import HeapTrimmer, LatestSlot, StaleFrameGate
from megapose_ros.time_sync import ApproximateTimeSync, stamp_ns
from megapose_ros.tracking import PoseTracker, projected_box

MS = 1_000_000


def msg(t_ms, tag=""):
    ns = int(round(t_ms * MS))
    return SimpleNamespace(tag=tag, header=SimpleNamespace(stamp=SimpleNamespace(sec=ns // 10**9, nanosec=ns % 10**9)))


def sync(timeout_s=0.1, tol_s=0.005, streams=("image", "camera_info", "detections")):
    return ApproximateTimeSync(list(streams), tol_s, 10, optional=["detections"], optional_timeout_s=timeout_s)


def stamps(match):
    return {k: stamp_ns(v) / MS for k, v in match.items()}


# ---------------------------------------------------------------- sync: optional detections
def test_complete_sets_are_emitted_at_once():
    s = sync()
    assert s.push("image", msg(0)) is None and s.push("camera_info", msg(0)) is None
    assert stamps(s.push("detections", msg(0))) == {"image": 0, "camera_info": 0, "detections": 0}
    assert s.stats.partial == 0


def test_frame_without_detections_waits_for_stream_time_then_goes_without():
    s = sync(timeout_s=0.1)
    s.push("image", msg(0))
    assert s.push("camera_info", msg(0)) is None           # waits for its detections
    s.push("image", msg(33))
    assert s.push("camera_info", msg(100)) is None         # 100 ms later: not more than the timeout yet
    m = s.push("camera_info", msg(133))                    # any stream, > 100 ms after frame 0
    # image 33 has no camera_info within tolerance: frame 0 goes, without detections
    assert stamps(m) == {"image": 0, "camera_info": 0}
    assert s.stats.partial == 1 and s.stats.matched == 1
    assert s.push("detections", msg(0)) is None and s.stats.reasons["late"] == 1  # too late for frame 0


def test_detections_stream_moving_past_releases_the_frame():
    s = sync(timeout_s=0.0, tol_s=0.005)
    s.push("image", msg(0))
    s.push("camera_info", msg(0))
    assert s.push("detections", msg(4)) is not None        # within tolerance: a complete set
    s.push("image", msg(33))
    assert s.push("camera_info", msg(33)) is None
    m = s.push("detections", msg(66))                       # the detector is past frame 33: no detection for it
    assert stamps(m) == {"image": 33, "camera_info": 33}
    s.push("image", msg(66))
    assert stamps(s.push("camera_info", msg(66))) == {"image": 66, "camera_info": 66, "detections": 66}


def test_a_late_complete_set_is_preferred_to_an_older_partial_one():
    s = sync(timeout_s=0.1)
    for t in (0, 33):
        s.push("image", msg(t))
        s.push("camera_info", msg(t))
    assert stamps(s.push("detections", msg(33))) == {"image": 33, "camera_info": 33, "detections": 33}
    assert s.stats.dropped["image"] == 1 and s.stats.partial == 0  # frame 0 superseded


def test_required_streams_are_never_given_up_on():
    s = sync(timeout_s=0.0)
    s.push("image", msg(0))
    s.push("detections", msg(0))
    assert s.push("image", msg(500)) is None and s.push("detections", msg(500)) is None  # no camera_info
    s.clear()
    assert s.pending() == {"image": 0, "camera_info": 0, "detections": 0}


def test_optional_streams_validation():
    with pytest.raises(ValueError, match="optional"):
        ApproximateTimeSync(["image", "camera_info"], 0.01, optional=["image"])
    with pytest.raises(ValueError, match="optional"):
        ApproximateTimeSync(["image", "camera_info"], 0.01, optional=["depth"])
    with pytest.raises(ValueError, match="optional_timeout_s"):
        ApproximateTimeSync(["image", "camera_info"], 0.01, optional=["camera_info"], optional_timeout_s=-1)
    # without optional streams nothing changes: an incomplete set never goes
    s = ApproximateTimeSync(["image", "camera_info", "detections"], 0.005)
    s.push("image", msg(0))
    s.push("camera_info", msg(0))
    assert s.push("camera_info", msg(10_000)) is None and s.stats.partial == 0


# ---------------------------------------------------------------- mailbox priority
def test_latest_slot_priority():
    slot = LatestSlot()
    assert slot.put("with detections", priority=1) is False
    assert slot.put("without", priority=0) is True          # refused: the frame with detections waits
    assert slot.get(timeout=0.01) == "with detections" and slot.dropped == 1
    slot.put("without 1", priority=0)
    assert slot.put("with 2", priority=1) is True and slot.put("with 3", priority=1) is True
    assert slot.get(timeout=0.01) == "with 3" and slot.dropped == 3
    slot.put("a")
    slot.put("b")                                           # equal priorities: newest wins, as before
    assert slot.get(timeout=0.01) == "b"


# ---------------------------------------------------------------- stale-frame skipping
def _gate_at(period_s, processing_s, n=8):
    gate = StaleFrameGate()
    for i in range(n):
        gate.arrived(i * period_s)
        gate.processed(processing_s)
    return gate


def test_stale_frames_are_skipped_once_when_the_worker_keeps_about_up():
    gate = _gate_at(1 / 30, 0.030)
    assert gate.period_s() == pytest.approx(1 / 30)
    assert not gate.should_skip(0.010)             # fresh enough: processed
    assert gate.should_skip(0.020)                 # over half a period late: the next frame is served instead
    assert not gate.should_skip(0.030)             # never twice in a row: at least 2 of 3 frames processed
    assert gate.should_skip(0.020) and gate.skipped == 2
    assert not gate.should_skip(0.030, keep=True)  # a frame with detections is always processed


def test_no_skipping_when_the_worker_is_too_slow_or_before_it_has_measured():
    assert not _gate_at(1 / 30, 0.045).should_skip(0.030)       # 1.35 periods: skipping would cost the rate
    assert not _gate_at(1 / 30, 0.030, n=3).should_skip(0.030)  # too few samples of period and processing
    slow_then_fast = _gate_at(1 / 30, 0.060)
    for _ in range(10):
        slow_then_fast.processed(0.025)                         # exponential average follows the new speed
    assert slow_then_fast.should_skip(0.020)


def test_heap_trimmer_trims_at_most_once_per_period():
    now = [100.0]
    trimmer = HeapTrimmer(period_s=5.0, clock=lambda: now[0])
    assert trimmer.available                     # glibc here
    assert not trimmer.maybe_trim()              # the period starts at creation
    now[0] += 5.0
    assert trimmer.maybe_trim() and not trimmer.maybe_trim() and trimmer.trims == 1
    now[0] += 4.9
    assert not trimmer.maybe_trim()
    now[0] += 0.2
    assert trimmer.maybe_trim() and trimmer.trims == 2


# ---------------------------------------------------------------- tracking without detections
K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
RGB = np.zeros((480, 640, 3), np.uint8)


class Estimator:
    labels = ["mug"]

    def __init__(self):
        self.calls, self.score = [], 0.9

    def mesh_extents(self, label):
        return np.array([0.1, 0.1, 0.1])

    def mesh_aabb(self, label):
        return np.array([[-0.05] * 3, [0.05] * 3])

    def estimate(self, rgb, K, detections, depth=None, n_refiner_iterations=5):
        self.calls.append("estimate")
        T = np.eye(4)
        T[2, 3] = 1.0
        return [SimpleNamespace(TCO=T, score=self.score, error=None, box=d.box) for d in detections]

    def track(self, rgb, K, previous, depth=None, n_refiner_iterations=1):
        self.calls.append("track")
        return [SimpleNamespace(TCO=T, score=self.score, error=None, box=None) for _, T in previous]


def mug():
    T = np.eye(4)
    T[2, 3] = 1.0
    return SimpleNamespace(label="mug", box=projected_box(K, T, np.array([0.1, 0.1, 0.1])), score=0.9)


def test_frames_without_detections_track_only_and_do_not_count_as_missed():
    est = Estimator()
    tr = PoseTracker(est, mode="track", lost_after_frames=2, score_threshold=0.3)
    assert tr.step(RGB, K, None).objects == [] and est.calls == []   # nothing tracked yet: nothing to do
    tr.step(RGB, K, [mug()])
    for _ in range(5):                                                # a slow detector: 5 frames without output
        out = tr.step(RGB, K, None)
        assert [t.source for t in out.objects] == ["track"] and out.objects[0].frames_without_detection == 0
    assert est.calls == ["estimate"] + ["track"] * 5
    out = tr.step(RGB, K, [])                                         # the detector ran and saw nothing
    assert out.objects[0].frames_without_detection == 1
    out = tr.step(RGB, K, None)
    assert out.objects[0].frames_without_detection == 1
    out = tr.step(RGB, K, [])
    assert out.objects == [] and out.events["lost_no_detection"] == 1   # the lost counter still works
    tr.step(RGB, K, [mug()])
    est.score = 0.1
    out = tr.step(RGB, K, None)
    assert out.objects == [] and out.events["lost_low_score"] == 1      # and so does the score


def test_estimate_mode_without_detections_does_nothing():
    est = Estimator()
    tr = PoseTracker(est, mode="estimate")
    tr.step(RGB, K, [mug()])
    out = tr.step(RGB, K, None)
    assert out.objects == [] and est.calls == ["estimate"] and len(tr.tracks) == 1


# ---------------------------------------------------------------- node parameters
@pytest.fixture
def rclpy_context(monkeypatch):
    import rclpy
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = random.randint(100, 199)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def make_node(ctx, **params):
    from rclpy.parameter import Parameter

    from megapose_ros.pose_node import PoseNode
    return PoseNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


@pytest.mark.timeout(30)
@pytest.mark.parametrize("params, match", [
    ({"coarse_run_dir": "/runs/c"}, "both coarse_run_dir and refiner_run_dir"),
    ({"refiner_run_dir": "/runs/r"}, "both coarse_run_dir and refiner_run_dir"),
    ({"so3_grid_size": 100}, "so3_grid_size must be one of"),
    ({"n_pose_hypotheses": -1}, "n_pose_hypotheses must be >= 0"),
    ({"dtype": "fp16"}, "dtype must be auto, fp32 or bf16"),
    ({"detections_timeout_s": -0.5}, "detections_timeout_s must be >= 0"),
    ({"model": "geometric"}, "model 'geometric' scores poses against the depth image: it needs depth .the node: "
                             "use_depth:=true"),
])
def test_bad_parameters_are_refused(rclpy_context, params, match):
    from megapose_ros.pose_node import ConfigError
    with pytest.raises(ConfigError, match=match):
        make_node(rclpy_context, meshes_dir="/nonexistent", **params)


def test_grid_sizes_match_the_core():
    from megapose_core.hypotheses import SO3_GRID_SIZES
    from megapose_ros.parameters import SO3_GRID_SIZES as NODE_SIZES
    assert set(NODE_SIZES) == set(SO3_GRID_SIZES) | {512}


@pytest.mark.timeout(30)
@pytest.mark.parametrize("params, expected", [
    ({"coarse_run_dir": "/runs/c1", "refiner_run_dir": "/runs/r1", "so3_grid_size": 72, "n_pose_hypotheses": 5,
      "dtype": "fp32"},
     {"coarse_run_dir": "/runs/c1", "refiner_run_dir": "/runs/r1", "so3_grid_size": 72, "n_pose_hypotheses": 5,
      "dtype": "fp32"}),
    ({}, {"coarse_run_dir": None, "refiner_run_dir": None, "so3_grid_size": 576, "dtype": "auto"}),
])
def test_parameters_reach_the_estimator(rclpy_context, monkeypatch, params, expected):
    got = {}

    class FakeEstimator:
        labels, requires_depth, model_name, model_note, mesh_db = ["mug"], False, "fake-model", "", {}

    def create_estimator(**kwargs):
        got.update(kwargs)
        return FakeEstimator()

    from megapose_core import estimators
    monkeypatch.setattr(estimators, "create_estimator", create_estimator)
    node = make_node(rclpy_context, meshes_dir="/nonexistent", **params)
    try:
        deadline = time.monotonic() + 20
        while node.diagnostics_status()["values"]["state"] != "ready" and time.monotonic() < deadline:
            time.sleep(0.05)
        values = node.diagnostics_status()["values"]
        assert values["state"] == "ready", values["last_error"]
        assert values["model"] == "fake-model"
        for key in ("last_stage", "estimate_steps", "track_steps", "frames_without_detections",
                    "last_frame_stamp_ns", "sets_without_detections"):
            assert key in values
    finally:
        node.stop()
        node.destroy_node()
    assert {k: got.get(k) for k in expected} == expected
    if "n_pose_hypotheses" not in expected:
        assert "n_pose_hypotheses" not in got  # 0 = the model's default: not passed


@pytest.mark.timeout(30)
@pytest.mark.parametrize("reliable", [False, True])
def test_image_streams_keep_a_short_dds_queue(rclpy_context, monkeypatch, reliable):
    """Fast DDS keeps one buffer of the largest sample's size per sample a reader ever held at once: the
    image and depth subscriptions keep IMAGE_QUEUE_DEPTH samples (not the 5 / 10 of the small streams), so
    that falling behind once does not leave megabytes held for the rest of the run."""
    from rclpy.qos import ReliabilityPolicy

    from megapose_ros.pose_node import IMAGE_QUEUE_DEPTH

    class FakeEstimator:
        labels, requires_depth, model_name, model_note, mesh_db = ["mug"], True, "fake-model", "", {}

    from megapose_core import estimators
    monkeypatch.setattr(estimators, "create_estimator", lambda **kwargs: FakeEstimator())
    node = make_node(rclpy_context, meshes_dir="/nonexistent", use_depth=True, reliable_qos=reliable)
    try:
        def input_qos():   # the subscriptions are created on activation, after the model is ready
            return {sub.topic_name.rsplit("/", 1)[-1]: sub.qos_profile for sub in list(node.subscriptions)
                    if sub.topic_name.rsplit("/", 1)[-1] in ("image", "depth", "camera_info", "detections")}
        deadline = time.monotonic() + 20
        while len(input_qos()) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        qos = input_qos()
        assert sorted(qos) == ["camera_info", "depth", "detections", "image"]
        assert IMAGE_QUEUE_DEPTH <= 2 and qos["image"].depth == qos["depth"].depth == IMAGE_QUEUE_DEPTH
        assert qos["camera_info"].depth == qos["detections"].depth == (10 if reliable else 5)
        want = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
        assert {q.reliability for q in qos.values()} == {want}
    finally:
        node.stop()
        node.destroy_node()


# ---------------------------------------------------------------- message round trips of the clients
def test_pose_msg_round_trip_and_boxes_to_detections():
    from msg_adapters.detections import boxes_to_detections, detections_to_boxes
    from msg_adapters.poses import pose_msg_to_matrix, pose_to_pose_msg
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        T = np.eye(4)
        T[:3, :3] = q * np.sign(np.linalg.det(q))
        T[:3, 3] = rng.normal(size=3)
        assert np.allclose(pose_msg_to_matrix(pose_to_pose_msg(T)), T, atol=1e-9)
    boxes = [("mug", (10.0, 20.0, 50.0, 80.0), 0.75), ("duck", (1.0, 2.0, 3.5, 4.0), None)]
    back = detections_to_boxes(boxes_to_detections(boxes))
    assert [(b.label, b.box, b.score) for b in back] == boxes


def test_frame_messages_and_node_command():
    from megapose_ros.client import frame_messages, pose_node_command
    rgb = np.zeros((4, 6, 3), np.uint8)
    K = np.array([[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]])
    msgs = frame_messages(1_500_000_000, rgb, K, [("mug", (1, 1, 3, 3), 0.5)], np.ones((4, 6), np.float32), "cam")
    assert sorted(msgs) == ["camera_info", "depth", "detections", "image"]
    assert all((m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (1, 500_000_000, "cam")
               for m in msgs.values())
    assert (msgs["camera_info"].width, msgs["camera_info"].height) == (6, 4) and msgs["depth"].encoding == "32FC1"
    assert "detections" not in frame_messages(0, rgb, K, None)
    cmd = pose_node_command({"mode": "track", "use_depth": True, "labels": ["a", "b"], "so3_grid_size": 72,
                             "x": None, "timeout": 0.5}, executable="/bin/node")
    assert cmd == ["/bin/node", "--ros-args", "-p", "mode:=track", "-p", "use_depth:=true", "-p", "labels:=[a, b]",
                   "-p", "so3_grid_size:=72", "-p", "timeout:=0.5"]


def test_optional_wall_timeout_releases_a_frame_without_waiting_for_the_next_one():
    now = [100.0]
    s = ApproximateTimeSync(["image", "camera_info", "detections"], 0.005, 10, optional=["detections"],
                            optional_timeout_s=0.1, optional_wall_timeout_s=0.004, clock=lambda: now[0])
    assert s.push("image", msg(0)) is None and s.push("camera_info", msg(0)) is None
    assert s.poll() is None                      # 0 ms waited
    now[0] += 0.003
    assert s.poll() is None                      # 3 ms < 4 ms
    now[0] += 0.002
    assert stamps(s.poll()) == {"image": 0, "camera_info": 0}
    assert s.push("detections", msg(0)) is None and s.stats.reasons["late"] == 1
    # A caller that cannot use a frame without detections switches the wall rule off.
    s.optional_wall_enabled = False
    s.push("image", msg(33)); s.push("camera_info", msg(33))
    now[0] += 1.0
    assert s.poll() is None
    assert stamps(s.push("detections", msg(33))) == {"image": 33, "camera_info": 33, "detections": 33}
    # Off by default; bounded bookkeeping whatever arrives.
    assert sync().poll() is None
    for k in range(100):
        s.push("image", msg(100 + 33 * k))
    assert s.pending()["image"] <= s.queue_size
