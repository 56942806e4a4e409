<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mfd_model</name>
  <version>0.2.0</version>
  <description>The regional MFD traffic and EV-charging model: network files, MFD and boundary laws, demand, the plant command, state types, metrics and the run loop (no ROS).</description>
  <maintainer email="maintainers@mfd-coordinator.org">mfd-coordinator maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-pydantic</exec_depend>
  <exec_depend>mfd_msgs_py</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
