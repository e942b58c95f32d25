# A 3D box, possibly rotated: its center pose and its full extents along its own axes (meters).
geometry_msgs/Pose center
geometry_msgs/Vector3 size
