"""Time of one Local_VP planning step: ppa-cuboid (5 faces) and ppa-mesh (30,000 patches).

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The setting is the
paper's (R_safe = 8 m, T = 1 m, 0.02 m sub-steps) around a standing anny actor, from --starts
random feasible camera positions 8-12 m away; each figure is the median over the starts.
The baseline, measured in the same run with the same compiled objective, is the paper's fixed
schedule: T / 0.02 = 50 gradient sub-steps of 0.02 m, with the tangent step on the safety
sphere. ``*-gain-vs-fixed`` is the median ratio of the objective gained by ppacap's adaptive
step to that gained by the fixed schedule (1: the same improvement).

    python benchmarks/planning.py [--starts 300] [--objective front-cos]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import time

import numpy as np

from ppacap.planning.models import ActorPose, Patches, cuboid_patches, mesh_patches
from ppacap.planning.ppa import Objective, local_vp_step, ppa_value_and_gradient
from ppacap.sim.body import body_model
from ppacap.sim.gait import standing_pose

RADIUS_M, STEP_M, SUB_STEP_M, FLOOR_M = 8.0, 1.0, 0.02, 1.0


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}))


def mesh_30k(seed: int = 0) -> tuple[Patches, ActorPose]:
    """30,000 patches spread over the standing anny body by area, with their triangles' normals."""
    body = body_model()
    vertices, _ = body.pose(standing_pose().rotvecs[None])
    mesh = mesh_patches(vertices[0], body.triangles)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(mesh), size=30_000, p=mesh.areas_m2 / mesh.areas_m2.sum())
    jitter = rng.normal(scale=0.003, size=(30_000, 3))
    jitter -= np.einsum("ij,ij->i", jitter, mesh.normals[chosen])[:, None] * mesh.normals[chosen]  # stay in the plane
    patches = Patches(mesh.centres_m[chosen] + jitter, mesh.normals[chosen], np.full(30_000, mesh.areas_m2.sum() / 30_000))
    return patches, ActorPose(0.0, 0.0, 0.0, height_m=body.height_m)


def starts(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    azimuth = rng.uniform(-math.pi, math.pi, count)
    elevation = rng.uniform(0.15, 0.9, count)
    distance = rng.uniform(RADIUS_M, RADIUS_M + 4.0, count)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=300, help="random start positions per figure")
    parser.add_argument("--objective", type=Objective, default=Objective.FRONT_COS, help="PPA term")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    positions = starts(args.starts, args.seed)
    patches, pose = mesh_30k(args.seed)
    measure("ppa-cuboid-step", cuboid_patches(pose), pose, positions, args.objective, "us")
    measure("ppa-mesh-step", patches, pose, positions[: max(1, args.starts // 3)], args.objective, "ms")


if __name__ == "__main__":
    main()
