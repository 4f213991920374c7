"""The walking actor: path + gait + body, posed in batches, with its exact ground truth.

``ActorTruth`` carries the body shape and surface detail, the root pose (including the gait's vertical
bob) and the rotation vectors of the driven bones, so ``regenerate`` rebuilds the rendered mesh exactly.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ppacap.errors import PpacapError
from ppacap.geometry.transforms import make_transform, matrix_from_quat, pose_from_transform, quat_from_yaw, transform_from_pose
from ppacap.messages.foxglove import Pose
from ppacap.messages.ppacap import ActorTruth
from ppacap.sim.body import DRIVEN_BONES, BodyModel, BodyShape, SurfaceDetail, anny_version, body_model, surface_detail, triangle_normals
from ppacap.sim.gait import gait_pose
from ppacap.sim.path import ActorPath, ActorState, SegmentKind


@dataclass
class ActorFrame:
    """The actor at one instant, in the world frame."""

    stamp_ns: int
    state: ActorState
    root: Pose
    """world_from_actor as recorded; ``world_from_actor`` is derived from it."""
    world_from_actor: np.ndarray
    rotvecs: np.ndarray
    vertices_m: np.ndarray
    triangles: np.ndarray
    """(F, 3) vertex indices, shared by every frame of a body."""
    keypoints_m: np.ndarray
    """The 17 COCO keypoints (17, 3)."""

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """Unit outward triangle normals (F, 3), world frame."""
        return triangle_normals(self.vertices_m, self.triangles)

    def truth(self, body: BodyModel) -> ActorTruth:
        """The message that regenerates this frame: the body's shape and surface detail, the root and the pose."""
        return ActorTruth(
            stamp_ns=self.stamp_ns,
            model="anny",
            model_version=anny_version(),
            shape=body.shape.as_named_values(),
            world_from_actor=self.root,
            speed_mps=self.state.speed_mps,
            gait_phase=self.state.gait_phase,
            pose_params=self.rotvecs.ravel().tolist(),
            surface_detail_m=0.0 if body.detail is None else body.detail.amplitude_m,
            surface_detail_seed=0 if body.detail is None else body.detail.seed,
        )


def _to_world(world_from_actor: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ world_from_actor[:3, :3].T + world_from_actor[:3, 3]


class Actor:
    """Poses the body along the path; ``frames`` batches the model for speed."""

    def __init__(self, path: ActorPath, body: BodyModel) -> None:
        self.path = path
        self.body = body

    def frames(self, stamps_ns: list[int]) -> list[ActorFrame]:
        states = [self.path.state(stamp / 1e9) for stamp in stamps_ns]
        poses = []
        for state in states:
            poses.append(
                gait_pose(
                    state.gait_phase,
                    stride_m=state.stride_m,
                    leg_m=self.body.leg_length_m,
                    stepping=state.kind is SegmentKind.TURN,
                )
            )
        vertices, keypoints = self.body.pose(np.stack([p.rotvecs for p in poses]))
        frames = []
        for i, (stamp, state, pose) in enumerate(zip(stamps_ns, states, poses)):
            # Through the message representation, so that regenerate() reproduces it bit for bit.
            root = pose_from_transform(
                make_transform(matrix_from_quat(quat_from_yaw(state.yaw_rad)), [state.xy_m[0], state.xy_m[1], pose.hip_drop_m])
            )
            world_from_actor = transform_from_pose(root)
            posed = ActorFrame(
                stamp_ns=stamp,
                state=state,
                root=root,
                world_from_actor=world_from_actor,
                rotvecs=pose.rotvecs,
                vertices_m=_to_world(world_from_actor, vertices[i]),
                triangles=self.body.triangles,
                keypoints_m=_to_world(world_from_actor, keypoints[i]),
            )
            remember(posed.truth(self.body), TruthFrame(posed.vertices_m, posed.triangles, posed.keypoints_m))
            frames.append(posed)
        return frames


@dataclass
class TruthFrame:
    """The actor an ActorTruth describes, world frame: mesh and COCO keypoints."""

    vertices_m: np.ndarray
    triangles: np.ndarray
    keypoints_m: np.ndarray
    """(17, 3) in COCO order."""


_RECENT: OrderedDict[bytes, TruthFrame] = OrderedDict()
_RECENT_SIZE = 32


def remember(truth: ActorTruth, frame: TruthFrame) -> None:
    """Keep a just-posed frame, so a stage asking for it in the same process (the live loop's
    truth detector) gets it without posing the body again. Bounded; the oldest go first."""
    _RECENT[truth.to_json_bytes()] = frame
    while len(_RECENT) > _RECENT_SIZE:
        _RECENT.popitem(last=False)


def regenerate_many(truths: list[ActorTruth]) -> list[TruthFrame]:
    """Rebuild the exact meshes and keypoints of several ActorTruths, posing them in batches.

    Posing costs about as much for a batch of eight as for one (``BodyModel.pose``), so callers
    with many instants should pass them together. Frames this process posed recently are reused.
    """
    found: dict[int, TruthFrame] = {}
    by_body: dict[tuple[BodyShape, SurfaceDetail | None], list[int]] = {}
    for index, truth in enumerate(truths):
        if len(truth.pose_params) != 3 * len(DRIVEN_BONES):
            raise PpacapError(
                f"ActorTruth at {truth.stamp_ns} ns holds {len(truth.pose_params)} pose_params; "
                f"the body model takes {3 * len(DRIVEN_BONES)} (a rotation vector per driven bone)"
            )
        recent = _RECENT.get(truth.to_json_bytes())
        if recent is not None:
            found[index] = recent
        else:
            detail = surface_detail(truth.surface_detail_m, seed=truth.surface_detail_seed)
            by_body.setdefault((BodyShape.from_named_values(truth.shape), detail), []).append(index)
    for (shape, detail), indices in by_body.items():
        body = body_model(shape, detail=detail)
        rotvecs = np.stack([np.asarray(truths[i].pose_params).reshape(-1, 3) for i in indices])
        vertices, keypoints = body.pose(rotvecs)
        for k, i in enumerate(indices):
            world_from_actor = transform_from_pose(truths[i].world_from_actor)
            found[i] = TruthFrame(_to_world(world_from_actor, vertices[k]), body.triangles, _to_world(world_from_actor, keypoints[k]))
    return [found[i] for i in range(len(truths))]


def regenerate(truth: ActorTruth) -> tuple[np.ndarray, np.ndarray]:
    """World-frame vertices (V, 3) and triangles (F, 3) of the mesh an ActorTruth describes."""
    frame = regenerate_many([truth])[0]
    return frame.vertices_m, frame.triangles
