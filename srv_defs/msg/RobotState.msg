# The subset of moveit_msgs/RobotState this server uses: the arm's joint state.
sensor_msgs/JointState joint_state
bool is_diff
