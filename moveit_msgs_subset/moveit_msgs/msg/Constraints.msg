# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): Constraints.msg - fields only, upstream comments left out
string name
JointConstraint[] joint_constraints
PositionConstraint[] position_constraints
OrientationConstraint[] orientation_constraints
VisibilityConstraint[] visibility_constraints
