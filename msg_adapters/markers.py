"""Object poses -> visualization_msgs/MarkerArray for RViz."""
from __future__ import annotations

import colorsys
import zlib
from typing import Iterable, Mapping, NamedTuple, Sequence

import numpy as np
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.poses import ObjectPose, box_pose, pose_to_pose_msg

DEFAULT_CUBE_SIZE_M = 0.02


class MeshResource(NamedTuple):
    """A mesh RViz can load: `uri` ("file:///abs/path.obj" or "package://..."), `scale` in metres per mesh
    unit (0.001 for a mesh in millimetres)."""
    uri: str
    scale: float


def label_color(label: str, alpha: float = 0.6) -> ColorRGBA:
    """A fixed, well-saturated colour per label (hue from the label's CRC32)."""
    hue = (zlib.crc32(label.encode()) % 360) / 360.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.8, 0.95)
    return ColorRGBA(r=r, g=g, b=b, a=float(alpha))


def _delete(header: Header, ns: str, marker_id: int, action: int) -> Marker:
    return Marker(header=header, ns=ns, id=int(marker_id), action=action)


def poses_to_marker_array(objects: Sequence[ObjectPose], header: Header, previous_ids: Iterable[int] = (),
                          mesh_resources: Mapping[str, MeshResource] | None = None, ns: str = "megapose",
                          alpha: float = 0.6) -> tuple[MarkerArray, set[int]]:
    """Objects -> (MarkerArray, ids now shown). Pass the returned ids as `previous_ids` next time.

    One marker per object, id = object_id, namespace `ns`, frame and stamp of `header`: a MESH_RESOURCE
    at the object pose when `mesh_resources` has the label, else a CUBE of the object's extents (2 cm when
    unknown) at the centre of its bounding box (`box_pose`). Objects shown before but absent now get a DELETE; when no object is left, a
    single DELETEALL (for `ns`) replaces the DELETEs.

    Raises:
        ValueError: a pose that is not a rigid transform, or two objects with the same object_id.
    """
    previous = {int(i) for i in previous_ids}
    current = [int(o.object_id) for o in objects]
    if len(set(current)) != len(current):
        raise ValueError(f"object ids are not unique: {current}")
    out = MarkerArray()
    if not objects:
        if previous:
            out.markers.append(_delete(header, ns, 0, Marker.DELETEALL))
        return out, set()
    for marker_id in sorted(previous - set(current)):
        out.markers.append(_delete(header, ns, marker_id, Marker.DELETE))
    meshes = mesh_resources or {}
    for obj in objects:
        mesh = meshes.get(obj.label)
        m = Marker(header=header, ns=ns, id=int(obj.object_id), action=Marker.ADD,
                   pose=pose_to_pose_msg(obj.TCO if mesh is not None else box_pose(obj)),
                   color=label_color(obj.label, alpha), text=obj.label)
        if mesh is not None:
            m.type = Marker.MESH_RESOURCE
            m.mesh_resource = mesh.uri
            m.scale.x = m.scale.y = m.scale.z = float(mesh.scale)
        else:
            m.type = Marker.CUBE
            size = (np.full(3, DEFAULT_CUBE_SIZE_M) if obj.extents is None
                    else np.asarray(obj.extents, dtype=np.float64).reshape(3))
            m.scale.x, m.scale.y, m.scale.z = (float(v) for v in size)
        out.markers.append(m)
    return out, set(current)
