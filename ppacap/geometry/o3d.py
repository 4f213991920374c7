"""open3d, importable also where the system library libusb-1.0 is missing.

open3d's Linux wheel links against libusb-1.0.so.0 and fails to import without it (so does
pyrealsense2's). When the system has no such library, the copy shipped by the PyPI package
``libusb-package`` is loaded with RTLD_GLOBAL first, which satisfies the dependency. Import
open3d only through here, and call ``ensure_libusb`` before importing pyrealsense2.
"""

from __future__ import annotations

import ctypes
import functools
import sys
from types import ModuleType

import numpy as np


def ensure_libusb() -> None:
    """Make libusb-1.0 loadable for the libraries imported after this call."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
    except OSError:
        import libusb_package

        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)


@functools.cache
def open3d() -> ModuleType:
    """The open3d module (imported on first use: it takes about a second), limited to one thread.

    open3d parallelises with oneAPI TBB, whose reductions (the normal equations of colored ICP)
    sum in an order that depends on thread scheduling: poses then differ by about 1e-15 from one
    run to the next, and so do the bytes of every output, and the cache keys downstream. One
    thread makes them repeat exactly (``tests/test_reconstruct_determinism.py``).
    """
    ensure_libusb()
    import open3d as o3d

    o3d.utility.set_max_threads(1)
    return o3d


def o3d_cloud(points_m: np.ndarray, colors: np.ndarray):
    """An open3d PointCloud of points (N, 3) with colours (N, 3) in [0, 1]."""
    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    cloud.colors = o3d.utility.Vector3dVector(colors)
    return cloud
