<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- Generated from the Rust definitions (core/msgs) and checked by its ros2_package test. -->
<package format="3">
  <name>fiveshot_msgs</name>
  <version>0.1.0</version>
  <description>fiveshot's own message types (targets, gripper state, episode and safety events, action chunks, robot status), as the fiveshot bus and episode files carry them in CDR.</description>
  <maintainer email="fiveshot@example.com">fiveshot</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
