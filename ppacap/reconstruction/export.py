"""A reconstruction's window clouds as PLY files, for tools outside Foxglove (MeshLab, Blender, Open3D)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.errors import PpacapError
from ppacap.geometry.o3d import o3d_cloud, open3d
from ppacap.messages.foxglove import PointCloud
from ppacap.messages.pointcloud import decode_cloud


def write_ply(path: Path, points_m: np.ndarray, colors: np.ndarray) -> None:
    """A binary PLY of the colored points."""
    if not open3d().io.write_point_cloud(str(path), o3d_cloud(points_m, colors)):
        raise PpacapError(f"{path}: could not write the PLY file")


def export_ply(recon_path: Path, directory: Path) -> list[Path]:
    """One PLY per window cloud of a reconstruction, named by its time: window_<stamp_ns>.ply."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for raw in ArtifactReader(recon_path).messages([topics.RECON_CLOUD]):
        points, colors = decode_cloud(raw.decode_as(PointCloud))
        path = directory / f"window_{raw.log_time_ns:019d}.ply"
        write_ply(path, points, colors)
        paths.append(path)
    return paths
