# mace_ros wire-identical subset of moveit_msgs (github.com/moveit/moveit_msgs, ros2 branch, Jazzy release 2.6.x); see ../README.md.
cmake_minimum_required(VERSION 3.8)
project(moveit_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(shape_msgs REQUIRED)
find_package(trajectory_msgs REQUIRED)
find_package(object_recognition_msgs REQUIRED)
find_package(octomap_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AllowedCollisionEntry.msg"
  "msg/AllowedCollisionMatrix.msg"
  "msg/AttachedCollisionObject.msg"
  "msg/BoundingVolume.msg"
  "msg/CollisionObject.msg"
  "msg/Constraints.msg"
  "msg/JointConstraint.msg"
  "msg/LinkPadding.msg"
  "msg/LinkScale.msg"
  "msg/MoveItErrorCodes.msg"
  "msg/ObjectColor.msg"
  "msg/OrientationConstraint.msg"
  "msg/PlanningScene.msg"
  "msg/PlanningSceneComponents.msg"
  "msg/PlanningSceneWorld.msg"
  "msg/PositionConstraint.msg"
  "msg/PositionIKRequest.msg"
  "msg/RobotState.msg"
  "msg/VisibilityConstraint.msg"
  "srv/ApplyPlanningScene.srv"
  "srv/GetPlanningScene.srv"
  "srv/GetPositionIK.srv"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs shape_msgs trajectory_msgs object_recognition_msgs octomap_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
