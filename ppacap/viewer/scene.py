"""ppacap's messages as Rerun entities on one timeline: what each topic becomes in the viewer.

Frames become entity paths (``/tf`` parent -> child: ``world/drone/camera``) so Rerun composes
the transforms itself; images, the calibration's frustum and the detection overlay live under
the camera's entity, scenes (``foxglove.SceneUpdate``: the actor mesh preview, the planner's
cuboid and view, any later body model) under their frame, and the numbers (track, latency,
objective, window diagnostics, evaluation scores) under ``plots/``. A new topic is one more
entry in ``SceneLogger``'s handlers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ppacap import topics
from ppacap.artifacts.messages import RawMessage
from ppacap.errors import PpacapError
from ppacap.geometry.transforms import matrix_from_quat
from ppacap.messages.foxglove import (
    CameraCalibration,
    Color,
    CompressedImage,
    FrameTransforms,
    ImageAnnotations,
    LineType,
    Log,
    LogLevel,
    PointCloud,
    PointsAnnotationType,
    Pose,
    PosesInFrame,
    RawImage,
    SceneEntity,
    SceneEntityDeletionType,
    SceneUpdate,
)
from ppacap.messages.images import MILLIMETRE_ENCODINGS
from ppacap.messages.pointcloud import decode_cloud
from ppacap.messages.ppacap import ActorObservation, ActorTrack, ActorTruth, DroneState, LoopStep, ReconWindow, ViewPlan

if TYPE_CHECKING:
    import rerun as rr

WORLD = "world"
"""The root entity: the ``world`` frame, z up."""
TIMELINE = "time"
"""The one timeline every file is logged on: the messages' log time."""
EPOCH_AFTER_NS = 946_684_800 * 10**9
"""Log times from 2000-01-01 on are wall-clock instants (a real flight); earlier ones count from the start (a simulation)."""
IMAGE_PLANE_M = 0.6
"""How far in front of the camera the 3D view draws the image and the frustum's far end."""

COLOR_ENTITY = "color"
DEPTH_ENTITY = "depth"
OVERLAY_ENTITY = "overlay"
DRONE_TRAIL = f"{WORLD}/drone_trail"
RECON_CLOUD_ENTITY = f"{WORLD}/recon/cloud"
TRACK_ENTITY = f"{WORLD}/actor_track"
PLOTS = "plots"
POSITION_PLOTS = f"{PLOTS}/actor_x_y"
LATENCY_PLOT = f"{PLOTS}/loop_latency_ms"
OBJECTIVE_PLOTS = f"{PLOTS}/plan_objective"
RECON_PLOTS = f"{PLOTS}/recon_fitness"
EVAL_PLOTS = f"{PLOTS}/eval"
LOG_ENTITY = "log"

_LEVELS = {
    LogLevel.DEBUG: "DEBUG", LogLevel.INFO: "INFO", LogLevel.WARNING: "WARN", LogLevel.ERROR: "ERROR", LogLevel.FATAL: "CRITICAL",
}  # fmt: skip


def rgba8(color: Color) -> list[int]:
    """A Foxglove colour (floats in [0, 1]) as 8-bit RGBA."""
    return [round(255 * min(max(channel, 0.0), 1.0)) for channel in (color.r, color.g, color.b, color.a)]


def _rotation(pose: Pose) -> np.ndarray:
    q = pose.orientation
    return matrix_from_quat([q.x, q.y, q.z, q.w])


def _posed(pose: Pose, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) given in ``pose``'s frame, in its parent's."""
    p = pose.position
    return points @ _rotation(pose).T + np.array([p.x, p.y, p.z])


def _xyz(points: Iterable[Any]) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in points], dtype=np.float64).reshape(-1, 3)


def _slug(topic: str) -> str:
    """``/plan/scene`` -> ``plan_scene``: one entity path part per topic."""
    return topic.strip("/").replace("/", "_") or "root"


@dataclass
class EvalScore:
    """One row of ``ppacap eval flight``'s flight_scores.csv: a view's or a window's scores at its time."""

    source: str
    stamp_ns: int
    coverage: float
    chamfer_mm: float


@dataclass
class SceneLogger:
    """Logs ppacap messages into a Rerun recording stream, each at its log time.

    ``frames`` maps a frame id to its entity path; give it the tree from ``frame_tree`` before
    the first message, as a frame's data may come before the transform that places it.
    """

    stream: rr.RecordingStream
    frames: dict[str, str] = field(default_factory=lambda: {WORLD: WORLD})
    wall_clock: bool = False
    """Log times are wall-clock instants (else durations from the flight's start)."""
    skipped: dict[str, int] = field(default_factory=dict)
    """Messages not shown, by topic and why (a schema this viewer does not draw, or one that did not decode)."""
    _trail: list[list[float]] = field(default_factory=list)
    _camera: str = ""
    _scene_parts: dict[str, set[str]] = field(default_factory=dict)
    _series: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        import rerun as rr

        self._rr = rr
        self.stream.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._handlers: dict[str, Callable[[Any, RawMessage], None]] = {
            FrameTransforms.schema_name: self._transforms,
            CameraCalibration.schema_name: self._calibration,
            CompressedImage.schema_name: self._compressed_image,
            RawImage.schema_name: self._raw_image,
            ImageAnnotations.schema_name: self._overlay,
            SceneUpdate.schema_name: self._scene,
            PointCloud.schema_name: self._cloud,
            PosesInFrame.schema_name: self._poses,
            Log.schema_name: self._log,
            DroneState.schema_name: self._drone,
            ActorTruth.schema_name: self._truth,
            ActorObservation.schema_name: self._observation,
            ActorTrack.schema_name: self._track,
            ViewPlan.schema_name: self._plan,
            LoopStep.schema_name: self._loop,
            ReconWindow.schema_name: self._window,
        }

    @staticmethod
    def shows(schema_name: str) -> bool:
        """Whether messages of this schema are drawn."""
        return schema_name in SHOWN_SCHEMAS

    def log(self, raw: RawMessage) -> None:
        """Log one stored message at its log time; one that is not drawn is counted in ``skipped``."""
        handler = self._handlers.get(raw.schema_name)
        if raw.topic in UNDRAWN_TOPICS:
            return
        if handler is None:
            self._skip(raw.topic, f"{raw.schema_name} is not drawn")
            return
        try:
            message = raw.decode()
            self._at(raw.log_time_ns)
            handler(message, raw)
        except PpacapError:  # a message that does not decode, or whose payload (image, cloud) does not
            self._skip(raw.topic, "does not decode")

    def finish(self) -> None:
        """What is drawn once all messages are in: the drone's whole trail."""
        if self._trail:
            self.stream.log(DRONE_TRAIL, self._rr.LineStrips3D([self._trail], colors=[[255, 200, 40, 255]], radii=[0.02]), static=True)

    def log_scores(self, scores: Sequence[EvalScore]) -> None:
        """An evaluation's per-view and per-window coverage and Chamfer distance, as plots at their times."""
        for score in scores:
            self._at(score.stamp_ns)
            self._scalars(f"{EVAL_PLOTS}/coverage_pct/{score.source}", [100 * score.coverage], [score.source])
            self._scalars(f"{EVAL_PLOTS}/chamfer_mm/{score.source}", [score.chamfer_mm], [score.source])

    def _skip(self, topic: str, why: str) -> None:
        key = f"{topic} ({why})"
        self.skipped[key] = self.skipped.get(key, 0) + 1

    def _at(self, log_time_ns: int) -> None:
        if self.wall_clock:
            self.stream.set_time(TIMELINE, timestamp=np.datetime64(log_time_ns, "ns"))
        else:
            self.stream.set_time(TIMELINE, duration=np.timedelta64(log_time_ns, "ns"))

    def frame(self, frame_id: str) -> str:
        """The entity path of a frame: under the frame that places it, else directly under the world."""
        return self.frames.get(frame_id or WORLD, f"{WORLD}/{frame_id}")

    def _scalars(self, path: str, values: Sequence[float], names: Sequence[str]) -> None:
        rr = self._rr
        if path not in self._series:
            self._series.add(path)
            self.stream.log(path, rr.SeriesLines(names=list(names)), static=True)
        self.stream.log(path, rr.Scalars(np.asarray(values, dtype=np.float64)))

    def _transforms(self, message: FrameTransforms, raw: RawMessage) -> None:
        rr = self._rr
        for transform in message.transforms:
            path = self.frames.setdefault(transform.child_frame_id, f"{self.frame(transform.parent_frame_id)}/{transform.child_frame_id}")
            t, q = transform.translation, transform.rotation
            self.stream.log(path, rr.Transform3D(translation=[t.x, t.y, t.z], quaternion=rr.Quaternion(xyzw=[q.x, q.y, q.z, q.w])))

    def _calibration(self, message: CameraCalibration, raw: RawMessage) -> None:
        rr = self._rr
        k = message.K
        self.stream.log(
            self.frame(message.frame_id),
            rr.Pinhole(
                image_from_camera=np.array(k, dtype=np.float64).reshape(3, 3), resolution=[message.width, message.height],
                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=IMAGE_PLANE_M, color=[255, 255, 255, 255],
            ),
        )  # fmt: skip

    def _compressed_image(self, message: CompressedImage, raw: RawMessage) -> None:
        rr = self._rr
        camera = self.frame(message.frame_id)
        if raw.topic == topics.DEPTH:
            self.stream.log(f"{camera}/{DEPTH_ENTITY}", rr.EncodedDepthImage(message.data, media_type="image/png", meter=1000.0))
            return
        self._camera = camera
        self.stream.log(f"{camera}/{COLOR_ENTITY}", rr.EncodedImage(contents=message.data, media_type=f"image/{message.format.lower()}"))

    def _raw_image(self, message: RawImage, raw: RawMessage) -> None:
        rr = self._rr
        if raw.topic != topics.DEPTH or message.encoding not in (*MILLIMETRE_ENCODINGS, "32FC1"):
            self._skip(raw.topic, f"{message.encoding} not drawn")
            return
        from ppacap.messages.images import decode_depth

        depth_m = decode_depth(message)
        self.stream.log(f"{self.frame(message.frame_id)}/{DEPTH_ENTITY}", rr.DepthImage(np.nan_to_num(depth_m), meter=1.0))

    def _overlay(self, message: ImageAnnotations, raw: RawMessage) -> None:
        """The detection's box, skeleton and keypoints over the colour image (the overlay names no frame: the last colour image's)."""
        rr = self._rr
        path = f"{self._camera or self.frame('camera')}/{COLOR_ENTITY}/{OVERLAY_ENTITY}"
        strips, strip_colors, radii = [], [], []
        for annotation in message.points:
            points = np.array([[p.x, p.y] for p in annotation.points], dtype=np.float64).reshape(-1, 2)
            if annotation.type is PointsAnnotationType.LINE_LIST:
                pieces = [points[i : i + 2] for i in range(0, len(points) - 1, 2)]
            elif annotation.type is PointsAnnotationType.LINE_LOOP:
                pieces = [np.vstack([points, points[:1]])]
            else:
                pieces = [points]
            strips += pieces
            strip_colors += [rgba8(annotation.outline_color)] * len(pieces)
            radii += [max(annotation.thickness, 1.0) / 2] * len(pieces)
        centres = np.array([[c.position.x, c.position.y] for c in message.circles], dtype=np.float64).reshape(-1, 2)
        self.stream.log(path, rr.LineStrips2D(strips, colors=strip_colors, radii=radii, draw_order=10.0))
        self.stream.log(
            f"{path}/keypoints",
            rr.Points2D(centres, colors=[rgba8(c.fill_color) for c in message.circles], radii=[c.diameter / 2 for c in message.circles],
                        draw_order=11.0),
        )  # fmt: skip

    def _scene(self, message: SceneUpdate, raw: RawMessage) -> None:
        """Each scene entity at ``<its frame>/<topic>/<id>``, a sub-entity per primitive kind; a kind
        an update no longer has is cleared, as are deleted entities."""
        rr = self._rr
        topic_paths = [path for path in self._scene_parts if path.rsplit("/", 1)[0].endswith(f"/{_slug(raw.topic)}")]
        for deletion in message.deletions:
            for path in topic_paths:
                if deletion.type is SceneEntityDeletionType.ALL or path.endswith(f"/{deletion.id}"):
                    self.stream.log(path, rr.Clear(recursive=True))
                    self._scene_parts[path] = set()
        for entity in message.entities:
            path = f"{self.frame(entity.frame_id)}/{_slug(raw.topic)}/{entity.id or 'entity'}"
            parts = _primitives(rr, entity)
            for kind, archetype in parts.items():
                self.stream.log(f"{path}/{kind}", archetype)
            for gone in self._scene_parts.get(path, set()) - parts.keys():
                self.stream.log(f"{path}/{gone}", rr.Clear(recursive=False))
            self._scene_parts[path] = set(parts)

    def _cloud(self, message: PointCloud, raw: RawMessage) -> None:
        rr = self._rr
        points, colors = decode_cloud(message)
        path = RECON_CLOUD_ENTITY if raw.topic == topics.RECON_CLOUD else f"{self.frame(message.frame_id)}/{_slug(raw.topic)}"
        self.stream.log(path, rr.Points3D(_posed(message.pose, points), colors=(colors * 255).astype(np.uint8), radii=[0.01]))

    def _poses(self, message: PosesInFrame, raw: RawMessage) -> None:
        rr = self._rr
        positions = _xyz(pose.position for pose in message.poses)
        path = f"{self.frame(message.frame_id)}/{_slug(raw.topic)}"
        self.stream.log(path, rr.LineStrips3D([positions], colors=[[120, 220, 255, 255]], radii=[0.015]))
        self.stream.log(f"{path}/poses", rr.Points3D(positions, colors=[[120, 220, 255, 255]], radii=[0.03]))

    def _log(self, message: Log, raw: RawMessage) -> None:
        self.stream.log(LOG_ENTITY, self._rr.TextLog(f"{message.name}: {message.message}", level=_LEVELS.get(message.level, "INFO")))

    def _drone(self, message: DroneState, raw: RawMessage) -> None:
        p = message.pose.position
        self._trail.append([p.x, p.y, p.z])

    def _truth(self, message: ActorTruth, raw: RawMessage) -> None:
        p = message.world_from_actor.position
        self._scalars(f"{POSITION_PLOTS}/truth", [p.x, p.y], ["truth x_m", "truth y_m"])

    def _observation(self, message: ActorObservation, raw: RawMessage) -> None:
        self._scalars(f"{POSITION_PLOTS}/observation", [message.x_m, message.y_m], ["observation x_m", "observation y_m"])

    def _track(self, message: ActorTrack, raw: RawMessage) -> None:
        rr = self._rr
        state = dict(zip(message.state_names, message.state, strict=True))
        if "x_m" not in state or "y_m" not in state:
            self._skip(raw.topic, "no x_m, y_m state")
            return
        self._scalars(f"{POSITION_PLOTS}/track", [state["x_m"], state["y_m"]], ["track x_m", "track y_m"])
        yaw = state.get("yaw_rad")
        origin = [state["x_m"], state["y_m"], 0.02]
        self.stream.log(TRACK_ENTITY, rr.Points3D([origin], colors=[[80, 255, 120, 255]], radii=[0.06], labels=[message.status.name]))
        if yaw is not None:
            self.stream.log(
                f"{TRACK_ENTITY}/heading",
                rr.Arrows3D(origins=[origin], vectors=[[0.6 * np.cos(yaw), 0.6 * np.sin(yaw), 0.0]], colors=[[80, 255, 120, 255]]),
            )

    def _plan(self, message: ViewPlan, raw: RawMessage) -> None:
        self._scalars(OBJECTIVE_PLOTS, [message.ppa_before, message.ppa_after], ["objective before", "objective after"])

    def _loop(self, message: LoopStep, raw: RawMessage) -> None:
        self._scalars(LATENCY_PLOT, [message.latency_ms], ["frame to setpoint ms"])

    def _window(self, message: ReconWindow, raw: RawMessage) -> None:
        if message.fitness:
            self._scalars(RECON_PLOTS, [float(np.mean(message.fitness))], ["mean ICP fitness"])


UNDRAWN_TOPICS = frozenset((topics.MASK, topics.DETECTION, topics.RECON_BODY_MODEL))
"""Known topics left out on purpose: the simulation's actor mask, the detection that its overlay draws, and
the whole-body model's parameters, which its scenes (/recon/body, /recon/body/mesh) draw."""
SHOWN_SCHEMAS = frozenset(
    (
        FrameTransforms.schema_name, CameraCalibration.schema_name, CompressedImage.schema_name, RawImage.schema_name,
        ImageAnnotations.schema_name, SceneUpdate.schema_name, PointCloud.schema_name, PosesInFrame.schema_name, Log.schema_name,
        DroneState.schema_name, ActorTruth.schema_name, ActorObservation.schema_name, ActorTrack.schema_name, ViewPlan.schema_name,
        LoopStep.schema_name, ReconWindow.schema_name,
    )
)  # fmt: skip
"""The schemas ``SceneLogger`` draws (its handlers)."""


def _primitives(rr: Any, entity: SceneEntity) -> dict[str, Any]:
    """A scene entity's primitives as Rerun archetypes, one per kind present (in the entity's frame)."""
    parts: dict[str, Any] = {}
    if entity.cubes:
        parts["cubes"] = rr.Boxes3D(
            centers=_xyz(c.pose.position for c in entity.cubes), sizes=_xyz(c.size for c in entity.cubes),
            quaternions=[rr.Quaternion(xyzw=[c.pose.orientation.x, c.pose.orientation.y, c.pose.orientation.z, c.pose.orientation.w])
                         for c in entity.cubes],
            colors=[rgba8(c.color)[:3] + [255] for c in entity.cubes], radii=[0.01],
        )  # fmt: skip
    if entity.spheres:
        parts["spheres"] = rr.Ellipsoids3D(
            centers=_xyz(s.pose.position for s in entity.spheres), half_sizes=_xyz(s.size for s in entity.spheres) / 2,
            colors=[rgba8(s.color) for s in entity.spheres], fill_mode="solid",
        )  # fmt: skip
    if entity.arrows:
        parts["arrows"] = rr.Arrows3D(
            origins=_xyz(a.pose.position for a in entity.arrows),
            vectors=np.array([_rotation(a.pose)[:, 0] * (a.shaft_length + a.head_length) for a in entity.arrows]),
            radii=[a.shaft_diameter / 2 for a in entity.arrows], colors=[rgba8(a.color) for a in entity.arrows],
        )  # fmt: skip
    if entity.lines:
        strips, colors, radii = [], [], []
        for line in entity.lines:
            points = _posed(line.pose, _xyz(line.points))
            if line.indices:
                points = points[np.asarray(line.indices, dtype=np.int64)]
            if line.type is LineType.LINE_LIST:
                pieces = [points[i : i + 2] for i in range(0, len(points) - 1, 2)]
            else:
                pieces = [np.vstack([points, points[:1]]) if line.type is LineType.LINE_LOOP else points]
            strips += pieces
            colors += [rgba8(line.color)] * len(pieces)
            radii += [line.thickness / 2] * len(pieces)
        parts["lines"] = rr.LineStrips3D(strips, colors=colors, radii=radii)
    if entity.triangles:
        positions, indices, vertex_colors, offset = [], [], [], 0
        for mesh in entity.triangles:
            points = _posed(mesh.pose, _xyz(mesh.points))
            faces = np.asarray(mesh.indices, dtype=np.uint32) if mesh.indices else np.arange(len(points), dtype=np.uint32)
            positions.append(points)
            indices.append(faces.reshape(-1, 3) + offset)
            if len(mesh.colors) == len(points):
                rgba = np.array([[c.r, c.g, c.b, c.a] for c in mesh.colors], dtype=np.float64).reshape(-1, 4)
                vertex_colors.append(np.rint(255 * np.clip(rgba, 0.0, 1.0)).astype(np.uint8))
            else:
                vertex_colors.append(np.tile(np.array(rgba8(mesh.color), dtype=np.uint8), (len(points), 1)))
            offset += len(points)
        parts["mesh"] = rr.Mesh3D(
            vertex_positions=np.vstack(positions), triangle_indices=np.vstack(indices), vertex_colors=np.vstack(vertex_colors),
        )  # fmt: skip
    if entity.models:  # a glTF binary (the whole-body model's mesh): its pose, then the asset under it
        model = entity.models[0]
        q = model.pose.orientation
        parts["models"] = rr.Transform3D(translation=_xyz([model.pose.position])[0], quaternion=rr.Quaternion(xyzw=[q.x, q.y, q.z, q.w]))
        parts["models/asset"] = rr.Asset3D(contents=bytes(model.data), media_type=model.media_type or None)
    if entity.texts:
        parts["texts"] = rr.Points3D(
            _xyz(t.pose.position for t in entity.texts), labels=[t.text for t in entity.texts],
            colors=[rgba8(t.color) for t in entity.texts], radii=[0.01], show_labels=True,
        )  # fmt: skip
    return parts
