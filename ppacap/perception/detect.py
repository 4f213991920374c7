"""Actor detection: a box and 17 COCO keypoints per image.

The ``truth`` backend (simulation) takes the box from the actor mask and the keypoints from the
true 3D keypoints projected through the camera, with pixel noise, dropout and occlusion by the
body itself (a ray cast against the true mesh): what a good 2D pose detector would report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppacap.geometry.o3d import open3d
from ppacap.geometry.transforms import invert_transform
from ppacap.messages.foxglove import CircleAnnotation, Color, ImageAnnotations, Point2, PointsAnnotation, PointsAnnotationType, Time
from ppacap.messages.ppacap import BoundingBox, Detection, Keypoint2D

COCO_SKELETON: tuple[tuple[int, int], ...] = (
    (15, 13), (13, 11), (16, 14), (14, 12), (11, 12), (5, 11), (6, 12), (5, 6), (5, 7),
    (6, 8), (7, 9), (8, 10), (1, 2), (0, 1), (0, 2), (1, 3), (2, 4), (3, 5), (4, 6),
)  # fmt: skip
"""The COCO keypoint links (0-based indices into COCO_KEYPOINTS), for drawing skeletons."""

OCCLUSION_MARGIN_M = 0.12
"""A keypoint (a joint, inside the body) is occluded when the body surface lies more than this
in front of it along the camera ray."""


def box_from_mask(mask: np.ndarray) -> BoundingBox | None:
    """The tight box around the mask's pixels (edges on pixel boundaries), None if the mask is empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return None
    return BoundingBox(x_min_px=float(cols[0]), y_min_px=float(rows[0]), x_max_px=float(cols[-1] + 1), y_max_px=float(rows[-1] + 1))


@dataclass(frozen=True)
class KeypointNoise:
    """How the truth detector degrades keypoints."""

    sigma_px: float = 2.0
    dropout: float = 0.05


def truth_keypoints(
    keypoints_world: np.ndarray,
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
    image_size: tuple[int, int],
    *,
    noise: KeypointNoise,
    rng: np.random.Generator,
) -> list[Keypoint2D]:
    """The 17 keypoints as a detector would see them: projected, noisy, occluded or dropped.

    ``image_size`` is (width, height). A keypoint behind the camera, outside the image, hidden
    by the body or dropped is reported invisible with score 0 (its position is still the noisy
    projection where there is one).
    """
    camera_from_world = invert_transform(world_from_camera)
    camera = keypoints_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    depth = camera[:, 2]
    in_front = depth > 1e-6
    uv = np.where(in_front[:, None], camera[:, :2] / np.where(in_front, depth, 1.0)[:, None], 0.0)
    uv = uv * [intrinsics[0, 0], intrinsics[1, 1]] + [intrinsics[0, 2], intrinsics[1, 2]]
    uv = uv + rng.normal(scale=noise.sigma_px, size=uv.shape)
    width, height = image_size
    inside = in_front & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    kept = rng.random(len(uv)) >= noise.dropout
    eye = world_from_camera[:3, 3]
    offsets = keypoints_world - eye
    distance = np.linalg.norm(offsets, axis=1)
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices_world.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    rays = np.hstack([np.broadcast_to(eye, offsets.shape), offsets / distance[:, None]]).astype(np.float32)
    first_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    unoccluded = first_hit >= distance - OCCLUSION_MARGIN_M
    visible = inside & kept & unoccluded
    return [
        Keypoint2D(x_px=float(u), y_px=float(v), score=1.0 if seen else 0.0, visible=bool(seen))
        for (u, v), seen in zip(uv, visible, strict=True)
    ]


def detection_annotations(detection: Detection) -> ImageAnnotations:
    """The detection drawn for Foxglove's Image panel: its box, skeleton and visible keypoints."""
    time = Time.from_ns(detection.stamp_ns)
    b = detection.bbox
    box = PointsAnnotation(
        timestamp=time,
        type=PointsAnnotationType.LINE_LOOP,
        points=[
            Point2(x=b.x_min_px, y=b.y_min_px),
            Point2(x=b.x_max_px, y=b.y_min_px),
            Point2(x=b.x_max_px, y=b.y_max_px),
            Point2(x=b.x_min_px, y=b.y_max_px),
        ],
        outline_color=Color(r=0.1, g=0.9, b=0.2, a=1.0),
        thickness=2.0,
    )
    k = detection.keypoints
    links = [(a, c) for a, c in COCO_SKELETON if k[a].visible and k[c].visible]
    skeleton = PointsAnnotation(
        timestamp=time,
        type=PointsAnnotationType.LINE_LIST,
        points=[Point2(x=k[i].x_px, y=k[i].y_px) for link in links for i in link],
        outline_color=Color(r=1.0, g=0.6, b=0.1, a=1.0),
        thickness=2.0,
    )
    joints = [
        CircleAnnotation(timestamp=time, position=Point2(x=p.x_px, y=p.y_px), diameter=5.0, thickness=1.0,
                         fill_color=Color(r=1.0, g=0.9, b=0.2, a=1.0), outline_color=Color(r=0.0, g=0.0, b=0.0, a=1.0))
        for p in k if p.visible
    ]  # fmt: skip
    return ImageAnnotations(circles=joints, points=[box, skeleton])
