# OctoMap/octomap_msgs ros2 branch: Octomap.msg - fields only, upstream comments left out
std_msgs/Header header
bool binary
string id
float64 resolution
int8[] data
