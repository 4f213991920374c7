"""The paper's simulation experiments (Sec. VI): PPA against reconstruction quality, and the planners.

The world is a standing anny actor at the origin (yaw 0) and a camera aimed at its centre from
views sampled uniformly in range, azimuth and elevation. Every view is rendered with exact depth
and scored with ``ppacap.geometry.metrics``: coverage of the true triangles, average points per covered
triangle, and the Chamfer distance to points sampled on the true surface. A planner experiment
is a grid of cells (view x planner x noise), each a pure function of its parameters, so cells
run the same on a local process pool or on a Dask cluster.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum

import numpy as np
from pydantic import Field, NonNegativeInt, field_validator

from ppacap.evaluation.scoring import check_body_names
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.metrics import PrismIndex, chamfer_mm, surface_samples
from ppacap.geometry.transforms import camera_pose
from ppacap.pipeline.runner import ProgressCallback
from ppacap.pipeline.stage import Params
from ppacap.planning.models import ActorPose, cuboid_patches, mesh_patches, observed_patches
from ppacap.planning.planners import PLANNERS, ActorModel, ActorNeed, Planner, PlanParams, TruthMesh, plan_view
from ppacap.planning.ppa import Objective, ppa_values
from ppacap.sim.render import actor_points, render

NOISE_SIGMA = 0.5
"""The paper's sensitivity test: Gaussian noise on the actor position (m) and yaw (rad)."""
CD_SAMPLES = 20000


class Preset(str, Enum):
    PAPER = "paper"
    """The paper's setting: R_safe 8 m, T 1 m, a 90 degree 1920x1080 camera, views 8-12 m away."""
    D435 = "d435"
    """ppacap's flights: R_safe 4 m, T 1 m, the D435 at 640x480, views 4-8 m away."""
    QUICK = "quick"
    """For tests: the D435's 424x240 mode, R_safe 3 m, views 3-5 m away, few enumeration candidates."""


@dataclass(frozen=True)
class PresetSpec:
    camera: CameraPreset
    safe_radius_m: float
    max_step_m: float
    range_m: tuple[float, float]
    enum_directions: int


PRESETS = {
    Preset.PAPER: PresetSpec(CameraPreset.PAPER, 8.0, 1.0, (8.0, 12.0), 32),
    Preset.D435: PresetSpec(CameraPreset.D435, 4.0, 1.0, (4.0, 8.0), 32),
    Preset.QUICK: PresetSpec(CameraPreset.D435_424, 3.0, 1.0, (3.0, 5.0), 8),
}
ELEVATION_RAD = (math.radians(5.0), math.radians(60.0))


def sample_views(count: int, *, seed: int, range_m: tuple[float, float]) -> np.ndarray:
    """Camera positions (count, 3) uniform in range, azimuth and elevation around the actor's centre."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(*range_m, count)
    azimuth = rng.uniform(-math.pi, math.pi, count)
    elevation = rng.uniform(*ELEVATION_RAD, count)
    direction = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1)
    return r[:, None] * direction


class World:
    """The standing actor of the experiments and what it takes to score views of it."""

    def __init__(self, camera: CameraPreset, body: str = "average") -> None:
        from ppacap.sim.body import NAMED_SHAPES, body_model
        from ppacap.sim.gait import standing_pose

        self.body = body_model(NAMED_SHAPES[body])
        vertices, _ = self.body.pose(standing_pose().rotvecs[None])
        self.vertices_m, self.triangles = vertices[0], self.body.triangles
        self.pose = ActorPose(0.0, 0.0, 0.0, height_m=self.body.height_m)
        self.spec = camera.spec()
        self.rays = self.spec.rays_camera()
        self.truth = TruthMesh(self.vertices_m, self.triangles)
        self.prisms = PrismIndex(self.vertices_m, self.triangles)
        self.samples = surface_samples(self.vertices_m, self.triangles, CD_SAMPLES, seed=0)
        self.mesh = mesh_patches(self.vertices_m, self.triangles)

    def offset(self, view_m: np.ndarray) -> np.ndarray:
        """A view sampled around the actor's centre, in the world."""
        return self.pose.look_at_m + view_m

    def observe(self, eye_m: np.ndarray, target_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact-depth actor points (N, 3) and their triangle ids (N,) seen from eye aimed at target."""
        return actor_points(self.spec, camera_pose(eye_m, target_m), self.vertices_m, self.triangles, rays_camera=self.rays)

    def score(self, points_m: np.ndarray) -> dict:
        counts = self.prisms.counts(points_m)
        covered = counts > 0
        return {
            "coverage": float(covered.mean()),
            "pixels_per_triangle": float(counts[covered].mean()) if covered.any() else 0.0,
            "cd_mm": chamfer_mm(points_m, self.samples),
            "points": len(points_m),
        }


@functools.lru_cache(maxsize=4)
def world(camera: CameraPreset, body: str = "average") -> World:
    """One World per camera, body shape and process (building one poses the body and indexes its mesh)."""
    return World(camera, body)


def correlation_rows(views_m: np.ndarray, *, camera: CameraPreset, on_progress: ProgressCallback | None = None) -> list[dict]:
    """Per view: PPA over the visible mesh triangles and over the cuboid, for every objective
    variant (columns ``ppa_mesh_<variant>``, ``ppa_cuboid_<variant>``), and the view's coverage
    and average points per covered triangle."""
    w = world(camera)
    cuboid = cuboid_patches(w.pose)
    rows = []
    for index, view in enumerate(views_m):
        eye = w.offset(view)
        points, triangle_ids = w.observe(eye, w.pose.look_at_m)
        visible = np.unique(triangle_ids)
        seen = type(w.mesh)(w.mesh.centres_m[visible], w.mesh.normals[visible], w.mesh.areas_m2[visible])
        row = {"view": index, "x_m": float(eye[0]), "y_m": float(eye[1]), "z_m": float(eye[2]), "range_m": float(np.linalg.norm(view))}
        for objective in Objective:
            name = objective.value.replace("-", "_")
            ppa = functools.partial(ppa_values, look_at_m=w.pose.look_at_m, objective=objective, focal_px=w.spec.focal_px)
            row[f"ppa_mesh_{name}"] = float(ppa(eye[None], seen)[0]) if len(visible) else 0.0
            row[f"ppa_cuboid_{name}"] = float(ppa(eye[None], cuboid)[0])
        score = w.score(points)
        row["coverage"], row["pixels_per_triangle"] = score["coverage"], score["pixels_per_triangle"]
        rows.append(row)
        if on_progress is not None:
            on_progress(index + 1, len(views_m))
    return rows


class CorrelationParams(Params):
    """The views ``ppacap eval correlation`` samples and the camera that films them."""

    views: int = Field(100, ge=3, description="Views sampled uniformly in range, azimuth and elevation.")
    preset: Preset = Field(Preset.D435, description="Camera and view ranges: paper, d435 or quick.")
    seed: int = Field(0, ge=0, description="Seed of the sampled views.")


def spearman_table(rows: list[dict]) -> list[dict]:
    """Spearman correlation of each PPA variant, on the mesh and on the cuboid, with the views'
    coverage and points per covered triangle (rows of ``correlation_rows``)."""
    from scipy.stats import spearmanr

    table = []
    for objective in Objective:
        variant = objective.value.replace("-", "_")
        for model in ("mesh", "cuboid"):
            values = [r[f"ppa_{model}_{variant}"] for r in rows]
            table.append({
                "ppa": objective.value, "model": model,
                "spearman_coverage": float(spearmanr(values, [r["coverage"] for r in rows]).statistic),
                "spearman_pixels_per_triangle": float(spearmanr(values, [r["pixels_per_triangle"] for r in rows]).statistic),
            })  # fmt: skip
    return table


@dataclass(frozen=True)
class PlannerCell:
    """One cell of the planners experiment: everything its result depends on."""

    preset: Preset
    view: int
    view_m: tuple[float, float, float]
    planner: Planner
    noise: bool
    seed: int
    body: str = "average"


def planner_cell(cell: PlannerCell) -> dict:
    """Plan one step from the cell's view and score the view planned (a pure function of the cell).

    With noise, the planner sees the actor's position and yaw with N(0, 0.5) errors (the same
    draw for every planner at this view); it is scored against the true actor.
    """
    spec = PRESETS[cell.preset]
    w = world(spec.camera, cell.body)
    start = w.offset(np.asarray(cell.view_m))
    estimate = w.pose
    if cell.noise:
        dx, dy, dyaw = np.random.default_rng([cell.seed, cell.view]).normal(0.0, NOISE_SIGMA, 3)
        estimate = ActorPose(dx, dy, dyaw, height_m=w.pose.height_m)
    observed = None
    if ActorNeed.OBSERVED in PLANNERS[cell.planner].needs:
        view = render(w.spec, camera_pose(start, estimate.look_at_m), w.vertices_m, w.triangles, w.body.vertex_colors, rays_camera=w.rays)
        observed = observed_patches(view.depth_m, view.mask, w.spec.intrinsics, camera_pose(start, estimate.look_at_m))
    params = PlanParams(
        planner=cell.planner, safe_radius_m=spec.safe_radius_m, max_step_m=spec.max_step_m,
        enum_directions=spec.enum_directions, enum_shells=1, cd_samples=CD_SAMPLES, camera_preset=spec.camera,
    )  # fmt: skip
    result = plan_view(start, ActorModel(estimate, observed=observed, truth=w.truth), params, camera=w.spec)
    points, _ = w.observe(result.position_m, result.look_at_m)
    score = w.score(points)
    return {
        "preset": cell.preset.value,
        "body": cell.body,
        "seed": cell.seed,
        "view": cell.view,
        "planner": cell.planner.value,
        "noise": cell.noise,
        "coverage_pct": 100.0 * score["coverage"],
        "cd_mm": score["cd_mm"],
        "points": score["points"],
        "moved_m": float(np.linalg.norm(result.position_m - start)),
        "status": result.status.name,
    }


def planner_cells(
    preset: Preset, views: int, *, seed: int, body: str = "average", planners: Iterable[Planner] = tuple(Planner)
) -> list[PlannerCell]:
    """The cells of one (seed, body) slice of a sweep: views x planners x (without, with noise)."""
    positions = sample_views(views, seed=seed, range_m=PRESETS[preset].range_m)
    return [
        PlannerCell(preset, index, (float(position[0]), float(position[1]), float(position[2])), planner, noise, seed, body)
        for index, position in enumerate(positions)
        for planner in planners
        for noise in (False, True)
    ]


class PlannersParams(Params):
    """The sweep ``ppacap eval planners`` runs (presets, views, seeds, body shapes) and where its cells run."""

    views: int = Field(50, ge=1, description="Initial views sampled around the actor.")
    preset: Preset = Field(Preset.D435, description="paper (R_safe 8 m, 90 degree 1920x1080), d435 (R_safe 4 m) or quick.")
    seeds: list[NonNegativeInt] = Field([0], description="Seeds of the views and the actor-pose noise (repeat for a sweep).")
    bodies: list[str] = Field(["average"], description="Body shapes: average, tall-male, short-female (repeat for a sweep).")
    workers: int = Field(2, ge=1, description="Local worker processes.")
    scheduler: str | None = Field(
        None,
        description="Run the cells on this Dask cluster (tcp://HOST:PORT or tls://HOST:PORT) instead; "
        "it must be a trusted cluster: Dask unpickles what it receives, so a scheduler can run any code here.",
    )

    @field_validator("scheduler")
    @classmethod
    def _scheduler_address(cls, value: str | None) -> str | None:
        return None if value is None else check_scheduler_address(value)


_SCHEDULER = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})")


def check_scheduler_address(address: str) -> str:
    """The Dask scheduler address, if it has the form tcp://HOST:PORT or tls://HOST:PORT (IPv6 in brackets).

    Only the form is checked: whether the cluster can be trusted is the user's call (docs/evaluation.md)."""
    match = _SCHEDULER.fullmatch(address)
    if match is None or not 0 < int(match.group(3)) < 65536:
        raise ValueError(f"scheduler address {address!r} is not tcp://HOST:PORT or tls://HOST:PORT")
    return address


def sweep_cells(params: PlannersParams) -> list[PlannerCell]:
    """The cells of the whole sweep, seed by seed and body by body (unknown body names are a user error)."""
    bodies = check_body_names(params.bodies)
    return [c for seed in params.seeds for body in bodies for c in planner_cells(params.preset, params.views, seed=seed, body=body)]


def run_cells(
    cells: list[PlannerCell], *, scheduler: str | None = None, workers: int = 2, on_progress: ProgressCallback | None = None
) -> list[dict]:
    """Every cell's row, in cell order: on a local process pool, or on the Dask cluster at ``scheduler``."""
    rows: dict[int, dict] = {}

    def finished(index: int, row: dict) -> None:
        rows[index] = row
        if on_progress is not None:
            on_progress(len(rows), len(cells))

    if scheduler is not None:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            futures = client.map(planner_cell, cells, pure=True)
            index_of = {future.key: i for i, future in enumerate(futures)}
            for future in as_completed(futures):
                finished(index_of[future.key], future.result())
    elif workers <= 1:
        for index, cell in enumerate(cells):
            finished(index, planner_cell(cell))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures import as_completed as completed

        # Forked workers would inherit warp's and torch's threads; spawn starts them clean.
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(planner_cell, cell): index for index, cell in enumerate(cells)}
            for future in completed(futures):
                finished(futures[future], future.result())
    return [rows[index] for index in range(len(cells))]


def summarize_planners(rows: list[dict]) -> list[dict]:
    """Mean coverage and Chamfer distance per (planner, noise), in planner order."""
    out = []
    for planner in Planner:
        for noise in (False, True):
            chosen = [r for r in rows if r["planner"] == planner.value and r["noise"] == noise]
            if chosen:
                out.append({
                    "planner": planner.value, "noise": noise, "coverage_pct": float(np.mean([r["coverage_pct"] for r in chosen])),
                    "cd_mm": float(np.mean([r["cd_mm"] for r in chosen])), "count": len(chosen),
                })  # fmt: skip
    return out


def markdown_table(summary: list[dict]) -> str:
    """The paper's Table I layout: metrics as rows, planners as columns."""
    planners = [p.value for p in Planner if any(s["planner"] == p.value for s in summary)]
    lookup = {(s["planner"], s["noise"]): s for s in summary}
    lines = ["| metric | " + " | ".join(planners) + " |", "| --- |" + " --- |" * len(planners)]
    for label, key, noise in (
        ("Coverage [%]", "coverage_pct", False),
        ("CD [mm]", "cd_mm", False),
        ("Coverage (noise) [%]", "coverage_pct", True),
        ("CD (noise) [mm]", "cd_mm", True),
    ):
        values = [f"{lookup[(p, noise)][key]:.2f}" if (p, noise) in lookup else "" for p in planners]
        lines.append(f"| {label} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"
