"""Offline reconstruction: windows of RGB-D frames fused by colored ICP, and their export (docs/reconstruction.md)."""
