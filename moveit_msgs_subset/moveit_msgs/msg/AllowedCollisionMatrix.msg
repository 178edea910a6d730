# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): AllowedCollisionMatrix.msg - fields only, upstream comments left out
string[] entry_names
AllowedCollisionEntry[] entry_values
string[] default_entry_names
bool[] default_entry_values
