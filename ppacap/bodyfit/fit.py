"""Fit anny to a flight: one body shape for the whole flight, one pose per frame.

The fit minimises, over every k-th usable frame at once, a sum of squared, robust (Geman-McClure,
scale ``robust_scale_m``) residuals, all in metres:

- points: each observed actor point to the nearest camera-facing model vertex, 80 % along that
  vertex's normal (point to plane) and 20 % point to point; only vertices the model itself leaves
  in sight take points or edge points (``unoccluded``): otherwise a limb hidden behind the body
  is pulled onto the body's front and outline (the hidden hand held 5 cm out of place on a
  flight that saw the actor's other side);
- silhouette: every model vertex projected into the image, by its distance outside the actor's
  mask (pixels times depth over focal length);
- edge: points spread along the mask's edge (``observations.silhouette_edge``), each by how far
  from it, along the edge's normal and on either side, the model vertex projected nearest to it
  lies: the body fills its silhouette. Without it nothing widens a body the points see from one
  side only, and the stereo noise along the rays (4-5 cm at 3.5 m) let the fit choose a body too
  thin; two-sided, the edge's pixel steps average out instead of widening the body;
- keypoints: the model's COCO keypoints projected, against the detector's (weighted by score,
  visible ones only), in metres at the keypoint's depth;
- floor: every model vertex by its depth below the ground (z = 0, where the ground alignment puts it);
- priors: the driven-bone rotations against a standing pose, each axis over how far a walk turns
  it (``WALKING_SD_DEG``: wide where the limbs swing, a few degrees for a hinge's sideways turn),
  each foot's sole against level (``FOOT_LEVEL_SD_DEG``), the phenotypes against the average
  (0.5), and the poses' second differences over time (temporal smoothness).

First the shape and the poses of a few frames spread over the flight are fitted together
(``shape_iterations``); then, with the shape fixed, the poses of every fitted frame
(``pose_iterations``, Adam), ``pose_rounds`` more times, each round starting from the last one's
poses with the body's ground path smoothed (``root_smoothing_s``) and Adam's step and the robust
scale restarted. Every frame starts from the tracker's position and heading and a standing pose,
with the average shape. Last, each fitted pose moves part of the way towards the poses of its
neighbours at the same gait phase (``phase_pooling``, ppacap.bodyfit.gait_phase): a walk repeats
every step, and one frame's depth noise places a limb no better than a few centimetres. Frames
between fitted ones get interpolated poses.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from pydantic import Field

from ppacap.bodyfit.gait_phase import GaitSeries, pool_by_phase, tricube
from ppacap.bodyfit.observations import EDGE_POINTS, FitFrame, ObservationSettings, read_fit_frames, silhouette_edge
from ppacap.bodyfit.skeleton import PosableBody
from ppacap.errors import PpacapError
from ppacap.pipeline.stage import Params
from ppacap.progress import ProgressCallback, report_progress
from ppacap.reconstruction.fusion import ReconstructParams
from ppacap.sim.body import ACTOR_FROM_ANNY_ROTATION, PHENOTYPES, BodyShape, anny_model, body_model
from ppacap.sim.gait import DRIVEN_BONES, standing_pose

if TYPE_CHECKING:
    from torch import Tensor

DTYPE_NAME = "float32"
"""The pose fit runs in single precision (anny's shape model in double): half the memory traffic."""
ROBUST_START = 4.0
"""The robust scale of each stage's first iteration, in multiples of ``robust_scale_m``; it
narrows linearly to 1 over the stage's first half."""
PHENOTYPE_STEP = 2.0
"""The phenotypes' Adam step relative to ``learning_rate``: a tall body (height 0.9) is 0.4 away
from the average, at the edge of reach of steps of 0.02 that decay."""
CORRESPONDENCE_EVERY = 5
"""Iterations between searches for each point's nearest model vertex."""
ROUND_STEP = 0.5
"""The Adam step of each further pose round relative to ``learning_rate``: its poses start close."""
WALKING_SD_DEG: dict[str, tuple[float, float, float]] = {
    "root": (3.0, 4.0, 5.0),
    "upperleg01": (30.0, 5.0, 6.0),
    "lowerleg01": (35.0, 3.0, 5.0),
    "foot": (30.0, 6.0, 6.0),
    "spine01": (4.0, 4.0, 6.0),
    "upperarm01": (20.0, 8.0, 10.0),
    "lowerarm01": (20.0, 5.0, 20.0),
}
"""How far each driven bone turns from standing in a walk, in degrees, about anny's local-ref axes
(at rest x across the body: flexion; y front to back: sideways, ab- and adduction; z up: a turn
about the vertical, the forearm's twist): the pose prior's standard deviations. Wide about the
axes a walk swings the hips, knees, ankles, shoulders and elbows through (the data decide those);
a few degrees where the pelvis and trunk turn and where a knee or elbow, a hinge, would bend
sideways (normal adult gait: Perry and Burnfield, "Gait Analysis", 2010). From one side a limb's
turn towards or away from the camera is barely seen, and without the prior it wanders."""
FOOT_LEVEL_SD_DEG = 20.0
"""How far a foot's sole turns from level (its pitch: the flexions of the pelvis, hip, knee and ankle
added) in a walk, in degrees: flat through most of the stance, toes up at heel strike and heel up
at push-off. From behind, the ankle's flexion is barely seen (COCO has no toe or heel keypoint);
the sole's level is what a walk keeps."""
OCCLUSION_CELL_SPACINGS = 2.0
"""The occlusion test's image cells, in model vertex spacings at the frame's median depth: small
enough that a limb in front fills the cells it covers, large enough that each holds a few vertices."""
OCCLUSION_TOLERANCE_SPACINGS = 5 / 3
"""A vertex counts as unoccluded within this many vertex spacings (5 cm at the default 3 cm) behind
the nearest vertex in its cell: a limb behind the body lies 15-30 cm back, while a surface at a
slant spans some depth within a cell (on the flights 3 cm hid too much of the limbs' rims, 8 cm
too little of what lay behind; docs/reconstruction.md)."""
RAY_DEPTH_WEIGHT = 0.1
"""How much a model vertex's offset along a point's camera ray counts, against its offset across
the ray, in choosing the point's vertex: stereo noise moves points along their rays by several
centimetres at 4 m, and a plain nearest vertex then lies on a limb's side for a point behind its
front, which pulls the fitted body thin."""


def walking_precision() -> np.ndarray:
    """(12, 3) the pose prior's precision (rad^-2) of each DRIVEN_BONES rotation-vector entry, from WALKING_SD_DEG."""
    return np.array([[math.radians(sd) ** -2 for sd in WALKING_SD_DEG[bone.split(".")[0]]] for bone in DRIVEN_BONES])


class BodyFitParams(Params):
    """Parameters of the body fit: what it reads of each frame, its terms' weights and its iterations."""

    frame_step: int = Field(3, ge=1, le=30, description="Fit every n-th usable frame; the others get interpolated poses")
    vertex_spacing_m: float = Field(0.03, gt=0.005, le=0.2, description="Model vertices the fit uses: one per cube of this size")
    max_points: int = Field(300, ge=10, le=20000, description="Actor depth points per frame (a seeded sample)")
    shape_frames: int = Field(8, ge=1, le=100, description="Frames the shape is fitted on (spread over the flight)")
    shape_iterations: int = Field(80, ge=0, le=2000, description="Adam iterations of the shape-and-pose fit on those frames")
    pose_iterations: int = Field(60, ge=0, le=2000, description="Adam iterations of the pose fit of every fitted frame")
    pose_rounds: int = Field(
        3, ge=0, le=20, description="Further pose fits of pose_iterations each, every one from the last's poses on its smoothed ground path"
    )
    learning_rate: float = Field(0.02, gt=0.0, le=1.0, description="Adam step (radians; metres at half of it); decays to a tenth")
    point_weight: float = Field(1.0, ge=0.0, description="Weight of the depth points' distance to the model")
    silhouette_weight: float = Field(0.3, ge=0.0, description="Weight of the model's distance outside the actor's silhouette")
    edge_weight: float = Field(
        1.0,
        ge=0.0,
        description="Weight of the model outline's distance from the silhouette's edge, either side (the model fills the silhouette)",
    )
    keypoint_weight: float = Field(0.5, ge=0.0, description="Weight of the 2D keypoints' reprojection error (in metres at their depth)")
    pose_prior_weight: float = Field(
        2e-5,
        ge=0.0,
        description="Weight of the joint rotations' squared distance to a standing pose, per WALKING_SD_DEG, and of the soles' pitch, per FOOT_LEVEL_SD_DEG",
    )
    shape_prior_weight: float = Field(1e-5, ge=0.0, description="Weight of the phenotypes' squared distance to the average (0.5)")
    floor_weight: float = Field(1.0, ge=0.0, description="Weight of the model's depth below the ground (z = 0, docs/conventions.md)")
    smoothness_weight: float = Field(1e-4, ge=0.0, description="Weight of the poses' squared second differences between fitted frames")
    root_smoothing_s: float = Field(
        0.5,
        ge=0.0,
        le=5.0,
        description="Place the body on its ground path smoothed over this long either side of each frame (local linear fits; 0: off)",
    )
    phase_pooling: float = Field(
        0.7,
        ge=0.0,
        le=1.0,
        description="Share of each fitted pose replaced by a Fourier series in gait phase of its neighbours' (times the walk's periodicity there; 0: off)",
    )
    phase_window_s: float = Field(
        4.0,
        gt=0.0,
        le=60.0,
        description="The gait phase and its series come from the fitted frames within this long either side of a frame",
    )
    phase_harmonics: int = Field(3, ge=1, le=8, description="Harmonics of the gait phase series")
    robust_scale_m: float = Field(0.05, gt=0.0, description="Residuals beyond about this much count less (Geman-McClure)")
    min_frames: int = Field(3, ge=1, description="Refuse a flight with fewer usable frames (depth, actor pixels, camera pose, track)")
    silhouette_scale: int = Field(2, ge=1, le=16, description="The silhouette's distance image is kept at 1/this resolution")

    def observation_settings(self, reconstruct: ReconstructParams) -> ObservationSettings:
        """What the fit reads of each frame: its own sampling, the rest as the reconstruct stage reads frames."""
        return ObservationSettings(max_points=self.max_points, silhouette_scale=self.silhouette_scale, reconstruct=reconstruct)


@dataclass
class FittedPose:
    """The body at one frame: where it stands and how its driven bones turn."""

    stamp_ns: int
    world_from_actor: np.ndarray
    """4x4, yaw about z and translation (the actor frame: x forward, origin on the ground below the pelvis)."""
    rotvecs: np.ndarray
    """(12, 3) rotation vectors of DRIVEN_BONES, anny's local-ref axes (as ActorTruth.pose_params)."""
    fitted: bool
    """False where the pose is interpolated between fitted frames."""
    world_from_recorded: np.ndarray = field(default_factory=lambda: np.eye(4))
    """4x4: carries the frame's points, as its recorded camera pose placed them, onto this pose's body
    (the root path's smoothing moved the body from where that frame alone put it; identity unsmoothed)."""


@dataclass
class BodyFit:
    """The fitted body of a flight."""

    shape: BodyShape
    poses: list[FittedPose]
    terms: dict[str, float] = field(default_factory=dict)
    """The loss terms at the end of the pose fit (m^2, weighted)."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Wall time per phase: read, setup, shape, poses, finish."""
    warnings: list[str] = field(default_factory=list)

    def pose_at(self, stamp_ns: int) -> FittedPose:
        for pose in self.poses:
            if pose.stamp_ns == stamp_ns:
                return pose
        raise PpacapError(f"the body fit has no pose at {stamp_ns} ns")


def posed_vertices(fit: BodyFit, stamps_ns: list[int]) -> list[np.ndarray]:
    """World-frame vertices (V, 3) of the fitted body at each stamp (triangles: ``body_model(fit.shape).triangles``)."""
    body = body_model(fit.shape)
    poses = [fit.pose_at(stamp) for stamp in stamps_ns]
    if not poses:
        return []
    vertices, _ = body.pose(np.stack([p.rotvecs for p in poses]))
    return [v @ p.world_from_actor[:3, :3].T + p.world_from_actor[:3, 3] for v, p in zip(vertices, poses, strict=True)]


def fit_flight(
    flight: str | os.PathLike[str],
    params: BodyFitParams | None = None,
    *,
    reconstruct: ReconstructParams | None = None,
    on_progress: ProgressCallback | None = None,
) -> BodyFit:
    """Read a recording's usable frames as ``reconstruct`` would and fit the body to them (progress: fit iterations)."""
    params = params or BodyFitParams()
    reconstruct = reconstruct or ReconstructParams()
    start = time.perf_counter()
    frames, observer = read_fit_frames(flight, params.observation_settings(reconstruct))
    read_s = time.perf_counter() - start
    skipped = [f"{count} frames skipped: they lack {what}" for what, count in observer.skipped.items()]
    fit = fit_body(frames, params, seed=reconstruct.seed, on_progress=on_progress)
    fit.seconds = {"read": read_s, **fit.seconds}
    fit.warnings = observer.warnings + skipped + fit.warnings
    return fit


@functools.lru_cache(maxsize=4)
def posable_body(spacing_m: float) -> PosableBody:
    """The posable anny on one vertex per cube of ``spacing_m`` (built once per process and spacing)."""
    return PosableBody(subset_vertices(spacing_m))


def subset_vertices(spacing_m: float) -> np.ndarray:
    """One anny vertex per cube of ``spacing_m`` of the average body's rest mesh (the nearest to the cube's centre)."""
    import torch

    with torch.no_grad():
        rest = anny_model()(phenotype_kwargs={})["vertices"][0].numpy()
    cells = np.floor(rest / spacing_m).astype(np.int64)
    offset = np.linalg.norm(rest - (cells + 0.5) * spacing_m, axis=1)
    order = np.lexsort((offset, cells[:, 2], cells[:, 1], cells[:, 0]))
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(cells[order[1:]] != cells[order[:-1]], axis=1)
    return np.sort(order[first])


@dataclass
class _Batch:
    """The fitted frames' observations as tensors."""

    points: Tensor  # (F, N, 3)
    point_valid: Tensor  # (F, N)
    outside: Tensor  # (F, 1, h, w)
    camera_rotation: Tensor  # (F, 3, 3) world_from_camera
    camera_position: Tensor  # (F, 3)
    focal: Tensor  # (F, 2)
    centre: Tensor  # (F, 2)
    image_size: Tensor  # (2,) width, height (full resolution)
    edge_px: Tensor  # (F, K, 2) points on the silhouette's edge, full-resolution pixels
    edge_normal: Tensor  # (F, K, 2) the edge's outward unit normal there
    edge_valid: Tensor  # (F, K)
    keypoints: Tensor  # (F, 17, 2)
    keypoint_weights: Tensor  # (F, 17)
    times_s: Tensor  # (F,)

    @classmethod
    def of(cls, frames: list[FitFrame]):
        import torch

        f32 = getattr(torch, DTYPE_NAME)

        def tensor(array) -> Tensor:
            return torch.as_tensor(np.asarray(array), dtype=f32)

        sizes = {f.outside_px.shape for f in frames}
        if len(sizes) > 1:
            raise PpacapError(f"the flight's frames differ in size ({sorted(sizes)}): the body fit takes one camera")
        most = max(max(len(f.points_m) for f in frames), 1)
        points = np.zeros((len(frames), most, 3))
        valid = np.zeros((len(frames), most), dtype=bool)
        for i, f in enumerate(frames):
            points[i, : len(f.points_m)] = f.points_m
            valid[i, : len(f.points_m)] = True
        h, w = frames[0].outside_px.shape
        scale = frames[0].silhouette_scale
        edges = [silhouette_edge(f.outside_px, scale) for f in frames]
        edge_px = np.zeros((len(frames), EDGE_POINTS, 2))
        edge_normal = np.zeros((len(frames), EDGE_POINTS, 2))
        edge_valid = np.zeros((len(frames), EDGE_POINTS), dtype=bool)
        for i, (at, normal) in enumerate(edges):
            edge_px[i, : len(at)], edge_normal[i, : len(at)], edge_valid[i, : len(at)] = at, normal, True
        return cls(
            points=tensor(points),
            point_valid=torch.from_numpy(valid),
            outside=tensor(np.stack([f.outside_px for f in frames])[:, None]),
            camera_rotation=tensor([f.world_from_camera[:3, :3] for f in frames]),
            camera_position=tensor([f.world_from_camera[:3, 3] for f in frames]),
            focal=tensor([[f.intrinsics[0, 0], f.intrinsics[1, 1]] for f in frames]),
            centre=tensor([[f.intrinsics[0, 2], f.intrinsics[1, 2]] for f in frames]),
            image_size=tensor([w * scale, h * scale]),
            edge_px=tensor(edge_px),
            edge_normal=tensor(edge_normal),
            edge_valid=torch.from_numpy(edge_valid),
            keypoints=tensor([f.keypoints_px for f in frames]),
            keypoint_weights=tensor([f.keypoint_weights for f in frames]),
            times_s=tensor([(f.stamp_ns - frames[0].stamp_ns) / 1e9 for f in frames]),
        )

    def take(self, index):
        return _Batch(**{k: (v if k == "image_size" else v[index]) for k, v in self.__dict__.items()})


class _Problem:
    """The fit's loss over a batch of frames."""

    def __init__(self, body: PosableBody, params: BodyFitParams) -> None:
        import torch

        self.torch = torch
        self.body = body
        self.params = params
        self.dtype = getattr(torch, DTYPE_NAME)
        self.actor_from_anny = torch.tensor(ACTOR_FROM_ANNY_ROTATION, dtype=self.dtype)
        self.prior = torch.tensor(standing_pose().rotvecs, dtype=self.dtype)
        self.prior_precision = torch.tensor(walking_precision(), dtype=self.dtype)
        self.foot_chains = [[DRIVEN_BONES.index(b) for b in ("root", f"upperleg01.{s}", f"lowerleg01.{s}", f"foot.{s}")] for s in "LR"]
        self._nearest: dict[tuple[int, str], tuple[Tensor, int]] = {}
        self.robust_factor = 1.0
        """Multiplies ``robust_scale_m``: each stage starts at ROBUST_START times it and narrows to it,
        so that residuals of the starting pose and shape (a swinging leg 30 cm off) still pull."""

    def forget_correspondences(self) -> None:
        self._nearest.clear()

    def _refreshed(self, key: tuple[int, str], search: Callable[[], Tensor]) -> Tensor:
        """A correspondence search's last result, searched again every ``CORRESPONDENCE_EVERY``
        evaluations of the same batch, as ICP does."""
        found = self._nearest.get(key)
        if found is not None and found[1] < CORRESPONDENCE_EVERY:
            self._nearest[key] = (found[0], found[1] + 1)
            return found[0]
        with self.torch.no_grad():
            result = search()
        self._nearest[key] = (result, 1)
        return result

    def _nearest_vertices(self, batch: _Batch, world, world_normals: Callable[[], Tensor], visible: Callable[[], Tensor]):
        """Per observed point, its nearest camera-facing, unoccluded model vertex (F, N), offsets along
        the point's camera ray counting ``RAY_DEPTH_WEIGHT`` as much as across it."""
        torch = self.torch

        def search() -> Tensor:
            facing = (((batch.camera_position[:, None] - world) * world_normals()).sum(-1) > 0) & visible()
            points, vertices = batch.points, world
            rays = points - batch.camera_position[:, None]
            rays = rays / rays.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            chunks = []
            for start in range(0, len(points), 16):
                part = slice(start, start + 16)
                squared = (vertices[part] ** 2).sum(-1)[:, None, :] - 2 * points[part] @ vertices[part].transpose(1, 2)
                along = (points[part] * rays[part]).sum(-1)[..., None] - rays[part] @ vertices[part].transpose(1, 2)
                cost = squared - (1.0 - RAY_DEPTH_WEIGHT) * along**2
                chunks.append(cost.masked_fill(~facing[part, None, :], float("inf")).argmin(-1))
            return torch.cat(chunks)

        return self._refreshed((id(batch), "points"), search)

    def _edge_vertices(self, batch: _Batch, pixels, visible: Callable[[], Tensor]):
        """Per silhouette edge point, the unoccluded model vertex (F, K) that projects nearest to it (pixels (F, M, 2))."""
        torch = self.torch

        def search() -> Tensor:
            hidden = ~visible()
            return torch.cat(
                [
                    torch.cdist(batch.edge_px[i : i + 16], pixels[i : i + 16])
                    .masked_fill(hidden[i : i + 16, None, :], float("inf"))
                    .argmin(-1)
                    for i in range(0, len(pixels), 16)
                ]
            )

        return self._refreshed((id(batch), "edge"), search)

    def _robust(self, squared):
        s2 = (self.robust_factor * self.params.robust_scale_m) ** 2
        return s2 * squared / (squared + s2)

    def _project(self, batch: _Batch, world):
        """Pixel coordinates (F, M, 2) and depth (F, M) of world points (F, M, 3)."""
        camera = (world - batch.camera_position[:, None]) @ batch.camera_rotation  # R^T (p - t), row vectors
        depth = camera[..., 2].clamp_min(0.05)
        pixels = camera[..., :2] / depth[..., None] * batch.focal[:, None] + batch.centre[:, None]
        return pixels, depth

    def terms(self, state, batch: _Batch, translation, yaw, rotvecs) -> dict:
        torch = self.torch
        p = self.params
        posed = self.body.pose_anny(state.to(self.dtype), rotvecs)
        cos, sin = torch.cos(yaw), torch.sin(yaw)
        zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
        rz = torch.stack([cos, -sin, zero, sin, cos, zero, zero, zero, one], -1).reshape(-1, 3, 3)
        rotation = rz @ self.actor_from_anny  # world_from_anny
        world = posed.vertices @ rotation.transpose(-1, -2) + translation[:, None]
        world_keypoints = posed.keypoints @ rotation.transpose(-1, -2) + translation[:, None]
        out = {}
        pixels, depth = self._project(batch, world)
        visible = functools.cache(
            lambda: unoccluded(pixels.detach(), depth.detach(), batch.focal[:, 0], batch.image_size, spacing_m=p.vertex_spacing_m)
        )
        # Points to the nearest camera-facing, unoccluded vertex (found without gradient).
        nearest = self._nearest_vertices(batch, world, lambda: posed.normals() @ rotation.transpose(-1, -2), visible)
        closest = torch.gather(world, 1, nearest[..., None].expand(-1, -1, 3))
        closest_normals = posed.normals(nearest) @ rotation.transpose(-1, -2)
        residual = batch.points - closest
        along = (residual * closest_normals).sum(-1)
        squared = 0.8 * along**2 + 0.2 * (residual**2).sum(-1)
        valid = batch.point_valid.to(squared.dtype)
        out["points"] = p.point_weight * (self._robust(squared) * valid).sum() / valid.sum().clamp_min(1.0)
        # Silhouette: how far outside the actor's pixels each vertex lands.
        grid = (2 * pixels / batch.image_size - 1)[:, :, None, :]
        outside_px = torch.nn.functional.grid_sample(batch.outside, grid, mode="bilinear", padding_mode="border", align_corners=False)
        outside_m = torch.relu(outside_px[:, 0, :, 0]) * depth / batch.focal[:, :1]
        out["silhouette"] = p.silhouette_weight * self._robust(outside_m**2).mean()
        if p.edge_weight > 0:  # the silhouette's edge: how far from it, along its normal, the model's outline lies
            edge_vertex = self._edge_vertices(batch, pixels.detach(), visible)
            across_px = ((torch.gather(pixels, 1, edge_vertex[..., None].expand(-1, -1, 2)) - batch.edge_px) * batch.edge_normal).sum(-1)
            across_m = across_px * torch.gather(depth, 1, edge_vertex) / batch.focal[:, :1]
            edge_valid = batch.edge_valid.to(across_m.dtype)
            out["edge"] = p.edge_weight * (self._robust(across_m**2) * edge_valid).sum() / edge_valid.sum().clamp_min(1.0)
        # Keypoints, in metres at their depth.
        pixels, depth = self._project(batch, world_keypoints)
        error_m = (pixels - batch.keypoints) * (depth / batch.focal[:, :1])[..., None]
        weights = batch.keypoint_weights
        out["keypoints"] = p.keypoint_weight * (self._robust((error_m**2).sum(-1)) * weights).sum() / weights.sum().clamp_min(1.0)
        out["floor"] = p.floor_weight * (torch.relu(-world[..., 2]) ** 2).mean()
        joints = ((rotvecs - self.prior) ** 2 * self.prior_precision).sum((-1, -2))
        soles = sum(rotvecs[:, chain, 0].sum(-1) ** 2 for chain in self.foot_chains) / math.radians(FOOT_LEVEL_SD_DEG) ** 2
        out["pose_prior"] = p.pose_prior_weight * (joints + soles).mean()
        if len(yaw) >= 3 and p.smoothness_weight > 0:
            times = batch.times_s
            step = (times[1:] - times[:-1]).clamp_min(1e-3)
            typical = step.mean()
            stacked = torch.cat([rotvecs.reshape(len(yaw), -1), translation, yaw[:, None]], 1)
            rate = (stacked[1:] - stacked[:-1]) / step[:, None]
            second = (rate[1:] - rate[:-1]) * typical**2
            out["smoothness"] = p.smoothness_weight * (second**2).sum(-1).mean()
        return out


def unoccluded(pixels, depth, focal_px, image_size, *, spacing_m: float):
    """(F, M) bool: whether each projected model vertex (pixels (F, M, 2), depth (F, M) m) is in front:
    within ``OCCLUSION_TOLERANCE_SPACINGS`` of the nearest vertex in its image cell (a z-buffer of cells
    ``OCCLUSION_CELL_SPACINGS`` vertex spacings wide at the frame's median depth; focal (F,) px,
    image_size (2,) px; vertices off the image share its border cells). A hidden limb must not take
    the points or the silhouette's edge of the body in front of it."""
    import torch

    frames = depth.shape[0]
    cell_px = (OCCLUSION_CELL_SPACINGS * spacing_m * focal_px / depth.median(dim=1).values).clamp_min(1.0)
    grid = torch.ceil(image_size[None] / cell_px[:, None]).long().amax(0)  # (2,) cells across and down
    cells = torch.floor(pixels / cell_px[:, None, None]).long()
    cells = torch.minimum(cells.clamp_min(0), grid - 1)
    key = cells[..., 1] * grid[0] + cells[..., 0] + torch.arange(frames)[:, None] * int(grid[0] * grid[1])
    nearest = torch.full((frames * int(grid[0] * grid[1]),), float("inf"), dtype=depth.dtype)
    nearest = nearest.scatter_reduce(0, key.reshape(-1), depth.reshape(-1), "amin")
    return depth <= nearest[key] + OCCLUSION_TOLERANCE_SPACINGS * spacing_m


def _adam(torch, problem: _Problem, groups, iterations: int, learning_rate: float, closure, on_step) -> dict:
    """Adam with the step decaying linearly to a tenth and the robust scale narrowing; returns the last terms."""
    optimizer = torch.optim.Adam([{"params": [t], "lr": learning_rate * scale} for t, scale in groups])
    bases = [g["lr"] for g in optimizer.param_groups]
    terms: dict = {}
    for iteration in range(iterations):
        fraction = iteration / max(iterations - 1, 1)
        for group, base in zip(optimizer.param_groups, bases, strict=True):
            group["lr"] = base * (1.0 - 0.9 * fraction)
        problem.robust_factor = ROBUST_START + (1.0 - ROBUST_START) * min(2 * fraction, 1.0)
        optimizer.zero_grad()
        terms = closure()
        total = sum(terms.values())
        if not torch.isfinite(total):
            raise FloatingPointError("the body fit's loss is not finite")
        total.backward()
        for group in optimizer.param_groups:
            for tensor in group["params"]:
                if tensor.grad is not None:
                    torch.nan_to_num_(tensor.grad, nan=0.0, posinf=0.0, neginf=0.0)
        optimizer.step()
        on_step()
    return terms


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """torch on one thread: the fit's tensors are small, and on this 2-core machine under load two
    threads made it 2-5x slower (synchronisation); one thread also makes its sums' order, and so
    its result, the same on every machine."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def fit_body(
    frames: list[FitFrame], params: BodyFitParams | None = None, *, seed: int = 0, on_progress: ProgressCallback | None = None
) -> BodyFit:
    """Fit one shape and per-frame poses to the frames (time order); progress counts Adam iterations."""
    with _one_thread():
        return _fit_body(frames, params or BodyFitParams(), seed, on_progress)


def _fit_body(frames: list[FitFrame], params: BodyFitParams, seed: int, on_progress: ProgressCallback | None) -> BodyFit:
    import torch

    if len(frames) < params.min_frames:
        raise PpacapError(
            f"too few usable frames for a body fit: {len(frames)} < {params.min_frames} "
            "(each needs depth, actor pixels, calibration, a camera pose and a track)"
        )
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    torch.manual_seed(seed)
    chosen = list(range(0, len(frames), params.frame_step))
    if chosen[-1] != len(frames) - 1:
        chosen.append(len(frames) - 1)
    fitted = [frames[i] for i in chosen]
    warnings = []
    keypoint_frames = sum(1 for f in fitted if f.keypoint_weights.sum() > 0)
    if keypoint_frames < params.min_frames:
        warnings.append(f"only {keypoint_frames} of {len(fitted)} fitted frames have detected keypoints: the poses rest on depth alone")
    batch = _Batch.of(fitted)
    body = posable_body(params.vertex_spacing_m)
    problem = _Problem(body, params)
    average = torch.full((len(PHENOTYPES),), 0.5, dtype=torch.float64)
    count = len(fitted)
    total_steps = params.shape_iterations + params.pose_iterations * (1 + params.pose_rounds)
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        report_progress(on_progress, done, total_steps, "iterations", phase="fitting")

    with torch.enable_grad():
        normals, pelvis_height = body.reference_normals(average)
        translation = torch.tensor([[f.track_xy_m[0], f.track_xy_m[1], pelvis_height] for f in fitted], dtype=problem.dtype)
        yaw = torch.tensor(np.unwrap([f.track_yaw_rad for f in fitted]), dtype=problem.dtype)
        rotvecs = problem.prior.expand(count, -1, -1).clone()
        phenotypes = average.clone()
        timings["setup"] = time.perf_counter() - clock
        clock = time.perf_counter()
        # 1. The shape, with the poses of a few frames spread over the flight.
        few = np.unique(np.linspace(0, count - 1, min(params.shape_frames, count)).round().astype(int))
        sub = batch.take(torch.from_numpy(few))
        shape_t = translation[few].clone().requires_grad_(True)
        shape_yaw = yaw[few].clone().requires_grad_(True)
        shape_rot = rotvecs[few].clone().requires_grad_(True)
        phenotypes.requires_grad_(True)

        def shape_closure() -> dict:
            state = body.shape_state(phenotypes, normals).to(problem.dtype)
            terms = problem.terms(state, sub, shape_t, shape_yaw, shape_rot)
            terms["shape_prior"] = params.shape_prior_weight * ((phenotypes - 0.5) ** 2).sum()
            return terms

        lr = params.learning_rate
        groups = [(shape_t, 0.5), (shape_yaw, 1.0), (shape_rot, 1.0), (phenotypes, PHENOTYPE_STEP)]
        if params.shape_iterations:
            _adam(torch, problem, groups, params.shape_iterations, lr, _clamped(shape_closure, phenotypes), step)
        phenotypes = phenotypes.detach().clamp(0.0, 1.0)
        with torch.no_grad():
            translation[few], yaw[few], rotvecs[few] = shape_t.detach(), shape_yaw.detach(), shape_rot.detach()
        timings["shape"] = time.perf_counter() - clock
        clock = time.perf_counter()
        # 2. Every fitted frame's pose, the shape fixed.
        normals, ground = body.reference_normals(phenotypes)
        with torch.no_grad():
            state = body.shape_state(phenotypes, normals).to(problem.dtype)
        times_s = np.array([frames[i].stamp_ns / 1e9 for i in chosen])
        translation.requires_grad_(True)
        yaw.requires_grad_(True)
        rotvecs.requires_grad_(True)
        for round_ in range(1 + params.pose_rounds):
            if round_:
                with torch.no_grad():
                    xy, heading = smooth_path(
                        times_s, translation[:, :2].double().numpy(), yaw.double().numpy(), half_window_s=params.root_smoothing_s
                    )
                    translation[:, :2] = torch.from_numpy(xy).to(problem.dtype)
                    yaw[:] = torch.from_numpy(heading).to(problem.dtype)
                problem.forget_correspondences()
            terms = _adam(
                torch,
                problem,
                [(translation, 0.5), (yaw, 1.0), (rotvecs, 1.0)],
                params.pose_iterations,
                lr * (ROUND_STEP if round_ else 1.0),
                lambda: problem.terms(state, batch, translation, yaw, rotvecs),
                step,
            )
        timings["poses"] = time.perf_counter() - clock
    clock = time.perf_counter()
    shape = BodyShape(**{name: float(v) for name, v in zip(PHENOTYPES, phenotypes.tolist(), strict=True)})
    fitted_t, fitted_yaw, fitted_rot = (t.detach().double().numpy() for t in (translation, yaw, rotvecs))
    raw = _all_poses(frames, chosen, fitted_t, fitted_yaw, fitted_rot, ground_offset_m=ground)
    smooth_xy, smooth_yaw = smooth_path(times_s, fitted_t[:, :2], fitted_yaw, half_window_s=params.root_smoothing_s)
    smooth_t = np.column_stack([smooth_xy, fitted_t[:, 2]])
    poses = _all_poses(frames, chosen, smooth_t, smooth_yaw, fitted_rot, ground_offset_m=ground)
    for pose, alone in zip(poses, raw, strict=True):
        pose.world_from_recorded = pose.world_from_actor @ np.linalg.inv(alone.world_from_actor)
    if params.phase_pooling > 0:
        series = GaitSeries.fit(times_s, fitted_rot, half_window_s=params.phase_window_s, harmonics=params.phase_harmonics)
        stamps_s = np.array([pose.stamp_ns / 1e9 for pose in poses])
        pooled = pool_by_phase(series, stamps_s, np.stack([pose.rotvecs for pose in poses]), share=params.phase_pooling)
        for pose, rotvecs in zip(poses, pooled, strict=True):
            pose.rotvecs = rotvecs
    timings["finish"] = time.perf_counter() - clock
    return BodyFit(shape=shape, poses=poses, terms={k: float(v.detach()) for k, v in terms.items()}, seconds=timings, warnings=warnings)


def smooth_path(times_s: np.ndarray, xy_m: np.ndarray, yaw_rad: np.ndarray, *, half_window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A ground path (N, 2) and its unwrapped heading (N,) at times (N,), each value replaced by a
    local fit over the values within ``half_window_s`` (tricube weights): a walk is smooth, each
    frame's own estimate carries that frame's camera pose error.

    A local line cuts a curve's corners (on a circle of radius R walked at w rad/s by about
    R w^2 h^2 / 14: 4 mm on the circle scenario at h = 0.5 s); a local quadratic follows the curve
    but passes on more of each frame's error (0.72 of white noise's standard deviation at 5 Hz,
    against the line's 0.54). Each coordinate takes the one of the two with the lower estimated
    risk (Mallows' C_L, the noise estimated from the quadratic's residuals): the quadratic where the
    path is precise, the line where the frames' errors dominate. Where too few neighbours carry
    weight for a line, their mean; unchanged for 0 or < 3 values."""
    values = np.column_stack([xy_m, yaw_rad])
    if half_window_s <= 0 or len(times_s) < 3:
        return values[:, :2].copy(), values[:, 2].copy()
    dt = times_s[None, :] - times_s[:, None]  # (N, N): row i, each value's time after value i's
    w = tricube(dt, half_window_s)
    mean, line, quadratic = (_local_polynomial_kernel(dt / half_window_s, w, degree=d) for d in (0, 1, 2))
    line = np.where(np.isnan(line[:, :1]), mean, line)
    quadratic = np.where(np.isnan(quadratic[:, :1]), line, quadratic)
    by_line, by_quadratic = line @ values, quadratic @ values
    residual_dof = len(values) - 2 * np.trace(quadratic) + (quadratic**2).sum()
    noise_var = ((values - by_quadratic) ** 2).sum(0) / max(residual_dof, 1e-9)  # (3,)
    risk_line = ((values - by_line) ** 2).sum(0) + 2 * noise_var * np.trace(line)
    risk_quadratic = ((values - by_quadratic) ** 2).sum(0) + 2 * noise_var * np.trace(quadratic)
    fitted = np.where(risk_quadratic < risk_line, by_quadratic, by_line)
    return fitted[:, :2], fitted[:, 2]


def _local_polynomial_kernel(u: np.ndarray, w: np.ndarray, *, degree: int) -> np.ndarray:
    """The equivalent kernel (N, N) of a weighted local polynomial fit: row i holds the weights by
    which the fit at value i takes every value, for offsets ``u`` and weights ``w`` (N, N); rows too
    ill-conditioned for this degree are NaN."""
    powers = u[..., None] ** np.arange(degree + 1)  # (N, N, degree + 1)
    gram = np.einsum("ij,ija,ijb->iab", w, powers, powers)
    kernel = np.full(w.shape, np.nan)
    solvable = np.linalg.cond(gram) < 1e8
    if solvable.any():
        first = np.linalg.solve(gram[solvable], np.eye(degree + 1)[0][None, :, None].repeat(solvable.sum(), 0))[..., 0]
        kernel[solvable] = np.einsum("ia,ija,ij->ij", first, powers[solvable], w[solvable])
    return kernel


def _clamped(closure, phenotypes):
    """The closure, with the phenotypes projected back into [0, 1] before each evaluation."""
    import torch

    def run() -> dict:
        with torch.no_grad():
            phenotypes.clamp_(0.0, 1.0)
        return closure()

    return run


def _all_poses(frames: list[FitFrame], chosen: list[int], translation, yaw, rotvecs, *, ground_offset_m: float) -> list[FittedPose]:
    """A pose for every frame: the fitted ones as fitted, the others interpolated in time between them."""
    import roma
    import torch

    times = np.array([frames[i].stamp_ns for i in chosen], dtype=np.float64)
    poses = []
    for index, frame in enumerate(frames):
        k = int(np.searchsorted(chosen, index))
        if k < len(chosen) and chosen[k] == index:
            t, psi, rot, fitted = translation[k], yaw[k], rotvecs[k], True
        else:
            a, b = k - 1, k
            w = (frame.stamp_ns - times[a]) / max(times[b] - times[a], 1.0)
            t = (1 - w) * translation[a] + w * translation[b]
            psi = (1 - w) * yaw[a] + w * yaw[b]
            rot = roma.rotvec_slerp(
                torch.from_numpy(rotvecs[a]), torch.from_numpy(rotvecs[b]), torch.tensor(w, dtype=torch.float64)
            ).numpy()
            fitted = False
        world_from_actor = np.eye(4)
        world_from_actor[:3, :3] = [[math.cos(psi), -math.sin(psi), 0.0], [math.sin(psi), math.cos(psi), 0.0], [0.0, 0.0, 1.0]]
        world_from_actor[:3, 3] = t - np.array([0.0, 0.0, ground_offset_m])
        poses.append(FittedPose(frame.stamp_ns, world_from_actor, np.asarray(rot, dtype=np.float64).reshape(len(DRIVEN_BONES), 3), fitted))
    return poses
