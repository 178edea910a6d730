# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): RobotState.msg - fields only, upstream comments left out
sensor_msgs/JointState joint_state
sensor_msgs/MultiDOFJointState multi_dof_joint_state
AttachedCollisionObject[] attached_collision_objects
bool is_diff
