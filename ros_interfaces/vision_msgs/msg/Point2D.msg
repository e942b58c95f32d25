# A point in an image, in pixels (x to the right, y down, as in sensor_msgs/Image).
float64 x
float64 y
