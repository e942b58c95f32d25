"""Object poses -> tf2_msgs/TFMessage for /tf: one transform per object, parent = the image's frame."""
from __future__ import annotations

from typing import Sequence

from geometry_msgs.msg import TransformStamped
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

from .poses import ObjectPose, pose_to_pose_msg


def poses_to_tf_message(objects: Sequence[ObjectPose], header: Header, child_frames: Sequence[str]) -> TFMessage:
    """One TransformStamped per object: header = ``header`` (stamp and parent frame of the input image),
    child_frame_id = ``child_frames[i]``, transform = the object's pose in that frame.

    Raises:
        ValueError: a pose that is not a rigid transform, or a child frame count that does not match.
    """
    if len(child_frames) != len(objects):
        raise ValueError(f"{len(objects)} objects but {len(child_frames)} child frames")
    msg = TFMessage()
    for obj, child in zip(objects, child_frames):
        pose = pose_to_pose_msg(obj.TCO)
        t = TransformStamped(header=header, child_frame_id=str(child))
        t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = (
            pose.position.x, pose.position.y, pose.position.z)
        t.transform.rotation = pose.orientation
        msg.transforms.append(t)
    return msg
