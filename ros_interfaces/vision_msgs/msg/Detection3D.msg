# One 3D detection: class hypotheses (each with an optional pose) located by a 3D box.
std_msgs/Header header

# Class hypotheses; scores of classes not listed are taken as 0.
ObjectHypothesisWithPose[] results

# 3D box around the object.
BoundingBox3D bbox

# Identifier kept across messages (e.g. a track id); may be empty.
string id
