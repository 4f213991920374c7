"""``ppacap fly``'s composed configuration: nested options, the old flat ones, one default per setting."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ppacap.cli import app
from ppacap.errors import PpacapError
from ppacap.live import flight
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, MavlinkConfig, RealSenseConfig, SimCameraConfig
from ppacap.live.safety import SafetyParams
from ppacap.planning.planners import PlanParams
from ppacap.stages.perception import DetectBackend, DetectParams

FLAT_OPTIONS = [
    "--duration", "--scenario", "--seed", "--camera-preset", "--speed-mps", "--follow-distance-m", "--follow-height-m",
    "--orbit-rate-radps", "--localization-noise-m", "--mesh-rate-hz", "--body-gender", "--body-age", "--body-muscle",
    "--body-weight", "--body-height", "--body-proportions", "--compression", "--planner", "--safe-radius-m", "--objective",
    "--max-step-m", "--actor-height-m", "--drone", "--connect", "--signing-key", "--engage", "--link-timeout-s",
    "--heartbeat-timeout-s", "--camera", "--realsense-bag", "--realsense-serial", "--detector", "--detector-model",
    "--frame-timeout-s", "--geofence-m", "--min-altitude-m", "--max-altitude-m", "--max-speed-mps",
]  # fmt: skip
"""Every option ``ppacap fly`` had while its config was one flat model (38 fields)."""


def parse(monkeypatch, *args: str) -> tuple[int, str, FlightParams | None]:
    """``ppacap fly ARGS`` up to the flight: the parameters it would fly with, or its error."""
    seen: list[FlightParams] = []

    def fake_run_flight(params: FlightParams, out: Path, **_: object) -> flight.FlightSummary:
        seen.append(params)
        return flight.FlightSummary(path=Path(out), frames=0, flight_s=0.0, wall_s=1.0, actor_in_view=math.nan, min_distance_m=math.nan)

    monkeypatch.setattr(flight, "run_flight", fake_run_flight)
    result = CliRunner().invoke(app, ["fly", *args])
    return result.exit_code, result.stderr, seen[0] if seen else None


def test_every_flat_option_of_before_still_works(monkeypatch):
    help_text = CliRunner().invoke(app, ["fly", "--help"], terminal_width=200).stdout
    missing = [option for option in FLAT_OPTIONS if option not in help_text]
    assert not missing
    code, _, params = parse(
        monkeypatch, "--duration", "3", "--scenario", "circle", "--body-height", "0.8", "--safe-radius-m", "5",
        "--max-step-m", "0.5", "--geofence-m", "40", "--planner", "greedy", "--follow-distance-m", "6", "--seed", "7",
    )  # fmt: skip
    assert code == 0 and params is not None
    assert params.camera == SimCameraConfig(duration_s=3.0, scenario="circle", body={"height": 0.8})
    assert params.safety == SafetyParams(safe_radius_m=5.0, max_step_m=0.5, geofence_m=40.0)
    assert params.plan.planner is FlyPlanner.GREEDY and params.follow.distance_m == 6.0
    assert params.detector.seed == 7, "the detector's noise follows --seed"


def test_nested_names_set_the_same_settings(monkeypatch):
    flat = parse(monkeypatch, "--drone", "mavlink", "--connect", "tcp:127.0.0.1:5760", "--link-timeout-s", "3")[2]
    nested = parse(monkeypatch, "--drone", "mavlink", "--drone.connect", "tcp:127.0.0.1:5760", "--drone.link-timeout-s", "3")[2]
    assert flat == nested == FlightParams(drone=MavlinkConfig(connect="tcp:127.0.0.1:5760", link_timeout_s=3.0))


def test_a_setting_of_a_backend_not_chosen_is_refused(monkeypatch):
    code, stderr, params = parse(monkeypatch, "--connect", "tcp:127.0.0.1:5760")
    assert code == 2 and params is None
    assert stderr.strip() == "error: --connect is a setting of --drone mavlink, not of --drone sim"
    code, stderr, _ = parse(monkeypatch, "--drone", "mavlink", "--duration", "5", "--camera", "realsense")
    assert code == 2 and "--duration is a setting of --camera sim, not of --camera realsense" in stderr


def test_a_bad_value_names_the_option_the_user_knows(monkeypatch):
    code, stderr, _ = parse(monkeypatch, "--drone", "mavlink", "--link-timeout-s", "0.5")
    assert code == 2 and stderr.startswith("error: --link-timeout-s: Input should be greater than 1")
    code, stderr, _ = parse(monkeypatch, "--min-altitude-m", "30")
    assert code == 2 and "min_altitude_m 30.0 is not below max_altitude_m 20.0" in stderr


def test_one_default_per_setting():
    """The planner keeps its margin beyond the safety radius: the offline plan stage's R_safe is the flight's."""
    flight_params = FlightParams()
    live = flight_params.plan.stage_params(flight_params.safety, camera_preset=flight_params.camera_preset)
    offline = PlanParams()
    assert offline.safe_radius_m == SafetyParams().safe_radius_m + LivePlanParams().margin_m == live.safe_radius_m
    for name in ("max_step_m", "min_altitude_m", "actor_height_m", "objective", "camera_preset"):
        assert getattr(live, name) == getattr(offline, name), name
    assert flight_params.detector == DetectParams(), "the flight's detector is the detect stage's, unchanged"


def test_a_real_camera_detects_with_pose_by_default_and_the_simulator_with_truth():
    assert FlightParams().detector.backend is DetectBackend.TRUTH
    real = FlightParams(camera=RealSenseConfig(), drone=MavlinkConfig())
    assert real.detector.backend is DetectBackend.POSE
    real.check()
    given = FlightParams(camera=RealSenseConfig(), drone=MavlinkConfig(), detector=DetectParams(keypoint_threshold=0.7))
    assert given.detector.backend is DetectBackend.POSE and given.detector.keypoint_threshold == 0.7
    as_dict = FlightParams.model_validate({"camera": {"kind": "realsense"}, "detector": {"backend": "truth"}})
    assert as_dict.detector.backend is DetectBackend.POSE
    onnx = DetectParams(backend=DetectBackend.ONNX, model=Path("m.onnx"))
    assert FlightParams(camera=RealSenseConfig(), detector=onnx).detector == onnx, "a chosen model detector is kept"


def test_an_explicit_sub_model_seed_is_kept():
    assert FlightParams(seed=3).detector.seed == 3
    assert FlightParams(seed=3, detector=DetectParams(seed=5)).detector.seed == 5


@pytest.mark.parametrize(
    ("params", "fragment"),
    [
        (FlightParams(camera=RealSenseConfig()), "films a real scene: it needs --drone mavlink"),
        (
            FlightParams(
                camera=RealSenseConfig(),
                drone=MavlinkConfig(),
                detector=DetectParams(backend=DetectBackend.ONNX, model=Path("m.onnx")),
                plan=LivePlanParams(planner=FlyPlanner.FOLLOW),
            ),
            "--planner follow reads the simulated actor",
        ),
        (FlightParams(detector=DetectParams(backend=DetectBackend.ONNX)), "--detector onnx needs --detector-model FILE"),
    ],
)
def test_combinations_no_backend_can_fly_are_refused(params, fragment):
    with pytest.raises(PpacapError, match=fragment):
        params.check()


def test_the_actor_wears_clothing_and_hair_unless_switched_off(monkeypatch):
    from ppacap.sim.body import BodyShape, SurfaceDetail

    _, _, dressed = parse(monkeypatch, "--seed", "5", "--body-height", "0.8")
    assert dressed is not None and dressed.camera.body.detail(seed=dressed.seed) == SurfaceDetail(0.03, seed=5)
    assert dressed.camera.body.shape() == BodyShape(height=0.8)
    _, _, bare = parse(monkeypatch, "--surface-detail-m", "0")
    assert bare is not None and bare.camera.body.detail(seed=bare.seed) is None
    code, error, _ = parse(monkeypatch, "--surface-detail-m", "-0.01")
    assert code == 2 and "surface-detail-m" in error
