"""The ROS 2 node (pose_node): wiring, parameters, time sync, publishers."""
