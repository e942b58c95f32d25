"""Which objects get a full estimate and which are tracked from their previous pose (pure Python, no ROS).

Per frame, given the 2D detections (label, box, score):
- mode "estimate": every detection gets a full estimate (coarse + refiner); track ids are kept across frames
  by associating each detection with the previous objects of its label.
- mode "track": every live track is refined from its previous pose (`estimator.track`), then
  * a track with a detection of its label (associated by IoU with the box its previous pose projects to)
    is re-initialised from that detection (full estimate) when its new score < score_threshold or when the
    box of its new pose and the detection box disagree (IoU < reinit_iou_threshold);
  * a track without a detection is kept on its tracked pose, and dropped after lost_after_frames frames in a
    row without a detection; one whose score falls below score_threshold is held: kept at its last pose that
    passed (so the next frame is tracked from it), but not output, for up to low_score_frames frames in a row
    (a blurred or briefly occluded frame), then dropped; one frame that passes again ends the hold;
  * a detection that no track claims starts a new track (full estimate); with max_new_objects_per_frame > 0, at
    most that many per frame (the best-scored first), the others waiting for the next frames, so the
    first pose comes after one estimate and the objects already found are tracked meanwhile. A new
    detection whose estimate failed backs off (not retried for 1, 2, 4, ... frames, then after the
    others; see detection_backoff), so that it cannot starve the other objects.
  A frame without any detector output (`detections=None`: the detector is slower than the camera) only
  refines the live tracks (low scores held or dropped as above), and their count of frames without a
  detection is left as it is (the detector said nothing about it).
  `reset()` forgets every track: the next frame starts again from the detections.

The estimator is a megapose_core.estimation.interface.PoseEstimator (what the tracker uses of it: `labels`,
`mesh_extents(label)`, `mesh_aabb(label)`, `estimate(rgb, K, detections, depth, n_refiner_iterations)` and
`track(rgb, K, previous, depth, n_refiner_iterations)`, each returning one result per input, in order, with
.TCO, .score, .error and (track) .box, the image box of the refined pose). Without that box, the mesh's
bounding box is projected instead.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple, Sequence

import numpy as np

from megapose_core.geometry import boxes
from megapose_ros.detection_backoff import DetectionBackoff

Box = tuple[float, float, float, float]  # x1, y1, x2, y2 in pixels
MODES = ("estimate", "track")


class _Detection(NamedTuple):
    """What the estimator gets for a detection: a (label, box, score) tuple (the interface takes tuples)."""
    label: str
    box: Box
    score: float | None


@dataclass
class Track:
    """An object followed across frames. TCO: [4, 4] camera <- object, metres."""
    track_id: int
    label: str
    TCO: np.ndarray
    score: float
    det_box: Box | None = None
    pose_box: Box | None = None  # box of the pose in the last image (the estimator's, or projected extents)
    frames_without_detection: int = 0
    source: str = "estimate"  # how the current pose was obtained: "estimate" | "track"
    low_score_frames: int = 0  # frames in a row whose tracked score fell below the threshold (held, not output)


@dataclass
class FrameOutput:
    """Result of one frame: the objects to publish (the tracks less those held for a low score), the
    problems met (one line each), event counts (new, tracked, held_low_score, reinit_low_score, reinit_iou,
    reinit_error, lost_no_detection, lost_low_score, lost_error, estimate_failed) and wall times in seconds
    (estimate_s, track_s); ``waiting``: detections of new objects left for the next frames
    (``max_new_objects_per_frame``)."""
    objects: list[Track]
    problems: list[str] = field(default_factory=list)
    events: Counter = field(default_factory=Counter)
    timings: dict[str, float] = field(default_factory=dict)
    waiting: int = 0


def box_iou(a: Box | None, b: Box | None) -> float:
    """Intersection over union of two (x1, y1, x2, y2) boxes; 0.0 if either is None or empty."""
    if a is None or b is None:
        return 0.0
    return float(boxes.box_iou(a, b))


def projected_box(K: np.ndarray, TCO: np.ndarray, extents: np.ndarray, center: np.ndarray | None = None
                  ) -> Box | None:
    """Pixel box (x1, y1, x2, y2) enclosing the projection of the object's box (extents [3] metres, centred
    on `center` [3] of the object frame, default the origin) seen with intrinsics K [3, 3] from pose TCO
    [4, 4]; None if a corner is not in front of the camera (z <= 1 mm)."""
    half = np.asarray(extents, dtype=np.float64).reshape(3) / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = signs * half + (0.0 if center is None else np.asarray(center, dtype=np.float64).reshape(3))
    TCO = np.asarray(TCO, dtype=np.float64)
    if np.any(corners @ TCO[2, :3] + TCO[2, 3] <= 1e-3):
        return None
    box = boxes.object_points_boxes(corners[None], TCO[None], np.asarray(K, dtype=np.float64))[0]
    return tuple(float(v) for v in box)


def _center_distance(a: Box, b: Box) -> float:
    return float(np.hypot((a[0] + a[2] - b[0] - b[2]) / 2, (a[1] + a[3] - b[1] - b[3]) / 2))


def associate(track_boxes: Sequence[tuple[str, Box | None]], detections: Sequence[Any]
              ) -> tuple[dict[int, int], list[int]]:
    """Greedy one-to-one association of tracks to detections of the same label.

    Pairs are taken by decreasing IoU, then increasing centre distance (so a single track and a single
    detection of a label always pair, even without overlap). A track without a box pairs last.

    Args:
        track_boxes: per track, (label, reference box or None).
        detections: objects with .label and .box.

    Returns:
        ({track index: detection index}, indices of the detections left unpaired).
    """
    cands = []
    for ti, (label, tbox) in enumerate(track_boxes):
        for di, det in enumerate(detections):
            if det.label != label:
                continue
            if tbox is None:
                cands.append((1, 0.0, 0.0, ti, di))
            else:
                cands.append((0, -box_iou(tbox, det.box), _center_distance(tbox, det.box), ti, di))
    cands.sort()
    pairs: dict[int, int] = {}
    used: set[int] = set()
    for *_, ti, di in cands:
        if ti not in pairs and di not in used:
            pairs[ti] = di
            used.add(di)
    return pairs, [di for di in range(len(detections)) if di not in used]


class PoseTracker:
    """The per-frame state machine of the module docstring around one estimator."""

    def __init__(self, estimator: Any, mode: str = "track", score_threshold: float = 0.3,
                 lost_after_frames: int = 10, reinit_iou_threshold: float = 0.3, n_refiner_iterations: int = 5,
                 track_refiner_iterations: int = 1, max_new_objects_per_frame: int = 0,
                 low_score_frames: int = 0):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if lost_after_frames < 1:
            raise ValueError(f"lost_after_frames must be >= 1, got {lost_after_frames}")
        if low_score_frames < 0:
            raise ValueError(f"low_score_frames must be >= 0, got {low_score_frames}")
        self.estimator = estimator
        self.mode = mode
        self.score_threshold = float(score_threshold)
        self.lost_after_frames = int(lost_after_frames)
        self.reinit_iou_threshold = float(reinit_iou_threshold)
        self.n_refiner_iterations = int(n_refiner_iterations)
        self.track_refiner_iterations = int(track_refiner_iterations)
        self.max_new_objects_per_frame = int(max_new_objects_per_frame)
        self.low_score_frames = int(low_score_frames)
        self.tracks: list[Track] = []
        self._next_id = 1
        self._extents: dict[str, np.ndarray] = {}
        self._box_centers: dict[str, np.ndarray] = {}
        self.backoff = DetectionBackoff(box_iou)

    def reset(self) -> None:
        """Forget every track and failed detection (ids keep increasing, so old ids are never reused)."""
        self.tracks = []
        self.backoff.reset()

    def extents(self, label: str) -> np.ndarray:
        """Mesh extents [3] metres of `label` (cached)."""
        if label not in self._extents:
            self._extents[label] = np.asarray(self.estimator.mesh_extents(label), dtype=np.float64).reshape(3)
        return self._extents[label]

    def box_center(self, label: str) -> np.ndarray:
        """Centre [3] metres of the mesh's axis-aligned bounding box in the object frame (the estimator's
        `mesh_aabb`), cached."""
        if label not in self._box_centers:
            aabb = np.asarray(self.estimator.mesh_aabb(label), dtype=np.float64).reshape(2, 3)
            self._box_centers[label] = aabb.mean(0)
        return self._box_centers[label]

    def _projected_box(self, K: np.ndarray, label: str, TCO: np.ndarray) -> Box | None:
        return projected_box(K, TCO, self.extents(label), self.box_center(label))

    def _pose_box(self, K: np.ndarray, label: str, TCO: np.ndarray, result: Any = None) -> Box | None:
        box = getattr(result, "box", None)
        return tuple(box) if box is not None else self._projected_box(K, label, TCO)

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    @staticmethod
    def _checked(results: Sequence[Any], n: int, what: str) -> list[Any]:
        results = list(results)
        if len(results) != n:
            raise RuntimeError(f"estimator.{what} returned {len(results)} results for {n} inputs")
        return results

    def step(self, rgb: np.ndarray, K: np.ndarray, detections: Sequence[Any] | None,
             depth: np.ndarray | None = None) -> FrameOutput:
        """One frame. rgb [H, W, 3] uint8, K [3, 3], detections with .label/.box/.score (pixels), or None
        when the detector gave nothing for this frame, depth [H, W] float32 metres or None. Returns the
        objects after this frame (also kept in self.tracks).

        Detections of labels the estimator does not know are skipped and reported in `problems`.
        Estimator exceptions propagate (the tracks are then left as they were before the frame).
        With detections=None, mode "estimate" has nothing to do (no objects, the tracks are kept) and mode
        "track" refines the live tracks only (see the module docstring).
        """
        out = FrameOutput(objects=[])
        no_detector_output = detections is None
        if no_detector_output and self.mode == "estimate":
            return out
        known = set(self.estimator.labels)
        dets = []
        for d in detections or ():
            if d.label in known:
                dets.append(d)
            else:
                out.problems.append(f"unknown label {d.label!r}: no mesh for it")
        pairs, unpaired = associate([(t.label, t.pose_box or t.det_box) for t in self.tracks], dets)
        kept: list[Track] = []
        to_estimate: list[tuple[Track | None, Any]] = []  # (track to re-initialise or None for a new one, det)

        if self.mode == "estimate":
            for ti, di in pairs.items():
                to_estimate.append((self.tracks[ti], dets[di]))
            out.events["lost_no_detection"] += len(self.tracks) - len(pairs)
        elif self.tracks:
            t0 = time.perf_counter()
            results = self._checked(self.estimator.track(
                rgb, K, [(t.label, t.TCO) for t in self.tracks], depth=depth,
                n_refiner_iterations=self.track_refiner_iterations), len(self.tracks), "track")
            out.timings["track_s"] = time.perf_counter() - t0
            for ti, (track, res) in enumerate(zip(self.tracks, results)):
                det = dets[pairs[ti]] if ti in pairs else None
                if res.error is not None:
                    out.problems.append(f"track {track.track_id} ({track.label}): tracking failed: {res.error}")
                    if det is not None:
                        out.events["reinit_error"] += 1
                        to_estimate.append((track, det))
                    else:
                        out.events["lost_error"] += 1
                    continue
                score = float(res.score)
                TCO = np.asarray(res.TCO, dtype=np.float64)
                box = self._pose_box(K, track.label, TCO, res)
                if det is not None:
                    if score < self.score_threshold:
                        out.events["reinit_low_score"] += 1
                        to_estimate.append((track, det))
                        continue
                    if box_iou(box, det.box) < self.reinit_iou_threshold:
                        out.events["reinit_iou"] += 1
                        to_estimate.append((track, det))
                        continue
                    missed, det_box = 0, tuple(det.box)
                else:
                    missed = track.frames_without_detection + (0 if no_detector_output else 1)
                    det_box = track.det_box
                    if score < self.score_threshold:
                        if track.low_score_frames >= self.low_score_frames or missed >= self.lost_after_frames:
                            out.events["lost_low_score"] += 1
                            continue
                        # Held: its last pose that passed stays (a pose that failed is no start for the next
                        # frame), and it is not output until a frame passes again.
                        kept.append(replace(track, score=score, frames_without_detection=missed,
                                            low_score_frames=track.low_score_frames + 1))
                        out.events["held_low_score"] += 1
                        continue
                    if missed >= self.lost_after_frames:
                        out.events["lost_no_detection"] += 1
                        continue
                kept.append(replace(track, TCO=TCO, score=score, det_box=det_box, pose_box=box,
                                    frames_without_detection=missed, source="track", low_score_frames=0))
                out.events["tracked"] += 1
        new = [dets[di] for di in unpaired]
        if self.mode == "track" and not no_detector_output:
            # Detections that failed lately wait (back off) and then come last: they cannot starve the others.
            self.backoff.next_frame()
            new, held = self.backoff.order(new)
            out.events["new_backed_off"] += held
            if self.max_new_objects_per_frame > 0 and len(new) > self.max_new_objects_per_frame:
                # A first pose soon rather than all at once: the best-scored new objects now, the others on
                # the next frames, while the objects found so far are tracked.
                out.waiting = len(new) - self.max_new_objects_per_frame
                new = new[:self.max_new_objects_per_frame]
            out.waiting += held
        to_estimate += [(None, d) for d in new]

        if to_estimate:
            t0 = time.perf_counter()
            results = self._checked(self.estimator.estimate(
                rgb, K, [_Detection(d.label, tuple(d.box), d.score) for _, d in to_estimate],
                depth=depth, n_refiner_iterations=self.n_refiner_iterations), len(to_estimate), "estimate")
            out.timings["estimate_s"] = time.perf_counter() - t0
            for (track, det), res in zip(to_estimate, results):
                if track is None and self.mode == "track":
                    self.backoff.record(det, res.error is None)
                if res.error is not None:
                    who = f"track {track.track_id}" if track is not None else "new object"
                    out.problems.append(f"{who} ({det.label}): estimate failed: {res.error}")
                    out.events["estimate_failed"] += 1
                    continue
                if track is None:
                    track = Track(self._new_id(), det.label, np.eye(4), 0.0)
                    out.events["new"] += 1
                TCO = np.asarray(res.TCO, dtype=np.float64)
                kept.append(replace(track, TCO=TCO, score=float(res.score), det_box=tuple(det.box),
                                    pose_box=self._projected_box(K, det.label, TCO),
                                    frames_without_detection=0, source="estimate", low_score_frames=0))

        self.tracks = sorted(kept, key=lambda t: t.track_id)
        out.objects = [t for t in self.tracks if t.low_score_frames == 0]
        return out

    # -- objects found by a search (no detector) -----------------------------------------------------
    def found_frame(self, K: np.ndarray, found: Sequence[Any]) -> FrameOutput:
        """Mode estimate with an object search: the objects ``found`` (results with .label, .TCO, .score,
        .box) are this frame's objects; each keeps the id of the previous frame's object of its label whose
        box it overlaps most (:func:`associate`), the others get new ids."""
        out = FrameOutput(objects=[])
        found = [f for f in found if f.TCO is not None]
        pairs, unpaired = associate([(t.label, t.pose_box or t.det_box) for t in self.tracks], found)
        by_found = {fi: self.tracks[ti] for ti, fi in pairs.items()}
        kept = []
        for fi, f in enumerate(found):
            track = by_found.get(fi)
            if track is None:
                track = Track(self._new_id(), f.label, np.eye(4), 0.0)
                out.events["new"] += 1
            TCO = np.asarray(f.TCO, dtype=np.float64)
            kept.append(replace(track, TCO=TCO, score=float(f.score), det_box=tuple(f.box),
                                pose_box=self._projected_box(K, f.label, TCO), frames_without_detection=0,
                                source="search", low_score_frames=0))
        out.events["lost_no_detection"] += len(self.tracks) - len(pairs)
        self.tracks = sorted(kept, key=lambda t: t.track_id)
        out.objects = list(self.tracks)
        return out

    def add_found(self, K: np.ndarray, found: Sequence[Any]) -> int:
        """Mode track with an object search: each object ``found`` (on an earlier frame) that no live track
        of its label overlaps (box IoU ≥ ``reinit_iou_threshold``) starts a track at its pose, tracked from
        the next frame on. Returns how many tracks it started."""
        started = 0
        for f in found:
            if f.TCO is None:
                continue
            TCO = np.asarray(f.TCO, dtype=np.float64)
            box = self._projected_box(K, f.label, TCO)
            if any(t.label == f.label and box_iou(t.pose_box or t.det_box, box) >= self.reinit_iou_threshold
                   for t in self.tracks):
                continue
            self.tracks.append(Track(self._new_id(), f.label, TCO, float(f.score), det_box=tuple(f.box),
                                     pose_box=box, source="search"))
            started += 1
        self.tracks.sort(key=lambda t: t.track_id)
        return started
