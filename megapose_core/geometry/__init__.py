"""Geometry on batched tensors: rotations, rigid transforms, pinhole cameras and crops.

Conventions everywhere: poses ``TCO`` are [..., 4, 4] object→camera transforms in metres, camera axes
are OpenCV's (x right, y down, z forward), intrinsics ``K`` are [..., 3, 3] pinhole matrices in pixels,
boxes are (x1, y1, x2, y2) pixels with the centre of pixel column u at coordinate u.
"""
