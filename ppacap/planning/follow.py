"""The scripted follow planner of ``ppacap fly --planner follow``: behind the actor, slowly circling.

It reads the true actor (the simulator's), so it is a baseline and a way to record fixed inputs
for the stages downstream, not something a real flight can use.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from ppacap.backends.drone import Setpoint
from ppacap.pipeline.stage import Params

LOOK_AT_HEIGHT_M = 1.0
"""The follow behaviour aims the camera at this height above the actor's root (the torso)."""


class FollowParams(Params):
    """The scripted follow behaviour: behind the actor at a distance and height, slowly circling."""

    distance_m: float = Field(4.0, gt=0.5, description="Start (and follow planner): horizontal distance from the actor")
    height_m: float = Field(2.0, gt=0.3, description="Start (and follow planner): drone altitude")
    orbit_rate_radps: float = Field(0.15, description="Follow planner: angular rate at which the drone circles the actor")


def follow_setpoint(actor_xy_m: np.ndarray, actor_yaw_rad: float, time_s: float, follow: FollowParams) -> Setpoint:
    """Behind the actor at (x, y) facing ``actor_yaw_rad`` (world frame), slowly circling, camera on the torso."""
    bearing = actor_yaw_rad + math.pi + follow.orbit_rate_radps * time_s
    offset = follow.distance_m * np.array([math.cos(bearing), math.sin(bearing)])
    target_xy = actor_xy_m + offset
    look_at = np.array([actor_xy_m[0], actor_xy_m[1], LOOK_AT_HEIGHT_M])
    return Setpoint(position_m=np.array([target_xy[0], target_xy[1], follow.height_m]), look_at_m=look_at)
