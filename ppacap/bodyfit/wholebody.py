"""The whole-body model of a flight: the body fit plus the frames' points fused on it, and its messages.

The reconstruct stage feeds ``WholeBodyBuilder`` each frame it back-projects (the same points, mask
and camera pose its windows use); at the end of the flight the builder fits anny to every usable
frame and fuses the frames' coloured points on the fitted body (``canonical.fuse_canonical``).
``WholeBody`` is the result; ``ppacap.BodyModel`` carries it in recon.mcap, and ``from_message``
reads it back (``ppacap eval flight`` scores it).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.bodyfit.canonical import CanonicalModel, CanonicalParams, four_view_figure, fuse_canonical, write_mesh
from ppacap.bodyfit.fit import BodyFit, BodyFitParams, FittedPose, fit_body
from ppacap.bodyfit.observations import FitFrame, Observer
from ppacap.errors import PpacapError
from ppacap.geometry.transforms import pose_from_transform, transform_from_pose
from ppacap.messages.foxglove import Color, ModelPrimitive, Point3, SceneEntity, SceneUpdate, Time, TriangleListPrimitive
from ppacap.messages.ppacap import BodyModel, BodyPose, NamedValue
from ppacap.pipeline.frames import Frame
from ppacap.pipeline.stage import Params
from ppacap.progress import ProgressCallback
from ppacap.reconstruction.fusion import FrameCloud, ReconstructParams
from ppacap.sim.body import BodyShape, anny_version, body_model


class BodyOutput(str, Enum):
    """Whether reconstruct builds the whole-body model."""

    FUSED = "fused"
    """Fit anny to the flight and fuse the frames' points on it."""
    NONE = "none"
    """Only the windows."""


class WholeBodyParams(Params):
    """The whole-body model: whether to build it, the body fit and the fusion on the fitted body."""

    model: BodyOutput = Field(
        BodyOutput.FUSED, description="fused: fit anny to the whole flight and fuse its points on it; none: windows only"
    )
    fit: BodyFitParams = Field(default_factory=BodyFitParams, description="The body fit")
    canonical: CanonicalParams = Field(default_factory=CanonicalParams, description="The fusion of the frames' points on the fitted body")
    fusion_points: int = Field(4000, ge=100, le=200000, description="Actor points per frame kept for the fusion (a seeded sample)")


@dataclass
class WholeBody:
    """A flight's whole-body model: the fitted shape and poses, and the surface fused on them."""

    fit: BodyFit
    model: CanonicalModel

    def plain(self) -> WholeBody:
        """The plain anny fit: the same shape, poses and colours without the fused offsets."""
        return WholeBody(self.fit, dataclasses.replace(self.model, offsets_m=np.zeros_like(self.model.offsets_m)))

    def pose_near(self, stamp_ns: int) -> FittedPose:
        """The pose of the frame nearest in time to ``stamp_ns``."""
        stamps = np.array([p.stamp_ns for p in self.fit.poses])
        return self.fit.poses[int(np.abs(stamps - stamp_ns).argmin())]

    def message(self) -> BodyModel:
        poses = [
            BodyPose(
                stamp_ns=p.stamp_ns,
                world_from_actor=pose_from_transform(p.world_from_actor),
                pose_params=p.rotvecs.ravel().tolist(),
                fitted=p.fitted,
            )
            for p in self.fit.poses
        ]
        return BodyModel(
            stamp_ns=self.fit.poses[0].stamp_ns,
            model="anny",
            model_version=anny_version(),
            shape=self.fit.shape.as_named_values(),
            poses=poses,
            vertex_offsets_m=self.model.offsets_m.tolist(),
            vertex_weights=self.model.weights.tolist(),
            vertex_colors=self.model.colors.ravel().tolist(),
            terms=[NamedValue(name=k, value=v) for k, v in self.fit.terms.items()],
        )

    @classmethod
    def from_message(cls, message: BodyModel) -> WholeBody:
        """The model a ``ppacap.BodyModel`` carries; PpacapError when its arrays disagree with the body model."""
        if message.model != "anny":
            raise PpacapError(f"ppacap.BodyModel of model {message.model!r}: ppacap reads anny's")
        shape = BodyShape.from_named_values(message.shape)
        vertices = len(body_model(shape).vertex_colors)
        sizes = (len(message.vertex_offsets_m), len(message.vertex_weights), len(message.vertex_colors) // 3)
        if sizes != (vertices,) * 3 or not message.poses:
            raise PpacapError(
                f"ppacap.BodyModel holds {sizes} offsets, weights and colours for {vertices} vertices, {len(message.poses)} poses"
            )
        poses = [
            FittedPose(
                p.stamp_ns, transform_from_pose(p.world_from_actor), np.asarray(p.pose_params, dtype=np.float64).reshape(-1, 3), p.fitted
            )
            for p in message.poses
        ]
        fit = BodyFit(shape=shape, poses=poses, terms={t.name: t.value for t in message.terms})
        model = CanonicalModel(
            shape=shape,
            offsets_m=np.asarray(message.vertex_offsets_m, dtype=np.float64),
            colors=np.asarray(message.vertex_colors, dtype=np.uint8).reshape(-1, 3),
            weights=np.asarray(message.vertex_weights, dtype=np.float64),
        )
        return cls(fit, model)

    def posed_scenes(self, stamps_ns: list[int]) -> list[SceneUpdate]:
        """The model posed at each stamp (the nearest frame's pose), on the body's decimated preview mesh, world frame."""
        body = body_model(self.fit.shape)
        index, triangles = body.preview_vertex_index, body.preview_triangles.ravel().tolist()
        colors = [Color(r=r, g=g, b=b, a=1.0) for r, g, b in (self.model.colors[index] / 255.0).tolist()]
        scenes = []
        for stamp, vertices in zip(stamps_ns, self.model.posed_vertices([self.pose_near(s) for s in stamps_ns]), strict=True):
            primitive = TriangleListPrimitive(
                points=[Point3(x=x, y=y, z=z) for x, y, z in vertices[index].tolist()], colors=colors, indices=triangles
            )
            entity = SceneEntity(timestamp=Time.from_ns(stamp), frame_id="world", id="body", triangles=[primitive])
            scenes.append(SceneUpdate(entities=[entity]))
        return scenes

    def mesh_scene(self) -> SceneUpdate:
        """The standing model as a glTF binary, where the actor stood at the first frame."""
        with tempfile.TemporaryDirectory() as directory:
            data = write_mesh(self.model, Path(directory) / "body.glb").read_bytes()
        first = self.fit.poses[0]
        model = ModelPrimitive(pose=pose_from_transform(first.world_from_actor), media_type="model/gltf-binary", data=data)
        entity = SceneEntity(timestamp=Time.from_ns(first.stamp_ns), frame_id="world", id="body-standing", models=[model])
        return SceneUpdate(entities=[entity])


class WholeBodyBuilder:
    """Gathers what the fit and the fusion need of each frame, then builds the model at the end of the flight."""

    def __init__(self, params: WholeBodyParams, reconstruct: ReconstructParams) -> None:
        self.params = params
        self._observer = Observer(params.fit.observation_settings(reconstruct))
        self._seed = reconstruct.seed
        self._rng = np.random.default_rng(reconstruct.seed + 2)
        self._frames: list[FitFrame] = []
        self._clouds: list[FrameCloud] = []

    def add(self, frame: Frame, cloud: FrameCloud, mask: np.ndarray, k: np.ndarray) -> None:
        """One back-projected frame (its cloud in the world by ``cloud.world_from_camera``)."""
        fitted = self._observer.fit_frame(frame, cloud.points_m, mask, k, cloud.world_from_camera)
        if fitted is None:
            return
        self._frames.append(fitted)
        keep = self.params.fusion_points
        if len(cloud.points_m) > keep:
            chosen = np.sort(self._rng.choice(len(cloud.points_m), keep, replace=False))
            cloud = dataclasses.replace(
                cloud, points_m=cloud.points_m[chosen].astype(np.float32), colors=cloud.colors[chosen].astype(np.float32)
            )
        self._clouds.append(cloud)

    def build(self, *, on_progress: ProgressCallback | None = None) -> tuple[WholeBody | None, list[str]]:
        """The model and the warnings of its making; no model (and a warning why) when the flight cannot give one."""
        skipped = [f"{n} frames lack {what}" for what, n in self._observer.skipped.items()]
        try:
            fit = fit_body(self._frames, self.params.fit, seed=self._seed, on_progress=on_progress)
        except (PpacapError, FloatingPointError) as exc:
            hint = f" ({'; '.join(skipped)})" if skipped else ""
            if any(topics.ACTOR_TRACK in line for line in skipped):
                hint += (
                    f"; for a {topics.ACTOR_TRACK}, run `ppacap detect`, `localize`, `heading` and `track` on the flight "
                    "and pass their output to reconstruct beside it"
                )
            return None, [*self._observer.warnings, f"no whole-body model: {exc}{hint}"]
        warnings = self._observer.warnings + [f"the body fit used {len(self._frames)} frames; {line}" for line in skipped]
        poses = {pose.stamp_ns: pose for pose in fit.poses}
        model = fuse_canonical(
            (_onto_body(c, poses.get(c.stamp_ns)) for c in self._clouds),
            fit,
            self.params.canonical,
            frames=len(self._clouds),
            on_progress=on_progress,
        )
        return WholeBody(fit, model), warnings + fit.warnings


def _onto_body(cloud: FrameCloud, pose: FittedPose | None) -> FrameCloud:
    """The cloud moved onto its frame's fitted body (``FittedPose.world_from_recorded``), camera included."""
    if pose is None:
        return cloud
    correction = pose.world_from_recorded
    points = cloud.points_m @ correction[:3, :3].T + correction[:3, 3]
    return dataclasses.replace(cloud, points_m=points, world_from_camera=correction @ cloud.world_from_camera)


def read_whole_body(recon: str | os.PathLike[str]) -> WholeBody | None:
    """The whole-body model of a reconstruction (None when it has none); PpacapError for a malformed one."""
    for raw in ArtifactReader(recon).messages([topics.RECON_BODY_MODEL]):
        try:
            return WholeBody.from_message(raw.decode_as(BodyModel))
        except ValueError as exc:  # pydantic's ValidationError among them
            raise PpacapError(f"{recon}: malformed {topics.RECON_BODY_MODEL} message: {exc}") from exc
    return None


def export_whole_body(recon: str | os.PathLike[str], mesh_path: Path) -> list[Path]:
    """The reconstruction's whole-body model as a mesh file (.ply or .glb) and, beside it, a PNG of it
    standing, from front, back, left and right (``<stem>.png``); PpacapError when it has no model."""
    whole = read_whole_body(recon)
    if whole is None:
        raise PpacapError(f"{recon} has no whole-body model ({topics.RECON_BODY_MODEL}): see reconstruct's warnings")
    mesh_path.parent.mkdir(parents=True, exist_ok=True)
    mesh = write_mesh(whole.model, mesh_path)
    picture = four_view_figure(
        whole.model.rest_vertices(), whole.model.triangles, mesh_path.with_suffix(".png"), colors=whole.model.colors,
        title=f"whole-body model of {Path(recon).name}",
    )  # fmt: skip
    return [mesh, picture]
