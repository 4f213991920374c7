"""``drone-path``: the drone's trail as foxglove.PosesInFrame, for Foxglove's 3D panel."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.geometry.transforms import ns_from_seconds
from ppacap.messages.foxglove import Pose, PosesInFrame, Time
from ppacap.messages.ppacap import DroneState
from ppacap.pipeline.stage import Envelope, Params, Stage


class DronePathParams(Params):
    rate_hz: float = Field(2.0, gt=0.0, le=100.0, description="Publish the trail at most this often")
    spacing_m: float = Field(0.1, ge=0.0, description="Add a pose once the drone has moved this far")
    max_poses: int = Field(5000, ge=2, description="Keep at most this many poses (oldest dropped first)")


def _distance_m(a: Pose, b: Pose) -> float:
    pa, pb = a.position, b.position
    return float(np.linalg.norm([pa.x - pb.x, pa.y - pb.y, pa.z - pb.z]))


class DronePathProcessor:
    def __init__(self, params: DronePathParams) -> None:
        self._period_ns = ns_from_seconds(1.0 / params.rate_hz)
        self._spacing_m = params.spacing_m
        self._max_poses = params.max_poses
        self._poses: list[Pose] = []
        self._frame_id = "world"
        self._last_publish_ns: int | None = None
        self._last_stamp_ns: int | None = None
        self._dirty = False

    def _trail(self, stamp_ns: int) -> Envelope:
        self._last_publish_ns = stamp_ns
        self._dirty = False
        trail = PosesInFrame(timestamp=Time.from_ns(stamp_ns), frame_id=self._frame_id, poses=list(self._poses))
        return Envelope.of(topics.DRONE_PATH, trail)

    def process(self, envelope: Envelope) -> Iterable[Envelope]:
        state = envelope.message
        if not isinstance(state, DroneState):
            return ()
        self._frame_id = state.frame_id
        self._last_stamp_ns = envelope.stamp_ns
        if not self._poses or _distance_m(state.pose, self._poses[-1]) >= self._spacing_m:
            self._poses.append(state.pose)
            del self._poses[: -self._max_poses]
            self._dirty = True
        due = self._last_publish_ns is None or envelope.stamp_ns - self._last_publish_ns >= self._period_ns
        return (self._trail(envelope.stamp_ns),) if due and self._dirty else ()

    def finish(self) -> Iterable[Envelope]:
        return (self._trail(self._last_stamp_ns),) if self._dirty and self._last_stamp_ns is not None else ()


DRONE_PATH = Stage(
    name="drone-path",
    version=1,
    summary="Turn the drone's states into a trail (foxglove.PosesInFrame) for viewing.",
    params_model=DronePathParams,
    factory=DronePathProcessor,
    input_topics=(topics.DRONE_STATE,),
    required_topics=(topics.DRONE_STATE,),
    output_topics={topics.DRONE_PATH: PosesInFrame.schema_name},
)
