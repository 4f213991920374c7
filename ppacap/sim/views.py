"""The walking actor rendered from around it at one distance: test and benchmark images for a
person detector, with what it should find (the mask and the true keypoints in the image)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ppacap.geometry.camera import CameraSpec
from ppacap.geometry.transforms import look_at_rotation, make_transform
from ppacap.sim.actor import Actor
from ppacap.sim.body import BodyModel
from ppacap.sim.path import ActorPath, Scenario
from ppacap.sim.render import render


@dataclass(frozen=True)
class ActorView:
    """One rendered view and its truth."""

    color: np.ndarray
    """RGB uint8 (H, W, 3)."""
    mask: np.ndarray
    """True on actor pixels (H, W)."""
    keypoints_px: np.ndarray
    """The 17 true COCO keypoints projected (17, 2), pixel centres at integer + 0.5."""
    ground_xy_m: np.ndarray
    """The actor's ground point (2,), world frame."""
    world_from_camera: np.ndarray


def actor_views(spec: CameraSpec, body: BodyModel, *, distance_m: float, count: int, height_m: float = 2.0) -> list[ActorView]:
    """The actor walking a circle, seen ``count`` times from evenly spread sides at ``distance_m``
    (horizontal) from ``height_m`` up, aimed at its hips (1 m); frames 0.31 s apart, so the gait varies."""
    path = ActorPath.build(Scenario.CIRCLE, duration_s=20.0, speed_mps=1.0, seed=0, leg_length_m=body.leg_length_m)
    k = spec.intrinsics
    views = []
    for i, frame in enumerate(Actor(path, body).frames([int(i * 0.31e9) for i in range(count)])):
        angle = 2 * math.pi * (i + 0.5) / count
        x, y = frame.state.xy_m
        eye = np.array([x + distance_m * math.cos(angle), y + distance_m * math.sin(angle), height_m])
        world_from_camera = make_transform(look_at_rotation(eye, np.array([x, y, 1.0])), eye)
        out = render(spec, world_from_camera, frame.vertices_m, frame.triangles, body.vertex_colors)
        camera = (frame.keypoints_m - eye) @ world_from_camera[:3, :3]
        uv = camera[:, :2] / camera[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
        views.append(ActorView(out.color, out.mask, uv, np.array([x, y]), world_from_camera))
    return views
