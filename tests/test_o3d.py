"""open3d imports through ppacap.geometry.o3d on a machine with or without the system libusb-1.0."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = """
import numpy as np
from ppacap.geometry.o3d import open3d
o3d = open3d()
scene = o3d.t.geometry.RaycastingScene()
vertices = o3d.core.Tensor([[0, 0, 1], [1, 0, 1], [0, 1, 1]], dtype=o3d.core.Dtype.Float32)
triangles = o3d.core.Tensor([[0, 1, 2]], dtype=o3d.core.Dtype.UInt32)
scene.add_triangles(vertices, triangles)
rays = o3d.core.Tensor([[0.2, 0.2, 0, 0, 0, 1]], dtype=o3d.core.Dtype.Float32)
print(float(scene.cast_rays(rays)["t_hit"].numpy()[0]))
"""


def test_open3d_imports_in_a_fresh_process_and_raycasts():
    result = subprocess.run([sys.executable, "-c", SCRIPT], check=False, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert abs(float(result.stdout.strip().splitlines()[-1]) - 1.0) < 1e-6
