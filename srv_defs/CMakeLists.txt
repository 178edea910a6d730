cmake_minimum_required(VERSION 3.8)
project(mace_ros_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(shape_msgs REQUIRED)
find_package(std_msgs REQUIRED)
find_package(moveit_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/IKSolutions.msg"
  "srv/ApplyCollisionObjects.srv"
  "srv/GetPositionIKBatch.srv"
  "srv/SampleIK.srv"
  "action/Tune.action"
  "action/TuneScene.action"
  DEPENDENCIES builtin_interfaces geometry_msgs moveit_msgs sensor_msgs shape_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
