# moveit_msgs/PositionIKRequest without `constraints`. Only the position of pose_stamped is used.
string group_name
RobotState robot_state
bool avoid_collisions
string ik_link_name
geometry_msgs/PoseStamped pose_stamped
string[] ik_link_names
geometry_msgs/PoseStamped[] pose_stamped_vector
builtin_interfaces/Duration timeout
