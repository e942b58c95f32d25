# Messages-only copy of object_recognition_msgs (ROS 2 Jazzy release 2.0.0): only ObjectType, the one
# message moveit_msgs/CollisionObject refers to; same package name and fields. Used only where the real
# object_recognition_msgs is not installed.
cmake_minimum_required(VERSION 3.8)
project(object_recognition_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ObjectType.msg"
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
