# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): PositionConstraint.msg - fields only, upstream comments left out
std_msgs/Header header
string link_name
geometry_msgs/Vector3 target_point_offset
BoundingVolume constraint_region
float64 weight
