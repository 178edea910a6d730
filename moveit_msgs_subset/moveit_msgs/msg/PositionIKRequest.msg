# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): PositionIKRequest.msg - fields only, upstream comments left out
string group_name
moveit_msgs/RobotState robot_state
Constraints constraints
bool avoid_collisions
string ik_link_name
geometry_msgs/PoseStamped pose_stamped
string[] ik_link_names
geometry_msgs/PoseStamped[] pose_stamped_vector
builtin_interfaces/Duration timeout
