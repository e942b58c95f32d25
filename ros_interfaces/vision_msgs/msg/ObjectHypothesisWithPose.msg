# A class hypothesis together with the object's pose and its covariance.
ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
