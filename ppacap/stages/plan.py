"""``plan``: the next view for every frame, as ppacap.ViewPlan plus a foxglove.SceneUpdate.

Messages are grouped into frames by log time (everything stamped alike belongs to one frame);
a frame with a drone state gets a plan from the latest actor estimate at or before it: an
ActorTrack, or with ``--actor truth`` the simulation's ActorTruth. ppa-mesh triangulates the
frame's depth inside its mask, ppa-observed inside its detection box near the actor's depth (what a
real flight has); ppa-complete keeps a CoverageMemory from every frame's detection box and records it
on /plan/coverage; the enumeration planners regenerate the true mesh from ActorTruth.
"""

from __future__ import annotations

import math
from enum import Enum

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.errors import PpacapError
from ppacap.geometry.camera import CameraSpec, intrinsics
from ppacap.geometry.transforms import make_transform, matrix_from_quat, pose_from_transform, transform_from_pose, yaw_from_matrix
from ppacap.messages.foxglove import (
    ArrowPrimitive,
    CameraCalibration,
    Color,
    CompressedImage,
    CubePrimitive,
    LinePrimitive,
    Point3,
    SceneEntity,
    SceneUpdate,
    Time,
    TriangleListPrimitive,
    Vector3,
)
from ppacap.messages.images import decode_depth, decode_depth_and_mask
from ppacap.messages.ppacap import ActorTrack, ActorTruth, BoundingBox, CoverageState, Detection, DroneState, ViewPlan
from ppacap.pipeline.frames import Frame, FrameProcessor, Framewise, camera_position, world_from_camera
from ppacap.pipeline.stage import Envelope, Stage, StageWarning
from ppacap.planning.coverage import CoverageMemory
from ppacap.planning.models import DEPTH_PER_HEIGHT, WIDTH_PER_HEIGHT, ActorPose, Patches, observed_patches
from ppacap.planning.planners import PLANNERS, ActorModel, ActorNeed, ActorPixels, PlanParams, PlanResult, TruthMesh, plan_view
from ppacap.reconstruction.fusion import segment_box


class ActorSource(str, Enum):
    TRACK = "track"
    """The tracker's ActorTrack (x_m, y_m, yaw_rad entries)."""
    TRUTH = "truth"
    """The simulation's ActorTruth."""


class PlanStageParams(PlanParams):
    """The planners' parameters plus where the stage reads the actor from."""

    actor: ActorSource = Field(ActorSource.TRACK, description="Actor estimate to plan on: track (ActorTrack) or truth (ActorTruth)")
    every_n: int = Field(1, ge=1, description="Plan at every n-th frame with a drone state")


def _pose_from_track(track: ActorTrack, height_m: float) -> ActorPose:
    if len(track.state_names) != len(track.state):
        raise PpacapError(f"ActorTrack at {track.stamp_ns} ns names {len(track.state_names)} state entries but holds {len(track.state)}")
    values = dict(zip(track.state_names, track.state, strict=True))
    missing = [name for name in ("x_m", "y_m", "yaw_rad") if name not in values]
    if missing:
        raise PpacapError(f"ActorTrack at {track.stamp_ns} ns has no {', '.join(missing)} state entries")
    return ActorPose(values["x_m"], values["y_m"], values["yaw_rad"], height_m=height_m)


def _pose_from_truth(truth: ActorTruth, height_m: float) -> ActorPose:
    world_from_actor = transform_from_pose(truth.world_from_actor)
    x, y = world_from_actor[:2, 3]
    return ActorPose(float(x), float(y), float(yaw_from_matrix(world_from_actor[:3, :3])), height_m=height_m)


def _spec_from_calibration(calibration: CameraCalibration) -> CameraSpec:
    """The recorded camera as a CameraSpec (square pixels, centred principal point; no frame rate)."""
    focal = calibration.K[0]
    if not (focal > 0 and calibration.width > 0 and calibration.height > 0):
        raise PpacapError(f"camera calibration with focal length {focal} and size {calibration.width}x{calibration.height} is unusable")
    return CameraSpec(calibration.width, calibration.height, 2 * math.atan(calibration.width / 2 / focal), 0.0)


def _box_px(box: BoundingBox) -> tuple[int, int, int, int]:
    """A detection box as whole pixels (col_min, row_min, col_max, row_max), end-exclusive, covering it."""
    return max(math.floor(box.x_min_px), 0), max(math.floor(box.y_min_px), 0), math.ceil(box.x_max_px), math.ceil(box.y_max_px)


def _coverage_entity(memory: CoverageMemory, pose: ActorPose, time: Time) -> SceneEntity:
    """The memory's side patches as quads around the actor, red where the capture still lacks them, green where it has them."""
    layout, lack = memory.layout, memory.lack
    patches = layout.in_world(pose)
    tangent = np.cross([0.0, 0.0, 1.0], patches.normals[:-1])  # along the rim, counter-clockwise
    half_width = 0.5 * patches.areas_m2[:-1] * layout.bands / pose.height_m  # half each patch's arc length
    half_height = 0.5 * pose.height_m / layout.bands
    corners = []
    for centre, along, half in zip(patches.centres_m[:-1], tangent, half_width, strict=True):
        up = np.array([0.0, 0.0, half_height])
        corners += [centre - half * along - up, centre + half * along - up, centre + half * along + up, centre - half * along + up]
    quads = np.arange(len(corners)).reshape(-1, 4)
    indices = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=1).ravel()
    colors = [Color(r=float(v), g=float(1 - v), b=0.2, a=0.6) for v in np.repeat(lack[:-1], 4)]
    triangles = TriangleListPrimitive(
        points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in corners], colors=colors, indices=indices.tolist()
    )
    return SceneEntity(timestamp=time, frame_id="world", id="actor-coverage", triangles=[triangles])


def _scene(result: PlanResult, pose: ActorPose, camera_m: np.ndarray, stamp_ns: int, memory: CoverageMemory | None) -> SceneUpdate:
    """The cuboid (or the coverage memory's patches), the planned view (an arrow along the optical axis) and the move to it."""
    time = Time.from_ns(stamp_ns)
    h = pose.height_m
    cuboid_pose = pose_from_transform(
        make_transform(matrix_from_quat([0.0, 0.0, math.sin(pose.yaw_rad / 2), math.cos(pose.yaw_rad / 2)]), pose.look_at_m)
    )
    cube = CubePrimitive(
        pose=cuboid_pose,
        size=Vector3(x=DEPTH_PER_HEIGHT * h, y=WIDTH_PER_HEIGHT * h, z=h),
        color=Color(r=0.2, g=0.6, b=1.0, a=0.35),
    )
    rotation = result.world_from_camera[:3, :3]
    arrow_frame = np.stack([rotation[:, 2], -rotation[:, 0], -rotation[:, 1]], axis=1)  # x along the optical axis
    arrow = ArrowPrimitive(
        pose=pose_from_transform(make_transform(arrow_frame, result.position_m)),
        shaft_length=0.5,
        shaft_diameter=0.04,
        head_length=0.15,
        head_diameter=0.1,
        color=Color(r=1.0, g=0.5, b=0.0, a=1.0),
    )
    move = LinePrimitive(
        points=[Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in (camera_m, result.position_m)],
        thickness=0.03,
        color=Color(r=1.0, g=0.5, b=0.0, a=1.0),
    )
    actor = (
        SceneEntity(timestamp=time, frame_id="world", id="actor-cuboid", cubes=[cube])
        if memory is None
        else _coverage_entity(memory, pose, time)
    )
    return SceneUpdate(entities=[actor, SceneEntity(timestamp=time, frame_id="world", id="planned-view", arrows=[arrow], lines=[move])])


class PlanProcessor(FrameProcessor):
    def __init__(self, params: PlanStageParams) -> None:
        self.params = params
        self._actor_pose: ActorPose | None = None
        self._truth: ActorTruth | None = None
        self._truth_mesh: tuple[int, TruthMesh] | None = None
        self._frames_with_state = 0
        self._actor_messages = 0
        self.warnings: list[StageWarning] = []
        self._coverage = (
            CoverageMemory(params.coverage, height_m=params.actor_height_m, reference_m=params.safe_radius_m)
            if ActorNeed.COVERAGE in PLANNERS[params.planner].needs
            else None
        )

    def finish_frames(self) -> list[Envelope]:
        """Refuse an input without one actor message: there was nothing to plan on."""
        if self._actor_messages == 0:
            if self.params.actor is ActorSource.TRACK:
                raise PpacapError(
                    f"no messages on {topics.ACTOR_TRACK}: nothing to plan on "
                    "(run `ppacap track` first, or plan on the simulation's truth with --actor truth)"
                )
            raise PpacapError(f"no messages on {topics.ACTOR_TRUTH}: nothing to plan on")
        return []

    def _update_actor(self, frame: Frame) -> None:
        height = self.params.actor_height_m
        truth = frame.get(topics.ACTOR_TRUTH, ActorTruth)
        if truth is not None:
            self._truth = truth
        track = frame.get(topics.ACTOR_TRACK, ActorTrack)
        if self.params.actor is ActorSource.TRUTH and truth is not None:
            self._actor_pose = _pose_from_truth(truth, height)
            self._actor_messages += 1
        elif self.params.actor is ActorSource.TRACK and track is not None:
            self._actor_pose = _pose_from_track(track, height)
            self._actor_messages += 1

    def _actor_model(self, pose: ActorPose, camera_pose: np.ndarray | None, frame: Frame) -> ActorModel:
        spec = PLANNERS[self.params.planner]
        observed = truth = None
        if ActorNeed.OBSERVED in spec.needs and camera_pose is not None:
            try:
                observed = self._observed(frame, camera_pose, spec.pixels)
            except PpacapError as exc:  # a damaged image costs its frame's observation, not the run
                self.warnings.append(
                    StageWarning(
                        f"frame at {frame.stamp_ns / 1e9:.3f} s: images not used: {exc}",
                        "frames",
                        "planned without images",
                        "unreadable image",
                    )
                )
        if ActorNeed.TRUTH in spec.needs and self._truth is not None:
            if self._truth_mesh is None or self._truth_mesh[0] != self._truth.stamp_ns:
                from ppacap.sim.actor import regenerate

                vertices, triangles = regenerate(self._truth)
                self._truth_mesh = (self._truth.stamp_ns, TruthMesh(vertices, triangles))
            truth = self._truth_mesh[1]
        lacking = self._coverage.weighted_patches(pose) if self._coverage is not None else None
        return ActorModel(pose, observed=observed, truth=truth, lacking=lacking)

    def _observed(self, frame: Frame, camera_pose: np.ndarray, pixels: ActorPixels) -> Patches | None:
        """The patches of the frame's depth view of the actor; None when the frame lacks an image they take."""
        depth = frame.depth()
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        if depth is None or calibration is None:
            return None
        if pixels is ActorPixels.MASK:
            mask = frame.get(topics.MASK, CompressedImage)
            if mask is None:
                return None
            depth_m, mask_px = decode_depth_and_mask(depth, mask)
            depth_m = np.nan_to_num(depth_m)
        else:
            detection = frame.get(topics.DETECTION, Detection)
            if detection is None:
                return None
            depth_m = np.nan_to_num(decode_depth(depth))
            mask_px = segment_box(depth_m, _box_px(detection.bbox), tolerance_m=self.params.box_depth_tolerance_m)
        return observed_patches(depth_m, mask_px, intrinsics(calibration), camera_pose, stride=self.params.mesh_stride)

    def on_frame(self, frame: Frame) -> list[Envelope]:
        """Plan on one complete frame now (also the live loop's entry)."""
        self._update_actor(frame)
        camera_m = camera_position(frame)
        if frame.get(topics.DRONE_STATE, DroneState) is None or camera_m is None or self._actor_pose is None:
            return []
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        if self._coverage is not None:
            self._observe(self._coverage, frame, calibration)
        self._frames_with_state += 1
        if (self._frames_with_state - 1) % self.params.every_n:
            return []
        camera = _spec_from_calibration(calibration) if calibration is not None else None
        pose, stamp = self._actor_pose, frame.stamp_ns
        result = plan_view(camera_m, self._actor_model(pose, world_from_camera(frame), frame), self.params, camera=camera)
        plan = ViewPlan(
            stamp_ns=stamp,
            planner=result.planner.value,
            target_pose=pose_from_transform(result.world_from_camera),
            look_at=Vector3(x=float(result.look_at_m[0]), y=float(result.look_at_m[1]), z=float(result.look_at_m[2])),
            ppa_before=result.value_before,
            ppa_after=result.value_after,
            active_constraints=list(result.active),
            iterations=result.iterations,
            status=result.status,
            reason=result.reason,
            objective=result.objective,
        )
        scene = _scene(result, pose, camera_m, stamp, self._coverage)
        out = [Envelope.of(topics.VIEW_PLAN, plan), Envelope.of(topics.PLAN_SCENE, scene, stamp_ns=stamp)]
        if self._coverage is not None:
            out.append(Envelope.of(topics.PLAN_COVERAGE, self._coverage.message(stamp)))
        return out

    def _observe(self, memory: CoverageMemory, frame: Frame, calibration: CameraCalibration | None) -> None:
        """Add the frame's view of the actor to the coverage memory: the detection's box, seen from the frame's camera."""
        pose, camera_pose = self._actor_pose, world_from_camera(frame)
        if pose is None or camera_pose is None or calibration is None:
            return
        detection = frame.get(topics.DETECTION, Detection)
        box = (
            None
            if detection is None
            else (detection.bbox.x_min_px, detection.bbox.y_min_px, detection.bbox.x_max_px, detection.bbox.y_max_px)
        )
        memory.observe(frame.stamp_ns, pose, camera_pose, intrinsics(calibration), box)


def _plan_needs(params: PlanStageParams) -> tuple[str, ...]:
    """The actor estimate planned on, and what the planner needs of the actor besides (PlannerSpec.needs)."""
    spec = PLANNERS[params.planner]
    needed = [topics.ACTOR_TRACK if params.actor is ActorSource.TRACK else topics.ACTOR_TRUTH]
    if ActorNeed.TRUTH in spec.needs:
        needed.append(topics.ACTOR_TRUTH)
    if ActorNeed.OBSERVED in spec.needs:
        needed += [topics.DEPTH, topics.CALIBRATION, topics.MASK if spec.pixels is ActorPixels.MASK else topics.DETECTION]
    if ActorNeed.COVERAGE in spec.needs:
        needed += [topics.CALIBRATION, topics.DETECTION]
    return tuple(needed)


PLAN = Stage(
    name="plan",
    version=4,
    summary="Plan the next camera view of every frame by maximizing PPA (or with a baseline planner).",
    params_model=PlanStageParams,
    factory=Framewise(PlanProcessor),
    input_topics=(
        topics.DRONE_STATE,
        topics.TF,
        topics.ACTOR_TRACK,
        topics.ACTOR_TRUTH,
        topics.DEPTH,
        topics.MASK,
        topics.DETECTION,
        topics.CALIBRATION,
    ),
    required_topics=(topics.DRONE_STATE,),
    output_topics={
        topics.VIEW_PLAN: ViewPlan.schema_name,
        topics.PLAN_SCENE: SceneUpdate.schema_name,
        topics.PLAN_COVERAGE: CoverageState.schema_name,
    },
    needs=_plan_needs,
)
