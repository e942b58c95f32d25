# Messages-only copy of vision_msgs 4.1.1 (ROS 2 Jazzy): same package name, message names and fields, so it
# interoperates on the wire with the released package. Used only where the real vision_msgs is not installed.
cmake_minimum_required(VERSION 3.8)
project(vision_msgs)

find_package(ament_cmake REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)

set(msg_files
  "msg/BoundingBox2D.msg"
  "msg/BoundingBox2DArray.msg"
  "msg/BoundingBox3D.msg"
  "msg/BoundingBox3DArray.msg"
  "msg/Classification.msg"
  "msg/Detection2D.msg"
  "msg/Detection2DArray.msg"
  "msg/Detection3D.msg"
  "msg/Detection3DArray.msg"
  "msg/LabelInfo.msg"
  "msg/ObjectHypothesis.msg"
  "msg/ObjectHypothesisWithPose.msg"
  "msg/Point2D.msg"
  "msg/Pose2D.msg"
  "msg/VisionClass.msg"
  "msg/VisionInfo.msg"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  DEPENDENCIES std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
