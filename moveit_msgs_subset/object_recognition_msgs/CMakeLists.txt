# mace_ros wire-identical subset of object_recognition_msgs (github.com/wg-perception/object_recognition_msgs, ros2 branch); see ../README.md.
cmake_minimum_required(VERSION 3.8)
project(object_recognition_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ObjectType.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
