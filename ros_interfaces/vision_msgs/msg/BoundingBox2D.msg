# A 2D box in an image, possibly rotated about its center. All sizes are in pixels (floating point for
# sub-pixel precision).

# Position and orientation of the box center.
Pose2D center

# Full extents of the box along its own axes.
float64 size_x
float64 size_y
