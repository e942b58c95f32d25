# Messages-only copy of moveit_msgs (ROS 2 Jazzy): only CollisionObject, what the node publishes on
# /collision_object for move_group; same package name and fields. Used only where the real moveit_msgs is
# not installed.
cmake_minimum_required(VERSION 3.8)
project(moveit_msgs)

find_package(ament_cmake REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(shape_msgs REQUIRED)
find_package(object_recognition_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/CollisionObject.msg"
  DEPENDENCIES std_msgs geometry_msgs shape_msgs object_recognition_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
