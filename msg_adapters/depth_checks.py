"""What is wrong with a depth image for the colour image it is paired with (pure functions, no DDS)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from sensor_msgs.msg import Image


MAX_PLAUSIBLE_DEPTH_M = 20.0   # a median depth beyond this is not metres (depth cameras see up to ~10 m)


class DepthProblem(NamedTuple):
    """kind: the diagnostics key (problems_<kind>); text: one line naming the stream and what to do;
    unusable: True when the frame cannot be used (no pose from it), False for a warning only."""
    kind: str
    text: str
    unusable: bool


def depth_problems(msg: Image, depth: np.ndarray, image_frame_id: str) -> list[DepthProblem]:
    """Problems of depth message `msg`, converted to `depth` [H, W] float32 metres (0 = unknown), paired with
    a colour image of frame `image_frame_id`:

    - depth_frame (warning): the depth's frame_id is not the image's: it must be registered to the colour
      camera (e.g. a RealSense's aligned_depth_to_color), else the depth is read at the wrong pixels;
    - depth_saturated (unusable): every valid pixel at one and the same value (e.g. all 65535 in 16UC1): a
      saturated or stuck sensor, no depth in it;
    - depth_units (unusable): 32FC1 values whose median is above ``MAX_PLAUSIBLE_DEPTH_M``: millimetres
      written as metres (a driver or a converter that forgot to scale), which would put every object
      about a kilometre away;
    - depth (unusable): no valid (finite, > 0) pixel.
    """
    out = []
    if msg.header.frame_id != image_frame_id:
        out.append(DepthProblem("depth_frame", f"depth frame_id {msg.header.frame_id!r} is not the image's "
                                f"{image_frame_id!r}: the depth must be registered to the colour image "
                                "(remap depth to the aligned stream)", False))
    valid = depth[depth > 0]
    if valid.size == 0:
        out.append(DepthProblem("depth", "depth image has no valid (finite, > 0) pixel", True))
    elif valid.size > 1 and valid.min() == valid.max():
        out.append(DepthProblem("depth_saturated", f"depth image is saturated: every valid pixel at "
                                f"{float(valid.max()):.5g} m ({msg.encoding}); no depth to use", True))
    elif msg.encoding == "32FC1" and float(np.median(valid)) > MAX_PLAUSIBLE_DEPTH_M:
        out.append(DepthProblem("depth_units", f"32FC1 depth must be metres, but its values look like millimetres "
                                f"(median {float(np.median(valid)):.0f}, range {float(valid.min()):.0f}-"
                                f"{float(valid.max()):.0f}); scale the depth by 0.001 or publish 16UC1 millimetres",
                                True))
    return out

