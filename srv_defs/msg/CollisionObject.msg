# moveit_msgs/CollisionObject without `type`. Shape poses are relative to `pose`.
std_msgs/Header header
geometry_msgs/Pose pose
string id

shape_msgs/SolidPrimitive[] primitives
geometry_msgs/Pose[] primitive_poses

shape_msgs/Mesh[] meshes
geometry_msgs/Pose[] mesh_poses

shape_msgs/Plane[] planes
geometry_msgs/Pose[] plane_poses

string[] subframe_names
geometry_msgs/Pose[] subframe_poses

# Adds the object, replacing one with the same id
byte ADD=0
# Removes the object
byte REMOVE=1
# Appends the shapes to an existing object (or adds it)
byte APPEND=2
# Moves an existing object to `pose` (shapes are ignored)
byte MOVE=3
byte operation
