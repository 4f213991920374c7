"""``trim``: cut a recording to a time window and a set of topics, copying messages untouched."""

from __future__ import annotations

from collections.abc import Iterable

from pydantic import Field, model_validator

from ppacap.geometry.transforms import ns_from_seconds
from ppacap.pipeline.stage import Envelope, Params, Stage


class TrimParams(Params):
    start_s: float = Field(0.0, ge=0.0, description="Keep messages from this many seconds after the first message")
    end_s: float | None = Field(None, ge=0.0, description="Drop messages after this many seconds (default: keep to the end)")
    topics: list[str] = Field(default_factory=list, description="Keep only these topics (default: all)")

    @model_validator(mode="after")
    def _window(self) -> TrimParams:
        if self.end_s is not None and self.end_s < self.start_s:
            raise ValueError(f"end_s ({self.end_s}) is before start_s ({self.start_s})")
        return self


class TrimProcessor:
    def __init__(self, params: TrimParams) -> None:
        self._params = params
        self._topics = set(params.topics)
        self._first_ns: int | None = None

    def process(self, envelope: Envelope) -> Iterable[Envelope]:
        if self._first_ns is None:
            self._first_ns = envelope.stamp_ns
        offset_ns = envelope.stamp_ns - self._first_ns
        if offset_ns < ns_from_seconds(self._params.start_s):
            return ()
        if self._params.end_s is not None and offset_ns > ns_from_seconds(self._params.end_s):
            return ()
        if self._topics and envelope.topic not in self._topics:
            return ()
        return (envelope,)

    def finish(self) -> Iterable[Envelope]:
        return ()


TRIM = Stage(
    name="trim",
    version=2,
    summary="Cut a recording to a time window and a set of topics.",
    params_model=TrimParams,
    factory=TrimProcessor,
)
