"""Frames: the messages of one instant (alike log times), the camera pose they record, and the
stage processors that work frame by frame (the live loop feeds them frames; offline runs group
the envelope stream into frames for them)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from ppacap import topics
from ppacap.artifacts import ArtifactError
from ppacap.geometry.transforms import Transform, transform_from_pose
from ppacap.messages import Message
from ppacap.messages.foxglove import FrameTransforms
from ppacap.messages.images import DepthImage
from ppacap.messages.ppacap import DroneState
from ppacap.pipeline.stage import Envelope, P, Stage, StageWarning
from ppacap.progress import Progress, ProgressCallback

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

    def depth(self) -> DepthImage | None:
        """The frame's depth image (/camera/depth), raw or PNG: ``decode_depth`` reads either."""
        message = self.messages.get(topics.DEPTH)
        return message if isinstance(message, DepthImage) else None


class FrameGrouper:
    """Groups envelopes, fed in log-time order, into frames; a newer stamp completes a frame.

    A message that does not decode (malformed, or sizes that disagree) is left out of its frame
    and named in ``skipped``, so one bad message costs that message, not the run; so is, once per
    topic, a schema ppacap does not know, whose messages no stage can use.
    """

    def __init__(self) -> None:
        self._frame: Frame | None = None
        self.skipped: list[StageWarning] = []
        self._unknown: set[tuple[str, str]] = set()

    def add(self, envelope: Envelope) -> Frame | None:
        """Add one message; return the frame it completes, if any."""
        message: Message | None = None
        try:
            decoded = envelope.message
        except ArtifactError as exc:
            self.skipped.append(StageWarning(f"skipped a message: {exc}", "messages", "skipped", "malformed"))
        else:
            if isinstance(decoded, Message):
                message = decoded
            elif (envelope.topic, envelope.schema_name) not in self._unknown:
                self._unknown.add((envelope.topic, envelope.schema_name))
                self.skipped.append(
                    StageWarning(
                        f"topic {envelope.topic}: schema {envelope.schema_name!r} is not one ppacap knows: its messages are ignored"
                    )
                )
        done = None
        if self._frame is not None and envelope.stamp_ns != self._frame.stamp_ns:
            done = self._frame
            self._frame = None
        if self._frame is None:
            self._frame = Frame(envelope.stamp_ns)
        if message is not None:
            self._frame.messages[envelope.topic] = message
        return done

    def flush(self) -> Frame | None:
        """The last, still open frame (at the end of the input)."""
        done, self._frame = self._frame, None
        return done


class FrameProcessor(Protocol):
    """A stage's processor that works on whole frames; subclass it to inherit the end hook's default."""

    def on_frame(self, frame: Frame) -> list[Envelope]:
        """Consume one complete frame, in time order; return what it produces now (a processor
        built for offline runs only may hold frames back until ``finish_frames``)."""
        ...

    def finish_frames(self) -> list[Envelope]:
        """After the last frame of an offline run: flush what is pending, or refuse the input."""
        return []

    def progress(self, frames_done: int, frames_expected: int | None) -> Progress:
        """How far an offline run is in this stage's unit, from the frames so far and expected: frames."""
        return Progress(frames_done, frames_expected, "frames")


class FrameStream:
    """A FrameProcessor as a stage ``Processor``: groups the envelopes into frames and hands on each
    completed one; at the end, the still open frame and then the end hook."""

    def __init__(self, frames: FrameProcessor) -> None:
        self.frames = frames
        self._grouper = FrameGrouper()
        self._frames_done = 0

    @property
    def warnings(self) -> list[StageWarning]:
        """Messages skipped as malformed, then the wrapped processor's warnings, for the run's report."""
        return self._grouper.skipped + getattr(self.frames, "warnings", [])

    @property
    def counts(self) -> dict[str, int]:
        """The frames seen and what the wrapped processor counts, for the warnings' summary."""
        return {"frames": self._frames_done, **getattr(self.frames, "counts", {})}

    def progress(self, expected: dict[str, int] | None) -> Progress:
        """Frames done of those expected (as many as the busiest input topic has messages), in the
        wrapped processor's unit where it has its own."""
        frames_expected = max(*expected.values(), self._frames_done) if expected else None
        own = getattr(self.frames, "progress", None)
        return own(self._frames_done, frames_expected) if own is not None else Progress(self._frames_done, frames_expected, "frames")

    def _on_frame(self, frame: Frame) -> list[Envelope]:
        self._frames_done += 1
        return self.frames.on_frame(frame)

    def process(self, envelope: Envelope) -> list[Envelope]:
        frame = self._grouper.add(envelope)
        return self._on_frame(frame) if frame is not None else []

    @property
    def finish_progress(self) -> ProgressCallback | None:
        """Where the wrapped processor reports work it does in ``finish_frames`` (None: nowhere)."""
        return getattr(self.frames, "finish_progress", None)

    @finish_progress.setter
    def finish_progress(self, callback: ProgressCallback | None) -> None:
        if hasattr(self.frames, "finish_progress"):
            self.frames.finish_progress = callback

    def finish(self) -> list[Envelope]:
        frame = self._grouper.flush()
        out = self._on_frame(frame) if frame is not None else []
        return out + self.frames.finish_frames()


@dataclass(frozen=True)
class Framewise(Generic[P]):
    """The ``Stage.factory`` of a stage that works frame by frame: offline runs get the frame
    processor in a FrameStream; the live loop takes the frame processor itself (``frame_processor``)."""

    frames: Callable[[P], FrameProcessor]
    """Makes the frame processor, answering on every frame as the live loop needs."""
    offline: Callable[[P], FrameProcessor] | None = field(default=None, kw_only=True)
    """Makes it for offline runs instead, where answers may wait (detect poses frames in batches)."""

    def __call__(self, params: P) -> FrameStream:
        return FrameStream((self.offline or self.frames)(params))


def frame_processor(stage: Stage[P], params: P | None = None) -> FrameProcessor:
    """A fresh frame processor of ``stage``, to be fed whole frames (the live loop)."""
    if not isinstance(stage.factory, Framewise):
        raise TypeError(f"stage {stage.name} cannot run in the live loop: it does not work frame by frame")
    return stage.factory.frames(params if params is not None else stage.params_model())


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
