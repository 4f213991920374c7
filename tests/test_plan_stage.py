"""The ``plan`` stage: ViewPlans for a recorded flight, a golden file, the live-loop reuse, errors."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from test_cli import assert_clean_error, invoke, run

from conftest import EXAMPLE, REPO
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.geometry.transforms import transform_from_pose
from ppacap.messages.foxglove import SceneUpdate
from ppacap.messages.ppacap import PlanStatus, ViewPlan
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.runner import run_stage
from ppacap.pipeline.stage import Envelope
from ppacap.planning.planners import Planner
from ppacap.stages.plan import PLAN, ActorSource, PlanStageParams

GOLDEN = REPO / "tests" / "golden" / "plan_example.json"


def _plans(path) -> list[ViewPlan]:
    return [m.decode() for m in ArtifactReader(path).messages([topics.VIEW_PLAN])]


def _summary(plans: list[ViewPlan]) -> list[dict]:
    return [
        {
            "stamp_ns": plan.stamp_ns,
            "status": plan.status.name,
            "position_m": [round(v, 6) for v in (plan.target_pose.position.x, plan.target_pose.position.y, plan.target_pose.position.z)],
            "ppa_after": round(plan.ppa_after, 9),
        }
        for plan in plans
    ]


def test_plan_on_the_example_flight_matches_the_golden_file(tmp_path):
    out = tmp_path / "plan.mcap"
    result = invoke("plan", str(EXAMPLE), "-o", str(out), "--actor", "truth", "--safe-radius-m", "4", "--cache-dir", str(tmp_path / "c"))
    assert result.exit_code == 0, result.output
    plans = _plans(out)
    states = list(ArtifactReader(EXAMPLE).messages([topics.DRONE_STATE]))
    assert len(plans) == len(states) > 10
    assert all(plan.status is PlanStatus.PLANNED and plan.planner == "ppa-cuboid" for plan in plans)
    assert all(plan.ppa_after >= plan.ppa_before for plan in plans)
    scenes = [m.decode() for m in ArtifactReader(out).messages([topics.PLAN_SCENE])]
    assert len(scenes) == len(plans) and all(isinstance(s, SceneUpdate) for s in scenes)
    expected = json.loads(GOLDEN.read_text())
    actual = _summary(plans)
    assert [a["stamp_ns"] for a in actual] == [e["stamp_ns"] for e in expected]
    for a, e in zip(actual, expected):
        assert a["status"] == e["status"]
        np.testing.assert_allclose(a["position_m"], e["position_m"], atol=1e-5)
        assert a["ppa_after"] == pytest.approx(e["ppa_after"], rel=1e-6)


def test_every_plan_keeps_the_constraints_from_the_recorded_camera(tmp_path):
    params = PlanStageParams(actor=ActorSource.TRUTH, planner=Planner.GREEDY, safe_radius_m=4.2, max_step_m=0.5)
    run_stage(PLAN, params, [EXAMPLE], tmp_path / "plan.mcap", cache=CacheStore(tmp_path / "c"))
    truths = {m.log_time_ns: m.decode() for m in ArtifactReader(EXAMPLE).messages([topics.ACTOR_TRUTH])}
    for plan in _plans(tmp_path / "plan.mcap"):
        target = transform_from_pose(plan.target_pose)[:3, 3]
        actor = transform_from_pose(truths[plan.stamp_ns].world_from_actor)[:3, 3]
        assert np.linalg.norm(target - [actor[0], actor[1], 0.0]) >= 4.2 * (1 - 1e-9)
        camera_forward = transform_from_pose(plan.target_pose)[:3, 2]
        to_look_at = np.array([plan.look_at.x, plan.look_at.y, plan.look_at.z]) - target
        np.testing.assert_allclose(camera_forward, to_look_at / np.linalg.norm(to_look_at), atol=1e-9)


def test_ppa_mesh_plans_from_the_recorded_depth(tmp_path):
    params = PlanStageParams(actor=ActorSource.TRUTH, planner=Planner.PPA_MESH, every_n=5)
    outcome = run_stage(PLAN, params, [EXAMPLE], tmp_path / "plan.mcap", cache=CacheStore(tmp_path / "c"))
    plans = _plans(tmp_path / "plan.mcap")
    assert outcome.messages_out == 2 * len(plans) and len(plans) >= 6
    assert all(plan.status is PlanStatus.PLANNED and plan.iterations >= 1 for plan in plans), [p.reason for p in plans]


def test_the_live_processor_gives_the_offline_plans(tmp_path):
    params = PlanStageParams(actor=ActorSource.TRUTH)
    run_stage(PLAN, params, [EXAMPLE], tmp_path / "plan.mcap", cache=CacheStore(tmp_path / "c"))
    processor = PLAN.processor(params)
    live = []
    for raw in ArtifactReader(EXAMPLE).messages(list(PLAN.input_topics)):
        live += processor.process(Envelope.from_raw(raw))
    live += processor.finish()
    assert [e.message for e in live if e.topic == topics.VIEW_PLAN] == _plans(tmp_path / "plan.mcap")


def test_no_track_is_one_clear_error(tmp_path):
    assert_clean_error(run("plan", str(EXAMPLE), "-o", str(tmp_path / "p.mcap"), "--cache-dir", str(tmp_path)), "ppacap track")
    assert not (tmp_path / "p.mcap").exists()


if __name__ == "__main__":
    """Regenerate the golden file: python tests/test_plan_stage.py"""
    import tempfile
    from pathlib import Path

    sys.path.insert(0, str(REPO / "tests"))
    with tempfile.TemporaryDirectory() as directory:
        out = Path(directory) / "plan.mcap"
        params = PlanStageParams(actor=ActorSource.TRUTH, safe_radius_m=4.0)
        run_stage(PLAN, params, [EXAMPLE], out, cache=CacheStore(Path(directory) / "c"))
        GOLDEN.write_text(json.dumps(_summary(_plans(out)), indent=1) + "\n")
        print(GOLDEN)
