# Verified solutions of the tuned posterior for the latest goal (published on ~/solutions).
std_msgs/Header header
# In the base frame
geometry_msgs/Point target
# true for a ~/pose_goal: the solutions also take `orientation` (base frame)
bool full_pose
geometry_msgs/Quaternion orientation
sensor_msgs/JointState[] solutions
float64[] position_errors
# rad, per solution; empty for a position goal
float64[] orientation_errors
# Fraction of the posterior's raw samples that refine into valid answers
float64 success_rate
uint64 scene_version
