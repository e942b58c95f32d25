"""Object poses (4x4 camera<-object transforms, metres) -> geometry_msgs / vision_msgs messages."""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
from geometry_msgs.msg import Pose, PoseStamped
from std_msgs.msg import Header
from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose


class ObjectPose(NamedTuple):
    """One estimated object, as the publishers need it.

    label: class id (the mesh label). TCO: [4, 4] float64, camera <- object, metres.
    score: in [0, 1], or None. extents: [3] metres (size of the mesh's axis-aligned bounding box along the
    object axes), or None. object_id: stable id across frames (a track id). box_center: [3] metres, the
    centre of that box in the object (mesh) frame, or None for the object origin.
    """
    label: str
    TCO: np.ndarray
    score: float | None = None
    extents: np.ndarray | None = None
    object_id: int = 0
    box_center: np.ndarray | None = None


def box_pose(obj: ObjectPose) -> np.ndarray:
    """[4, 4] camera <- box: the pose of the centre of the object's bounding box (axes of the object), i.e.
    TCO moved by `box_center` in the object frame (TCO itself when box_center is None).

    Raises:
        ValueError: TCO not a rigid transform.
    """
    T = check_pose(obj.TCO).copy()
    if obj.box_center is not None:
        T[:3, 3] += T[:3, :3] @ np.asarray(obj.box_center, dtype=np.float64).reshape(3)
    return T


def check_pose(TCO: np.ndarray) -> np.ndarray:
    """Validate a rigid transform; returns it as a [4, 4] float64 array.

    Raises:
        ValueError: wrong shape, non-finite values, last row not (0, 0, 0, 1), or a rotation part that is
            not a rotation (|R^T R - I| > 1e-3 or det(R) <= 0).
    """
    T = np.asarray(TCO, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be [4, 4], got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("pose has non-finite values")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"pose last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        raise ValueError("pose rotation part is not a rotation matrix")
    return T


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion [4] in (x, y, z, w) order (ROS order), w >= 0.

    R is first projected to the nearest rotation (SVD); the quaternion comes from the branch of the largest
    component (Shepperd's method) and is normalised.
    """
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    R = U @ np.diag((1.0, 1.0, np.linalg.det(U @ Vt))) @ Vt
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    sq = np.array((1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22))
    i = int(np.argmax(sq))
    r = np.sqrt(max(sq[i], 0.0))  # 2 * |largest component|
    d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s21, s02, s10 = R[2, 1] + R[1, 2], R[0, 2] + R[2, 0], R[1, 0] + R[0, 1]
    inv = 0.5 / r
    q = (np.array((d21 * inv, d02 * inv, d10 * inv, 0.5 * r)),  # w largest
         np.array((0.5 * r, s10 * inv, s02 * inv, d21 * inv)),  # x largest
         np.array((s10 * inv, 0.5 * r, s21 * inv, d02 * inv)),  # y largest
         np.array((s02 * inv, s21 * inv, 0.5 * r, d10 * inv)))[i]  # z largest
    q = -q if q[3] < 0 else q
    return q / np.linalg.norm(q)


def pose_to_pose_msg(TCO: np.ndarray) -> Pose:
    """[4, 4] camera <- object (metres) -> geometry_msgs/Pose (position in metres, unit quaternion)."""
    T = check_pose(TCO)
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    qx, qy, qz, qw = (float(v) for v in rotmat_to_quat_xyzw(T[:3, :3]))
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = qx, qy, qz, qw
    return msg


def pose_to_msg(TCO: np.ndarray, header: Header) -> PoseStamped:
    """[4, 4] camera <- object (metres) -> geometry_msgs/PoseStamped with `header` (the input image's).

    Raises:
        ValueError: not a rigid transform (see `check_pose`).
    """
    return PoseStamped(header=header, pose=pose_to_pose_msg(TCO))


def poses_to_detection3d_array(objects: Sequence[ObjectPose], header: Header) -> Detection3DArray:
    """Objects -> vision_msgs/Detection3DArray, one Detection3D per object, all with `header`.

    Each detection has one hypothesis (class_id = label, score, or 0.0 when unknown) carrying the object
    pose, a bbox whose centre is that of the mesh's bounding box (vision_msgs: the box centre, not the object
    origin; see `box_pose`) with size = extents (zeros when unknown), and id = str(object_id).

    Raises:
        ValueError: a pose that is not a rigid transform.
    """
    out = Detection3DArray(header=header)
    for obj in objects:
        det = Detection3D(header=header, id=str(obj.object_id))
        hyp = ObjectHypothesisWithPose()
        hyp.hypothesis.class_id = obj.label
        hyp.hypothesis.score = float(obj.score) if obj.score is not None else 0.0
        hyp.pose.pose = pose_to_pose_msg(obj.TCO)
        det.results.append(hyp)
        det.bbox.center = pose_to_pose_msg(box_pose(obj))
        if obj.extents is not None:
            sx, sy, sz = (float(v) for v in np.asarray(obj.extents, dtype=np.float64).reshape(3))
            det.bbox.size.x, det.bbox.size.y, det.bbox.size.z = sx, sy, sz
        out.detections.append(det)
    return out


def quat_xyzw_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """Quaternion (x, y, z, w), normalised first, -> rotation matrix [3, 3] float64.

    Raises:
        ValueError: a zero or non-finite quaternion.
    """
    x, y, z, w = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {list(q)} is zero or not finite")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_msg_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> [4, 4] float64 transform (the inverse of `pose_to_pose_msg`)."""
    T = np.eye(4)
    o, p = pose.orientation, pose.position
    T[:3, :3] = quat_xyzw_to_rotmat((o.x, o.y, o.z, o.w))
    T[:3, 3] = (p.x, p.y, p.z)
    return T
