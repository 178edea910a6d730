<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>moveit_msgs</name>
  <version>2.6.0</version>
  <description>mace_ros wire-identical subset of moveit_msgs (github.com/moveit/moveit_msgs, ros2 branch, Jazzy release 2.6.x): only the types mace_ros needs, with upstream's names, fields and constants. Not the real package; built only where no real moveit_msgs exists.</description>
  <maintainer email="dev@mace-ros.invalid">mace_ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>shape_msgs</depend>
  <depend>trajectory_msgs</depend>
  <depend>object_recognition_msgs</depend>
  <depend>octomap_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
