# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): PlanningSceneWorld.msg - fields only, upstream comments left out
CollisionObject[] collision_objects
octomap_msgs/OctomapWithPose octomap
