"""Coloured point clouds to and from foxglove.PointCloud: float32 x, y, z and uint8 red, green,
blue, alpha in 16-byte points (the layout Foxglove draws with per-point colour)."""

from __future__ import annotations

import numpy as np

from ppacap.errors import PpacapError
from ppacap.messages.foxglove import NumericType, PackedElementField, PointCloud, Time

_CLOUD_FIELDS = [
    PackedElementField(name="x", offset=0, type=NumericType.FLOAT32),
    PackedElementField(name="y", offset=4, type=NumericType.FLOAT32),
    PackedElementField(name="z", offset=8, type=NumericType.FLOAT32),
    PackedElementField(name="red", offset=12, type=NumericType.UINT8),
    PackedElementField(name="green", offset=13, type=NumericType.UINT8),
    PackedElementField(name="blue", offset=14, type=NumericType.UINT8),
    PackedElementField(name="alpha", offset=15, type=NumericType.UINT8),
]
_CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])


def cloud_message(points_m: np.ndarray, colors: np.ndarray, *, stamp_ns: int, frame_id: str = "world") -> PointCloud:
    """A foxglove.PointCloud of float32 x, y, z and uint8 red, green, blue, alpha (16-byte points)."""
    packed = np.zeros(len(points_m), dtype=_CLOUD_DTYPE)
    for i, axis in enumerate("xyz"):
        packed[axis] = points_m[:, i]
    rgb = np.clip(np.rint(np.asarray(colors) * 255), 0, 255).astype(np.uint8)
    for i, channel in enumerate(("red", "green", "blue")):
        packed[channel] = rgb[:, i]
    packed["alpha"] = 255
    return PointCloud(
        timestamp=Time.from_ns(stamp_ns), frame_id=frame_id, point_stride=_CLOUD_DTYPE.itemsize,
        fields=_CLOUD_FIELDS, data=packed.tobytes(),
    )  # fmt: skip


def decode_cloud(message: PointCloud) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float64 and colors (N, 3) in [0, 1] of a PointCloud with x, y, z float32 fields.

    Colors are the red, green, blue uint8 fields when present, else gray.
    """
    fields = {f.name: f for f in message.fields}
    if not {"x", "y", "z"} <= fields.keys() or any(fields[a].type != NumericType.FLOAT32 for a in "xyz"):
        raise PpacapError(f"point cloud {message.frame_id!r} has no float32 x, y, z fields")
    stride = message.point_stride
    if stride <= 0 or len(message.data) % stride:
        raise PpacapError(f"point cloud data of {len(message.data)} bytes is not a whole number of {stride}-byte points")
    raw = np.frombuffer(message.data, np.uint8).reshape(-1, stride)

    def column(name: str, dtype: str) -> np.ndarray:
        offset = fields[name].offset
        return raw[:, offset : offset + np.dtype(dtype).itemsize].copy().view(dtype)[:, 0]

    points = np.stack([column(a, "<f4") for a in "xyz"], axis=1).astype(np.float64)
    if all(c in fields and fields[c].type == NumericType.UINT8 for c in ("red", "green", "blue")):
        colors = np.stack([column(c, "u1") for c in ("red", "green", "blue")], axis=1) / 255.0
    else:
        colors = np.full_like(points, 0.5)
    return points, colors
