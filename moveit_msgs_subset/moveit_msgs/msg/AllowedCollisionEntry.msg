# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): AllowedCollisionEntry.msg - fields only, upstream comments left out
bool[] enabled
