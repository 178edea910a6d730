# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): AttachedCollisionObject.msg - fields only, upstream comments left out
string link_name
CollisionObject object
string[] touch_links
trajectory_msgs/JointTrajectory detach_posture
float64 weight
