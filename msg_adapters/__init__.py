"""Pure conversions between ROS messages and megapose_core types (no DDS needed)."""
