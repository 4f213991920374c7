"""Kalman tracking of the actor's ground-plane pose (x, y, yaw) with a constant-velocity model.

State (6,): x_m, y_m, yaw_rad, vx_mps, vy_mps, yaw_rate_radps. filterpy's ``predict`` and
``update`` do the algebra; this module adds what a heading needs: the yaw measurement is
unwrapped against the prediction before the update (so the innovation never jumps by 2 pi) and
the state's yaw is wrapped after it. Measurements are gated by their Mahalanobis distance.
While the actor walks, the direction of its estimated velocity is fused as a second yaw
measurement (people walk forward), with the variance that the velocity's uncertainty implies.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from ppacap.geometry.transforms import wrap_angle
from ppacap.messages.ppacap import ActorObservation, ActorTrack, TrackStatus, YawSource
from ppacap.pipeline.stage import Params

STATE_NAMES = ["x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps"]
_H_POSITION = np.array([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0]])
_H_YAW = np.array([[0, 0, 1.0, 0, 0, 0]])


class TrackParams(Params):
    """The tracker's motion model, gating and track management."""

    accel_sigma_mps2: float = Field(1.5, gt=0.0, description="White acceleration noise of the position (walking starts, stops, turns)")
    yaw_accel_sigma_radps2: float = Field(2.0, gt=0.0, description="White angular acceleration noise of the yaw")
    gate_probability: float = Field(0.999, gt=0.5, lt=1.0, description="Chi-square probability inside the Mahalanobis gate")
    lost_after: int = Field(15, ge=1, description="Frames without an accepted update before the track is LOST")
    walking_speed_mps: float = Field(0.3, ge=0.0, description="Fuse the velocity direction as a heading above this speed")
    velocity_yaw_floor_rad: float = Field(0.1, gt=0.0, description="Smallest std. dev. of the velocity-direction heading")
    initial_speed_sigma_mps: float = Field(
        1.0, gt=0.0, description="Velocity std. dev. of a new track (the actor walks at most about 1 m/s)"
    )


@functools.cache
def _filterpy():
    """filterpy's predict and update, imported on first use: importing filterpy imports
    matplotlib, a second of start-up for every command otherwise."""
    from filterpy.kalman import predict, update

    return predict, update


def transition(dt_s: float) -> np.ndarray:
    """F (6, 6) of the constant-velocity model over dt."""
    f = np.eye(6)
    f[0, 3] = f[1, 4] = f[2, 5] = dt_s
    return f


def process_noise(dt_s: float, params: TrackParams) -> np.ndarray:
    """Q (6, 6): discrete white acceleration on each axis (filterpy's Q_discrete_white_noise per
    (position, velocity) pair: sigma^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]), written out because
    building it block by block costs more than the rest of a filter step."""
    sigma2 = np.array([params.accel_sigma_mps2, params.accel_sigma_mps2, params.yaw_accel_sigma_radps2]) ** 2
    q = np.zeros((6, 6))
    index = np.arange(3)
    q[index, index] = sigma2 * dt_s**4 / 4
    q[index, index + 3] = q[index + 3, index] = sigma2 * dt_s**3 / 2
    q[index + 3, index + 3] = sigma2 * dt_s**2
    return q


def mahalanobis2(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, h: np.ndarray) -> float:
    """Squared Mahalanobis distance of measurement z from the prediction."""
    y = z - h @ x
    s = h @ p @ h.T + r
    return float(y @ np.linalg.solve(s, y))


def update_wrapped(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, h: np.ndarray, yaw_row: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's update with the yaw component of z unwrapped to within pi of the prediction."""
    z = np.array(z, dtype=float)
    if yaw_row is not None:
        z[yaw_row] = x[2] + wrap_angle(z[yaw_row] - x[2])
    x, p = _filterpy()[1](x, p, z, r, h)
    x = np.array(x, dtype=float)
    x[2] = wrap_angle(x[2])
    return x, p


@dataclass
class Tracker:
    """One actor's track; feed it frames in time order."""

    params: TrackParams
    x: np.ndarray | None = None
    p: np.ndarray | None = None
    stamp_ns: int | None = None
    missed: int = 0

    def __post_init__(self) -> None:
        from scipy.stats import chi2

        # Chi-square gates for 1, 2 and 3 measured values (scipy's ppf is slow: compute once).
        self._gate = {dof: float(chi2.ppf(self.params.gate_probability, dof)) for dof in (1, 2, 3)}

    def _start(self, observation: ActorObservation) -> None:
        yaw_known = observation.yaw_source is not YawSource.NONE
        self.x = np.array([observation.x_m, observation.y_m, wrap_angle(observation.yaw_rad) if yaw_known else 0.0, 0.0, 0.0, 0.0])
        covariance = np.asarray(observation.covariance_xy_m2, dtype=float).reshape(2, 2)
        self.p = np.diag(
            [0.0, 0.0, observation.yaw_variance_rad2 if yaw_known else math.pi**2, *[self.params.initial_speed_sigma_mps**2] * 2, 1.0]
        )
        self.p[:2, :2] = covariance
        self.missed = 0

    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        """The filter's mean x and covariance p, once the track has started."""
        if self.x is None or self.p is None:
            raise RuntimeError("the track has not started: x and p are unset")
        return self.x, self.p

    def step(self, stamp_ns: int, observation: ActorObservation | None) -> ActorTrack | None:
        """Advance to ``stamp_ns`` and fuse the frame's observation, if any; None before the first."""
        usable = observation if observation is not None and _finite(observation) else None
        if self.x is None or self.missed >= self.params.lost_after and usable is not None:
            if usable is None:
                return None
            self._start(usable)
            self.stamp_ns = stamp_ns
            return self._message(stamp_ns)
        if self.stamp_ns is None:
            raise RuntimeError("the track has a state but no stamp_ns")
        x, p = self._state()
        dt = max((stamp_ns - self.stamp_ns) / 1e9, 0.0)
        self.stamp_ns = stamp_ns
        self.x, self.p = _filterpy()[0](x, p, transition(dt), process_noise(dt, self.params))
        self.x = np.asarray(self.x, dtype=float)
        self.x[2] = wrap_angle(self.x[2])
        accepted = usable is not None and self._fuse(usable)
        self.missed = 0 if accepted else self.missed + 1
        if accepted:
            self._fuse_velocity_heading()
        return self._message(stamp_ns)

    def _fuse(self, observation: ActorObservation) -> bool:
        x, p = self._state()
        position = np.array([observation.x_m, observation.y_m])
        r_position = np.asarray(observation.covariance_xy_m2, dtype=float).reshape(2, 2)
        gate2, gate3 = self._gate[2], self._gate[3]
        if observation.yaw_source is not YawSource.NONE:
            h = np.vstack([_H_POSITION, _H_YAW])
            z = np.array([*position, x[2] + wrap_angle(observation.yaw_rad - x[2])])
            r = np.zeros((3, 3))
            r[:2, :2] = r_position
            r[2, 2] = max(observation.yaw_variance_rad2, 1e-6)
            if mahalanobis2(x, p, z, r, h) <= gate3:
                self.x, self.p = update_wrapped(x, p, z, r, h, yaw_row=2)
                return True
        if mahalanobis2(x, p, position, r_position, _H_POSITION) <= gate2:
            self.x, self.p = update_wrapped(x, p, position, r_position, _H_POSITION, yaw_row=None)
            return True
        return False

    def _fuse_velocity_heading(self) -> None:
        x, p = self._state()
        vx, vy = x[3], x[4]
        speed = math.hypot(vx, vy)
        if speed < max(self.params.walking_speed_mps, 1e-6):
            return
        jacobian = np.array([-vy, vx]) / speed**2
        variance = float(jacobian @ p[3:5, 3:5] @ jacobian) + self.params.velocity_yaw_floor_rad**2
        z = np.array([math.atan2(vy, vx)])
        r = np.array([[variance]])
        if mahalanobis2(x, p, np.array([x[2] + wrap_angle(z[0] - x[2])]), r, _H_YAW) <= self._gate[1]:
            self.x, self.p = update_wrapped(x, p, z, r, _H_YAW, yaw_row=0)

    def _message(self, stamp_ns: int) -> ActorTrack:
        status = (
            TrackStatus.TRACKING if self.missed == 0 else TrackStatus.COASTING if self.missed < self.params.lost_after else TrackStatus.LOST
        )
        x, p = self._state()
        return ActorTrack(
            stamp_ns=stamp_ns,
            state_names=STATE_NAMES,
            state=[float(v) for v in x],
            covariance=[float(v) for v in np.asarray(p).ravel()],
            status=status,
            missed_updates=self.missed,
        )


def _finite(observation: ActorObservation) -> bool:
    values = [observation.x_m, observation.y_m, *observation.covariance_xy_m2]
    if observation.yaw_source is not YawSource.NONE:
        values += [observation.yaw_rad, observation.yaw_variance_rad2]
    return all(math.isfinite(v) for v in values)
