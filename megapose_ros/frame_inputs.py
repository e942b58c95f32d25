"""A matched set of input messages -> the arrays the tracker takes: RGB, K, the detection boxes (mapped to
mesh labels, filtered to ``labels``) or None, depth; or the problem that makes the frame unusable."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import numpy as np

from megapose_ros.label_map import map_label
from msg_adapters.camera_info import camera_info_has_distortion, camera_info_intrinsics
from msg_adapters.depth_checks import depth_problems
from msg_adapters.detections import detections_to_boxes_checked
from msg_adapters.image import depth_to_numpy, image_to_numpy


class FrameArrays(NamedTuple):
    """rgb [H, W, 3] uint8, K [3, 3], boxes (detections with .label / .box / .score, or None: no detector
    output for this frame), depth [H, W] float32 metres or None."""
    rgb: np.ndarray
    K: np.ndarray
    boxes: list | None
    depth: np.ndarray | None


class FrameConverter:
    """Converts the frames of one node (module docstring); problems go to ``problem(kind, text)``.

    Args:
        cfg: the node's configuration (``intrinsics``, ``use_depth``, ``label_map_parsed``, ``labels``).
        problem: reports a problem (counted by kind in the diagnostics, throttled warning).
        warn_once: logs a warning (the distortion notice, once).
    """

    def __init__(self, cfg: dict, problem: Callable[[str, str], None], warn_once: Callable[[str], None]):
        self.cfg = cfg
        self.problem = problem
        self.warn_once = warn_once
        self.intrinsics_used = ""   # of the last camera_info: k | p (diagnostics)
        self._distortion_warned = False

    def convert(self, frame: dict[str, Any]) -> FrameArrays | None:
        """The arrays of ``frame`` (stream -> message), or None (the problem reported)."""
        try:
            rgb = image_to_numpy(frame["image"])
        except ValueError as e:
            return self.problem("image", str(e))
        try:
            K, (h, w), self.intrinsics_used = camera_info_intrinsics(frame["camera_info"], self.cfg["intrinsics"])
        except ValueError as e:
            return self.problem("camera_info", str(e))
        if (self.intrinsics_used == "k" and not self._distortion_warned
                and camera_info_has_distortion(frame["camera_info"])):
            # Only with intrinsics:=k: by default a distorted camera's image is taken as rectified (p).
            self._distortion_warned = True
            self.warn_once("camera_info has non-zero distortion but intrinsics:=k: MegaPose expects an undistorted "
                           "image; subscribe to the rectified stream (image_rect) and leave intrinsics at auto (or p)")
        if rgb.shape[:2] != (h, w):
            return self.problem("size_mismatch", f"image is {rgb.shape[1]}x{rgb.shape[0]} but camera_info is {w}x{h}")
        # No pose, for new or tracked objects, from an image that cannot hold them: the tracks wait.
        from megapose_core.geometry.camera import image_geometry_problem   # torch: loaded by the model by now
        problem = image_geometry_problem(K, (h, w))
        if problem:
            return self.problem("frame_geometry", problem)
        depth = None
        if self.cfg["use_depth"]:
            try:
                depth = depth_to_numpy(frame["depth"])
            except ValueError as e:
                return self.problem("depth", str(e))
            if depth.shape != (h, w):
                return self.problem("size_mismatch", f"depth is {depth.shape[1]}x{depth.shape[0]} but image is {w}x{h}")
            unusable = False
            for p in depth_problems(frame["depth"], depth, frame["image"].header.frame_id):
                self.problem(p.kind, p.text)
                unusable |= p.unusable
            if unusable:
                return None
        if "detections" not in frame:   # mode track: no detections in time, track the objects we have
            return FrameArrays(rgb, K, None, depth)
        boxes, rejected = detections_to_boxes_checked(frame["detections"], (h, w))
        for reason in rejected:
            self.problem("detection", reason)
        if self.cfg["label_map_parsed"]:
            boxes = [b._replace(label=map_label(self.cfg["label_map_parsed"], b.label)) for b in boxes]
        if self.cfg["labels"]:
            boxes = [b for b in boxes if b.label in self.cfg["labels"]]
        return FrameArrays(rgb, K, boxes, depth)
