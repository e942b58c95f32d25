<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>object_recognition_msgs</name>
  <version>2.0.0</version>
  <description>
    Messages-only copy of object_recognition_msgs (ROS 2 Jazzy) for machines without the released package:
    ObjectType only, with the same fields, hence the same wire type. The released package wins wherever it
    is installed (see README.md).
  </description>
  <maintainer email="maintainers@megapose-ros.invalid">megapose_ros maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
