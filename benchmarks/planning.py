"""Time of one Local_VP planning step: ppa-cuboid (5 faces) and ppa-mesh (30,000 patches); the live ppa-observed step.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The setting is the
paper's (R_safe = 8 m, T = 1 m, 0.02 m sub-steps) around a standing anny actor, from --starts
random feasible camera positions 8-12 m away; each figure is the median over the starts.
The baseline, measured in the same run with the same compiled objective, is the paper's fixed
schedule: T / 0.02 = 50 gradient sub-steps of 0.02 m, with the tangent step on the safety
sphere. ``*-gain-vs-fixed`` is the median ratio of the objective gained by ppacap's adaptive
step to that gained by the fixed schedule (1: the same improvement).

``ppa-observed-step-p50`` / ``-p99`` time the live planner as the plan stage runs it on a frame:
the actor's pixels from its box cut at its depth, the patches of the noisy 640x480 (d435) depth
view, and the plan, from --views random views 4-8 m from the standing actor (the live loop's
R_safe = 4 m); ``ppa-complete-step-*`` is ppa-complete's memory update from the frame (the
box's view of its patches) and its plan, the memory carried from view to view as in a flight;
``ppa-cuboid-live-step-*`` is the cuboid planner from the same views in the same run. ``observed-patches-1920x1080-stride1`` is the patches alone of one exact paper-camera
view, median of 10.

    python benchmarks/planning.py [--starts 300] [--views 300] [--objective front-cos]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import time

import numpy as np

from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import camera_pose
from ppacap.planning.coverage import CoverageMemory
from ppacap.planning.models import ActorPose, Patches, cuboid_patches, mesh_patches, observed_patches
from ppacap.planning.planners import ActorModel, Planner, PlanParams, plan_view, warm_up
from ppacap.planning.ppa import Objective, local_vp_step, ppa_value_and_gradient
from ppacap.reconstruction.fusion import segment_box
from ppacap.sim.body import BodyModel, body_model
from ppacap.sim.gait import standing_pose
from ppacap.sim.render import NoiseSampler, render

RADIUS_M, STEP_M, SUB_STEP_M, FLOOR_M = 8.0, 1.0, 0.02, 1.0
LIVE_RADIUS_M = 4.0
"""The live loop's R_safe: the safety module's 3.5 m plus the planner's 0.5 m margin."""


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}))


def standing_actor() -> tuple[np.ndarray, BodyModel, ActorPose]:
    """The default anny body standing at the origin: its posed vertices (V, 3), the model, and its ground pose."""
    body = body_model()
    vertices, _ = body.pose(standing_pose().rotvecs[None])
    return vertices[0], body, ActorPose(0.0, 0.0, 0.0, height_m=body.height_m)


def mesh_30k(seed: int = 0) -> tuple[Patches, ActorPose]:
    """30,000 patches spread over the standing anny body by area, with their triangles' normals."""
    vertices, body, pose = standing_actor()
    mesh = mesh_patches(vertices, body.triangles)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(mesh), size=30_000, p=mesh.areas_m2 / mesh.areas_m2.sum())
    jitter = rng.normal(scale=0.003, size=(30_000, 3))
    jitter -= np.einsum("ij,ij->i", jitter, mesh.normals[chosen])[:, None] * mesh.normals[chosen]  # stay in the plane
    patches = Patches(mesh.centres_m[chosen] + jitter, mesh.normals[chosen], np.full(30_000, mesh.areas_m2.sum() / 30_000))
    return patches, pose


def starts(count: int, seed: int, *, radius_m: float = RADIUS_M) -> np.ndarray:
    rng = np.random.default_rng(seed)
    azimuth = rng.uniform(-math.pi, math.pi, count)
    elevation = rng.uniform(0.15, 0.9, count)
    distance = rng.uniform(radius_m, radius_m + 4.0, count)
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1) * distance[:, None]


def fixed_schedule(start: np.ndarray, patches: Patches, pose: ActorPose, objective: Objective) -> float:
    """The paper's loop: 50 normalized-gradient sub-steps of 0.02 m, tangent on the sphere."""
    p = start.copy()
    for _ in range(int(STEP_M / SUB_STEP_M)):
        _, g = ppa_value_and_gradient(p, patches, look_at_m=pose.look_at_m, objective=objective)
        e = p - pose.ground_m
        if np.linalg.norm(e) <= RADIUS_M * (1 + 1e-9) and g @ e < 0:
            g = g - (g @ e) / (e @ e) * e
        norm = np.linalg.norm(g)
        if norm == 0:
            break
        q = p + SUB_STEP_M * g / norm
        e = q - pose.ground_m
        if np.linalg.norm(e) < RADIUS_M:
            q = pose.ground_m + e * RADIUS_M / np.linalg.norm(e)
        q[2] = max(q[2], FLOOR_M)
        p = q
    return ppa_value_and_gradient(p, patches, look_at_m=pose.look_at_m, objective=objective)[0]


def measure(name: str, patches: Patches, pose: ActorPose, positions: np.ndarray, objective: Objective, unit: str) -> None:
    scale = 1e6 if unit == "us" else 1e3
    step_from = functools.partial(
        local_vp_step, look_at_m=pose.look_at_m, anchor_m=pose.ground_m, safe_radius_m=RADIUS_M, min_altitude_m=FLOOR_M,
        max_step_m=STEP_M, min_sub_step_m=SUB_STEP_M, objective=objective,
    )  # fmt: skip
    step_from(positions[0], patches)  # compile or load the kernels
    adaptive, fixed, gains, evaluations = [], [], [], []
    for start in positions:
        t0 = time.perf_counter()
        step = step_from(start, patches)
        t1 = time.perf_counter()
        fixed_value = fixed_schedule(start, patches, pose, objective)
        t2 = time.perf_counter()
        adaptive.append((t1 - t0) * scale)
        fixed.append((t2 - t1) * scale)
        evaluations.append(step.evaluations)
        if fixed_value - step.value_before > 1e-12:
            gains.append((step.value_after - step.value_before) / (fixed_value - step.value_before))
    emit(name, statistics.median(adaptive), unit)
    emit(f"{name}-fixed-substeps", statistics.median(fixed), unit)
    emit(f"{name}-evaluations", statistics.median(evaluations), "count")
    emit(f"{name}-gain-vs-fixed", statistics.median(gains) if gains else float("nan"), "ratio")


def measure_live(views: int, objective: Objective, seed: int) -> None:
    """p50 and p99 of ppa-observed (box pixels, patches, plan) and of ppa-cuboid on the same noisy d435 views."""
    vertices, body, pose = standing_actor()
    spec = CameraPreset.D435.spec()
    assert spec.noise is not None, "the d435 preset models stereo depth noise"
    noise = NoiseSampler(spec.noise, (spec.height_px, spec.width_px), seed)
    live = PlanParams(safe_radius_m=LIVE_RADIUS_M, max_step_m=STEP_M, objective=objective)
    observed_params, cuboid_params, complete_params = (
        live.model_copy(update={"planner": p}) for p in (Planner.PPA_OBSERVED, Planner.PPA_CUBOID, Planner.PPA_COMPLETE)
    )
    warm_up(observed_params)
    memory = CoverageMemory(complete_params.coverage, height_m=pose.height_m, reference_m=LIVE_RADIUS_M)
    observed, cuboid, complete = [], [], []
    for index, start in enumerate(starts(views, seed, radius_m=LIVE_RADIUS_M)):
        world_from_camera = camera_pose(start, pose.look_at_m)
        view = render(spec, world_from_camera, vertices, body.triangles, body.vertex_colors)
        depth_m = noise.apply(view.depth_m, spec.focal_px)
        rows, cols = np.flatnonzero(view.mask.any(axis=1)), np.flatnonzero(view.mask.any(axis=0))
        box = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)  # a perfect detector's box
        t0 = time.perf_counter()
        mask = segment_box(depth_m, box, tolerance_m=live.box_depth_tolerance_m)
        patches = observed_patches(depth_m, mask, spec.intrinsics, world_from_camera, stride=live.mesh_stride)
        plan_view(start, ActorModel(pose, observed=patches), observed_params, camera=spec)
        t1 = time.perf_counter()
        plan_view(start, ActorModel(pose), cuboid_params, camera=spec)
        t2 = time.perf_counter()
        memory.observe(index * 66_666_667, pose, world_from_camera, spec.intrinsics, box)
        plan_view(start, ActorModel(pose, lacking=memory.weighted_patches(pose)), complete_params, camera=spec)
        t3 = time.perf_counter()
        observed.append((t1 - t0) * 1e3)
        cuboid.append((t2 - t1) * 1e3)
        complete.append((t3 - t2) * 1e3)
    for name, times in (("ppa-observed-step", observed), ("ppa-cuboid-live-step", cuboid), ("ppa-complete-step", complete)):
        p50, p99 = np.percentile(times, [50, 99])
        emit(f"{name}-p50", float(p50), "ms")
        emit(f"{name}-p99", float(p99), "ms")


def measure_paper_patches(seed: int) -> None:
    """The patches of one exact 1920x1080 view at stride 1, 8 m from the standing actor: median of 10."""
    vertices, body, pose = standing_actor()
    spec = CameraPreset.PAPER.spec()
    start = starts(1, seed)[0]
    world_from_camera = camera_pose(start, pose.look_at_m)
    view = render(spec, world_from_camera, vertices, body.triangles, body.vertex_colors)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        observed_patches(view.depth_m, view.mask, spec.intrinsics, world_from_camera, stride=1)
        times.append((time.perf_counter() - t0) * 1e3)
    emit("observed-patches-1920x1080-stride1", statistics.median(times), "ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=300, help="random start positions per figure")
    parser.add_argument("--objective", type=Objective, default=Objective.FRONT_COS, help="PPA term")
    parser.add_argument("--views", type=int, default=300, help="rendered d435 views for the live figures")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    positions = starts(args.starts, args.seed)
    patches, pose = mesh_30k(args.seed)
    measure("ppa-cuboid-step", cuboid_patches(pose), pose, positions, args.objective, "us")
    measure("ppa-mesh-step", patches, pose, positions[: max(1, args.starts // 3)], args.objective, "ms")
    measure_live(args.views, args.objective, args.seed)
    measure_paper_patches(args.seed)


if __name__ == "__main__":
    main()
