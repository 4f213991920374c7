"""``trim``: cut a recording to a time window and a set of topics, copying messages untouched
(or, if asked, raw depth converted to lossless PNG), into chunks compressed as chosen."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from enum import Enum

from pydantic import Field, model_validator

from ppacap import topics
from ppacap.artifacts import ArtifactError
from ppacap.artifacts.container import Compression
from ppacap.errors import PpacapError
from ppacap.geometry.transforms import ns_from_seconds
from ppacap.messages import Message, schema_bytes
from ppacap.messages.images import DepthCodec, DepthImage, stored_depth
from ppacap.pipeline.stage import Envelope, Params, Stage


class DepthConversion(str, Enum):
    KEEP = "keep"
    """Depth images stay as recorded."""
    PNG = "png"
    """Raw 16UC1 depth (foxglove.RawImage, what ppacap fly wrote before PNG depth) becomes a lossless
    16-bit PNG (foxglove.CompressedImage), about 6x smaller on D435 depth; 32FC1 depth stays raw."""
    RAW = "raw"
    """PNG depth becomes RawImage 16UC1, losslessly: for tools that read only raw depth, and for
    Foxglove's colour maps, which apply to a 16UC1 RawImage, not to a PNG the browser decodes."""


class TrimParams(Params):
    start_s: float = Field(0.0, ge=0.0, description="Keep messages from this many seconds after the first message")
    end_s: float | None = Field(None, ge=0.0, description="Drop messages after this many seconds (default: keep to the end)")
    topics: list[str] = Field(default_factory=list, description="Keep only these topics (default: all)")
    compression: Compression = Field(
        Compression.ZSTD, description="Chunk compression of the output: zstd (smallest), lz4 or none (cheapest to read)"
    )
    depth: DepthConversion = Field(
        DepthConversion.KEEP,
        description="keep: depth as recorded; png: raw 16UC1 depth becomes lossless 16-bit PNG (about 6x smaller); raw: PNG depth becomes 16UC1",
    )

    @model_validator(mode="after")
    def _window(self) -> TrimParams:
        if self.end_s is not None and self.end_s < self.start_s:
            raise ValueError(f"end_s ({self.end_s}) is before start_s ({self.start_s})")
        return self

    def output_compression(self) -> Compression:
        return self.compression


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
        if self._params.depth is not DepthConversion.KEEP and envelope.topic == topics.DEPTH:
            return (_converted_depth(envelope, DepthCodec(self._params.depth.value)),)
        return (envelope,)

    def finish(self) -> Iterable[Envelope]:
        return ()


def _converted_depth(envelope: Envelope, codec: DepthCodec) -> Envelope:
    """The envelope with its depth stored as ``codec`` says, its record's publish time, sequence and
    channel metadata kept; a message that is no depth image or does not decode as it is."""
    try:
        message = envelope.raw.decode()
        converted = stored_depth(message, codec) if isinstance(message, DepthImage) else message
    except (ArtifactError, PpacapError):
        return envelope
    if converted is message or not isinstance(converted, Message):
        return envelope
    data, schema = converted.to_json_bytes(), schema_bytes(type(converted))
    return Envelope.from_raw(dataclasses.replace(envelope.raw, schema_name=converted.schema_name, data=data, schema_data=schema))


TRIM = Stage(
    name="trim",
    version=2,
    summary="Cut a recording to a time window and a set of topics; recompress it, and store raw depth as PNG.",
    params_model=TrimParams,
    factory=TrimProcessor,
)
