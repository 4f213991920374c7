"""The message layer: ppacap's pydantic messages as the JSON payloads of MCAP records.

A stored message is a ``RawMessage`` (topic, schema name, log time, JSON bytes); ``decode``
turns it into its pydantic type (a plain dict for a schema ppacap does not know) and
``decode_as`` into an expected one; ``encoded`` is the way back, with the log time taken from
the message's own stamp.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, TypeVar

from pydantic import ValidationError

from ppacap.artifacts import ArtifactError
from ppacap.messages import MESSAGE_TYPES, Message, schema_bytes

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

M = TypeVar("M", bound=Message)


def message_stamp_ns(message: Message) -> int | None:
    """The time a message carries itself (``stamp_ns`` or a Foxglove ``timestamp``), if any."""
    stamp = getattr(message, "stamp_ns", None)
    if stamp is not None:
        return int(stamp)
    timestamp = getattr(message, "timestamp", None)
    return timestamp.to_ns() if timestamp is not None else None


def encoded(topic: str, message: Message, *, stamp_ns: int | None = None) -> RawMessage:
    """The message as stored; its log time is its own stamp (or ``stamp_ns`` for unstamped types)."""
    own = message_stamp_ns(message)
    log_time_ns = own if own is not None else stamp_ns
    if log_time_ns is None:
        raise ValueError(f"{message.schema_name} carries no time: pass stamp_ns")
    if own is not None and stamp_ns is not None and own != stamp_ns:
        raise ValueError(f"stamp_ns {stamp_ns} differs from the message's own time {own}")
    return RawMessage(topic, message.schema_name, log_time_ns, message.to_json_bytes(), schema_data=schema_bytes(type(message)))


@dataclass
class RawMessage:
    """One message as stored: topic, schema, log time and payload, with what its record and channel carry besides."""

    topic: str
    schema_name: str
    log_time_ns: int
    data: bytes
    message_encoding: str = MESSAGE_ENCODING
    schema_encoding: str = SCHEMA_ENCODING
    schema_data: bytes = b""
    publish_time_ns: int | None = None
    """The record's publish time; None: the log time (as ppacap writes it)."""
    sequence: int = 0
    channel_metadata: dict[str, str] = field(default_factory=dict)

    def decode(self) -> Message | dict[str, Any]:
        """The message as its pydantic type, or a plain dict for a schema ppacap does not know."""
        if self.message_encoding != MESSAGE_ENCODING:
            raise ArtifactError(f"topic {self.topic}: message encoding {self.message_encoding!r} is not json")
        model = MESSAGE_TYPES.get(self.schema_name)
        try:
            if model is None:
                return json.loads(self.data)
            return model.from_json_bytes(self.data)
        except (ValidationError, ValueError) as exc:
            first = str(exc).splitlines()
            detail = "; ".join(first[:3]) if first else type(exc).__name__
            raise ArtifactError(
                f"topic {self.topic}: message at {self.log_time_ns} ns is not a valid {self.schema_name}: {detail}"
            ) from None

    def decode_as(self, cls: type[M]) -> M:
        """The message as ``cls``; raises ArtifactError when it is of another schema."""
        message = self.decode()
        if not isinstance(message, cls):
            raise ArtifactError(f"topic {self.topic}: message at {self.log_time_ns} ns is a {self.schema_name}, expected {cls.__name__}")
        return message
