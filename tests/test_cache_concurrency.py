"""The stage cache shared by concurrent processes, and runs killed mid-write: every run succeeds,
every entry stays valid, and nothing temporary outlives its writer's next run."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
from collections.abc import Iterable
from pathlib import Path

import pytest
from test_stage_cache import ShiftParams, shift_stage

from conftest import write_small
from ppacap.artifacts.container import ArtifactReader
from ppacap.pipeline import cache as cache_module
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.runner import CachePolicy, RunStatus, run_stage
from ppacap.pipeline.stage import Envelope
from ppacap.stages.trim import TRIM, TrimParams

FORK = multiprocessing.get_context("fork")
RACES = 30
RACERS = 4


def _race(barrier, index: int, root: Path, source: Path, results) -> None:
    """One racer: half reuse the cache, half force a recompute that replaces the shared entry."""
    barrier.wait()
    try:
        policy = CachePolicy.FORCE if index % 2 else CachePolicy.USE
        outcome = run_stage(
            TRIM, TrimParams(end_s=1.0), [source], root / f"out{index}.mcap", cache=CacheStore(root / "cache"), policy=policy
        )
        results.put((index, outcome.status.value, outcome.reason))
    except Exception as exc:  # noqa: BLE001 (reported to the parent, which fails the test)
        results.put((index, "failed", f"{type(exc).__name__}: {exc}"))


def test_processes_racing_on_one_cache_all_succeed_and_leave_valid_entries(tmp_path):
    source = tmp_path / "small.mcap"
    write_small(source, seconds=2.0)
    for race in range(RACES):
        root = tmp_path / f"race{race}"
        barrier, results = FORK.Barrier(RACERS), FORK.Queue()
        racers = [FORK.Process(target=_race, args=(barrier, i, root, source, results), daemon=True) for i in range(RACERS)]
        for racer in racers:
            racer.start()
        outcomes = [results.get(timeout=30) for _ in racers]
        for racer in racers:
            racer.join()
        assert all(status != "failed" for _, status, _ in outcomes), outcomes
        assert not any("corrupt" in reason for _, _, reason in outcomes), outcomes
        assert not list((root / "cache" / "tmp").iterdir()), "staging left behind"
        expected = (root / "out0.mcap").read_bytes()
        assert all((root / f"out{i}.mcap").read_bytes() == expected for i in range(RACERS))
        store = CacheStore(root / "cache")
        keys = [p.name for p in (root / "cache" / "entries").glob("*/*")]
        assert len(keys) == 1
        with store.lookup(keys[0]) as (cached, note):
            assert cached is not None and note is None
        assert not list(root.glob(".*partial"))


class StallingProcessor:
    """Writes one message, tells the parent, then waits to be killed."""

    def __init__(self, params: ShiftParams, started) -> None:
        self.params = params
        self.started = started

    def process(self, envelope: Envelope) -> Iterable[Envelope]:
        yield Envelope.of("/shifted", envelope.message)
        self.started.set()
        signal.pause()

    def finish(self) -> Iterable[Envelope]:
        return ()


def _killed_writer(source: Path, output: Path, cache_root: Path, started) -> None:
    stalling = dataclasses.replace(shift_stage(), factory=lambda params: StallingProcessor(params, started))
    run_stage(stalling, ShiftParams(), [source], output, cache=CacheStore(cache_root))


def test_a_killed_writers_partial_file_is_removed_by_the_next_run(tmp_path, small_recording):
    source, _ = small_recording
    output = tmp_path / "out.mcap"
    started = FORK.Event()
    writer = FORK.Process(target=_killed_writer, args=(source, output, tmp_path / "cache", started), daemon=True)
    writer.start()
    assert started.wait(timeout=30)
    (partial,) = tmp_path.glob(".out.mcap.*.partial")
    assert str(writer.pid) in partial.name
    os.kill(writer.pid, signal.SIGKILL)
    writer.join()
    assert partial.exists() and not output.exists()  # killed: no output at all rather than a corrupt one

    outcome = run_stage(shift_stage(), ShiftParams(), [source], output, cache=CacheStore(tmp_path / "cache"))
    assert outcome.status is RunStatus.RAN
    assert not list(tmp_path.glob(".out.mcap.*.partial"))
    assert ArtifactReader(output).report.truncated_at is None


def test_a_running_writers_partial_file_is_left_alone(tmp_path, small_recording):
    source, _ = small_recording
    output = tmp_path / "out.mcap"
    started = FORK.Event()
    writer = FORK.Process(target=_killed_writer, args=(source, output, tmp_path / "cache", started), daemon=True)
    writer.start()
    try:
        assert started.wait(timeout=30)
        run_stage(shift_stage(), ShiftParams(dx_m=2.0), [source], output, cache=CacheStore(tmp_path / "cache"))
        assert len(list(tmp_path.glob(".out.mcap.*.partial"))) == 1  # the live writer's, still in use
    finally:
        os.kill(writer.pid, signal.SIGKILL)
        writer.join()


def _killed_in_store(source: Path, output: Path, cache_root: Path, started) -> None:
    copy = cache_module.shutil.copyfile

    def stalling_copy(src, dst):
        copy(src, dst)
        started.set()
        signal.pause()

    cache_module.shutil.copyfile = stalling_copy
    run_stage(TRIM, TrimParams(), [source], output, cache=CacheStore(cache_root))


def test_a_killed_writers_cache_staging_is_removed_by_the_next_store(tmp_path, small_recording):
    source, _ = small_recording
    started = FORK.Event()
    writer = FORK.Process(target=_killed_in_store, args=(source, tmp_path / "a.mcap", tmp_path / "cache", started), daemon=True)
    writer.start()
    assert started.wait(timeout=30)
    os.kill(writer.pid, signal.SIGKILL)
    writer.join()
    (staging,) = (tmp_path / "cache" / "tmp").iterdir()
    assert staging.name.startswith(f"{writer.pid}-")
    assert not list((tmp_path / "cache").glob("entries/*/*"))  # killed before publishing: no entry at all

    outcome = run_stage(TRIM, TrimParams(), [source], tmp_path / "b.mcap", cache=CacheStore(tmp_path / "cache"))
    assert outcome.status is RunStatus.RAN
    assert not list((tmp_path / "cache" / "tmp").iterdir())


@pytest.mark.parametrize("policy", [CachePolicy.USE, CachePolicy.FORCE])
def test_cached_reruns_repeat_the_warnings_of_the_run_they_stand_for(tmp_path, policy):
    source = tmp_path / "small.mcap"
    write_small(source)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    cache = CacheStore(tmp_path / "cache")
    first = run_stage(TRIM, TrimParams(), [truncated], tmp_path / "out.mcap", cache=cache, policy=policy)
    assert first.status is RunStatus.RAN
    assert len(first.warnings) == 1 and first.warnings[0].startswith(f"{truncated}: truncated at byte ")
    again = run_stage(TRIM, TrimParams(), [truncated], tmp_path / "out.mcap", cache=cache)
    assert again.status is RunStatus.UP_TO_DATE and again.warnings == first.warnings
    moved = tmp_path / "moved.mcap"
    truncated.rename(moved)
    restored = run_stage(TRIM, TrimParams(), [moved], tmp_path / "other.mcap", cache=cache)
    assert restored.status is RunStatus.RESTORED
    assert restored.warnings == [first.warnings[0].replace(str(truncated), str(moved))]
