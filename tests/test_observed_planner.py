"""ppa-observed in the live loop: it plans on the depth view inside the detector's box and keeps R_safe."""

from __future__ import annotations

import numpy as np
import pytest

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import transform_from_pose
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.live.safety import SafetyParams
from ppacap.messages.ppacap import PlanStatus
from ppacap.pipeline.stage import Envelope
from ppacap.stages.plan import PLAN


@pytest.fixture(scope="module")
def observed_flight(tmp_path_factory, body):
    """A 3 s walk flown by ppa-observed at 424x240."""
    params = FlightParams(
        camera=SimCameraConfig(duration_s=3.0, mesh_rate_hz=0.0), camera_preset=CameraPreset.D435_424,
        plan=LivePlanParams(planner=FlyPlanner.PPA_OBSERVED), safety=SafetyParams(safe_radius_m=3.5), seed=2,
    )  # fmt: skip
    path = tmp_path_factory.mktemp("observed") / "flight.mcap"
    return params, run_flight(params, path), path


def test_ppa_observed_plans_every_frame_and_keeps_the_safety_radius(observed_flight):
    params, summary, path = observed_flight
    plans = [r.decode() for r in ArtifactReader(path).messages([topics.VIEW_PLAN])]
    assert len(plans) == summary.frames > 40
    assert all(plan.planner == "ppa-observed" for plan in plans)
    assert sum(plan.status is PlanStatus.PLANNED for plan in plans) >= 0.95 * len(plans), {plan.reason for plan in plans}
    assert np.mean([plan.ppa_after - plan.ppa_before for plan in plans]) > 0
    steps = [r.decode() for r in ArtifactReader(path).messages([topics.LOOP_STEP])]
    assert sum(step.action == "fly" for step in steps) >= 0.95 * len(steps)
    truths = [r.decode() for r in ArtifactReader(path).messages([topics.ACTOR_TRUTH])]
    states = [r.decode() for r in ArtifactReader(path).messages([topics.DRONE_STATE])]
    for truth, state in zip(truths, states, strict=True):
        actor = transform_from_pose(truth.world_from_actor)[:3, 3]
        drone = transform_from_pose(state.pose)[:3, 3]
        assert np.hypot(*(drone[:2] - actor[:2])) >= params.safety.safe_radius_m


def test_the_recording_replans_to_the_flown_plans_without_the_mask(observed_flight):
    """The recorded depth is the image the loop planned on, and ppa-observed never reads the simulator's mask."""
    params, _summary, path = observed_flight
    processor = PLAN.processor(params.plan.stage_params(params.safety, camera_preset=params.camera_preset))
    replanned = []
    for raw in ArtifactReader(path).messages([topic for topic in PLAN.input_topics if topic != topics.MASK]):
        replanned += processor.process(Envelope.from_raw(raw))
    replanned += processor.finish()
    flown = [r.decode() for r in ArtifactReader(path).messages([topics.VIEW_PLAN])]
    assert [e.message for e in replanned if e.topic == topics.VIEW_PLAN] == flown
