# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): LinkPadding.msg - fields only, upstream comments left out
string link_name
float64 padding
