"""Frame processors: one adapter groups the envelope stream into frames for offline runs; the live
loop takes the frame processors themselves."""

from __future__ import annotations

import pytest
from pydantic import Field

from conftest import observation
from ppacap.live.loop import LIVE_CHAIN
from ppacap.pipeline.frames import Frame, FrameProcessor, FrameStream, Framewise, frame_processor
from ppacap.pipeline.stage import Envelope, Params, Stage
from ppacap.stages import STAGES
from ppacap.stages.perception import DETECT, DetectParams, DetectProcessor


class CountParams(Params):
    tag: str = Field("n", description="Topic of the count each frame produces")


class Recorder(FrameProcessor):
    """Records what it was handed; each frame gives one envelope naming the frame's topics."""

    def __init__(self, params: CountParams) -> None:
        self.params = params
        self.calls: list[tuple[int, tuple[str, ...]] | str] = []
        self.warnings = ["one"]

    def on_frame(self, frame: Frame) -> list[Envelope]:
        self.calls.append((frame.stamp_ns, tuple(sorted(frame.messages))))
        return [Envelope.of(f"/{self.params.tag}", observation(frame.stamp_ns))]

    def finish_frames(self) -> list[Envelope]:
        self.calls.append("end")
        return [Envelope.of("/end", observation(99))]


def test_frames_are_grouped_by_stamp_the_last_flushed_then_the_end_hook():
    recorder = Recorder(CountParams())
    stream = FrameStream(recorder)
    fed = [("/a", 1), ("/b", 1), ("/a", 2), ("/a", 3), ("/b", 3)]
    out = [e for topic, stamp in fed for e in stream.process(Envelope.of(topic, observation(stamp)))]
    assert [e.stamp_ns for e in out] == [1, 2], "a newer stamp completes a frame"
    out += stream.finish()
    assert recorder.calls == [(1, ("/a", "/b")), (2, ("/a",)), (3, ("/a", "/b")), "end"]
    assert [(e.topic, e.stamp_ns) for e in out] == [("/n", 1), ("/n", 2), ("/n", 3), ("/end", 99)]
    assert stream.warnings == recorder.warnings


def test_the_end_hook_defaults_to_nothing_and_an_empty_input_makes_no_frame():
    class Quiet(FrameProcessor):
        def on_frame(self, frame: Frame) -> list[Envelope]:
            raise AssertionError("no frame was fed")

    stream = FrameStream(Quiet())
    assert stream.finish() == [] and stream.warnings == []


def test_offline_runs_get_the_adapter_and_the_live_loop_the_frame_processor():
    stage = Stage(name="count", version=1, summary="", params_model=CountParams, factory=Framewise(Recorder))
    offline = stage.processor(CountParams(tag="x"))
    assert isinstance(offline, FrameStream) and isinstance(offline.frames, Recorder) and offline.frames.params.tag == "x"
    live = frame_processor(stage)
    assert isinstance(live, Recorder) and live.params == CountParams()


def test_detect_batches_offline_only():
    """Offline detections may wait for a batch of eight frames; the live loop needs each frame's now."""
    assert DETECT.processor(DetectParams()).frames._batch == DetectProcessor.BATCH
    assert frame_processor(DETECT)._batch == 1


def test_every_live_stage_works_frame_by_frame_and_others_are_refused():
    assert all(isinstance(STAGES[name].factory, Framewise) for name in LIVE_CHAIN)
    with pytest.raises(TypeError, match="stage trim cannot run in the live loop"):
        frame_processor(STAGES["trim"])
