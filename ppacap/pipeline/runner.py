"""Offline execution of one stage, file to file, through the stage cache."""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from ppacap.artifacts import ArtifactError
from ppacap.artifacts.container import ArtifactReader, RecordingWriter, merged, open_readers
from ppacap.errors import PpacapError
from ppacap.pipeline.cache import CacheStore, KeyParts, explain_change, file_digest, partial_file, remove_stale_partials
from ppacap.pipeline.checks import MissingDirs, check_output, check_stage_inputs, open_input
from ppacap.pipeline.stage import Envelope, Params, Processor, Stage, StageWarning, warning_summary
from ppacap.progress import Progress, ProgressCallback


class CachePolicy(str, Enum):
    USE = "use"
    """Reuse a verified cached output when the key matches."""
    FORCE = "force"
    """Recompute, then replace the cache entry."""


class RunStatus(str, Enum):
    RAN = "ran"
    RESTORED = "restored"
    UP_TO_DATE = "up-to-date"


@dataclass
class RunOutcome:
    """What one stage run did and why."""

    stage: str
    output: Path
    status: RunStatus
    reason: str
    key: str
    messages_in: int = 0
    messages_out: int = 0
    warnings: list[str] = field(default_factory=list)
    """Every warning of the run (or of the run a cached result stands for), whole."""
    summary: list[str] = field(default_factory=list)
    """The same in a few lines: alike warnings counted (``ppacap.pipeline.stage.warning_summary``)."""

    def describe(self) -> str:
        """One line in the manner of ``dvc repro``."""
        if self.status is RunStatus.UP_TO_DATE:
            return f"stage '{self.stage}' didn't change, skipping ({self.output})"
        if self.status is RunStatus.RESTORED:
            return f"stage '{self.stage}' restored from cache: {self.reason} ({self.output})"
        return f"stage '{self.stage}' ran: {self.reason} ({self.messages_in} messages in, {self.messages_out} out -> {self.output})"


def _replace_from(source: Path, output: Path) -> None:
    with partial_file(output) as (tmp, stream), open(source, "rb") as handle:
        shutil.copyfileobj(handle, stream)
        stream.flush()
        os.replace(tmp, output)


def _expected_counts(readers: list[ArtifactReader], topics: Sequence[str]) -> dict[str, int] | None:
    """Messages per input topic (of ``topics``; all where empty) over every input, as the files'
    summaries declare them; None when one has no summary."""
    expected: dict[str, int] = {}
    for reader in readers:
        declared = reader.declared_counts()
        if declared is None:
            return None
        for topic, count in declared.items():
            if not topics or topic in topics:
                expected[topic] = expected.get(topic, 0) + count
    return expected


def _progress(processor: Processor, messages_in: int, expected: dict[str, int] | None) -> Progress:
    """How far a run is: in the processor's own unit where it says (``progress``), else in messages."""
    own = getattr(processor, "progress", None)
    if own is not None:
        return own(expected)
    return Progress(messages_in, None if expected is None else sum(expected.values()), "messages")


def run_stage(
    stage: Stage,
    params: Params,
    inputs: Sequence[str | os.PathLike[str]],
    output: str | os.PathLike[str],
    *,
    cache: CacheStore | None = None,
    policy: CachePolicy = CachePolicy.USE,
    dirs: MissingDirs = MissingDirs.CREATE,
    on_progress: ProgressCallback | None = None,
) -> RunOutcome:
    """Run ``stage`` over the inputs (merged by log time) into ``output``, reusing the cache.

    The inputs and the output are checked first, from the inputs' summaries (``check_stage_inputs``,
    ``check_output``; ``MissingDirs.REFUSE``, what the CLI passes without --mkdir, refuses a
    missing output directory). The output is written to a temporary file and renamed into place
    only when complete, so a failed or interrupted run never leaves a partial output behind; such
    a run's temporary file is removed by the next run of the same output. Inputs are never modified.
    """
    cache = cache if cache is not None else CacheStore()
    input_paths = [Path(p) for p in inputs]
    output = Path(output)
    check_stage_inputs(stage, params, [open_input(path) for path in input_paths])
    if any(output.resolve() == p.resolve() for p in input_paths):
        raise PpacapError(f"{output}: the output would overwrite an input")
    check_output(output, dirs=dirs)
    readers = open_readers(input_paths)
    parts = KeyParts.of(stage, params, [file_digest(p) for p in input_paths])
    key = parts.key
    path_names = [str(p) for p in input_paths]
    change = explain_change(cache.last_run(output), parts, path_names)

    output.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(output)
    if policy is CachePolicy.USE:
        with cache.lookup(key) as (cached, note):
            if cached is not None:
                cache.record_run(output, parts, path_names)
                warnings = [w.render(path_names) for w in cached.warnings]
                summary = warning_summary(cached.warnings, cached.counts, path_names)
                if output.exists() and file_digest(output) == cached.sha256:
                    return RunOutcome(stage.name, output, RunStatus.UP_TO_DATE, "up to date", key, warnings=warnings, summary=summary)
                why = "output missing" if not output.exists() else f"{change}; matching result was cached"
                _replace_from(cached.path, output)
                return RunOutcome(stage.name, output, RunStatus.RESTORED, why, key, warnings=warnings, summary=summary)
        reason = f"{note}; {change}" if note else change
    else:
        reason = "forced"

    outcome = RunOutcome(stage.name, output, RunStatus.RAN, reason, key)
    seen: Counter[str] = Counter()
    expected = _expected_counts(readers, stage.input_topics) if on_progress is not None else None
    last: Progress | None = None
    with partial_file(output) as (partial, stream):
        processor = stage.processor(params)
        with RecordingWriter(stream, compression=params.output_compression()) as writer:

            def emit(envelopes) -> None:
                for envelope in envelopes:
                    stage.check_output(envelope)
                    writer.copy(envelope.raw, log_time_ns=envelope.stamp_ns)

            for count, raw in enumerate(merged(readers, stage.input_topics or None), start=1):
                seen[raw.topic] += 1
                emit(processor.process(Envelope.from_raw(raw)))
                if on_progress is not None and (now := _progress(processor, count, expected)) != last:
                    on_progress(now)
                    last = now
            if hasattr(processor, "finish_progress"):  # work at the end of the input (a fit over every frame) reports too
                processor.finish_progress = on_progress
            emit(processor.finish())
            if stage.output_topics is None:  # a stage that passes its input through (trim) keeps the files' other records
                for reader in readers:
                    for metadata in reader.report.metadata:
                        writer.write_metadata(metadata)
                    for attachment in reader.report.attachments:
                        writer.write_attachment(attachment)
            outcome.messages_out = writer.message_count
        stream.flush()
        missing = [topic for topic in stage.required_topics if not seen[topic]]
        if missing:
            names = ", ".join(path_names)
            raise ArtifactError(f"stage {stage.name}: no messages on {', '.join(missing)} in {names}")
        outcome.messages_in = sum(seen.values())
        stored: list[StageWarning] = list(getattr(processor, "warnings", ()))
        for index, reader in enumerate(readers):
            report = reader.report
            if report.truncated:
                stored.append(
                    StageWarning(f"truncated at byte {report.truncated_at}; used the {report.messages} messages before it", input=index)
                )
            stored.extend(StageWarning(f"skipped {chunk}", input=index) for chunk in report.skipped_chunks)
            stored.extend(StageWarning(problem, input=index) for problem in report.problems)
        counts = {"messages": outcome.messages_in, **getattr(processor, "counts", {})}
        outcome.warnings = [w.render(path_names) for w in stored]
        outcome.summary = warning_summary(stored, counts, path_names)
        cache.store(parts, partial, warnings=stored, counts=counts)
        os.replace(partial, output)
        cache.record_run(output, parts, path_names)
    if on_progress is not None:
        final = _progress(processor, outcome.messages_in, expected)
        on_progress(Progress(final.done, final.done, final.unit))
    return outcome
