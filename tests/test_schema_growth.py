"""Schemas only grow: every field ever released keeps its path and JSON type.

tests/golden/schema_fields.json lists the released fields. Appending a field passes (add it to
the golden file with `python tests/test_schema_growth.py`); removing, renaming or retyping one
fails: that is a breaking change and needs a new schema name.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ppacap.messages import MESSAGE_TYPES, flat_json_schema

GOLDEN = Path(__file__).parent / "golden" / "schema_fields.json"


def field_types(schema: dict, prefix: str = "") -> dict[str, str]:
    """Every property path of a flat schema with its JSON type; arrays are marked with []."""
    out = {}
    for name, node in schema.get("properties", {}).items():
        path = f"{prefix}{name}"
        kind = node.get("type", "any")
        out[path] = kind
        if kind == "object":
            out.update(field_types(node, path + "."))
        elif kind == "array" and node.get("items", {}).get("type") == "object":
            out.update(field_types(node["items"], path + "[]."))
    return out


def current() -> dict[str, dict[str, str]]:
    return {name: field_types(flat_json_schema(model)) for name, model in sorted(MESSAGE_TYPES.items())}


def test_released_fields_keep_their_paths_and_types():
    released = json.loads(GOLDEN.read_text())
    now = current()
    broken = []
    for schema, fields in released.items():
        if schema not in now:
            broken.append(f"{schema}: schema removed")
            continue
        for path, kind in fields.items():
            if now[schema].get(path) != kind:
                broken.append(f"{schema}.{path}: was {kind}, now {now[schema].get(path, 'missing')}")
    assert not broken, "breaking schema change (use a new schema name): " + "; ".join(broken)


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps(current(), indent=1, sort_keys=True) + "\n")
    print(GOLDEN, file=sys.stderr)
