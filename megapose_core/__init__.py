"""MegaPose, the method: meshes, cameras and crops, hypotheses, rendering, networks, inference.

Pure Python + torch; nothing in this package imports ROS.
"""
__version__ = "0.1.0"
