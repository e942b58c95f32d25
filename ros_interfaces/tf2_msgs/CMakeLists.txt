# Messages-only copy of tf2_msgs (ROS 2 Jazzy, geometry2 0.36): same package name, message names and fields,
# so /tf messages interoperate on the wire with tf2 listeners and RViz. Used only where the real tf2_msgs
# is not installed.
cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TF2Error.msg"
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
