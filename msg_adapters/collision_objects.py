"""Object meshes and poses -> moveit_msgs/CollisionObject (the planning scene of move_group).

The object's pose goes in ``pose`` (frame and stamp of ``header``, the input image's), its mesh in
``meshes[0]`` with an identity ``mesh_poses[0]`` (relative to ``pose``), vertices in metres. ADD carries
the mesh, MOVE only the new pose (MoveIt: "the geometry arrays must be left empty"), REMOVE only the id.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose
from moveit_msgs.msg import CollisionObject
from shape_msgs.msg import Mesh, MeshTriangle
from std_msgs.msg import Header

from msg_adapters.poses import pose_to_pose_msg

OPERATIONS = {"add": CollisionObject.ADD, "move": CollisionObject.MOVE, "remove": CollisionObject.REMOVE}


def mesh_to_shape_msg(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    """vertices [V, 3] metres, faces [F, 3] vertex indices -> shape_msgs/Mesh.

    Raises:
        ValueError: wrong shapes, non-finite vertices or a face index out of range.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh must be vertices [V, 3] and faces [F, 3], got {v.shape} and {f.shape}")
    if not np.isfinite(v).all():
        raise ValueError("mesh has non-finite vertices")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"mesh face index out of range [0, {len(v)})")
    msg = Mesh()
    msg.vertices = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in v]
    msg.triangles = [MeshTriangle(vertex_indices=np.asarray(t, dtype=np.uint32)) for t in f]
    return msg


def collision_object(object_id: str, operation: str, header: Header, TCO: np.ndarray | None = None,
                     mesh: Mesh | None = None) -> CollisionObject:
    """One CollisionObject. operation: add (needs TCO [4, 4] camera <- object, metres, and mesh) | move
    (needs TCO) | remove.

    Raises:
        ValueError: an unknown operation, a missing pose or mesh, or a pose that is not rigid.
    """
    if operation not in OPERATIONS:
        raise ValueError(f"operation must be one of {sorted(OPERATIONS)}, got {operation!r}")
    msg = CollisionObject(header=header, id=object_id, operation=OPERATIONS[operation])
    if operation in ("add", "move"):
        if TCO is None:
            raise ValueError(f"{operation} needs the object pose")
        msg.pose = pose_to_pose_msg(TCO)
    if operation == "add":
        if mesh is None:
            raise ValueError("add needs the object mesh")
        msg.meshes = [mesh]
        identity = Pose()
        identity.orientation.w = 1.0
        msg.mesh_poses = [identity]
    return msg
