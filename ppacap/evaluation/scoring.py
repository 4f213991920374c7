"""Scoring recorded simulated flights and their reconstructions against the ground truth.

Every score comes from ``ppacap.geometry.metrics`` (the same code the planners' upper bounds use): the
coverage of the true mesh's triangles by the points (prism test) and the Chamfer distance to
points sampled on the true surface, at the instant the points show the actor.
"""

from __future__ import annotations

import bisect
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.errors import PpacapError
from ppacap.geometry.camera import intrinsics
from ppacap.geometry.metrics import PrismIndex, chamfer_parts_mm, mesh_chamfer_parts_mm, mesh_samples, surface_distances_m, surface_samples
from ppacap.geometry.pointcloud import backproject
from ppacap.messages import Message
from ppacap.messages.foxglove import CameraCalibration, CompressedImage, PointCloud
from ppacap.messages.images import decode_depth_and_mask
from ppacap.messages.pointcloud import decode_cloud
from ppacap.messages.ppacap import ActorObservation, ActorTrack, ActorTruth, CoverageState, Detection, DroneState
from ppacap.pipeline.checks import InputSpec
from ppacap.pipeline.frames import FrameGrouper, world_from_camera
from ppacap.pipeline.stage import Envelope, Params
from ppacap.progress import ProgressCallback, report_progress
from ppacap.sim.body import NAMED_SHAPES
from ppacap.sim.path import Scenario
from ppacap.stages.perception import DetectBackend

if TYPE_CHECKING:
    from ppacap.bodyfit.wholebody import WholeBody

FLIGHT_INPUT = InputSpec(
    "flight", required=(topics.ACTOR_TRUTH, topics.DEPTH, topics.MASK, topics.CALIBRATION, topics.TF), read=(topics.DRONE_STATE,)
)
"""What ``eval flight`` scores the views of: a simulated flight (its truth, depth, mask and camera poses)."""
RECON_INPUT = InputSpec("reconstruction", required=(topics.RECON_CLOUD,))
"""What ``eval flight`` scores the windows of: the flight's reconstruction."""


def write_csv(path: Path, rows: list[dict]) -> Path:
    """Rows (dicts with the same keys) as a CSV file with a header; creates the directory."""
    import csv

    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


@dataclass(frozen=True)
class ViewScore:
    """How well one set of points (a frame's view or a fused window) captures the true actor."""

    source: str
    """``frame`` (one recorded view) or ``window`` (a reconstruction window)."""
    stamp_ns: int
    points: int
    coverage: float
    chamfer_mm: float
    chamfer_forward_mm: float
    chamfer_backward_mm: float

    def as_row(self) -> dict:
        return asdict(self)


class TruthScorer:
    """Regenerates the true mesh at a recorded instant and scores points against it."""

    def __init__(self, truths: dict[int, ActorTruth], *, samples: int = 20000, seed: int = 0) -> None:
        self._truths = truths
        self._stamps = sorted(truths)
        self._samples = samples
        self._seed = seed
        self._posed: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.seen: np.ndarray | None = None
        """(F,) bool: the true triangles that any scored frame covered (cumulative coverage; windows not counted)."""

    def true_mesh(self, stamp_ns: int, what: str) -> tuple[np.ndarray, np.ndarray]:
        """World-frame vertices (V, 3) and triangles (F, 3) of the true actor at ``stamp_ns``.

        Scoring asks for instants in time order, and posing eight costs about as much as posing
        one (``BodyModel.pose``, with the same bits), so a miss poses this instant and the next
        recorded ones together, POSE_BATCH in all, and keeps them until the next miss."""
        from ppacap.sim.body import POSE_BATCH

        if stamp_ns not in self._truths:
            raise PpacapError(f"no {topics.ACTOR_TRUTH} at {stamp_ns} ns to score the {what} against")
        if stamp_ns not in self._posed:
            start = bisect.bisect_left(self._stamps, stamp_ns)
            self.pose_together(self._stamps[start : start + POSE_BATCH])
        return self._posed[stamp_ns]

    def pose_together(self, stamps: Sequence[int]) -> None:
        """Pose the true actor at these recorded instants in one go, for the ``true_mesh`` calls that follow."""
        from ppacap.sim.actor import regenerate_many

        frames = regenerate_many([self._truths[s] for s in stamps])
        self._posed = {s: (frame.vertices_m, frame.triangles) for s, frame in zip(stamps, frames, strict=True)}

    @classmethod
    def from_flight(cls, flight: str | os.PathLike[str], **kwargs) -> TruthScorer:
        truths = {raw.log_time_ns: raw.decode_as(ActorTruth) for raw in ArtifactReader(flight).messages([topics.ACTOR_TRUTH])}
        if not truths:
            raise PpacapError(f"{flight}: no {topics.ACTOR_TRUTH} messages: only simulated flights can be scored")
        return cls(truths, **kwargs)

    def score(self, source: str, stamp_ns: int, points_m: np.ndarray) -> ViewScore:
        vertices, triangles = self.true_mesh(stamp_ns, source)
        covered = PrismIndex(vertices, triangles).counts(points_m) > 0
        if source == "frame":
            self.seen = covered if self.seen is None else self.seen | covered
        forward, backward = chamfer_parts_mm(points_m, surface_samples(vertices, triangles, self._samples, seed=self._seed))
        return ViewScore(source, stamp_ns, len(points_m), float(covered.mean()), 0.5 * (forward + backward), forward, backward)

    def score_meshes(
        self, stamp_ns: int, models: dict[str, tuple[np.ndarray, np.ndarray | None]], triangles: np.ndarray
    ) -> list[ViewScore]:
        """Scores of meshes sharing the true mesh's triangles (``source: (vertices, region)``): the
        coverage of the true triangles by dense samples of the model (``mesh_samples``), and the
        Chamfer distance between the two surfaces (``mesh_chamfer_parts_mm``); a region (triangle
        mask) scores only those triangles of both the model and the truth."""
        true_vertices, true_triangles = self.true_mesh(stamp_ns, "whole-body model")
        if true_triangles.shape != triangles.shape:
            raise PpacapError(
                f"the whole-body model has {len(triangles)} triangles, the true mesh {len(true_triangles)}: not the same body model"
            )
        scores = []
        for source, (vertices, region) in models.items():
            chosen = slice(None) if region is None else region
            points = mesh_samples(vertices, triangles[chosen], seed=self._seed)
            covered = PrismIndex(true_vertices, true_triangles[chosen]).counts(points) > 0
            forward, backward = mesh_chamfer_parts_mm(vertices, triangles[chosen], true_vertices, true_triangles[chosen], seed=self._seed)
            scores.append(ViewScore(source, stamp_ns, len(points), float(covered.mean()), 0.5 * (forward + backward), forward, backward))
        return scores

    @property
    def cumulative_coverage(self) -> float:
        """Fraction of the true triangles that at least one scored frame covered (0 before any)."""
        return 0.0 if self.seen is None else float(self.seen.mean())


@dataclass(frozen=True)
class FlightPaths:
    """Where a flight went, seen from above: the drone's and the actor's ground positions with their times,
    and where the camera looked (for the trajectory figure)."""

    drone_stamp_ns: np.ndarray
    """(N,) times of /drone/state."""
    drone_xy_m: np.ndarray
    """(N, 2) the drone's ground position."""
    camera_heading_xy: np.ndarray
    """(N, 2) the camera's optical axis projected on the ground, unit length (zero when it looks straight down)."""
    actor_stamp_ns: np.ndarray
    """(M,) times of /actor/truth."""
    actor_xy_m: np.ndarray
    """(M, 2) the actor's ground position."""


@dataclass(frozen=True)
class CoverageHistory:
    """ppa-complete's recorded memory over a flight (/plan/coverage), and where the camera was around the actor meanwhile."""

    stamp_ns: np.ndarray
    """(T,) times of the memory's states."""
    azimuth_rad: np.ndarray
    """(S,) each sector's direction from the actor's heading, counter-clockwise (sector 0 faces the heading)."""
    lack: np.ndarray
    """(T, S) each sector's lack, the mean over its bands (1: never seen)."""
    camera_azimuth_rad: np.ndarray
    """(T,) the drone's direction from the tracked actor, from its heading, in (-pi, pi]."""


def coverage_history(flight: str | os.PathLike[str]) -> CoverageHistory | None:
    """The memory of a flight ppa-complete flew (None for another planner's), with the drone's direction around the track."""
    from ppacap.geometry.transforms import transform_from_pose

    states: list[tuple[CoverageState, float]] = []
    drone_xy = track = None
    for raw in ArtifactReader(flight).messages([topics.DRONE_STATE, topics.ACTOR_TRACK, topics.PLAN_COVERAGE]):
        if raw.topic == topics.DRONE_STATE:
            drone_xy = transform_from_pose(raw.decode_as(DroneState).pose)[:2, 3]
        elif raw.topic == topics.ACTOR_TRACK:
            message = raw.decode_as(ActorTrack)
            track = dict(zip(message.state_names, message.state, strict=True))
        elif drone_xy is not None and track is not None and {"x_m", "y_m", "yaw_rad"} <= set(track):
            state = raw.decode_as(CoverageState)
            if len(state.lack) != state.sectors * state.bands + 1:
                raise PpacapError(
                    f"{flight}: {topics.PLAN_COVERAGE} at {state.stamp_ns} ns holds {len(state.lack)} lack values "
                    f"for {state.sectors} sectors x {state.bands} bands and the top"
                )
            azimuth = math.atan2(drone_xy[1] - track["y_m"], drone_xy[0] - track["x_m"]) - track["yaw_rad"]
            states.append((state, math.remainder(azimuth, 2 * math.pi)))
    if not states:
        return None
    sectors, bands = states[0][0].sectors, states[0][0].bands
    lack = np.array([np.asarray(state.lack[: sectors * bands]).reshape(sectors, bands).mean(axis=1) for state, _ in states])
    return CoverageHistory(
        stamp_ns=np.array([state.stamp_ns for state, _ in states], dtype=np.int64),
        azimuth_rad=np.arange(sectors) * (2 * math.pi / sectors),
        lack=lack,
        camera_azimuth_rad=np.array([azimuth for _, azimuth in states]),
    )


def trajectories(flight: str | os.PathLike[str]) -> FlightPaths:
    """The drone's (from /drone/state, with its camera's heading) and the actor's (from /actor/truth) ground paths."""
    from ppacap.backends.drone import drone_from_camera
    from ppacap.geometry.transforms import transform_from_pose

    drone: list[tuple[int, np.ndarray, np.ndarray]] = []
    actor: list[tuple[int, np.ndarray]] = []
    for raw in ArtifactReader(flight).messages([topics.DRONE_STATE, topics.ACTOR_TRUTH]):
        if raw.topic == topics.DRONE_STATE:
            state = raw.decode_as(DroneState)
            world_from_drone = transform_from_pose(state.pose)
            axis = (world_from_drone @ drone_from_camera(state.gimbal_pitch_rad))[:2, 2]
            norm = float(np.linalg.norm(axis))
            drone.append((state.stamp_ns, world_from_drone[:2, 3], axis / norm if norm > 1e-6 else np.zeros(2)))
        else:
            truth = raw.decode_as(ActorTruth)
            actor.append((truth.stamp_ns, transform_from_pose(truth.world_from_actor)[:2, 3]))
    return FlightPaths(
        drone_stamp_ns=np.array([d[0] for d in drone], dtype=np.int64),
        drone_xy_m=np.array([d[1] for d in drone]).reshape(-1, 2),
        camera_heading_xy=np.array([d[2] for d in drone]).reshape(-1, 2),
        actor_stamp_ns=np.array([a[0] for a in actor], dtype=np.int64),
        actor_xy_m=np.array([a[1] for a in actor]).reshape(-1, 2),
    )


def score_frames(
    flight: str | os.PathLike[str], scorer: TruthScorer, *, every_n: int = 1, on_progress: ProgressCallback | None = None
) -> list[ViewScore]:
    """Scores of the actor points of every ``every_n``-th recorded frame (depth + mask + pose);
    progress counts the views scored."""
    reader = ArtifactReader(flight)
    declared = reader.declared_counts()
    frames = None if declared is None else declared.get(topics.DEPTH, 0)
    views = None if frames is None else -(-frames // every_n)
    wanted = [topics.DEPTH, topics.MASK, topics.CALIBRATION, topics.TF, topics.DRONE_STATE]
    grouper = FrameGrouper()
    scores: list[ViewScore] = []
    index = 0

    def score(frame) -> None:
        nonlocal index
        depth = frame.depth()
        mask = frame.get(topics.MASK, CompressedImage)
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        pose = world_from_camera(frame)
        if depth is None or mask is None or calibration is None or pose is None:
            return
        index += 1
        if (index - 1) % every_n:
            return
        try:
            depth_m, mask_px = decode_depth_and_mask(depth, mask)
        except PpacapError as exc:
            raise PpacapError(f"{flight}: frame at {frame.stamp_ns} ns: {exc}") from None
        points = backproject(np.nan_to_num(depth_m), intrinsics(calibration), pose, mask=mask_px)
        scores.append(scorer.score("frame", frame.stamp_ns, points))

    for raw in reader.messages(wanted):
        envelope = Envelope.from_raw(raw)
        message = envelope.message  # a malformed message is refused here (ArtifactError names topic and time), not left out
        if not isinstance(message, Message):
            raise PpacapError(f"{flight}: topic {raw.topic} carries {raw.schema_name!r}, a schema ppacap does not know")
        done = grouper.add(envelope)
        if done is not None:
            score(done)
            report_progress(on_progress, len(scores), None if views is None else max(views, len(scores)), "views")
    last = grouper.flush()
    if last is not None:
        score(last)
    return scores


def score_windows(
    recon: str | os.PathLike[str], scorer: TruthScorer, *, every_n: int = 1, on_progress: ProgressCallback | None = None
) -> list[ViewScore]:
    """Scores of every ``every_n``-th fused window cloud of a reconstruction; progress counts the windows scored."""
    reader = ArtifactReader(recon)
    declared = reader.declared_counts()
    windows = None if declared is None else -(-declared.get(topics.RECON_CLOUD, 0) // every_n)
    scores = []
    for index, raw in enumerate(reader.messages([topics.RECON_CLOUD])):
        if index % every_n:
            continue
        points, _ = decode_cloud(raw.decode_as(PointCloud))
        scores.append(scorer.score("window", raw.log_time_ns, points))
        report_progress(on_progress, len(scores), None if windows is None else max(windows, len(scores)), "windows")
    if not scores:
        raise PpacapError(f"{recon}: no {topics.RECON_CLOUD} messages (is it the output of `ppacap reconstruct`?)")
    return scores


@dataclass
class BodyScores:
    """How well a reconstruction's whole-body model matches the true actor over the flight."""

    scores: list[ViewScore]
    """Per scored instant: ``body-fit`` (the plain anny fit), ``body`` (the fused model) and ``body-seen`` (its parts ever seen)."""
    distance_mm: np.ndarray
    """(V,) each model vertex's mean distance to the true surface over the scored instants."""
    rest_vertices_m: np.ndarray
    """(V, 3) the model standing, actor frame (where the picture draws ``distance_mm``)."""
    triangles: np.ndarray


def score_whole_body(whole: WholeBody, scorer: TruthScorer, *, instants: int, on_progress: ProgressCallback | None = None) -> BodyScores:
    """Scores of a whole-body model (``read_whole_body``) posed at ``instants`` of its frames spread
    over the flight; progress counts the instants."""
    poses = [p for p in whole.fit.poses if p.stamp_ns in scorer._truths]
    if not poses:
        raise PpacapError(f"no pose of the whole-body model is at a time of the flight's {topics.ACTOR_TRUTH}")
    poses = [poses[i] for i in np.unique(np.linspace(0, len(poses) - 1, min(instants, len(poses))).round().astype(int))]
    model, plain = whole.model, whole.plain().model
    triangles = model.triangles
    seen = (model.weights[triangles] > 0).all(axis=1)
    scores: list[ViewScore] = []
    distance = np.zeros(len(model.offsets_m))
    scorer.pose_together([pose.stamp_ns for pose in poses])
    for done, (pose, fused, bare) in enumerate(zip(poses, model.posed_vertices(poses), plain.posed_vertices(poses), strict=True), start=1):
        models = {"body-fit": (bare, None), "body": (fused, None)} | ({"body-seen": (fused, seen)} if seen.any() else {})
        scores += scorer.score_meshes(pose.stamp_ns, models, triangles)
        distance += surface_distances_m(fused, *scorer.true_mesh(pose.stamp_ns, "whole-body model"))
        report_progress(on_progress, done, len(poses), "instants")
    return BodyScores(scores, 1000.0 * distance / len(poses), model.rest_vertices(), triangles)


class FlightEvalParams(Params):
    """What ``ppacap eval flight`` scores: which recorded frames, and the samples of the true surface."""

    every_n: int = Field(1, ge=1, description="Score every n-th recorded frame.")
    samples: int = Field(20000, ge=100, description="Points sampled on the true surface for the Chamfer distance.")
    seed: int = Field(0, ge=0, description="Seed of the surface samples.")
    body_instants: int = Field(10, ge=1, le=1000, description="Score the whole-body model at this many frames spread over the flight.")


SOURCE_LABELS = {
    "frame": "recorded views",
    "window": "reconstruction windows",
    "body-fit": "whole-body model: plain anny fit",
    "body": "whole-body model: fused",
    "body-seen": "whole-body model: fused, parts ever seen",
}


@dataclass(frozen=True)
class SourceSummary:
    """Means over the scores of one source: what ``ppacap eval flight`` prints per source."""

    source: str
    label: str
    count: int
    points: float
    coverage: float
    chamfer_mm: float
    chamfer_forward_mm: float
    chamfer_backward_mm: float


def summarize_scores(scores: Sequence[ViewScore]) -> list[SourceSummary]:
    """Mean points, coverage and Chamfer distances per source: recorded views, then windows (a source without scores is left out)."""
    summaries = []
    for source, label in SOURCE_LABELS.items():
        chosen = [s for s in scores if s.source == source]
        if chosen:
            summaries.append(
                SourceSummary(
                    source,
                    label,
                    len(chosen),
                    points=_mean([s.points for s in chosen]),
                    coverage=_mean([s.coverage for s in chosen]),
                    chamfer_mm=_mean([s.chamfer_mm for s in chosen]),
                    chamfer_forward_mm=_mean([s.chamfer_forward_mm for s in chosen]),
                    chamfer_backward_mm=_mean([s.chamfer_backward_mm for s in chosen]),
                )
            )
    return summaries


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values)


def check_body_names(names: Sequence[str]) -> list[str]:
    """The names as a list when each is one of ``NAMED_SHAPES``; a user error naming the unknown ones otherwise."""
    unknown = [name for name in names if name not in NAMED_SHAPES]
    if unknown:
        raise PpacapError(f"unknown body shape {', '.join(unknown)}: choose from {', '.join(NAMED_SHAPES)}")
    return list(names)


@dataclass(frozen=True)
class TrackingScore:
    """Position and heading error of one estimate stream of one simulated walk."""

    scenario: str
    body: str
    source: str
    """``observation`` (per frame, from localize + heading) or ``track`` (the Kalman filter)."""
    frames: int
    position_rmse_m: float
    yaw_mae_deg: float
    yaw_frames: int
    detector: str = DetectBackend.TRUTH.value
    in_view_frames: int = 0
    """Frames whose image shows some of the actor (the simulation's mask)."""
    detected_frames: int = 0
    """Of those, the frames with a detection."""
    keypoint_error_px: float = math.nan
    """Median distance of the detected keypoints it calls visible from the true joints that can be
    seen (projected inside the image, not hidden by the body), over all frames."""

    @property
    def detection_rate(self) -> float:
        return self.detected_frames / self.in_view_frames if self.in_view_frames else math.nan

    def as_row(self) -> dict:
        return {**asdict(self), "detection_rate": self.detection_rate}


def _errors(
    truth: dict[int, tuple[float, float, float]], estimates: Sequence[tuple[int, float, float, float | None]]
) -> tuple[float, float, int]:
    position = [math.hypot(x - truth[t][0], y - truth[t][1]) for t, x, y, _ in estimates if t in truth]
    yaw = [abs(math.degrees(math.remainder(v - truth[t][2], 2 * math.pi))) for t, _, _, v in estimates if t in truth and v is not None]
    rmse = math.sqrt(sum(p * p for p in position) / len(position)) if position else math.nan
    return rmse, (sum(yaw) / len(yaw) if yaw else math.nan), len(yaw)


def tracking_totals(scores: Sequence[TrackingScore]) -> list[TrackingScore]:
    """All walks together, per detector and source (scenario and body ``all``): the position RMSE
    over every frame, the yaw MAE over every frame with a yaw, the detections over all frames in
    view and the walks' keypoint errors weighted by their detections; nan where no frame counts."""
    totals = []
    for detector in dict.fromkeys(s.detector for s in scores):
        for source in ("observation", "track"):
            chosen = [s for s in scores if s.source == source and s.detector == detector]
            frames = sum(s.frames for s in chosen)
            yaw_frames = sum(s.yaw_frames for s in chosen)
            detected = sum(s.detected_frames for s in chosen)
            rmse = (sum(s.position_rmse_m**2 * s.frames for s in chosen if s.frames) / frames) ** 0.5 if frames else math.nan
            mae = sum(s.yaw_mae_deg * s.yaw_frames for s in chosen if s.yaw_frames) / yaw_frames if yaw_frames else math.nan
            keypoints = [
                (s.keypoint_error_px, s.detected_frames) for s in chosen if s.detected_frames and math.isfinite(s.keypoint_error_px)
            ]
            error = sum(e * n for e, n in keypoints) / sum(n for _, n in keypoints) if keypoints else math.nan
            in_view = sum(s.in_view_frames for s in chosen)
            totals.append(TrackingScore("all", "all", source, frames, rmse, mae, yaw_frames, detector, in_view, detected, error))
    return totals


def _detections(path: Path) -> list[Detection]:
    return [raw.decode_as(Detection) for raw in ArtifactReader(path).messages([topics.DETECTION])]


def keypoint_errors_px(truth: list[Detection], found: list[Detection]) -> list[float]:
    """Pixel distances of ``found``'s visible keypoints from the joints a noise-free truth detector
    sees (projected, inside the image, not hidden by the body), matched by stamp."""
    exact = {d.stamp_ns: d for d in truth}
    errors = []
    for detection in found:
        reference = exact.get(detection.stamp_ns)
        if reference is None:
            continue
        for k, r in zip(detection.keypoints, reference.keypoints, strict=True):
            if k.visible and r.visible:
                errors.append(math.hypot(k.x_px - r.x_px, k.y_px - r.y_px))
    return errors


class TrackingEvalParams(Params):
    """The walks ``ppacap eval tracking`` simulates and the detectors it scores on them."""

    scenarios: list[Scenario] = Field(
        [Scenario.LINE, Scenario.CIRCLE, Scenario.WAYPOINTS], description="Walks to simulate (repeat the option)."
    )
    bodies: list[str] = Field(list(NAMED_SHAPES), description="Body shapes: average, tall-male, short-female (repeat).")
    duration_s: float = Field(20.0, ge=1.0, description="Seconds simulated per walk.")
    noise_px: float = Field(2.0, ge=0.0, description="Keypoint pixel noise of the truth detector.")
    seed: int = Field(0, ge=0, description="Seed of the walks and the detector noise.")
    detectors: list[DetectBackend] = Field(
        [DetectBackend.TRUTH], description="Detectors to score on the same walks (repeat the option): truth, pose."
    )


def evaluate_tracking(
    params: TrackingEvalParams, *, camera_preset: str = "d435", on_progress: ProgressCallback | None = None
) -> list[TrackingScore]:
    """Simulate each (scenario, body) walk, run detect -> localize -> heading -> track on it with
    each detector and score the per-frame observations and the track against the truth, and the
    detections against a noise-free truth detector's (which frames show the actor, where its
    visible joints are)."""
    import tempfile

    from ppacap.geometry.transforms import transform_from_pose, yaw_from_matrix
    from ppacap.live.config import BodyParams, FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
    from ppacap.live.flight import run_flight
    from ppacap.messages.ppacap import YawSource
    from ppacap.perception.track import TrackParams
    from ppacap.pipeline.cache import CacheStore
    from ppacap.pipeline.runner import run_stage
    from ppacap.stages.perception import DETECT, HEADING, LOCALIZE, TRACK, DetectParams, HeadingParams, LocalizeParams

    scores: list[TrackingScore] = []
    bodies = check_body_names(params.bodies)
    runs = [(s.value, b) for s in params.scenarios for b in bodies]
    with tempfile.TemporaryDirectory() as directory:
        work = Path(directory)
        cache = CacheStore(work / "cache")
        for index, (scenario, body) in enumerate(runs):
            flight = work / f"{scenario}-{body}.mcap"
            camera = SimCameraConfig(
                duration_s=params.duration_s, scenario=scenario, mesh_rate_hz=0.0, body=BodyParams.of(NAMED_SHAPES[body])
            )
            flight_params = FlightParams(
                camera=camera, seed=params.seed + index, camera_preset=camera_preset, plan=LivePlanParams(planner=FlyPlanner.FOLLOW)
            )
            run_flight(flight_params, flight)
            truth = {}
            for raw in ArtifactReader(flight).messages([topics.ACTOR_TRUTH]):
                m = transform_from_pose(raw.decode_as(ActorTruth).world_from_actor)
                truth[raw.log_time_ns] = (float(m[0, 3]), float(m[1, 3]), float(yaw_from_matrix(m[:3, :3])))
            exact = work / f"{index}-exact.mcap"
            run_stage(DETECT, DetectParams(noise_px=0.0, dropout=0.0), [flight], exact, cache=cache)
            exact_detections = _detections(exact)
            for detector in params.detectors:
                det, loc, head, track = (work / f"{index}-{detector.value}-{name}.mcap" for name in ("det", "loc", "head", "track"))
                detect = DetectParams(backend=detector, noise_px=params.noise_px, seed=params.seed + index)
                run_stage(DETECT, detect, [flight], det, cache=cache)
                run_stage(LOCALIZE, LocalizeParams(), [flight, det], loc, cache=cache)
                run_stage(HEADING, HeadingParams(), [flight, det, loc], head, cache=cache)
                run_stage(TRACK, TrackParams(), [flight, head], track, cache=cache)
                detections = _detections(det)
                errors = keypoint_errors_px(exact_detections, detections)
                observations = [
                    (o.stamp_ns, o.x_m, o.y_m, o.yaw_rad if o.yaw_source is not YawSource.NONE else None)
                    for o in (raw.decode_as(ActorObservation) for raw in ArtifactReader(head).messages([topics.ACTOR_OBSERVATION]))
                ]
                tracks = [
                    (t.stamp_ns, t.state[0], t.state[1], t.state[2])
                    for t in (raw.decode_as(ActorTrack) for raw in ArtifactReader(track).messages([topics.ACTOR_TRACK]))
                ]
                in_view = {d.stamp_ns for d in exact_detections}
                detected = len(in_view & {d.stamp_ns for d in detections})
                error = float(np.median(errors)) if errors else math.nan
                for source, estimates in (("observation", observations), ("track", tracks)):
                    rmse, mae, yaw_frames = _errors(truth, estimates)
                    scores.append(
                        TrackingScore(
                            scenario, body, source, len(estimates), rmse, mae, yaw_frames, detector.value, len(in_view), detected, error
                        )
                    )
            report_progress(on_progress, index + 1, len(runs), "walks")
    return scores
