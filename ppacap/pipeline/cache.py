"""Stage cache: keys from an explicit allowlist, verified entries, and reasons for every run.

Key = sha256 of the canonical JSON of exactly {stage, version, params, inputs}, where inputs
are the sha256 digests of the input files' contents, in the order given. Nothing else (paths,
times, the machine) enters the key. An entry holds the output file and ``entry.json`` with the
output's digest; a lookup that finds a missing, partial or altered entry deletes it and reports
a miss, so a corrupt entry is never returned.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import platformdirs

from ppacap.pipeline.stage import Params, Stage

OUTPUT_NAME = "output.mcap"
ENTRY_NAME = "entry.json"
CACHE_ENV = "PPACAP_CACHE_DIR"


def canonical_json(value: Any) -> str:
    """Deterministic JSON: sorted keys, no whitespace, ASCII, NaN refused."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def file_digest(path: str | os.PathLike[str]) -> str:
    """sha256 of a file's content, hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class KeyParts:
    """The allowlist that makes up a cache key."""

    stage: str
    version: int
    params: dict[str, Any]
    inputs: tuple[str, ...]

    @classmethod
    def of(cls, stage: Stage, params: Params, input_digests: list[str]) -> KeyParts:
        return cls(stage.name, stage.version, params.model_dump(mode="json"), tuple(input_digests))

    def as_json(self) -> dict[str, Any]:
        return {"stage": self.stage, "version": self.version, "params": self.params, "inputs": list(self.inputs)}

    @property
    def key(self) -> str:
        return hashlib.sha256(canonical_json(self.as_json()).encode()).hexdigest()


def default_cache_dir() -> Path:
    """$PPACAP_CACHE_DIR, else the user's cache directory (e.g. ~/.cache/ppacap)."""
    override = os.environ.get(CACHE_ENV)
    return Path(override) if override else Path(platformdirs.user_cache_dir("ppacap"))


@dataclass(frozen=True)
class CachedOutput:
    """A verified cache entry's output file and its sha256."""

    path: Path
    sha256: str


class CacheStore:
    """Content-verified stage outputs under ``root/entries/<key[:2]>/<key>/``."""

    def __init__(self, root: str | os.PathLike[str] | None = None) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()

    def _entry_dir(self, key: str) -> Path:
        return self.root / "entries" / key[:2] / key

    def lookup(self, key: str) -> tuple[CachedOutput | None, str | None]:
        """(output, None) on a verified hit; (None, why) when a damaged entry was removed."""
        entry = self._entry_dir(key)
        if not entry.exists():
            return None, None
        problem = None
        try:
            meta = json.loads((entry / ENTRY_NAME).read_text())
            output = entry / OUTPUT_NAME
            if meta.get("key") != key:
                problem = "entry belongs to another key"
            elif output.stat().st_size != meta["output_size"]:
                problem = "output size differs from the entry"
            elif file_digest(output) != meta["output_sha256"]:
                problem = "output digest differs from the entry"
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problem = f"unreadable entry ({type(exc).__name__})"
        if problem is None:
            return CachedOutput(entry / OUTPUT_NAME, meta["output_sha256"]), None
        shutil.rmtree(entry, ignore_errors=True)
        return None, f"corrupt cache entry removed: {problem}"

    def store(self, parts: KeyParts, produced: Path) -> Path:
        """Move a produced output into the cache atomically; return its cached path."""
        key = parts.key
        final = self._entry_dir(key)
        staging = self.root / "tmp" / uuid.uuid4().hex
        staging.mkdir(parents=True)
        output = staging / OUTPUT_NAME
        shutil.move(produced, output)
        meta = {**parts.as_json(), "key": key, "output_sha256": file_digest(output), "output_size": output.stat().st_size}
        (staging / ENTRY_NAME).write_text(json.dumps(meta, indent=2, sort_keys=True))
        final.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(staging, final)
        return final / OUTPUT_NAME

    def _run_record_path(self, output: Path) -> Path:
        name = hashlib.sha256(str(output.resolve()).encode()).hexdigest()
        return self.root / "runs" / f"{name}.json"

    def last_run(self, output: Path) -> dict[str, Any] | None:
        """What produced ``output`` last time (key parts and input paths), if recorded."""
        try:
            return json.loads(self._run_record_path(output).read_text())
        except (OSError, ValueError):
            return None

    def record_run(self, output: Path, parts: KeyParts, input_paths: list[str]) -> None:
        path = self._run_record_path(output)
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {**parts.as_json(), "key": parts.key, "input_paths": input_paths, "output": str(output)}
        tmp = path.with_suffix(f".{uuid.uuid4().hex}.tmp")
        tmp.write_text(json.dumps(record, indent=2, sort_keys=True))
        os.replace(tmp, path)


def explain_change(previous: dict[str, Any] | None, parts: KeyParts, input_paths: list[str]) -> str:
    """Why the key differs from the last run for the same output, in the words of ``dvc repro``."""
    if previous is None:
        return "no previous run for this output"
    reasons = []
    if previous.get("stage") != parts.stage:
        reasons.append(f"stage changed ({previous.get('stage')} -> {parts.stage})")
    if previous.get("version") != parts.version:
        reasons.append(f"stage version changed ({previous.get('version')} -> {parts.version})")
    old_params = previous.get("params") or {}
    for name in sorted(set(old_params) | set(parts.params)):
        if old_params.get(name) != parts.params.get(name):
            reasons.append(f"param {name} changed ({old_params.get(name)!r} -> {parts.params.get(name)!r})")
    old_inputs = previous.get("inputs") or []
    old_paths = previous.get("input_paths") or []
    if old_paths != input_paths:
        reasons.append(f"inputs changed ({', '.join(old_paths)} -> {', '.join(input_paths)})")
    else:
        for path, old, new in zip(input_paths, old_inputs, parts.inputs):
            if old != new:
                reasons.append(f"input {path} modified")
    return "; ".join(reasons) if reasons else "nothing changed since the last run"
