"""Foxglove's well-known messages in ppacap's JSON encoding beside their Protobuf encoding: bytes
and encode and decode cost per camera frame of a real recording.

For every foxglove.* message of the recording (images, calibration, transforms, overlays, scenes,
clouds; ppacap.* types have no well-known Protobuf schema), the JSON payload ppacap writes is set
beside the same message as Foxglove's Protobuf type (package foxglove-schemas-protobuf, not a
ppacap dependency: ``pip install foxglove-schemas-protobuf``). Sizes are per camera frame (the
recording's bytes over its /camera/color count), raw and zstd level 1 as ppacap's chunks
compress them. Encode: JSON ``to_json_bytes`` of the pydantic message, Protobuf
``SerializeToString`` of the built message; decode: ``from_json_bytes`` (pydantic, validated)
beside ``ParseFromString``: each the median of --repeats passes, in ms of CPU per frame. The
baseline is the JSON encoding, what recordings hold today. The last line is the load average.

    python benchmarks/recording_encoding.py [RECORDING] [--repeats 5]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zstandard

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.messages import MESSAGE_TYPES, Message

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "flight.mcap"
_TIME_KEYS = {"timestamp": "Timestamp", "lifetime": "Duration"}


def _protobuf_json(value: Any, key: str = "") -> Any:
    """ppacap's JSON of a Foxglove message in the form protobuf's json_format reads: times and
    durations ({sec, nsec}) as google.protobuf's strings."""
    from google.protobuf.duration_pb2 import Duration
    from google.protobuf.timestamp_pb2 import Timestamp

    if isinstance(value, dict) and key in _TIME_KEYS and set(value) == {"sec", "nsec"}:
        stamp = Timestamp() if key == "timestamp" else Duration()
        stamp.FromNanoseconds(value["sec"] * 1_000_000_000 + value["nsec"])
        return stamp.ToJsonString()
    if isinstance(value, dict):
        return {k: _protobuf_json(v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_protobuf_json(v) for v in value]
    return value


def protobuf_message(message: Message) -> Any:
    """The same message as Foxglove's Protobuf type (foxglove.CompressedImage -> CompressedImage_pb2.CompressedImage)."""
    from google.protobuf import json_format

    name = message.schema_name.removeprefix("foxglove.")
    module = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
    return json_format.ParseDict(_protobuf_json(json.loads(message.to_json_bytes())), getattr(module, name)())


def _cpu_ms(work: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.process_time()
        work()
        times.append(1000 * (time.process_time() - start))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", nargs="?", type=Path, default=EXAMPLE)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    reader = ArtifactReader(args.recording)
    raws = [raw for raw in reader.messages() if raw.schema_name.startswith("foxglove.")]
    frames = sum(1 for raw in raws if raw.topic == topics.COLOR)
    messages = [MESSAGE_TYPES[raw.schema_name].from_json_bytes(raw.data) for raw in raws]
    protos = [protobuf_message(message) for message in messages]
    json_payloads = [message.to_json_bytes() for message in messages]
    proto_payloads = [proto.SerializeToString() for proto in protos]
    zstd = zstandard.ZstdCompressor(level=1)
    figures = {
        "json_bytes_per_frame": (sum(map(len, json_payloads)) / frames, "bytes"),
        "protobuf_bytes_per_frame": (sum(map(len, proto_payloads)) / frames, "bytes"),
        "json_zstd1_bytes_per_frame": (len(zstd.compress(b"".join(json_payloads))) / frames, "bytes"),
        "protobuf_zstd1_bytes_per_frame": (len(zstd.compress(b"".join(proto_payloads))) / frames, "bytes"),
        "json_encode_ms_per_frame": (_cpu_ms(lambda: [m.to_json_bytes() for m in messages], args.repeats) / frames, "ms"),
        "protobuf_encode_ms_per_frame": (_cpu_ms(lambda: [p.SerializeToString() for p in protos], args.repeats) / frames, "ms"),
        "json_decode_ms_per_frame": (
            _cpu_ms(lambda: [type(m).from_json_bytes(d) for m, d in zip(messages, json_payloads, strict=True)], args.repeats) / frames,
            "ms",
        ),
        "protobuf_decode_ms_per_frame": (
            _cpu_ms(lambda: [type(p).FromString(d) for p, d in zip(protos, proto_payloads, strict=True)], args.repeats) / frames,
            "ms",
        ),
    }
    for name, (value, unit) in figures.items():
        print(json.dumps({"bench": name, "value": round(value, 4 if unit == "ms" else 0), "unit": unit}))
    by_schema: dict[str, list[int]] = {}
    for raw, json_payload, proto_payload in zip(raws, json_payloads, proto_payloads, strict=True):
        sizes = by_schema.setdefault(raw.topic, [0, 0])
        sizes[0] += len(json_payload)
        sizes[1] += len(proto_payload)
    for topic, (json_bytes, proto_bytes) in sorted(by_schema.items()):
        print(json.dumps({"bench": f"protobuf_over_json_bytes {topic}", "value": round(proto_bytes / json_bytes, 3), "unit": "ratio"}))
    print(json.dumps({"bench": "load_average_1min", "value": os.getloadavg()[0], "unit": "processes"}))


if __name__ == "__main__":
    main()
