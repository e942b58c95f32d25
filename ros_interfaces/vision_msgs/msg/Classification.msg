# Classification of a whole input (no position): class probabilities, not necessarily for every class.
std_msgs/Header header
ObjectHypothesis[] results
