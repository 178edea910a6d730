# moveit/moveit_msgs ros2 branch (Jazzy 2.6.x): BoundingVolume.msg - fields only, upstream comments left out
shape_msgs/SolidPrimitive[] primitives
geometry_msgs/Pose[] primitive_poses
shape_msgs/Mesh[] meshes
geometry_msgs/Pose[] mesh_poses
