"""Pure conversions between ROS messages and megapose_core types (no DDS needed).

Submodules import only the message packages they convert: `image`, `camera_info` (sensor_msgs),
`detections` (vision_msgs), `poses`, `markers` (geometry_msgs, vision_msgs, visualization_msgs),
`diagnostics` (diagnostic_msgs).
"""
