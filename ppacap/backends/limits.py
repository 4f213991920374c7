"""The limits a drone backend enforces on its own, below the safety module: the last line before the vehicle.

The safety module (``ppacap.live.safety``) plans within these limits; a backend checks them again
on everything it sends (a hold at the vehicle's position included) and on every position the
vehicle reports, because a report can be spoofed, glitch or jump with an estimator reset. A
report that is not finite, lies outside the box or moved faster than any vehicle can fly is
implausible: the backend then stops commanding until the reports have been plausible again for
``settle_s``, and never sends that position back as a setpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_SLACK_M = 1e-9


@dataclass(frozen=True)
class VehicleLimits:
    """The box setpoints stay in (world frame, docs/conventions.md) and what a report may plausibly do."""

    geofence_m: float = 100.0
    """Half-width of the square around the world origin."""
    min_altitude_m: float = 1.0
    max_altitude_m: float = 20.0
    max_vehicle_speed_mps: float = 25.0
    """Faster than any multirotor ppacap flies: a report that moved faster is a glitch or a spoof."""
    max_speed_mps: float = 3.0
    """The fastest the setpoints move (the safety module's max_speed_mps): the velocity sent with one is at most this."""
    report_jitter_m: float = 0.5
    """Allowed on top of speed x interval (estimator noise between two reports), and beyond the box for a report."""
    settle_s: float = 1.0
    """How long reports must be plausible again before commanding resumes."""

    def contains(self, position_m: np.ndarray, *, margin_m: float = 0.0) -> bool:
        """Whether a world point (3,) is finite and inside the geofence box and altitude limits (grown by ``margin_m``)."""
        x, y, z = (float(v) for v in position_m)
        fence = self.geofence_m + margin_m + _SLACK_M
        return (
            math.isfinite(x + y + z)
            and -fence <= x <= fence
            and -fence <= y <= fence
            and self.min_altitude_m - margin_m - _SLACK_M <= z <= self.max_altitude_m + margin_m + _SLACK_M
        )

    def report_problem(self, position_m: np.ndarray, *, previous_m: np.ndarray | None, interval_s: float) -> str:
        """Why a reported vehicle position (3,) cannot be trusted, given the previous trusted one
        ``interval_s`` earlier; empty when it is plausible. A vehicle flying a setpoint at a limit
        is up to ``report_jitter_m`` beyond it (PX4 SIH and ArduCopter SITL, sent to the 1 m floor,
        reported 0.83 to 0.98 m): that is the vehicle, not a spoof."""
        point = np.asarray(position_m, dtype=float)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            return "reported position is not finite"
        if not self.contains(point, margin_m=self.report_jitter_m):
            return f"reported position ({point[0]:.1f}, {point[1]:.1f}, {point[2]:.1f}) m is outside the geofence or altitude limits"
        if previous_m is not None:
            jump_m = float(np.linalg.norm(point - previous_m))
            if jump_m > self.max_vehicle_speed_mps * max(interval_s, 0.0) + self.report_jitter_m:
                return f"reported position jumped {jump_m:.1f} m in {interval_s:.2f} s"
        return ""
