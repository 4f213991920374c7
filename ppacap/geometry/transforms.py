"""Rigid transforms, quaternions and time helpers: pure, vectorized over leading axes.

Conventions (docs/conventions.md): world z-up; quaternions in (x, y, z, w) order with w the
scalar part, unit norm, sign-normalized to w >= 0 where a canonical form is needed; a transform
``dst_from_src`` maps points in frame ``src`` into frame ``dst``, composing right to left:
``world_from_camera = world_from_drone @ drone_from_camera``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import overload

import numpy as np
import numpy.typing as npt

from ppacap.messages.foxglove import NS_PER_S, FrameTransform, Pose, Quaternion, Time, Vector3


@overload
def seconds_from_ns(stamp_ns: int) -> float: ...
@overload
def seconds_from_ns(stamp_ns: np.ndarray) -> np.ndarray: ...
def seconds_from_ns(stamp_ns: int | np.ndarray) -> float | np.ndarray:
    return stamp_ns / NS_PER_S


def ns_from_seconds(time_s: float) -> int:
    """Nearest integer nanosecond of a time in seconds."""
    return round(time_s * NS_PER_S)


def normalize_quat(quat_xyzw: npt.ArrayLike) -> np.ndarray:
    """Unit quaternions (..., 4) in (x, y, z, w) order."""
    quat_xyzw = np.asarray(quat_xyzw, dtype=float)
    norm = np.linalg.norm(quat_xyzw, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("quaternion of zero norm")
    return quat_xyzw / norm


def matrix_from_quat(quat_xyzw: npt.ArrayLike) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in (x, y, z, w) order."""
    x, y, z, w = np.moveaxis(normalize_quat(quat_xyzw), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) in (x, y, z, w) order with w >= 0 from rotation matrices (..., 3, 3).

    Uses the largest of the four diagonal combinations for numerical stability (Shepperd's method).
    """
    r = np.asarray(rotation, dtype=float)
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    candidates = np.stack(
        [
            np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], -1),
            np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], -1),
            np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], -1),
            np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], -1),
        ],
        -2,
    )
    traces = np.stack([m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11, m00 + m11 + m22], -1)
    best = np.argmax(traces, axis=-1)
    quat = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    return np.where(quat[..., 3:4] < 0, -quat, quat)


def quat_multiply(a_xyzw: np.ndarray, b_xyzw: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (rotation b first, then a), (..., 4) in (x, y, z, w) order."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a_xyzw, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b_xyzw, dtype=float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def quat_from_yaw(yaw_rad: float | np.ndarray) -> np.ndarray:
    """Rotation about +z by yaw (counter-clockwise seen from above, from +x towards +y)."""
    half = np.asarray(yaw_rad, dtype=float) / 2
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], -1)


def yaw_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Heading of the rotated +x axis projected on the ground plane, in (-pi, pi]."""
    r = np.asarray(rotation, dtype=float)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


@overload
def wrap_angle(angle_rad: float) -> float: ...
@overload
def wrap_angle(angle_rad: np.ndarray) -> np.ndarray: ...
def wrap_angle(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped into [-pi, pi): a float for a float, an array for an array (the same arithmetic)."""
    if isinstance(angle_rad, np.ndarray):
        return (angle_rad + np.pi) % (2 * np.pi) - np.pi
    return (float(angle_rad) + math.pi) % (2 * math.pi) - math.pi


def rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (axis times angle in radians), Rodrigues' formula."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(rotvec))
    if angle == 0.0:
        return np.eye(3)
    k = rotvec / angle
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def make_transform(rotation: npt.ArrayLike, translation: npt.ArrayLike) -> np.ndarray:
    """Homogeneous transforms (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros(shape + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_transform(dst_from_src: np.ndarray) -> np.ndarray:
    """src_from_dst for rigid transforms (..., 4, 4), exact (transpose, not a general inverse)."""
    rotation_t = np.swapaxes(dst_from_src[..., :3, :3], -1, -2)
    translation = -(rotation_t @ dst_from_src[..., :3, 3:4])[..., 0]
    return make_transform(rotation_t, translation)


def transform_points(dst_from_src: np.ndarray, points_src: np.ndarray) -> np.ndarray:
    """Map points (..., N, 3) in src into dst with a transform (..., 4, 4)."""
    points_src = np.asarray(points_src, dtype=float)
    return points_src @ np.swapaxes(dst_from_src[..., :3, :3], -1, -2) + dst_from_src[..., None, :3, 3]


def look_at_rotation(eye_m: np.ndarray, target_m: np.ndarray, up: npt.ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_camera rotation (..., 3, 3) of an optical camera at eye looking at target.

    Optical frame: x right, y down, z forward. ``up`` is the world direction that should appear
    upwards in the image; it must not be parallel to the viewing direction.
    """
    forward = np.asarray(target_m, dtype=float) - np.asarray(eye_m, dtype=float)
    forward = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    right = np.cross(forward, np.broadcast_to(np.asarray(up, dtype=float), forward.shape))
    norm = np.linalg.norm(right, axis=-1, keepdims=True)
    if np.any(norm < 1e-9):
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    right = right / norm
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=-1)


def pose_from_transform(parent_from_child: np.ndarray) -> Pose:
    """A Foxglove Pose from a 4x4 transform."""
    x, y, z, w = quat_from_matrix(parent_from_child[:3, :3])
    tx, ty, tz = parent_from_child[:3, 3]
    return Pose(
        position=Vector3(x=float(tx), y=float(ty), z=float(tz)),
        orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def transform_from_pose(pose: Pose) -> np.ndarray:
    """The 4x4 parent_from_child transform of a Foxglove Pose."""
    q = pose.orientation
    p = pose.position
    return make_transform(matrix_from_quat([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])


@dataclass(frozen=True)
class Transform:
    """A rigid transform that knows its frames: ``Transform(m, dst="world", src="camera")``.

    Composition checks frames at run time, so ``world_from_drone @ camera_from_drone`` fails
    instead of silently producing garbage.
    """

    matrix: np.ndarray
    dst: str
    src: str

    def __post_init__(self) -> None:
        matrix = np.asarray(self.matrix, dtype=float)
        if matrix.shape != (4, 4):
            raise ValueError(f"transform {self.dst}_from_{self.src}: expected 4x4, got {matrix.shape}")
        object.__setattr__(self, "matrix", matrix)

    def __matmul__(self, other: Transform) -> Transform:
        if not isinstance(other, Transform):
            return NotImplemented
        if self.src != other.dst:
            raise ValueError(
                f"cannot compose {self.dst}_from_{self.src} @ {other.dst}_from_{other.src}: frame {self.src!r} != {other.dst!r}"
            )
        return Transform(self.matrix @ other.matrix, dst=self.dst, src=other.src)

    def inverse(self) -> Transform:
        return Transform(invert_transform(self.matrix), dst=self.src, src=self.dst)

    def apply(self, points_src: np.ndarray) -> np.ndarray:
        """Points (N, 3) in src mapped into dst."""
        return transform_points(self.matrix, points_src)

    def to_message(self, stamp_ns: int) -> FrameTransform:
        """Foxglove FrameTransform: parent = dst, child = src."""
        pose = pose_from_transform(self.matrix)
        return FrameTransform(
            timestamp=Time.from_ns(stamp_ns),
            parent_frame_id=self.dst,
            child_frame_id=self.src,
            translation=pose.position,
            rotation=pose.orientation,
        )

    @classmethod
    def from_message(cls, message: FrameTransform) -> Transform:
        pose = Pose(position=message.translation, orientation=message.rotation)
        return cls(transform_from_pose(pose), dst=message.parent_frame_id, src=message.child_frame_id)


def camera_pose(eye_m: np.ndarray, target_m: np.ndarray) -> np.ndarray:
    """world_from_camera aimed from eye at target; straight down, the image's up is world +x."""
    forward = np.asarray(target_m, dtype=float) - np.asarray(eye_m, dtype=float)
    norm = float(np.linalg.norm(forward))
    if norm == 0:
        forward, norm = np.array([1.0, 0.0, 0.0]), 1.0
    vertical = abs(forward[2]) / norm > 1 - 1e-9
    up = (1.0, 0.0, 0.0) if vertical else (0.0, 0.0, 1.0)
    return make_transform(look_at_rotation(eye_m, np.asarray(eye_m, dtype=float) + forward, up=up), eye_m)
