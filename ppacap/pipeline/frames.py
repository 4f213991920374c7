"""Frames: the messages of one instant (alike log times), and the camera pose they record."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ppacap import topics
from ppacap.geometry.transforms import Transform, transform_from_pose
from ppacap.messages.foxglove import FrameTransforms
from ppacap.messages.ppacap import DroneState
from ppacap.pipeline.stage import Envelope

M = TypeVar("M")


@dataclass
class Frame:
    """The decoded messages stamped ``stamp_ns``, by topic (the last one where a topic repeats)."""

    stamp_ns: int
    messages: dict[str, Any] = field(default_factory=dict)

    def get(self, topic: str, kind: type[M]) -> M | None:
        """The frame's message on ``topic`` if it is a ``kind``, else None."""
        message = self.messages.get(topic)
        return message if isinstance(message, kind) else None


class FrameGrouper:
    """Groups envelopes, fed in log-time order, into frames; a newer stamp completes a frame."""

    def __init__(self) -> None:
        self._frame: Frame | None = None

    def add(self, envelope: Envelope) -> Frame | None:
        """Add one message; return the frame it completes, if any."""
        done = None
        if self._frame is not None and envelope.stamp_ns != self._frame.stamp_ns:
            done = self._frame
            self._frame = None
        if self._frame is None:
            self._frame = Frame(envelope.stamp_ns)
        self._frame.messages[envelope.topic] = envelope.message
        return done

    def flush(self) -> Frame | None:
        """The last, still open frame (at the end of the input)."""
        done, self._frame = self._frame, None
        return done


def world_from_camera(frame: Frame) -> np.ndarray | None:
    """The camera's 4x4 pose, /tf's world_from_drone @ drone_from_camera; None without them."""
    tf = frame.get(topics.TF, FrameTransforms)
    if tf is None:
        return None
    found = {(t.parent_frame_id, t.child_frame_id): Transform.from_message(t) for t in tf.transforms}
    if ("world", "drone") in found and ("drone", "camera") in found:
        return (found["world", "drone"] @ found["drone", "camera"]).matrix
    return None


def camera_position(frame: Frame) -> np.ndarray | None:
    """Where the camera is (3,): from /tf, else the drone state's position (the camera's offset
    from the drone's centre is a few centimetres); None when the frame has neither."""
    pose = world_from_camera(frame)
    if pose is not None:
        return pose[:3, 3]
    state = frame.get(topics.DRONE_STATE, DroneState)
    return None if state is None else transform_from_pose(state.pose)[:3, 3]
