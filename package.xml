<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>megapose_ros</name>
  <version>0.1.0</version>
  <description>6D pose estimation and tracking of novel objects from a CAD mesh and a 2D box (MegaPose render and compare), for ROS 2 Jazzy.</description>
  <maintainer email="maintainers@megapose-ros.invalid">megapose_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS messages and client library -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>vision_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>shape_msgs</exec_depend>
  <exec_depend>moveit_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- the launch file (launch/pose_node.launch.py) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Python libraries: system keys where rosdep has them for Jazzy's platforms, pip keys otherwise -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-opengl</exec_depend>
  <exec_depend>python3-trimesh-pip</exec_depend>
  <exec_depend>python3-pytorch-pip</exec_depend>
  <exec_depend>python3-pyrender-pip</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <!-- Synthetic training data only: rosdep install with MEGAPOSE_TRAINING=1 in the environment -->
  <exec_depend condition="$MEGAPOSE_TRAINING == 1">python3-pybullet-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
