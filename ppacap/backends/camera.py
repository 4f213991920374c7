"""The camera interface of ``ppacap fly``: one frame source behind every backend.

A backend says when its next frame arrives (``wait``) and then hands it over as a ``Capture``
(``capture``), given the camera pose the drone reports at that instant: the simulator renders
from that pose, a real camera ignores it. The capture holds what the live loop reads (the
calibration, and the colour image or the simulator's mask and truth) and a function that
writes the frame's images to the recording on the recorder thread, so encoding overlaps with
the next frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ppacap.artifacts.container import RecordingWriter
from ppacap.errors import PpacapError
from ppacap.messages import Message
from ppacap.messages.images import DepthCodec


class CameraEnded(PpacapError):
    """The source has no more frames (a recorded file reached its end, the duration is over)."""


@dataclass(frozen=True)
class ActorGround:
    """The actor's true ground pose (simulation), world frame."""

    xy_m: np.ndarray
    """(2,) ground position."""
    yaw_rad: float


@dataclass
class Capture:
    """One camera frame, stamped on the flight clock (ns since the flight started)."""

    stamp_ns: int
    messages: list[tuple[str, Message]]
    """What the live loop reads of this frame, by topic (at least the calibration); the flight records them."""
    record: Callable[[RecordingWriter, DepthCodec], None]
    """Writes the rest of the frame (the images not in ``messages``, depth stored as the codec says)
    to the recording; called on the recorder thread."""
    actor_fraction: float | None = None
    """Simulator only: the fraction of the image that shows the actor."""
    actor_xy_m: np.ndarray | None = None
    """Simulator only: the actor's true ground position (2,), world frame."""
    world_from_actor: np.ndarray | None = None
    """Simulator only: the actor's true pose (4x4), recorded on /tf."""
    depth: Callable[[], Message] | None = None
    """The depth image (/camera/depth) for a live loop that plans on it, made when first asked and
    then also what ``record`` writes; a loop that does not ask leaves the work to the recorder thread."""
    color: Callable[[], Message] | None = None
    """The colour image (/camera/color) for a live loop that detects in it, as ``depth``; None when
    ``messages`` already carry it."""

    def write(
        self, writer: RecordingWriter, extra: Sequence[tuple[str, Message]] = (), *, depth_codec: DepthCodec = DepthCodec.PNG
    ) -> None:
        """Record the whole frame, plus ``extra`` messages of the same instant (transforms, the loop's outputs)."""
        self.record(writer, depth_codec)
        for topic, message in [*self.messages, *extra]:
            writer.write(topic, message, stamp_ns=self.stamp_ns)


@runtime_checkable
class CameraBackend(Protocol):
    """What the flight loop needs from a camera: the simulator's, or a RealSense (live or a .bag)."""

    rate_hz: float
    """Nominal frame rate."""

    @property
    def frame_count(self) -> int | None:
        """How many frames the source will deliver, when known (for progress)."""
        ...

    def wait(self, timeout_s: float) -> int | None:
        """Block until the next frame arrives and return its stamp (ns, flight clock).

        None when no frame came within ``timeout_s`` (the loop then applies its frame-timeout
        failsafe); raises ``CameraEnded`` when the source has no more frames.
        """
        ...

    def capture(self, world_from_camera: np.ndarray) -> Capture:
        """The frame ``wait`` announced, seen from ``world_from_camera`` (4x4, where the drone says the camera is)."""
        ...

    def actor_truth(self) -> ActorGround | None:
        """The actor's true ground pose at the frame ``wait`` announced (before the first ``wait``:
        at the start), for the simulator's drone placement and follow planner; None for a real camera."""
        ...

    def close(self) -> None: ...
