"""Geometry shared by every part: rigid transforms, point clouds, the camera model, coverage and Chamfer metrics."""
