<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mstrack_world</name>
  <version>0.1.0</version>
  <description>
    The mstrack simulated world (target, gas plume, obstacles, sensing, kinematics), metrics,
    the in-process reference simulator, recording and the mstrack command line.
  </description>
  <maintainer email="mstrack@example.com">mstrack maintainers</maintainer>
  <license>Apache-2.0</license>

  <depend>mstrack_msgs_py</depend>
  <depend>mstrack_node</depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- rosbags (bags) and foxglove-sdk (the Foxglove bridge) have no rosdep keys: pip install them
       (requirements.txt pins both) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
