# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): JointConstraint.msg - fields only, upstream comments left out
string joint_name
float64 position
float64 tolerance_above
float64 tolerance_below
float64 weight
