"""A small synthetic recording for examples/data, written by ppacap's own writer.

A camera drone circles an actor walking along +x, both seen from above a checkered ground.
The actor is a vertical cylinder rendered analytically (ray casting in numpy), so the file
needs no simulator; the simulator issue replaces it with a real simulated flight.
``python -m ppacap.examples examples/data/walk.mcap`` regenerates it, byte for byte.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ppacap import topics
from ppacap.artifact import RecordingWriter
from ppacap.images import color_message, depth_message
from ppacap.messages.foxglove import CameraCalibration, FrameTransforms, Log, Time, Vector3
from ppacap.messages.ppacap import ActorObservation, DroneState, YawSource
from ppacap.transforms import (
    Transform,
    invert_transform,
    look_at_rotation,
    make_transform,
    matrix_from_quat,
    ns_from_seconds,
    pose_from_transform,
    quat_from_yaw,
)

WIDTH, HEIGHT, FOCAL_PX = 160, 120, 110.0
ACTOR_RADIUS_M, ACTOR_HEIGHT_M, ACTOR_SPEED_MPS = 0.25, 1.75, 0.8
ORBIT_RADIUS_M, ORBIT_ALTITUDE_M, ORBIT_RATE_RADPS = 4.0, 2.5, 0.3


def _intrinsics() -> np.ndarray:
    return np.array([[FOCAL_PX, 0.0, WIDTH / 2], [0.0, FOCAL_PX, HEIGHT / 2], [0.0, 0.0, 1.0]])


def render(world_from_camera: np.ndarray, actor_xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Color (H, W, 3) uint8 and depth (H, W) in metres of ground plane plus cylinder actor."""
    u, v = np.meshgrid(np.arange(WIDTH) + 0.5, np.arange(HEIGHT) + 0.5)
    rays_camera = np.stack([(u - WIDTH / 2) / FOCAL_PX, (v - HEIGHT / 2) / FOCAL_PX, np.ones_like(u)], -1)
    rays = rays_camera @ world_from_camera[:3, :3].T
    eye = world_from_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rays[..., 2] < 0, -eye[2] / rays[..., 2], np.inf)
        ox, oy = eye[0] - actor_xy_m[0], eye[1] - actor_xy_m[1]
        a = rays[..., 0] ** 2 + rays[..., 1] ** 2
        b = 2 * (ox * rays[..., 0] + oy * rays[..., 1])
        c = ox**2 + oy**2 - ACTOR_RADIUS_M**2
        disc = b**2 - 4 * a * c
        t_actor = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    z_actor = eye[2] + t_actor * rays[..., 2]
    t_actor = np.where((t_actor > 0) & (z_actor >= 0) & (z_actor <= ACTOR_HEIGHT_M), t_actor, np.inf)
    hit_actor = t_actor < t_ground
    t = np.minimum(t_actor, t_ground)
    hit = np.isfinite(t)
    points = eye + np.where(hit, t, 0.0)[..., None] * rays
    checker = ((np.floor(points[..., 0]) + np.floor(points[..., 1])) % 2)[..., None]
    stripes = (np.floor(points[..., 2] * 8) % 2)[..., None]
    color = np.where(checker > 0, [170, 170, 160], [90, 110, 90])
    color = np.where(hit_actor[..., None], np.where(stripes > 0, [200, 40, 40], [40, 40, 160]), color)
    color = np.where(hit[..., None], color, [140, 175, 225]).astype(np.uint8)
    depth = np.where(hit, t * rays_camera[..., 2], 0.0)
    return color, depth


def write_example(path: str | Path, *, seed: int = 0, duration_s: float = 10.0) -> Path:
    """Write the example recording; identical bytes for the same seed."""
    rng = np.random.default_rng(seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    k = _intrinsics()
    calibration = CameraCalibration(
        frame_id="camera",
        width=WIDTH,
        height=HEIGHT,
        D=[0.0] * 5,
        K=k.ravel().tolist(),
        P=np.hstack([k, np.zeros((3, 1))]).ravel().tolist(),
    )
    with RecordingWriter(path, metadata={"generator": "ppacap.examples", "seed": str(seed)}) as writer:
        writer.write(topics.LOG, Log(message=f"example recording, seed {seed}"))
        for step in range(int(duration_s * 10) + 1):
            stamp_ns = ns_from_seconds(step / 10)
            time_s = step / 10
            actor_xy = np.array([ACTOR_SPEED_MPS * time_s, 0.0])
            angle = ORBIT_RATE_RADPS * time_s - np.pi / 2
            eye = np.array([*(actor_xy + ORBIT_RADIUS_M * np.array([np.cos(angle), np.sin(angle)])), ORBIT_ALTITUDE_M])
            target = np.array([*actor_xy, 1.0])
            world_from_camera = make_transform(look_at_rotation(eye, target), eye)
            forward = target - eye
            world_from_drone = make_transform(matrix_from_quat(quat_from_yaw(np.arctan2(forward[1], forward[0]))), eye)
            drone_from_camera = invert_transform(world_from_drone) @ world_from_camera
            tf = FrameTransforms(
                transforms=[
                    Transform(world_from_drone, dst="world", src="drone").to_message(stamp_ns),
                    Transform(drone_from_camera, dst="drone", src="camera").to_message(stamp_ns),
                ]
            )
            writer.write(topics.TF, tf, stamp_ns=stamp_ns)
            writer.write(
                topics.DRONE_STATE,
                DroneState(
                    stamp_ns=stamp_ns,
                    pose=pose_from_transform(world_from_drone),
                    velocity_mps=Vector3(
                        x=-ORBIT_RADIUS_M * ORBIT_RATE_RADPS * np.sin(angle) + ACTOR_SPEED_MPS,
                        y=ORBIT_RADIUS_M * ORBIT_RATE_RADPS * np.cos(angle),
                    ),
                    gimbal_pitch_rad=float(np.arctan2(-forward[2], np.hypot(forward[0], forward[1]))),
                ),
            )
            noise = rng.normal(0.0, [0.1, 0.1, 0.2])
            writer.write(
                topics.ACTOR_OBSERVATION,
                ActorObservation(
                    stamp_ns=stamp_ns,
                    x_m=float(actor_xy[0] + noise[0]),
                    y_m=float(actor_xy[1] + noise[1]),
                    covariance_xy_m2=[0.01, 0.0, 0.0, 0.01],
                    yaw_rad=float(noise[2]),
                    yaw_variance_rad2=0.04,
                    yaw_source=YawSource.MLP,
                ),
            )
            if step % 5 == 0:
                calibration.timestamp = Time.from_ns(stamp_ns)
                writer.write(topics.CALIBRATION, calibration)
                color, depth = render(world_from_camera, actor_xy)
                writer.write(topics.COLOR, color_message(color, stamp_ns=stamp_ns, frame_id="camera"))
                writer.write(topics.DEPTH, depth_message(depth, stamp_ns=stamp_ns, frame_id="camera"))
    return path


if __name__ == "__main__":
    print(write_example(sys.argv[1] if len(sys.argv) > 1 else "examples/data/walk.mcap"))
