"""Figures of the evaluation commands (PNG, matplotlib's non-interactive backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ppacap.planning.ppa import Objective


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path: Path) -> Path:
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    _pyplot().close(figure)
    return path


def correlation_figure(rows: list[dict], variant: str, path: Path) -> Path:
    """The paper's correlation figure for one PPA variant: coverage and points per triangle
    against the mesh PPA (top), and the cuboid PPA against the mesh PPA (bottom)."""
    plt = _pyplot()
    mesh = np.array([r[f"ppa_mesh_{variant}"] for r in rows])
    cuboid = np.array([r[f"ppa_cuboid_{variant}"] for r in rows])
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(6.5, 7.5), sharex=True)
    top.scatter(mesh, [r["pixels_per_triangle"] for r in rows], s=10, color="tab:blue", label="points per covered triangle")
    top.set_ylabel("points per covered triangle", color="tab:blue")
    twin = top.twinx()
    twin.scatter(mesh, [100 * r["coverage"] for r in rows], s=10, marker="^", color="tab:red", label="coverage")
    twin.set_ylabel("coverage [%]", color="tab:red")
    top.set_title(f"PPA ({variant.replace('_', '-')}) and reconstruction quality, {len(rows)} views")
    bottom.scatter(mesh, mesh, s=10, color="tab:blue", label="mesh triangles")
    bottom.scatter(mesh, cuboid, s=10, color="tab:green", label="cuboid faces")
    for x, y in zip(mesh, cuboid, strict=True):
        bottom.plot([x, x], [x, y], color="tab:green", alpha=0.25, linewidth=0.7)
    bottom.set_xlabel("PPA on the mesh triangles")
    bottom.set_ylabel("PPA")
    bottom.legend(loc="upper left")
    return _save(figure, path)


def correlation_figures(rows: list[dict], out: Path) -> list[Path]:
    """The correlation figure of every objective variant, as ``correlation_<variant>.png`` in ``out``."""
    variants = [objective.value.replace("-", "_") for objective in Objective]
    return [correlation_figure(rows, variant, out / f"correlation_{variant}.png") for variant in variants]


def coverage_over_time_figure(scores: list, path: Path) -> Path:
    """Coverage (%) of each recorded view and reconstruction window against time."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(7.5, 3.5))
    for source, label, style in (("frame", "recorded views", "-"), ("window", "reconstruction windows", "o-")):
        chosen = [s for s in scores if s.source == source]
        if chosen:
            axis.plot([s.stamp_ns / 1e9 for s in chosen], [100 * s.coverage for s in chosen], style, markersize=3, label=label)
    axis.set_xlabel("time [s]")
    axis.set_ylabel("coverage [%]")
    axis.legend()
    axis.grid(alpha=0.3)
    return _save(figure, path)


def trajectory_figure(drone_xy: np.ndarray, actor_xy: np.ndarray, path: Path) -> Path:
    """Top-down paths (x, y) of the drone and the actor, with the start of each marked."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6.0, 6.0))
    for xy, label, color in ((drone_xy, "drone", "tab:orange"), (actor_xy, "actor", "tab:blue")):
        if len(xy):
            axis.plot(xy[:, 0], xy[:, 1], color=color, label=label)
            axis.plot(*xy[0], "o", color=color)
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_xlabel("x [m]")
    axis.set_ylabel("y [m]")
    axis.legend()
    axis.grid(alpha=0.3)
    return _save(figure, path)


def flights_box_figure(rows: list[dict], metric: str, label: str, path: Path) -> Path:
    """The closed-loop study's box plot of one per-flight metric: one panel per scenario, one box per planner."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    planners = list(dict.fromkeys(r["label"] for r in rows))
    figure, axes = plt.subplots(
        1, len(scenarios), figsize=(max(6.5, 1.2 + 0.5 * len(planners) * len(scenarios)), 5.0), sharey=True, squeeze=False
    )
    for axis, scenario in zip(axes[0], scenarios, strict=True):
        values = [[r[metric] for r in rows if r["scenario"] == scenario and r["label"] == p and np.isfinite(r[metric])] for p in planners]
        axis.boxplot(values, showmeans=True)
        axis.set_xticks(range(1, len(planners) + 1), planners, rotation=60, ha="right", fontsize=8)
        axis.set_title(f"scenario {scenario}", fontsize=10)
        axis.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel(label)
    figure.suptitle(f"Closed-loop planner study: {label}\n{len(rows)} flights; box: quartiles, triangle: mean", fontsize=11)
    return _save(figure, path)
