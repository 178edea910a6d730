# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): ObjectColor.msg - fields only, upstream comments left out
string id
std_msgs/ColorRGBA color
