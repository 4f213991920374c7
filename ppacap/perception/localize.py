"""Ground-plane localization of the actor from its detection box (the paper's Sec. V-A1).

The midpoint of the box's bottom edge is where the actor stands in the image; its ray through
the pinhole model and the camera pose meets the ground z = 0 at the actor's feet. The box's
bottom is the near side of the body, so the point is pushed ``depth_offset_m`` further along the
ray's horizontal direction to land at the body's centre. A box whose feet are out of view (it
ends at the image's bottom edge) is localized from its top edge at the actor's head height instead.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from ppacap.geometry.transforms import invert_transform
from ppacap.messages.ppacap import BoundingBox


def ground_point(
    pixel_uv: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray, *, ground_z_m: float = 0.0
) -> np.ndarray | None:
    """World (x, y) where the ray through pixel (u, v) meets the plane z = ground_z_m, or None."""
    ray_camera = np.array([(pixel_uv[0] - intrinsics[0, 2]) / intrinsics[0, 0], (pixel_uv[1] - intrinsics[1, 2]) / intrinsics[1, 1], 1.0])
    ray = world_from_camera[:3, :3] @ ray_camera
    eye = world_from_camera[:3, 3]
    if ray[2] >= -1e-9 or eye[2] <= ground_z_m:
        return None  # at or above the horizon, or the camera under the ground
    t = (ground_z_m - eye[2]) / ray[2]
    return (eye + t * ray)[:2]


class BoxEdge(str, Enum):
    """Which edge of the detection box localizes the actor."""

    FEET = "feet"
    """The bottom edge's midpoint, on the ground (the paper's)."""
    HEAD = "head"
    """The top edge's midpoint, at the actor's head height: for a box whose feet are out of view."""


def localize_box(
    box: BoundingBox,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
    *,
    pixel_sigma_px: float,
    depth_offset_m: float,
    floor_sigma_m: float,
    edge: BoxEdge = BoxEdge.FEET,
    head_height_m: float = 1.7,
    head_sigma_m: float = 0.15,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The actor's ground position (2,) and its covariance (2, 2), or None if the edge's point
    does not meet its plane (the ground for the feet, z = ``head_height_m`` for the head).

    The covariance carries the pixel uncertainty of that point through the ray-plane
    intersection (its Jacobian, by central differences; it grows with range), for the head also
    the uncertainty of the actor's height (``head_sigma_m``), plus an isotropic
    ``floor_sigma_m`` for where the feet are relative to the body's centre.
    """
    centre_x = 0.5 * (box.x_min_px + box.x_max_px)
    pixel, plane_z = (
        (np.array([centre_x, box.y_max_px]), 0.0) if edge is BoxEdge.FEET else (np.array([centre_x, box.y_min_px]), head_height_m)
    )

    def meet(uv: np.ndarray, z: float = plane_z) -> np.ndarray | None:
        return ground_point(uv, intrinsics, world_from_camera, ground_z_m=z)

    centre = meet(pixel)
    if centre is None:
        return None
    jacobian = np.zeros((2, 2))
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = 0.5
        high, low = meet(pixel + step), meet(pixel - step)
        if high is None or low is None:
            return None
        jacobian[:, axis] = high - low
    covariance = pixel_sigma_px**2 * jacobian @ jacobian.T + floor_sigma_m**2 * np.eye(2)
    if edge is BoxEdge.HEAD:
        high, low = meet(pixel, plane_z + 0.05), meet(pixel, plane_z - 0.05)
        if high is None or low is None:
            return None
        per_m = (high - low) / 0.1
        covariance += head_sigma_m**2 * np.outer(per_m, per_m)
    horizontal = centre - world_from_camera[:2, 3]
    distance = np.linalg.norm(horizontal)
    if distance > 0:
        centre = centre + depth_offset_m * horizontal / distance
    return centre, covariance


def body_box(
    ground_xy_m: np.ndarray,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
    image_size: tuple[int, int],
    *,
    height_m: float = 1.8,
    radius_m: float = 0.3,
) -> BoundingBox | None:
    """The image box of a standing person at a ground point: an upright square prism (``radius_m``
    around it, from the ground to ``height_m``) projected through the camera, clipped to the image
    (``image_size``: width, height); None when any of it is behind the camera or none in the image."""
    x, y = float(ground_xy_m[0]), float(ground_xy_m[1])
    corners = np.array([[x + dx, y + dy, z] for dx in (-radius_m, radius_m) for dy in (-radius_m, radius_m) for z in (0.0, height_m)])
    camera_from_world = invert_transform(world_from_camera)
    camera = corners @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    if np.any(camera[:, 2] <= 1e-3):
        return None
    u = intrinsics[0, 0] * camera[:, 0] / camera[:, 2] + intrinsics[0, 2]
    v = intrinsics[1, 1] * camera[:, 1] / camera[:, 2] + intrinsics[1, 2]
    width, height = image_size
    x_min, x_max = np.clip([u.min(), u.max()], 0.0, width)
    y_min, y_max = np.clip([v.min(), v.max()], 0.0, height)
    if x_max - x_min < 1.0 or y_max - y_min < 1.0:
        return None
    return BoundingBox(x_min_px=float(x_min), y_min_px=float(y_min), x_max_px=float(x_max), y_max_px=float(y_max))
