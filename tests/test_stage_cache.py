"""Stage framework and cache: hits do no work, changes invalidate, corruption is recomputed."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import pytest
from pydantic import Field

from conftest import EXAMPLE
from ppacap import topics
from ppacap.artifacts import ArtifactError
from ppacap.artifacts.container import ArtifactReader
from ppacap.messages.foxglove import Log
from ppacap.messages.ppacap import ActorObservation
from ppacap.pipeline.cache import CacheStore, KeyParts, canonical_json
from ppacap.pipeline.runner import CachePolicy, RunStatus, run_stage
from ppacap.pipeline.stage import Envelope, Params, Stage
from ppacap.stages import STAGES
from ppacap.stages.drone_path import DRONE_PATH, DronePathParams
from ppacap.stages.trim import TRIM, TrimParams


class ShiftParams(Params):
    dx_m: float = Field(1.0, description="Added to every observation's x")


CALLS = {"process": 0}


class ShiftProcessor:
    """Counts its calls, so a test can tell whether a run did any work."""

    def __init__(self, params: ShiftParams) -> None:
        self.params = params

    def process(self, envelope: Envelope) -> Iterable[Envelope]:
        CALLS["process"] += 1
        observation = envelope.message
        yield Envelope.of("/shifted", observation.model_copy(update={"x_m": observation.x_m + self.params.dx_m}))

    def finish(self) -> Iterable[Envelope]:
        return ()


def shift_stage(version: int = 1) -> Stage:
    return Stage(
        name="shift",
        version=version,
        summary="test stage",
        params_model=ShiftParams,
        factory=ShiftProcessor,
        input_topics=("/actor/observation",),
        required_topics=("/actor/observation",),
        output_topics={"/shifted": ActorObservation.schema_name},
    )


def run(tmp_path: Path, source: Path, *, params=None, version=1, policy=CachePolicy.USE, output="out.mcap"):
    CALLS["process"] = 0
    return run_stage(
        shift_stage(version), params or ShiftParams(), [source], tmp_path / output, cache=CacheStore(tmp_path / "cache"), policy=policy
    )


def test_first_run_computes_and_rerun_is_a_hit_that_does_no_work(tmp_path, small_recording):
    source, written = small_recording
    first = run(tmp_path, source)
    observations = sum(1 for topic, _ in written if topic == "/actor/observation")
    assert first.status is RunStatus.RAN and CALLS["process"] == observations
    assert first.reason == "no previous run for this output"
    shifted = [m.decode() for m in ArtifactReader(tmp_path / "out.mcap")]
    assert [m.x_m for m in shifted][:3] == pytest.approx([1.0, 1.05, 1.1])
    second = run(tmp_path, source)
    assert second.status is RunStatus.UP_TO_DATE and CALLS["process"] == 0
    assert "didn't change, skipping" in second.describe()


def test_missing_output_is_restored_from_cache_without_work(tmp_path, small_recording):
    source, _ = small_recording
    run(tmp_path, source)
    (tmp_path / "out.mcap").unlink()
    again = run(tmp_path, source)
    assert again.status is RunStatus.RESTORED and again.reason == "output missing" and CALLS["process"] == 0
    assert (tmp_path / "out.mcap").exists()


def test_param_change_invalidates_and_says_which(tmp_path, small_recording):
    source, _ = small_recording
    run(tmp_path, source)
    changed = run(tmp_path, source, params=ShiftParams(dx_m=2.0))
    assert changed.status is RunStatus.RAN and CALLS["process"] > 0
    assert changed.reason == "param dx_m changed (1.0 -> 2.0)"


def test_version_change_invalidates(tmp_path, small_recording):
    source, _ = small_recording
    run(tmp_path, source)
    bumped = run(tmp_path, source, version=2)
    assert bumped.status is RunStatus.RAN and bumped.reason == "stage version changed (1 -> 2)"


def test_input_change_invalidates(tmp_path, small_recording):
    source, _ = small_recording
    run(tmp_path, source)
    from conftest import write_small

    write_small(source, seconds=2.0)
    changed = run(tmp_path, source)
    assert changed.status is RunStatus.RAN and changed.reason == f"input {source} modified"


def test_force_recomputes(tmp_path, small_recording):
    source, _ = small_recording
    run(tmp_path, source)
    forced = run(tmp_path, source, policy=CachePolicy.FORCE)
    assert forced.status is RunStatus.RAN and forced.reason == "forced" and CALLS["process"] > 0


@pytest.mark.parametrize("damage", ["truncate-output", "garbage-entry", "remove-entry-json", "flip-output"])
def test_corrupt_entry_is_detected_deleted_and_recomputed(tmp_path, small_recording, damage):
    source, _ = small_recording
    first = run(tmp_path, source)
    entry = tmp_path / "cache" / "entries" / first.key[:2] / first.key
    output = entry / "output.mcap"
    if damage == "truncate-output":
        output.write_bytes(output.read_bytes()[:100])
    elif damage == "garbage-entry":
        (entry / "entry.json").write_text("{not json")
    elif damage == "remove-entry-json":
        (entry / "entry.json").unlink()
    else:
        blob = bytearray(output.read_bytes())
        blob[len(blob) // 2] ^= 0x01
        output.write_bytes(bytes(blob))
    (tmp_path / "out.mcap").unlink()
    again = run(tmp_path, source)
    assert again.status is RunStatus.RAN and CALLS["process"] > 0
    assert again.reason.startswith("corrupt cache entry removed")
    assert run(tmp_path, source).status is RunStatus.UP_TO_DATE
    assert json.loads((entry / "entry.json").read_text())["key"] == first.key


def test_cache_keys_are_pinned():
    """An accidental change of the key recipe (fields, order, encoding) fails here."""
    parts = KeyParts(stage="shift", version=1, params={"dx_m": 1.0}, inputs=("ab" * 32,))
    assert canonical_json(parts.as_json()) == ('{"inputs":["' + "ab" * 32 + '"],"params":{"dx_m":1.0},"stage":"shift","version":1}')
    assert parts.key == "79b08cfac6d0eef7ae8221d7f87c3d8b127509ae1c9ef22b2e080a5f0c3a739b"
    trim = KeyParts.of(TRIM, TrimParams(end_s=5.0), ["00" * 32])
    assert trim.key == "9b4f1948bcc4d1be4c28edbe1d2cda7173c5a1089b179b152add755f8834c300"


STAGE_KEYS = {
    "trim": "6e03fef265f77fd197c4755263e40bfd9e4c4107335e2eb2148ab59958c4d2e4",  # version 2: copies what it does not decode (issue 19); compression, depth (issue 17)
    "drone-path": "113c3322825ab0d9f8e1e41039f033f847e0dd0d7678bd3712a3c5f24291ccc1",
    "detect": "4db6fe2b82cfe8563b426a70816fbd1c2fcb1a06944401bcbdfe1de758a40dc5",  # pose_detection_score, pose_presence (the pose backend, issue 16)
    "localize": "c8fa476d5ec3a5d9587a58ca8961a9d711b425aa5d55fc6d047e6fe8466e42e5",
    "heading": "f0077ea487d03f8ee3043f8a7fe128e28dcb27fa42088c690a28dfa4734d5267",  # version 2: flags mean "inside the image" (issue 16)
    "track": "56b3a9c6ecf3abb15eec15fe155efcd3bc9002549e0f6a00597acc7cdaa792e7",  # accel_sigma_mps2 1.5: the gate let a turning actor go (issue 20)
    "plan": "b7e2d67bd5dfa76c11bdddeefa3f341efbe4fc0360c06fe51fad443200f97062",  # version 4: ppa-complete's elevation cap (issue 20)
    "reconstruct": "17965cd10cece277ada19345fe260e813d838763093454b9f15698c44ad7e438",  # version 11: the root path smoothed by a local line or quadratic (issue 14)
}
"""Every stage's key with its default parameters: a refactoring that changes one (a renamed or
moved field, a new default) would silently invalidate every user's cached results."""


def test_every_stage_keeps_its_cache_key():
    from ppacap.stages import STAGES

    keys = {name: KeyParts.of(stage, stage.params_model(), ["00" * 32]).key for name, stage in STAGES.items()}
    assert keys == STAGE_KEYS


def test_missing_required_topic_is_a_clean_error_and_leaves_no_output(tmp_path):
    from ppacap.artifacts.container import RecordingWriter
    from ppacap.messages.foxglove import Time

    source = tmp_path / "logs.mcap"
    with RecordingWriter(source) as writer:
        writer.write("/log", Log(timestamp=Time.from_ns(1)))
    with pytest.raises(ArtifactError, match="no messages on /actor/observation"):
        run(tmp_path, source)
    assert not (tmp_path / "out.mcap").exists()
    assert not list(tmp_path.glob(".*partial"))


def test_a_failing_run_leaves_neither_output_nor_cache_entry(tmp_path, small_recording):
    source, _ = small_recording

    class Boom(ShiftProcessor):
        def process(self, envelope):
            raise RuntimeError("boom")

    stage = Stage(name="boom", version=1, summary="", params_model=ShiftParams, factory=Boom, input_topics=("/actor/observation",))
    with pytest.raises(RuntimeError):
        run_stage(stage, ShiftParams(), [source], tmp_path / "out.mcap", cache=CacheStore(tmp_path / "cache"))
    assert not (tmp_path / "out.mcap").exists() and not list(tmp_path.glob(".*partial"))
    assert not list((tmp_path / "cache").glob("entries/*/*"))


def test_undeclared_output_topic_is_refused(tmp_path, small_recording):
    source, _ = small_recording
    stage = Stage(
        name="shift", version=1, summary="", params_model=ShiftParams, factory=ShiftProcessor,
        input_topics=("/actor/observation",), output_topics={"/other": ActorObservation.schema_name},
    )  # fmt: skip
    with pytest.raises(RuntimeError, match="undeclared topic /shifted"):
        run_stage(stage, ShiftParams(), [source], tmp_path / "out.mcap", cache=CacheStore(tmp_path / "cache"))


def test_params_must_describe_every_field():
    with pytest.raises(TypeError, match="needs a description"):

        class Undescribed(Params):
            x: int = 1


@pytest.mark.parametrize("stage", list(STAGES.values()), ids=list(STAGES))
def test_registered_stages_have_described_params_and_defaults(stage):
    assert all(info.description for info in stage.params_model.model_fields.values())
    stage.processor()  # default params are valid


def test_live_feeding_matches_the_offline_run(tmp_path):
    """One implementation: the processor fed in process gives exactly the offline file's messages."""
    params = DronePathParams(rate_hz=1.0, spacing_m=0.2)
    offline = run_stage(DRONE_PATH, params, [EXAMPLE], tmp_path / "trail.mcap", cache=CacheStore(tmp_path / "c"))
    assert offline.messages_out > 0
    processor = DRONE_PATH.processor(params)
    live = []
    for message in ArtifactReader(EXAMPLE).messages([topics.DRONE_STATE]):
        live.extend(processor.process(Envelope.of(message.topic, message.decode())))
    live.extend(processor.finish())
    from_file = [(m.topic, m.log_time_ns, m.decode()) for m in ArtifactReader(tmp_path / "trail.mcap")]
    assert [(e.topic, e.stamp_ns, e.message) for e in live] == from_file


def test_trim_keeps_window_and_topics(tmp_path):
    run_stage(TRIM, TrimParams(start_s=1.0, end_s=1.5, topics=[topics.DRONE_STATE]), [EXAMPLE], tmp_path / "t.mcap")
    messages = list(ArtifactReader(tmp_path / "t.mcap"))
    assert {m.topic for m in messages} == {topics.DRONE_STATE}
    assert [m.log_time_ns for m in messages] == [round(i * 1e9 / 15) for i in range(15, 23)]
    with pytest.raises(ValueError, match="before start_s"):
        TrimParams(start_s=2.0, end_s=1.0)
