# The class map of a detector and the score threshold it applies.
std_msgs/Header header
VisionClass[] class_map
float32 threshold
