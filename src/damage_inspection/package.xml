<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>damage_inspection</name>
  <version>0.1.0</version>
  <description>Inline metrology of surface damage on laser-scanned cylinders: six ROS 2 nodes
    (scan replayer, cleaner, feature fitter, slicer/CWT, LSTM classifier, damage publisher),
    their ROS-free algorithm library and the damage-inspect command line.</description>
  <maintainer email="damage-inspection@example.com">damage_inspection developers</maintainer>
  <license>Apache-2.0</license>

  <depend>damage_inspection_msgs</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>shape_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rosidl_runtime_py</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- Not in rosdep's base keys: install from PyPI (see README, "On a stock ROS 2 install"). -->
  <!-- torch==2.13.0, PyWavelets, mcap, mcap-ros2-support, open3d -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
