"""Message types: Foxglove's well-known schemas and ppacap's own, one registry by schema name."""

from ppacap.messages import foxglove, ppacap
from ppacap.messages.base import MESSAGE_TYPES, Base64Bytes, Message, Struct, flat_json_schema, schema_bytes
from ppacap.messages.ppacap import COCO_KEYPOINTS

__all__ = [
    "COCO_KEYPOINTS",
    "MESSAGE_TYPES",
    "Base64Bytes",
    "Message",
    "Struct",
    "flat_json_schema",
    "foxglove",
    "ppacap",
    "schema_bytes",
    "write_schema_files",
]


def write_schema_files(directory) -> list:
    """Write one ``<schema name>.json`` per message type into ``directory``; return the paths."""
    import json
    from pathlib import Path

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, model in sorted(MESSAGE_TYPES.items()):
        path = directory / f"{name}.json"
        path.write_text(json.dumps(flat_json_schema(model), indent=2, sort_keys=True) + "\n")
        paths.append(path)
    return paths
