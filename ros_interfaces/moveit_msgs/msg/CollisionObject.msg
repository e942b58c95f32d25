# An object of the planning scene: its geometry, its pose, and what to do with it (operation).
# Field names, types and constants are those of the released moveit_msgs (ROS 2).

# Frame and time of the poses below
std_msgs/Header header

# Pose of the object in the header frame; the shapes and subframes are placed relative to it
geometry_msgs/Pose pose

# Name of the object in MoveIt
string id

# Type of the object in a database of known objects
object_recognition_msgs/ObjectType type

# Solid primitives and their poses (relative to pose)
shape_msgs/SolidPrimitive[] primitives
geometry_msgs/Pose[] primitive_poses

# Triangle meshes and their poses (relative to pose)
shape_msgs/Mesh[] meshes
geometry_msgs/Pose[] mesh_poses

# Planes and their poses (relative to pose)
shape_msgs/Plane[] planes
geometry_msgs/Pose[] plane_poses

# Named points of interest on the object ("<id>/<name>" frames for planning); both lists of one length
string[] subframe_names
geometry_msgs/Pose[] subframe_poses

# Add the object (replacing one of the same id)
byte ADD=0

# Remove every object of this id
byte REMOVE=1

# Add the shapes to an existing object (or add it)
byte APPEND=2

# Move an existing object to new poses (leave the shape lists empty)
byte MOVE=3

# One of the operations above
byte operation
