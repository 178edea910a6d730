# mace_ros wire-identical subset of octomap_msgs (github.com/OctoMap/octomap_msgs, ros2 branch); see ../README.md.
cmake_minimum_required(VERSION 3.8)
project(octomap_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Octomap.msg"
  "msg/OctomapWithPose.msg"
  DEPENDENCIES std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
