<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gear_vibration</name>
  <version>0.1.0</version>
  <description>
    Spur gear pair vibration: a 10-DOF lateral-torsional-rocking model with a numba kernel,
    design studies, offline replay of rosbag2 telemetry and an online digital-twin node.
  </description>
  <maintainer email="gear.vibration@example.com">gear_vibration developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>gear_vibration_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-pydantic</exec_depend>
  <!-- From PyPI (no rosdep keys): numba, pint, mcap, rerun-sdk, dask[distributed]; see requirements.txt -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
