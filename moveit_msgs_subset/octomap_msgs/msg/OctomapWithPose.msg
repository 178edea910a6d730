# OctoMap/octomap_msgs ros2 branch: OctomapWithPose.msg - fields only, upstream comments left out
std_msgs/Header header
geometry_msgs/Pose origin
octomap_msgs/Octomap octomap
