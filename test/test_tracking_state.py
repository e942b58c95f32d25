"""megapose_ros.tracking: the estimate/track state machine, driven by a tiny fake estimator."""
from types import SimpleNamespace

import numpy as np
import pytest

from megapose_ros.overlay import draw_overlay
from megapose_ros.tracking import PoseTracker, associate, box_iou, projected_box

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
RGB = np.zeros((480, 640, 3), np.uint8)
EXTENTS = {"mug": np.array([0.1, 0.1, 0.1]), "duck": np.array([0.05, 0.06, 0.04])}


def pose_at(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


class FakeEstimator:
    """Knows the true scene: estimate() returns the scene object that best overlaps each detection box;
    track() follows the scene object of the label nearest to the previous pose if it is within `reach`
    metres, else keeps the previous pose (it lost the object). Scores come from `scores` (label -> score)."""

    def __init__(self):
        self.labels = list(EXTENTS)
        self.scene = []  # (label, TCO)
        self.scores = {}
        self.reach = 0.05
        self.errors = {}  # label -> error string for the next calls
        self.track_box = None  # box that track() reports for its refined pose (None: no box)
        self.calls = []   # ("estimate" | "track", [labels], n_refiner_iterations)

    def mesh_extents(self, label):
        return EXTENTS[label]

    def mesh_aabb(self, label):
        return np.stack((-EXTENTS[label] / 2, EXTENTS[label] / 2))

    def _result(self, label, TCO, box=None):
        return SimpleNamespace(label=label, TCO=TCO.copy(), coarse_score=0.5, score=self.scores.get(label, 0.9),
                               box=box, timings={}, error=self.errors.get(label))

    def estimate(self, rgb, K, detections, depth=None, n_refiner_iterations=5):
        self.calls.append(("estimate", [d.label for d in detections], n_refiner_iterations))
        out = []
        for d in detections:
            cands = [T for label, T in self.scene if label == d.label]
            best = max(cands, key=lambda T: box_iou(projected_box(K, T, EXTENTS[d.label]), d.box))
            out.append(self._result(d.label, best, d.box))
        return out

    def track(self, rgb, K, previous, depth=None, n_refiner_iterations=1):
        self.calls.append(("track", [label for label, _ in previous], n_refiner_iterations))
        out = []
        for label, prev in previous:
            cands = [T for lab, T in self.scene if lab == label]
            near = min(cands, key=lambda T: np.linalg.norm(T[:3, 3] - prev[:3, 3]), default=None)
            ok = near is not None and np.linalg.norm(near[:3, 3] - prev[:3, 3]) <= self.reach
            out.append(self._result(label, near if ok else prev, self.track_box))
        return out


def det(label, TCO, score=0.9):
    return SimpleNamespace(label=label, box=projected_box(K, TCO, EXTENTS[label]), score=score)


def kinds(est):
    return [c[0] for c in est.calls]


@pytest.fixture
def est():
    e = FakeEstimator()
    e.scene = [("mug", pose_at(0.0, 0.0, 1.0))]
    return e


def make(est, **kw):
    kw = {"mode": "track", "score_threshold": 0.3, "lost_after_frames": 3, "reinit_iou_threshold": 0.5, **kw}
    return PoseTracker(est, **kw)


# ---------------------------------------------------------------- geometry helpers
def test_box_iou_and_projected_box():
    assert box_iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(1 / 3)
    assert box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0 and box_iou(None, (0, 0, 1, 1)) == 0.0
    box = projected_box(K, pose_at(0, 0, 1.0), np.array([0.1, 0.1, 0.1]))
    # the near face (z = 0.95 m) is the widest: half size 500 * 0.05 / 0.95 px
    half = 500 * 0.05 / 0.95
    np.testing.assert_allclose(box, (320 - half, 240 - half, 320 + half, 240 + half))
    assert projected_box(K, pose_at(0, 0, 0.02), np.array([0.1, 0.1, 0.1])) is None  # straddles the camera


def test_associate_prefers_overlap_then_distance():
    dets = [SimpleNamespace(label="mug", box=(100, 100, 120, 120)), SimpleNamespace(label="mug", box=(0, 0, 20, 20)),
            SimpleNamespace(label="duck", box=(0, 0, 20, 20))]
    pairs, unpaired = associate([("mug", (1, 1, 21, 21)), ("mug", (300, 300, 320, 320)), ("duck", None)], dets)
    assert pairs == {0: 1, 1: 0, 2: 2} and unpaired == []
    pairs, unpaired = associate([("mug", (1, 1, 21, 21))], dets)
    assert pairs == {0: 1} and unpaired == [0, 2]


# ---------------------------------------------------------------- state machine, mode track
def test_new_object_is_estimated_then_tracked(est):
    tr = make(est, n_refiner_iterations=5, track_refiner_iterations=1)
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert kinds(est) == ["estimate"] and est.calls[0][2] == 5
    assert [(o.track_id, o.label, o.source) for o in out.objects] == [(1, "mug", "estimate")]
    assert out.events["new"] == 1 and "estimate_s" in out.timings
    est.scene[0] = ("mug", pose_at(0.01, 0.0, 1.0))  # small motion
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert kinds(est) == ["estimate", "track"] and est.calls[1][2] == 1
    assert [(o.track_id, o.source) for o in out.objects] == [(1, "track")]
    np.testing.assert_allclose(out.objects[0].TCO, est.scene[0][1])
    assert out.events["tracked"] == 1 and "track_s" in out.timings and "estimate_s" not in out.timings


def test_low_score_reinitialises_from_detection(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.scores["mug"] = 0.1
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert kinds(est) == ["estimate", "track", "estimate"]
    assert out.events["reinit_low_score"] == 1
    assert [(o.track_id, o.source) for o in out.objects] == [(1, "estimate")]  # same object, same id


def test_box_disagreement_reinitialises(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.scene[0] = ("mug", pose_at(0.3, 0.0, 1.0))  # jumps beyond the tracker's reach
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert out.events["reinit_iou"] == 1 and kinds(est) == ["estimate", "track", "estimate"]
    assert out.objects[0].track_id == 1
    np.testing.assert_allclose(out.objects[0].TCO, est.scene[0][1])


def test_box_of_the_tracked_pose_from_the_estimator_is_used(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.track_box = (0.0, 0.0, 10.0, 10.0)  # the estimator projects the refined pose elsewhere
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert out.events["reinit_iou"] == 1
    est.track_box = det("mug", est.scene[0][1]).box
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert out.events["tracked"] == 1 and out.objects[0].pose_box == est.track_box


def test_lost_after_frames_without_detection(est):
    tr = make(est, lost_after_frames=3)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    for missed in (1, 2):
        out = tr.step(RGB, K, [])
        assert [o.frames_without_detection for o in out.objects] == [missed]
    out = tr.step(RGB, K, [])
    assert out.objects == [] and out.events["lost_no_detection"] == 1
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])  # comes back: a new object
    assert [(o.track_id, o.source) for o in out.objects] == [(2, "estimate")] and out.events["new"] == 1


def test_detection_resets_the_missed_count(est):
    tr = make(est, lost_after_frames=2)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    tr.step(RGB, K, [])
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert out.objects[0].frames_without_detection == 0
    out = tr.step(RGB, K, [])
    assert len(out.objects) == 1


def test_low_score_without_detection_drops(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.scores["mug"] = 0.1
    out = tr.step(RGB, K, [])
    assert out.objects == [] and out.events["lost_low_score"] == 1 and kinds(est) == ["estimate", "track"]


def test_low_score_without_detection_is_held_then_dropped(est):
    tr = make(est, low_score_frames=2)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.scores["mug"] = 0.1
    for n, detections in ((1, []), (2, None)):   # held: not output, still tracked (with or without a detector)
        out = tr.step(RGB, K, detections)
        assert out.objects == [] and out.events["held_low_score"] == 1
        assert [(t.track_id, t.low_score_frames) for t in tr.tracks] == [(1, n)]
    out = tr.step(RGB, K, [])
    assert out.objects == [] and tr.tracks == [] and out.events["lost_low_score"] == 1
    assert kinds(est) == ["estimate", "track", "track", "track"]


def test_held_track_resumes_from_its_last_confirmed_pose(est):
    tr = make(est, low_score_frames=2)
    first = est.scene[0][1].copy()
    tr.step(RGB, K, [det("mug", first)])
    est.scene = [("mug", pose_at(0.03, 0.0, 1.0))]   # the failing frame's pose is not taken
    est.scores["mug"] = 0.1
    tr.step(RGB, K, None)
    np.testing.assert_array_equal(tr.tracks[0].TCO, first)
    est.scores["mug"] = 0.8
    out = tr.step(RGB, K, None)
    assert [(o.track_id, o.source, o.low_score_frames) for o in out.objects] == [(1, "track", 0)]
    assert out.objects[0].TCO[0, 3] == pytest.approx(0.03) and out.objects[0].score == 0.8
    est.scores["mug"] = 0.1   # a new hold counts from zero again
    tr.step(RGB, K, None)
    assert tr.tracks[0].low_score_frames == 1


def test_held_track_with_a_detection_is_reinitialised(est):
    tr = make(est, low_score_frames=2)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.scores["mug"] = 0.1
    tr.step(RGB, K, [])
    est.scores["mug"] = 0.9
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert out.events["tracked"] == 1 and [(o.track_id, o.low_score_frames) for o in out.objects] == [(1, 0)]
    est.scores["mug"] = 0.1
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])   # low with a detection: re-estimated, as before
    assert out.events["reinit_low_score"] == 1 and kinds(est)[-1] == "estimate"


def test_reset_starts_again_from_detections(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    tr.reset()
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert kinds(est) == ["estimate", "estimate"] and out.objects[0].track_id == 2


def test_two_instances_keep_their_ids(est):
    a, b = pose_at(-0.2, 0.0, 1.0), pose_at(0.2, 0.0, 1.0)
    est.scene = [("mug", a), ("mug", b)]
    tr = make(est)
    out = tr.step(RGB, K, [det("mug", a), det("mug", b)])
    ids = {o.track_id: o.TCO[0, 3] for o in out.objects}
    assert sorted(ids.values()) == [-0.2, 0.2]
    est.scene = [("mug", pose_at(-0.19, 0, 1)), ("mug", pose_at(0.21, 0, 1))]
    out = tr.step(RGB, K, [det("mug", est.scene[1][1]), det("mug", est.scene[0][1])])  # order swapped
    assert kinds(est) == ["estimate", "track"]
    for o in out.objects:
        assert o.TCO[0, 3] == pytest.approx(ids[o.track_id] + 0.01)


def test_unknown_label_is_reported_and_skipped(est):
    tr = make(est)
    out = tr.step(RGB, K, [SimpleNamespace(label="cat", box=(0, 0, 10, 10), score=None), det("mug", est.scene[0][1])])
    assert out.problems == ["unknown label 'cat': no mesh for it"]
    assert est.calls == [("estimate", ["mug"], 5)] and len(out.objects) == 1


def test_estimator_error_result_skips_object(est):
    tr = make(est)
    est.errors["mug"] = "box too small"
    out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
    assert out.objects == [] and out.events["estimate_failed"] == 1
    assert "estimate failed: box too small" in out.problems[0]


def test_tracking_error_reinitialises_or_drops(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    est.errors["mug"] = "render failed"
    out = tr.step(RGB, K, [])
    assert out.objects == [] and out.events["lost_error"] == 1 and "tracking failed" in out.problems[0]


def test_estimator_exception_leaves_tracks_unchanged(est):
    tr = make(est)
    tr.step(RGB, K, [det("mug", est.scene[0][1])])
    before = [(t.track_id, t.TCO.copy(), t.frames_without_detection) for t in tr.tracks]
    est.track = lambda *a, **k: []  # wrong number of results
    with pytest.raises(RuntimeError, match="returned 0 results for 1 inputs"):
        tr.step(RGB, K, [])
    after = [(t.track_id, t.TCO, t.frames_without_detection) for t in tr.tracks]
    assert len(after) == 1 and after[0][0] == before[0][0] and after[0][2] == before[0][2]
    np.testing.assert_array_equal(after[0][1], before[0][1])


# ---------------------------------------------------------------- mode estimate
def test_estimate_mode_estimates_every_frame_with_stable_ids(est):
    tr = make(est, mode="estimate")
    for i in range(3):
        est.scene[0] = ("mug", pose_at(0.01 * i, 0.0, 1.0))
        out = tr.step(RGB, K, [det("mug", est.scene[0][1])])
        assert [o.track_id for o in out.objects] == [1]
    assert kinds(est) == ["estimate"] * 3
    out = tr.step(RGB, K, [])
    assert out.objects == [] and est.calls[-1][0] == "estimate" and len(est.calls) == 3


def test_bad_arguments():
    with pytest.raises(ValueError, match="mode"):
        PoseTracker(FakeEstimator(), mode="follow")
    with pytest.raises(ValueError, match="lost_after_frames"):
        PoseTracker(FakeEstimator(), lost_after_frames=0)
    with pytest.raises(ValueError, match="low_score_frames"):
        PoseTracker(FakeEstimator(), low_score_frames=-1)


# ---------------------------------------------------------------- overlay
def test_overlay_draws_in_front_objects_only():
    img = draw_overlay(RGB, K, [("mug", pose_at(0, 0, 1.0), EXTENTS["mug"], 0.9)])
    assert img.shape == RGB.shape and img.dtype == np.uint8 and img.any() and not RGB.any()
    assert img[240 - 30:240 + 30, 320 - 30:320 + 30].any()
    behind = draw_overlay(RGB, K, [("mug", pose_at(0, 0, -1.0), EXTENTS["mug"], None)])
    assert not behind.any()


def test_new_objects_wait_for_later_frames_while_the_found_are_tracked(est):
    """max_new_objects_per_frame = 1: the best-scored new object first, one more per frame, the found
    ones tracked meanwhile; mode estimate is not limited."""
    est.scene = [("mug", pose_at(0.0, 0.0, 1.0)), ("mug", pose_at(0.3, 0.0, 1.0)), ("mug", pose_at(-0.3, 0.0, 1.0))]
    dets = [det("mug", est.scene[0][1], 0.5), det("mug", est.scene[1][1], 0.9), det("mug", est.scene[2][1], 0.7)]
    tr = make(est, max_new_objects_per_frame=1)
    out = tr.step(RGB, K, dets)
    assert [o.TCO[0, 3] for o in out.objects] == [0.3] and out.waiting == 2     # score 0.9 first
    assert kinds(est) == ["estimate"] and len(est.calls[0][1]) == 1
    out = tr.step(RGB, K, dets)
    assert sorted(o.TCO[0, 3] for o in out.objects) == [-0.3, 0.3] and out.waiting == 1
    assert kinds(est)[1:] == ["track", "estimate"]
    out = tr.step(RGB, K, dets)
    assert len(out.objects) == 3 and out.waiting == 0
    out = tr.step(RGB, K, dets)
    assert len(out.objects) == 3 and kinds(est)[-1] == "track" and out.waiting == 0
    # 0 = every new object at once; mode estimate estimates every detection on every frame.
    assert len(make(est, max_new_objects_per_frame=0).step(RGB, K, dets).objects) == 3
    assert len(make(est, mode="estimate", max_new_objects_per_frame=1).step(RGB, K, dets).objects) == 3


# ---------------------------------------------------------------- objects found by a search (no detector)
def _found(label, T, score=0.7):
    box = projected_box(K, T, EXTENTS[label])
    return SimpleNamespace(label=label, TCO=T.copy(), score=score, box=box)


def test_search_finds_start_tracks_once_and_keep_them():
    est = FakeEstimator()
    mug = pose_at(0.0, 0.0, 1.0)
    est.scene = [("mug", mug)]
    tracker = PoseTracker(est, mode="track")
    assert tracker.add_found(K, [_found("mug", mug)]) == 1
    out = tracker.step(RGB, K, None)                    # tracked from the next frame on, without detections
    assert [t.label for t in out.objects] == ["mug"] and out.events["tracked"] == 1
    # The same object found again by a later search: no second track; another mug elsewhere: a new one.
    other = pose_at(0.3, 0.0, 1.0)
    assert tracker.add_found(K, [_found("mug", mug), _found("mug", other)]) == 1
    assert sorted(t.track_id for t in tracker.tracks) == [1, 2]


def test_search_results_are_the_objects_of_a_frame_in_mode_estimate():
    est = FakeEstimator()
    tracker = PoseTracker(est, mode="estimate")
    mug, duck = pose_at(0.0, 0.0, 1.0), pose_at(0.2, 0.0, 1.0)
    first = tracker.found_frame(K, [_found("mug", mug), _found("duck", duck)])
    ids = {t.label: t.track_id for t in first.objects}
    assert first.events["new"] == 2 and set(ids) == {"mug", "duck"}
    moved = pose_at(0.01, 0.0, 1.0)
    second = tracker.found_frame(K, [_found("mug", moved)])        # the duck not found this time
    assert [(t.label, t.track_id) for t in second.objects] == [("mug", ids["mug"])]
    assert np.allclose(second.objects[0].TCO, moved) and second.events["lost_no_detection"] == 1
