<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mfd_bringup</name>
  <version>0.2.0</version>
  <description>Bring-up of the MFD coordinator suite: the launch file, the installed parameter files and mfd-suite.</description>
  <maintainer email="maintainers@mfd-coordinator.org">mfd-coordinator maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>launch</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>mfd_bags</exec_depend>
  <exec_depend>mfd_coordinator</exec_depend>
  <exec_depend>mfd_foxglove</exec_depend>
  <exec_depend>mfd_model</exec_depend>
  <exec_depend>mfd_msgs_py</exec_depend>
  <exec_depend>mfd_sim</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
