# One 2D detection: class hypotheses (each with an optional pose) located by a box in the image.
std_msgs/Header header

# Class hypotheses; scores of classes not listed are taken as 0.
ObjectHypothesisWithPose[] results

# Box around the object in the image.
BoundingBox2D bbox

# Identifier kept across messages (e.g. a track id); may be empty.
string id
