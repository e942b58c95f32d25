# A list of 3D boxes sharing one header.
std_msgs/Header header
BoundingBox3D[] boxes
