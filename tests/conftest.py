"""Shared fixtures; hypothesis runs derandomized (seeded) with no deadline on shared machines."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

from ppacap.artifacts.container import RecordingWriter
from ppacap.messages.foxglove import Log, Time
from ppacap.messages.ppacap import ActorObservation

settings.register_profile("ppacap", deadline=None, derandomize=True, max_examples=60)
settings.load_profile("ppacap")

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "data" / "flight.mcap"


def observation(stamp_ns: int, x_m: float = 0.0) -> ActorObservation:
    return ActorObservation(stamp_ns=stamp_ns, x_m=x_m, y_m=-x_m, covariance_xy_m2=[0.01, 0.0, 0.0, 0.01])


def write_small(path: Path, *, seconds: float = 3.0, rate_hz: float = 15.0, **writer_args) -> list[tuple[str, int]]:
    """A small recording of observations and logs; returns (topic, stamp_ns) of every message."""
    written = []
    with RecordingWriter(path, **writer_args) as writer:
        for i in range(int(seconds * rate_hz)):
            stamp_ns = int(i * 1e9 / rate_hz)
            writer.write("/actor/observation", observation(stamp_ns, x_m=i * 0.05))
            written.append(("/actor/observation", stamp_ns))
            if i % 5 == 0:
                writer.write("/log", Log(timestamp=Time.from_ns(stamp_ns), message=f"step {i}"))
                written.append(("/log", stamp_ns))
    return written


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own stage cache, never the user's."""
    monkeypatch.setenv("PPACAP_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))


@pytest.fixture
def small_recording(tmp_path) -> tuple[Path, list[tuple[str, int]]]:
    path = tmp_path / "small.mcap"
    return path, write_small(path)


@pytest.fixture(scope="session")
def body():
    """The default anny body, loaded once: its first use on a machine builds anny's cache."""
    from ppacap.sim.body import body_model

    return body_model()


@pytest.fixture(scope="session")
def short_flight(tmp_path_factory, body):
    """A 1.5 s simulated flight at 424x240 (the fastest preset) and its parameters."""
    from ppacap.geometry.camera import CameraPreset
    from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
    from ppacap.live.flight import run_flight

    params = FlightParams(
        camera=SimCameraConfig(duration_s=1.5, scenario="circle"),
        camera_preset=CameraPreset.D435_424,
        seed=4,
        plan=LivePlanParams(planner=FlyPlanner.FOLLOW),
    )
    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    summary = run_flight(params, path)
    return path, params, summary


def windows_only(**params):
    """The reconstruct stage's parameters without the whole-body model: for tests of the windows alone."""
    from ppacap.stages.reconstruct import ReconstructStageParams

    return ReconstructStageParams(**params, body={"model": "none"})
