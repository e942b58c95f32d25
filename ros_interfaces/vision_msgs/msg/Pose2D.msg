# A 2D pose in an image: a position in pixels and a rotation in radians (counterclockwise positive).
Point2D position
float64 theta
