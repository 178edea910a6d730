# Verified solutions of the tuned posterior for the latest goal (published on ~/solutions).
std_msgs/Header header
# In the base frame
geometry_msgs/Point target
sensor_msgs/JointState[] solutions
float64[] position_errors
# Fraction of the posterior's raw samples that are collision-free
float64 success_rate
uint64 scene_version
