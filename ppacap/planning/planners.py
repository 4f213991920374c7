"""The planners behind one interface: camera position + actor model -> next view + diagnostics.

Each planner is one entry of ``PLANNERS`` (its function, what it needs of the actor, the
parameters it reads, whether the live loop may fly it); ``plan_view`` makes the checks they
share and dispatches. Every planner works on the camera position; the orientation follows from the look-at rule
(the camera aims at the actor's centre). Constraints, for a start that satisfies them:
displacement <= T (``max_step_m``), distance to the actor's ground point >= R_safe (the safety
hemisphere) and altitude >= ``min_altitude_m``. A start that violates the safety or altitude
constraint gets a recovery move instead (outward and up, within T), never a plan inward.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum
from functools import cached_property

import numpy as np
from pydantic import Field

from ppacap.geometry.camera import CameraPreset, CameraSpec
from ppacap.geometry.metrics import PrismIndex, chamfer_mm, surface_samples
from ppacap.geometry.transforms import camera_pose
from ppacap.messages.ppacap import Constraint, PlanStatus
from ppacap.pipeline.stage import Params
from ppacap.planning.coverage import CoverageParams
from ppacap.planning.models import ActorPose, Patches, cuboid_patches
from ppacap.planning.ppa import ACTIVE_ALTITUDE, ACTIVE_SAFETY, DEFAULT_OBJECTIVE, Objective, StopReason, local_vp_step, ppa_values
from ppacap.sim.render import actor_points

_TOLERANCE = 1e-9
"""Relative slack of the constraint checks (floating-point rounding of the projections)."""


class Planner(str, Enum):
    NONE = "none"
    """Stay where the drone is."""
    GREEDY = "greedy"
    """Move along the line to the actor to the safety sphere, keeping the viewing direction."""
    PPA_CUBOID = "ppa-cuboid"
    """Local_VP on the cuboid built from the actor's ground-plane pose (the paper's method)."""
    PPA_MESH = "ppa-mesh"
    """Local_VP on the patches triangulated from the current depth view of the actor, its pixels from the simulator's mask."""
    PPA_OBSERVED = "ppa-observed"
    """ppa-mesh as a real flight can fly it: the actor's pixels are the detector's box cut to the actor's depth, not the mask."""
    PPA_COMPLETE = "ppa-complete"
    """PPA on patches of the actor, each weighted by what the flight has not yet observed of it (ppacap.planning.coverage):
    a goal over the safety sphere, then Local_VP near it."""
    ENUM_COVERAGE = "enum-coverage"
    """Upper bound on the other planners: the view in reach with the best coverage of the true mesh
    among shell candidates projected onto the feasible set and every other planner's end point, refined locally."""
    ENUM_CD = "enum-cd"
    """The same bound on the Chamfer distance to the true mesh (lowest)."""


class PlanParams(Params):
    """Parameters of the planners; the ``plan`` stage's options and cache key."""

    planner: Planner = Field(
        Planner.PPA_CUBOID, description="none, greedy, ppa-cuboid, ppa-mesh, ppa-observed, ppa-complete, enum-coverage or enum-cd"
    )
    objective: Objective = Field(
        DEFAULT_OBJECTIVE,
        description="PPA term: front-cos (back faces count 0), abs-cos (the paper's released code) or pixel-density (f^2 cos/d^2)",
    )
    safe_radius_m: float = Field(4.0, gt=0.0, description="R_safe: radius of the safety hemisphere around the actor's ground point")
    max_step_m: float = Field(1.0, gt=0.0, description="T: the longest move of one planning step")
    sub_step_m: float = Field(0.02, gt=0.0, description="Shortest optimizer sub-step; sub-steps adapt upward from it while they improve")
    min_altitude_m: float = Field(1.0, ge=0.0, description="The camera never plans below this height")
    max_evaluations: int = Field(64, ge=1, le=10000, description="Objective evaluations allowed per planning step")
    actor_height_m: float = Field(1.7, gt=0.3, le=2.5, description="Actor height for the cuboid when the input has none")
    mesh_stride: int = Field(2, ge=1, le=16, description="ppa-mesh, ppa-observed: use every n-th depth pixel of the actor")
    box_depth_tolerance_m: float = Field(
        0.5, gt=0.0, description="ppa-observed: keep the detection box's pixels this close to the actor's depth (the box's median)"
    )
    enum_directions: int = Field(32, ge=4, le=1000, description="enum-*: candidate directions on each shell around the drone")
    enum_shells: int = Field(2, ge=1, le=10, description="enum-*: candidate shells, at radii T, T/2, ... (plus the current view)")
    cd_samples: int = Field(20000, ge=100, description="enum-cd: points sampled on the true surface for the Chamfer distance")
    seed: int = Field(0, ge=0, description="Seed of the surface samples")
    camera_preset: CameraPreset = Field(
        CameraPreset.D435, description="Camera for enum-* renders and the pixel-density focal length, when the input has none"
    )
    coverage: CoverageParams = Field(CoverageParams(), description="ppa-complete: what it remembers of the actor and how much that counts")


class ActorNeed(str, Enum):
    """What a planner needs of the actor beyond its ground-plane pose (which gives the cuboid)."""

    OBSERVED = "observed"
    """Patches triangulated from the current depth view of the actor."""
    TRUTH = "truth"
    """The simulation's true mesh."""
    COVERAGE = "coverage"
    """What the flight has observed of the actor so far: a CoverageMemory the plan stage keeps from every frame's
    detection box (what a real flight has; the mask would credit views a detector missed)."""


class ActorPixels(str, Enum):
    """Where a planner that needs the observed patches finds the actor's pixels in the depth view."""

    MASK = "mask"
    """The simulator's actor mask (/actor/mask): exact, and only a simulation has it."""
    DETECTION = "detection"
    """The detector's box (/actor/detection), keeping the pixels near the actor's depth: what a real flight has."""


@dataclass(frozen=True)
class TruthMesh:
    """The actor's true surface (simulation): what the enumeration planners score views against."""

    vertices_m: np.ndarray
    triangles: np.ndarray

    @cached_property
    def prisms(self) -> PrismIndex:
        return PrismIndex(self.vertices_m, self.triangles)

    def samples(self, count: int, seed: int) -> np.ndarray:
        return surface_samples(self.vertices_m, self.triangles, count, seed=seed)


@dataclass(frozen=True)
class ActorModel:
    """What a planner may know of the actor: its ground pose, and optionally observed or true surfaces."""

    pose: ActorPose
    observed: Patches | None = None
    truth: TruthMesh | None = None
    lacking: Patches | None = None
    """ActorNeed.COVERAGE: the memory's patches at the actor's pose, weighted by what each still lacks."""


@dataclass(frozen=True)
class PlanResult:
    """A planned view (world frame) and why it is what it is."""

    planner: Planner
    status: PlanStatus
    reason: str
    position_m: np.ndarray
    look_at_m: np.ndarray
    value_before: float = 0.0
    value_after: float = 0.0
    objective: str = ""
    iterations: int = 0
    active: tuple[Constraint, ...] = field(default_factory=tuple)

    @property
    def world_from_camera(self) -> np.ndarray:
        """4x4 pose of the optical camera at the planned position, aimed at the look-at point."""
        return camera_pose(self.position_m, self.look_at_m)


@dataclass(frozen=True)
class _Bounds:
    start_m: np.ndarray
    anchor_m: np.ndarray
    radius_m: float
    min_z_m: float
    max_step_m: float

    def distance_m(self, q: np.ndarray) -> float:
        return float(np.linalg.norm(q - self.anchor_m))

    def violations(self, q: np.ndarray) -> list[str]:
        out = []
        if np.linalg.norm(q - self.start_m) > self.max_step_m * (1 + _TOLERANCE) + 1e-12:
            out.append("step")
        if self.distance_m(q) < self.radius_m * (1 - _TOLERANCE):
            out.append("safety")
        if q[2] < self.min_z_m - 1e-9:
            out.append("altitude")
        return out

    def active(self, q: np.ndarray) -> tuple[Constraint, ...]:
        found = []
        if np.linalg.norm(q - self.start_m) >= self.max_step_m * (1 - 1e-6):
            found.append(Constraint.STEP)
        if self.distance_m(q) <= self.radius_m * (1 + 1e-6):
            found.append(Constraint.SAFETY)
        if q[2] <= self.min_z_m + 1e-6:
            found.append(Constraint.MIN_ALTITUDE)
        return tuple(found)

    def clamp(self, q: np.ndarray) -> np.ndarray:
        """q pulled back into the step ball, then out of the sphere and up to the floor."""
        q = np.array(q, dtype=float)
        for _ in range(4):
            step = q - self.start_m
            length = np.linalg.norm(step)
            if length > self.max_step_m:
                q = self.start_m + step * (self.max_step_m / length)
            e = q - self.anchor_m
            distance = np.linalg.norm(e)
            if 0 < distance < self.radius_m:
                q = self.anchor_m + e * (self.radius_m / distance)
            q[2] = max(q[2], self.min_z_m)
        return q

    def recovery(self) -> np.ndarray:
        """Out of the sphere (along the ray from the anchor, horizontally where that ray points
        down), then up to the floor, within T. Neither move brings the drone closer to the
        anchor: below the anchor's height it climbs along the sphere's tangent.
        """
        e = self.start_m - self.anchor_m
        distance = np.linalg.norm(e)
        up = np.array([0.0, 0.0, 1.0])
        radial = e / distance if distance > 0 else up
        out = radial if radial[2] >= 0 else np.array([radial[0], radial[1], 0.0])  # never out and down
        out = out / np.linalg.norm(out) if np.linalg.norm(out) > 1e-12 else np.array([1.0, 0.0, 0.0])
        if distance < self.radius_m:
            along = e @ out  # the distance grows all the way along `out`, as along >= 0
            moved = min(-along + math.sqrt(along * along - distance * distance + self.radius_m**2), self.max_step_m) * out
        else:
            moved = np.zeros(3)
        climb = up - min(up @ radial, 0.0) * radial
        rate = climb[2]
        if self.start_m[2] + moved[2] >= self.min_z_m or rate <= 1e-12:
            return self.start_m + moved
        # The longest climb c with |moved + c * climb| <= T, and the one that reaches the floor.
        a, b = climb @ climb, moved @ climb
        reach = (-b + math.sqrt(max(b * b - a * (moved @ moved - self.max_step_m**2), 0.0))) / a
        needed = (self.min_z_m - self.start_m[2] - moved[2]) / rate
        return self.start_m + moved + max(min(reach, needed), 0.0) * climb


def _hold(planner: Planner, position: np.ndarray, look_at: np.ndarray, reason: str) -> PlanResult:
    return PlanResult(planner, PlanStatus.HOLD, reason, position.copy(), look_at.copy())


def fibonacci_directions(count: int) -> np.ndarray:
    """``count`` unit vectors (count, 3) spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    azimuth = math.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(azimuth), r * np.sin(azimuth), z], axis=1)


def warm_up(params: PlanParams) -> None:
    """Plan once for a standing actor (its cuboid's faces standing in for observed and coverage patches), so numba
    loads (or compiles) the kernels now, not on the first live frame (about 0.6 s)."""
    pose = ActorPose(0.0, 0.0, 0.0)
    plan_view(np.array([6.0, 0.0, 2.0]), ActorModel(pose, observed=cuboid_patches(pose), lacking=cuboid_patches(pose)), params)


def plan_view(drone_m: np.ndarray, actor: ActorModel, params: PlanParams, *, camera: CameraSpec | None = None) -> PlanResult:
    """The next view for a camera at ``drone_m`` (3,), world frame.

    Never raises on bad numbers: non-finite input, no patches or a camera at the actor's centre
    give a HOLD with the reason.
    """
    planner = params.planner
    start = np.asarray(drone_m, dtype=float).reshape(3)
    pose = actor.pose
    if not (np.all(np.isfinite(start)) and pose.is_finite()):
        fallback = start if np.all(np.isfinite(start)) else np.zeros(3)
        return _hold(planner, fallback, fallback, "non-finite drone or actor state")
    look_at = pose.look_at_m
    if np.linalg.norm(start - look_at) < 1e-6:
        return _hold(planner, start, look_at, "camera at the actor's centre: no viewing direction")
    bounds = _Bounds(start, pose.ground_m, params.safe_radius_m, params.min_altitude_m, params.max_step_m)
    spec = PLANNERS[planner]
    camera = camera if camera is not None else params.camera_preset.spec()
    if not spec.moves:
        return spec.plan(start, actor, params, bounds, camera)
    if bounds.violations(start):
        q = bounds.recovery()
        where = "inside the safety radius" if "safety" in bounds.violations(start) else "below the altitude floor"
        return PlanResult(planner, PlanStatus.RECOVERY, f"{where}: moving out", q, look_at, active=bounds.active(q))
    result = spec.plan(start, actor, params, bounds, camera)
    problems = bounds.violations(result.position_m) if np.all(np.isfinite(result.position_m)) else ["non-finite"]
    if problems:
        return _hold(planner, start, look_at, f"planned view failed the {', '.join(problems)} check")
    return result


def _greedy(start: np.ndarray, actor: ActorModel, params: PlanParams, bounds: _Bounds, camera: CameraSpec) -> PlanResult:
    look_at = actor.pose.look_at_m
    e = start - bounds.anchor_m
    distance = float(np.linalg.norm(e))
    move = max(min(distance - bounds.radius_m, bounds.max_step_m), 0.0)
    q = bounds.clamp(start - move * e / distance)
    reason = "on the safety sphere" if move < bounds.max_step_m else "towards the safety sphere"
    return PlanResult(Planner.GREEDY, PlanStatus.PLANNED, reason, q, look_at, active=bounds.active(q))


def _local_vp(start: np.ndarray, actor: ActorModel, params: PlanParams, bounds: _Bounds, camera: CameraSpec) -> PlanResult:
    planner = params.planner
    if planner is Planner.PPA_CUBOID:
        patches = cuboid_patches(actor.pose)
    else:
        given, what = (actor.lacking, "coverage") if planner is Planner.PPA_COMPLETE else (actor.observed, "observed actor")
        if given is None or len(given) == 0:
            return _hold(planner, start, actor.pose.look_at_m, f"no {what} patches")
        patches = given
    if not patches.is_finite():
        return _hold(planner, start, actor.pose.look_at_m, "non-finite actor patches")
    step = local_vp_step(
        start,
        patches,
        look_at_m=actor.pose.look_at_m,
        anchor_m=bounds.anchor_m,
        safe_radius_m=bounds.radius_m,
        min_altitude_m=bounds.min_z_m,
        max_step_m=bounds.max_step_m,
        min_sub_step_m=params.sub_step_m,
        objective=params.objective,
        focal_px=camera.focal_px,
        max_evaluations=params.max_evaluations,
    )
    active = set(bounds.active(step.position_m))
    active |= {Constraint.SAFETY} if step.active & ACTIVE_SAFETY else set()
    active |= {Constraint.MIN_ALTITUDE} if step.active & ACTIVE_ALTITUDE else set()
    reasons = {
        StopReason.BUDGET: "step budget used",
        StopReason.CONVERGED: "objective stopped improving",
        StopReason.STATIONARY: "stationary point",
        StopReason.MAX_EVALUATIONS: "evaluation limit reached",
    }
    return PlanResult(
        planner,
        PlanStatus.PLANNED,
        reasons[step.reason],
        step.position_m,
        actor.pose.look_at_m,
        value_before=step.value_before,
        value_after=step.value_after,
        objective=params.objective.value,
        iterations=step.evaluations,
        active=tuple(sorted(active)),
    )


GOAL_AZIMUTHS = 24
"""ppa-complete: the directions around the actor it weighs as the next goal, at each of its elevations."""
GOAL_ELEVATIONS_RAD = (math.radians(15.0), math.radians(30.0), math.radians(45.0))
"""ppa-complete: the goals' elevations on the safety sphere, besides the camera's own height."""
TRAVEL_SCALE_M = 10.0
"""ppa-complete: a goal this far away over the sphere must be worth twice the objective of one here."""
MAX_ELEVATION_RAD = GOAL_ELEVATIONS_RAD[-1]
"""ppa-complete: the highest the camera climbs, as seen from the actor's ground point. Once every
side is seen only the top lacks, and the exact-gradient step would take the camera over the actor,
where a person shrinks to a head and shoulders too small to detect."""


def _complete(start: np.ndarray, actor: ActorModel, params: PlanParams, bounds: _Bounds, camera: CameraSpec) -> PlanResult:
    """Head over the safety sphere for the view with the most lack-weighted PPA, then Local_VP near it.

    A back-facing patch gives no pixels, so the lack-weighted objective has no gradient towards the
    patches beyond the horizon: a purely local ascent settles where the last visible lacking patch
    saturates. The goal is chosen among GOAL_AZIMUTHS directions around the actor at the camera's
    height and at GOAL_ELEVATIONS_RAD, each on the safety sphere (PPA grows as the camera nears, so
    its optimum lies there), discounted by the way to it. The camera heads for the point 0.9 T of arc
    along the way on the sphere (the move clamped to T: off the sphere it first closes in, as the
    actor walks away); within T of the goal, or where that move is not feasible, the exact-gradient
    step takes over, kept below MAX_ELEVATION_RAD.
    """
    patches = actor.lacking
    look_at = actor.pose.look_at_m
    if patches is None or len(patches) == 0:
        return _hold(Planner.PPA_COMPLETE, start, look_at, "no coverage patches")
    if not patches.is_finite():
        return _hold(Planner.PPA_COMPLETE, start, look_at, "non-finite coverage patches")
    e = start - bounds.anchor_m
    range_m, radius = float(np.linalg.norm(e)), bounds.radius_m
    value = functools.partial(ppa_values, patches=patches, look_at_m=look_at, objective=params.objective, focal_px=camera.focal_px)
    if np.hypot(e[0], e[1]) < 1e-6:  # straight above the actor: every direction is the same way around
        return _below_elevation_cap(_local_vp(start, actor, params, bounds, camera), bounds, value)
    azimuth, elevation = math.atan2(e[1], e[0]), math.asin(e[2] / range_m)
    own = math.asin(e[2] / radius) if abs(e[2]) < radius else elevation  # the camera's height, on the sphere
    floor = math.asin(float(np.clip((bounds.min_z_m - bounds.anchor_m[2]) / radius, -1.0, 1.0)))
    elevations = np.array([own, *(el for el in GOAL_ELEVATIONS_RAD if el >= floor)])
    turns = np.arange(GOAL_AZIMUTHS) * (2 * math.pi / GOAL_AZIMUTHS)
    turns = np.where(turns > math.pi, turns - 2 * math.pi, turns)  # signed, counter-clockwise positive
    turn, rise = (grid.ravel() for grid in np.meshgrid(turns, elevations - elevation))
    goals = _on_sphere(bounds.anchor_m, radius, azimuth + turn, elevation + rise)
    arc = radius * np.hypot(np.cos(np.minimum(elevation, elevation + rise)) * turn, rise)  # a bound: the way's widest circle
    travel = arc + abs(range_m - radius)
    best = int(np.argmax(value(goals) / (1.0 + travel / TRAVEL_SCALE_M)))
    if np.linalg.norm(goals[best] - start) <= bounds.max_step_m:
        return _below_elevation_cap(_local_vp(start, actor, params, bounds, camera), bounds, value)
    way = 0.9 * bounds.max_step_m
    f = 1.0 if arc[best] <= way else way / arc[best]  # no arc (straight in to the sphere): all the way, clamped to T
    q = bounds.clamp(_on_sphere(bounds.anchor_m, radius, azimuth + f * turn[best], elevation + f * rise[best]))
    if bounds.violations(q):
        return _below_elevation_cap(_local_vp(start, actor, params, bounds, camera), bounds, value)
    before, after = value(np.stack([start, q]))
    height = bounds.anchor_m[2] + radius * math.sin(elevation + rise[best])
    reason = f"heading {math.degrees(turn[best]):+.0f} deg around the actor, to {height:.1f} m, for what it lacks"
    return PlanResult(
        Planner.PPA_COMPLETE, PlanStatus.PLANNED, reason, q, look_at, value_before=float(before), value_after=float(after),
        objective=params.objective.value, iterations=len(goals), active=bounds.active(q),
    )  # fmt: skip


def _elevation_rad(q: np.ndarray, anchor_m: np.ndarray) -> float:
    e = q - anchor_m
    return math.atan2(e[2], math.hypot(e[0], e[1]))


def _below_elevation_cap(result: PlanResult, bounds: _Bounds, value: Callable[[np.ndarray], np.ndarray]) -> PlanResult:
    """A ppa-complete step that climbed above MAX_ELEVATION_RAD brought down to it: the planned
    point at its range and azimuth on the cap's cone, pulled back into the step ball and out of
    the sphere; where that still breaks a limit or climbs above both the cap and the camera, the camera stays."""
    q = result.position_m
    if result.status is not PlanStatus.PLANNED or _elevation_rad(q, bounds.anchor_m) <= MAX_ELEVATION_RAD + 1e-9:
        return result
    e = q - bounds.anchor_m
    horizontal = math.hypot(e[0], e[1])
    toward = bounds.start_m - bounds.anchor_m if horizontal < 1e-9 else e
    azimuth = math.atan2(toward[1], toward[0])
    capped = bounds.clamp(_on_sphere(bounds.anchor_m, float(np.linalg.norm(e)), azimuth, MAX_ELEVATION_RAD))
    ceiling = max(MAX_ELEVATION_RAD, _elevation_rad(bounds.start_m, bounds.anchor_m)) + 1e-9
    fits = _elevation_rad(capped, bounds.anchor_m) <= ceiling and not bounds.violations(capped)
    q = capped if fits else bounds.start_m.copy()
    reason = f"{result.reason}; kept below {math.degrees(MAX_ELEVATION_RAD):.0f} deg elevation"
    return replace(result, reason=reason, position_m=q, value_after=float(value(q[None])[0]), active=bounds.active(q))


def _on_sphere(centre_m: np.ndarray, radius_m: float, azimuth_rad: np.ndarray | float, elevation_rad: np.ndarray | float) -> np.ndarray:
    """Points (K, 3), or (3,) for scalars, at these azimuths and elevations on the sphere."""
    ce = np.cos(elevation_rad)
    offset = np.stack([ce * np.cos(azimuth_rad), ce * np.sin(azimuth_rad), np.sin(elevation_rad) * np.ones_like(ce)], axis=-1)
    return centre_m + radius_m * offset


def enumeration_candidates(start: np.ndarray, params: PlanParams) -> np.ndarray:
    """The current position, then ``enum_directions`` points on each shell of radius T, T/2, ..."""
    directions = fibonacci_directions(params.enum_directions)
    shells = [params.max_step_m / (i + 1) for i in range(params.enum_shells)]
    return np.concatenate([start[None], *(start + radius * directions for radius in shells)])


REFINE_ROUNDS = 3
"""Rounds of the enumerations' local pattern search (axis steps of T/4, T/8, T/16 on the true metric)."""


def _realizable_end_points(
    start: np.ndarray, actor: ActorModel, params: PlanParams, bounds: _Bounds, camera: CameraSpec
) -> list[np.ndarray]:
    """Where every planner that needs no truth would go from here (each PPA objective), so the bound includes them."""
    ends = []
    for planner, spec in PLANNERS.items():
        given = {ActorNeed.OBSERVED: actor.observed, ActorNeed.COVERAGE: actor.lacking}
        if ActorNeed.TRUTH in spec.needs or not spec.moves or any(given[need] is None for need in spec.needs):
            continue
        for objective in Objective if "objective" in spec.params else (params.objective,):
            result = spec.plan(start, actor, params.model_copy(update={"planner": planner, "objective": objective}), bounds, camera)
            ends.append(result.position_m)
    return ends


def _enumerate(start: np.ndarray, actor: ActorModel, params: PlanParams, bounds: _Bounds, camera: CameraSpec) -> PlanResult:
    """The best view in reach on the true metric: the current view, the shell candidates moved onto
    the feasible set (not dropped), every other planner's end point, and the ends of a local pattern
    search on each metric (coverage, Chamfer distance), so either enumeration bounds the other too."""
    planner = params.planner
    look_at = actor.pose.look_at_m
    truth = actor.truth
    if truth is None:
        return _hold(planner, start, look_at, f"{planner.value} needs the ground-truth mesh")
    rays = camera.rays_camera()
    reference = truth.samples(params.cd_samples, params.seed)
    seen: dict[bytes, tuple[float, float]] = {}

    def metrics(q: np.ndarray) -> tuple[float, float]:
        """(coverage, -Chamfer distance in mm) of the exact view from q: both larger-is-better."""
        key = q.tobytes()
        if key not in seen:
            points, _ = actor_points(camera, camera_pose(q, look_at), truth.vertices_m, truth.triangles, rays_camera=rays)
            seen[key] = (float((truth.prisms.counts(points) > 0).mean()), -chamfer_mm(points, reference))
        return seen[key]

    shells = [bounds.clamp(q) for q in enumeration_candidates(start, params)[1:]]
    candidates = [q for q in [start, *shells, *_realizable_end_points(start, actor, params, bounds, camera)] if not bounds.violations(q)]
    by_metric = (lambda q: metrics(q)[0], lambda q: metrics(q)[1])
    ends = [_pattern_search(max(candidates, key=value), value, bounds, params.max_step_m) for value in by_metric]
    own = 0 if planner is Planner.ENUM_COVERAGE else 1
    q = max([*candidates, *ends], key=by_metric[own])
    value_before, value = metrics(start)[own], metrics(q)[own]
    name = "coverage" if planner is Planner.ENUM_COVERAGE else "-chamfer-mm"
    reason = "current view is the best candidate" if value == value_before else f"best of {len(seen)} views on the true mesh"
    return PlanResult(
        planner, PlanStatus.PLANNED, reason, q, look_at,
        value_before=value_before, value_after=value, objective=name,
        iterations=len(seen), active=bounds.active(q),
    )  # fmt: skip


def _pattern_search(q: np.ndarray, value: Callable[[np.ndarray], float], bounds: _Bounds, max_step_m: float) -> np.ndarray:
    """Axis steps of T/4, T/8, T/16 (projected onto the feasible set) from q, each taken when it improves ``value``."""
    best, best_value = q, value(q)
    for round_index in range(REFINE_ROUNDS):
        h = max_step_m / 2 ** (round_index + 2)
        for axis in np.concatenate([np.eye(3), -np.eye(3)]):
            trial = bounds.clamp(best + h * axis)
            if not bounds.violations(trial) and value(trial) > best_value:
                best, best_value = trial, value(trial)
    return best


PlanFunction = Callable[[np.ndarray, ActorModel, PlanParams, _Bounds, CameraSpec], PlanResult]
"""A planner: start (3,), actor model, parameters, constraints and camera -> planned view."""


@dataclass(frozen=True)
class PlannerSpec:
    """One planner (its description is the Planner member's): what it runs, needs and reads, and where it may run."""

    plan: PlanFunction
    needs: frozenset[ActorNeed] = frozenset()
    params: tuple[str, ...] = ()
    """The PlanParams fields it reads beyond the constraints (SHARED_PARAMS)."""
    live: bool = False
    """``ppacap fly`` may fly it: it needs nothing a real flight lacks and plans within a frame."""
    pixels: ActorPixels = ActorPixels.MASK
    """With ActorNeed.OBSERVED: where the plan stage finds the actor's pixels of the depth view."""
    moves: bool = True
    """False for a planner that never moves (no recovery out of the safety radius either)."""


SHARED_PARAMS = ("planner", "safe_radius_m", "max_step_m", "min_altitude_m", "actor_height_m")
"""The PlanParams fields every planner lives under: the choice and the constraints."""


def _stay(start: np.ndarray, actor: ActorModel, params: PlanParams, bounds: _Bounds, camera: CameraSpec) -> PlanResult:
    return PlanResult(Planner.NONE, PlanStatus.PLANNED, "planner none stays", start.copy(), actor.pose.look_at_m)


_PPA = ("objective", "sub_step_m", "max_evaluations")
_ENUM = ("enum_directions", "enum_shells", "camera_preset", *_PPA, "cd_samples", "seed")
"""The enumerations score coverage and Chamfer distance alike and include the PPA planners' ends."""
PLANNERS: dict[Planner, PlannerSpec] = {
    Planner.NONE: PlannerSpec(_stay, live=True, moves=False),
    Planner.GREEDY: PlannerSpec(_greedy, live=True),
    Planner.PPA_CUBOID: PlannerSpec(_local_vp, params=(*_PPA, "camera_preset"), live=True),
    Planner.PPA_MESH: PlannerSpec(_local_vp, frozenset({ActorNeed.OBSERVED}), params=(*_PPA, "mesh_stride", "camera_preset")),
    Planner.PPA_OBSERVED: PlannerSpec(
        _local_vp,
        frozenset({ActorNeed.OBSERVED}),
        params=(*_PPA, "mesh_stride", "box_depth_tolerance_m", "camera_preset"),
        live=True,
        pixels=ActorPixels.DETECTION,
    ),
    Planner.PPA_COMPLETE: PlannerSpec(_complete, frozenset({ActorNeed.COVERAGE}), params=(*_PPA, "coverage", "camera_preset"), live=True),
    Planner.ENUM_COVERAGE: PlannerSpec(_enumerate, frozenset({ActorNeed.TRUTH, ActorNeed.OBSERVED}), params=(*_ENUM, *_PPA)),
    Planner.ENUM_CD: PlannerSpec(
        _enumerate, frozenset({ActorNeed.TRUTH, ActorNeed.OBSERVED}), params=(*_ENUM, *_PPA, "cd_samples", "seed")
    ),
}
"""Every planner, by name: adding one is an enum member and an entry here."""
