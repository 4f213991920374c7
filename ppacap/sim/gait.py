"""A procedural walking gait: joint rotations of the driven bones from gait phase and stride.

Sagittal-plane model with straight-leg stance: during stance (the first DUTY of the cycle) the
ankle moves backwards under the hip at exactly the walking speed, so the stance foot does not
slide; in swing the knee flexes to clear the ground and the leg swings forward. The hip height
follows the stance leg (the vertical bob), the more upright one in double support. Arms
counter-swing with the opposite leg; the pelvis twists with the swinging leg. Stepping in place
(turning) is the same cycle with zero stride.

Rotation axes are anny's ``local-ref`` axes, which are world aligned in anny's rest frame
(x: the actor's left, y: backwards, z: up): a forward (flexion) rotation of the thigh is a
negative rotation about x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DUTY = 0.6
"""Fraction of a cycle a foot is on the ground."""

DRIVEN_BONES: tuple[str, ...] = (
    "root",
    "upperleg01.L", "lowerleg01.L", "foot.L",
    "upperleg01.R", "lowerleg01.R", "foot.R",
    "spine01",
    "upperarm01.L", "lowerarm01.L",
    "upperarm01.R", "lowerarm01.R",
)  # fmt: skip
"""Bones the gait rotates, in the order of ActorTruth.pose_params (3 rotation-vector entries each)."""

ARM_DOWN_RAD = math.radians(36.0)
"""Brings anny's A-pose arms down along the body."""
ARM_SWING = 0.6
"""Shoulder swing per radian of the opposite hip's flexion."""
ELBOW_RAD = math.radians(-25.0)
"""Elbow flexion relative to anny's rest pose, whose forearms already point forward (negative:
straighter); the forward-swinging arm bends further."""


@dataclass(frozen=True)
class GaitPose:
    """Rotation vectors (J, 3) for DRIVEN_BONES and the hip height change from rest (m, <= 0)."""

    rotvecs: np.ndarray
    hip_drop_m: float


def _rx(angle: float) -> np.ndarray:
    return np.array([angle, 0.0, 0.0])


def _compose_xy(x_angle: float, y_angle: float) -> np.ndarray:
    """Rotation vector of Rx(x_angle) @ Ry(y_angle): the arm lowered, then swung."""
    cx, sx, cy, sy = math.cos(x_angle), math.sin(x_angle), math.cos(y_angle), math.sin(y_angle)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r = rx @ ry
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


def _leg(phase: float, stride_m: float, leg_m: float, lift: float) -> tuple[float, float, float, float]:
    """(hip flexion, knee flexion, ankle rotation, hip height above the ankle) of one leg."""
    reach = DUTY * stride_m / 2  # ankle travel either side of the hip during stance
    if phase < DUTY:
        offset = reach - 2 * reach * phase / DUTY
        hip = math.asin(max(-0.95, min(0.95, offset / leg_m)))
        return hip, 0.0, hip, leg_m * math.cos(hip)
    s = (phase - DUTY) / (1 - DUTY)
    ease = 0.5 - 0.5 * math.cos(math.pi * s)
    hip_back = math.asin(max(-0.95, min(0.95, -reach / leg_m)))
    hip_front = -hip_back
    hip = hip_back + (hip_front - hip_back) * ease + lift * math.radians(12.0) * math.sin(math.pi * s)
    knee = lift * math.radians(55.0) * math.sin(math.pi * s)
    ankle = (hip - knee) - math.radians(8.0) * math.sin(math.pi * s)
    return hip, knee, ankle, -1.0  # the swing leg does not carry the hip


def gait_pose(phase: float, *, stride_m: float, leg_m: float, stepping: bool) -> GaitPose:
    """The pose at gait ``phase`` in [0, 1): the left foot strikes at 0, the right at 0.5.

    ``stride_m`` 0 means standing still, unless ``stepping`` (turning in place), where the feet
    still lift in turn.
    """
    if stride_m <= 0 and not stepping:
        return standing_pose()
    lift = 1.0 if stride_m > 0 else 0.6
    left = _leg(phase % 1.0, stride_m, leg_m, lift)
    right = _leg((phase + 0.5) % 1.0, stride_m, leg_m, lift)
    # In double support the hip rides on the more upright leg; the other, more inclined, foot
    # lifts its heel slightly (toe-off / heel-strike) instead of sinking into the ground.
    carried = [leg[3] for leg in (left, right) if leg[3] > 0]
    hip_drop = (max(carried) if carried else leg_m) - leg_m
    swing_scale = min(stride_m / 1.4, 1.2)
    arm_left = ARM_SWING * right[0] * (1 if stride_m > 0 else 0)
    arm_right = ARM_SWING * left[0] * (1 if stride_m > 0 else 0)
    twist = math.radians(5.0) * swing_scale * math.sin(2 * math.pi * phase)
    rotvecs = np.stack(
        [
            np.array([0.0, 0.0, twist]),
            _rx(-left[0]), _rx(left[1]), _rx(left[2]),
            _rx(-right[0]), _rx(right[1]), _rx(right[2]),
            np.array([0.0, 0.0, -twist]),
            _compose_xy(-arm_left, ARM_DOWN_RAD), _rx(-ELBOW_RAD - 0.5 * max(arm_left, 0.0)),
            _compose_xy(-arm_right, -ARM_DOWN_RAD), _rx(-ELBOW_RAD - 0.5 * max(arm_right, 0.0)),
        ]
    )  # fmt: skip
    return GaitPose(rotvecs=rotvecs, hip_drop_m=hip_drop)


def standing_pose() -> GaitPose:
    """Arms down, elbows slightly bent, legs straight."""
    rotvecs = np.zeros((len(DRIVEN_BONES), 3))
    rotvecs[DRIVEN_BONES.index("upperarm01.L")] = _compose_xy(0.0, ARM_DOWN_RAD)
    rotvecs[DRIVEN_BONES.index("upperarm01.R")] = _compose_xy(0.0, -ARM_DOWN_RAD)
    rotvecs[DRIVEN_BONES.index("lowerarm01.L")] = _rx(-ELBOW_RAD)
    rotvecs[DRIVEN_BONES.index("lowerarm01.R")] = _rx(-ELBOW_RAD)
    return GaitPose(rotvecs=rotvecs, hip_drop_m=0.0)
