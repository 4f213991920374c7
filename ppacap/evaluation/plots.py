"""Figures of the evaluation commands (PNG, matplotlib's non-interactive backend).

Every figure is titled with the command that made it and what it was given (the title is also the
PNG's Title text), keeps its legend outside the axes, and says in its labels what it shows, so it
reads without the code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ppacap.evaluation.statistics import bootstrap_mean_ci
from ppacap.planning.ppa import Objective

if TYPE_CHECKING:
    from ppacap.evaluation.scoring import BodyScores, CoverageHistory, FlightPaths, ViewScore

DPI = 120
"""Pixels per inch of every figure: a figure of W x H inches is W * DPI x H * DPI pixels."""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path: Path, *, title: str) -> Path:
    """Write ``figure`` under ``title`` (also the PNG's Title text); its layout is constrained, so
    the title and the legends outside the axes fit without moving the axes onto each other."""
    figure.suptitle(title, fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI, metadata={"Title": title})
    _pyplot().close(figure)
    return path


def png_title(path: Path) -> str:
    """The Title text of a PNG written here (what its figure's title says)."""
    from PIL import Image

    with Image.open(path) as image:
        return str(image.text.get("Title", ""))  # type: ignore[attr-defined]


def coverage_over_time_figure(scores: Sequence[ViewScore], path: Path, *, command: str) -> Path:
    """Coverage (%) of each recorded view and reconstruction window against time since the first one scored."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(8.0, 4.5), layout="constrained")
    start_ns = min(s.stamp_ns for s in scores)
    for source, label, style in (("frame", "recorded views", "-"), ("window", "reconstruction windows", "o-")):
        chosen = [s for s in scores if s.source == source]
        if chosen:
            coverage = [100 * s.coverage for s in chosen]
            axis.plot(
                [(s.stamp_ns - start_ns) / 1e9 for s in chosen], coverage, style, markersize=3,
                label=f"{label}: {len(chosen)}, mean {np.mean(coverage):.1f} %",
            )  # fmt: skip
    axis.set_xlabel("time since the first scored frame [s]")
    axis.set_ylabel("coverage of the true mesh [%]")
    axis.grid(alpha=0.3)
    figure.legend(loc="outside lower center", ncols=2, fontsize=9)
    scored = "each recorded view" + (" and each fused window" if any(s.source == "window" for s in scores) else "")
    return _save(figure, path, title=f"{command}\ncoverage of the actor's true mesh by {scored}")


def _each_second(stamps_ns: np.ndarray, start_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """The whole seconds since ``start_ns`` that ``stamps_ns`` (sorted) span, and the index of the first sample at or after each."""
    if not len(stamps_ns):
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    seconds = np.arange(0, int((stamps_ns[-1] - start_ns) // 1_000_000_000) + 1)
    indices = np.minimum(np.searchsorted(stamps_ns, start_ns + seconds * 1_000_000_000), len(stamps_ns) - 1)
    return seconds, indices


def trajectory_figure(paths: FlightPaths, path: Path, *, command: str) -> Path:
    """Top-down paths of the drone and the actor: start and end marked, a dot each second (labelled in s
    since the start), and an arrow each second along the camera's optical axis as seen from above."""
    from matplotlib.lines import Line2D

    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(7.0, 7.5), layout="constrained")
    stamps = [s[0] for s in (paths.drone_stamp_ns, paths.actor_stamp_ns) if len(s)]
    start_ns = int(min(stamps)) if stamps else 0
    everything = np.vstack([paths.drone_xy_m, paths.actor_xy_m, np.zeros((1, 2))])
    arrow_m = max(0.3, 0.08 * float(np.ptp(everything, axis=0).max()))
    duration_s = max(((s[-1] - start_ns) / 1e9 for s in (paths.drone_stamp_ns, paths.actor_stamp_ns) if len(s)), default=0.0)
    label_every = 1 if duration_s <= 15 else 5
    for name, stamps_ns, xy, color in (
        ("drone", paths.drone_stamp_ns, paths.drone_xy_m, "tab:orange"),
        ("actor", paths.actor_stamp_ns, paths.actor_xy_m, "tab:blue"),
    ):
        if not len(xy):
            continue
        axis.plot(xy[:, 0], xy[:, 1], color=color, linewidth=1.6, label=f"{name} path")
        axis.plot(*xy[0], "o", color=color, markersize=9, markeredgecolor="black", zorder=4)
        axis.plot(*xy[-1], "s", color=color, markersize=9, markeredgecolor="black", zorder=4)
        seconds, at = _each_second(stamps_ns, start_ns)
        axis.plot(xy[at, 0], xy[at, 1], ".", color="black", markersize=5, zorder=3)
        for second, index in zip(seconds, at, strict=True):
            if second % label_every == 0:
                axis.annotate(f"{second} s", xy[index], xytext=(7, -12), textcoords="offset points", fontsize=7, color=color)
        if name == "drone":
            heading = paths.camera_heading_xy[at] * arrow_m
            axis.quiver(xy[at, 0], xy[at, 1], heading[:, 0], heading[:, 1], angles="xy", scale_units="xy", scale=1,
                        color="tab:red", width=0.004, zorder=2)  # fmt: skip
    axis.set_aspect("equal", adjustable="datalim")
    axis.margins(0.1)
    axis.set_xlabel("x [m]")
    axis.set_ylabel("y [m]")
    axis.grid(alpha=0.3)
    handles = [
        *axis.get_legend_handles_labels()[0],
        *(
            Line2D([], [], marker=m, color="lightgray", markeredgecolor="black", linestyle="none", markersize=8, label=name)
            for m, name in (("o", "start"), ("s", "end"))
        ),
        Line2D([], [], marker=".", color="black", linestyle="none", label=f"each second (labelled every {label_every} s)"),
        Line2D([], [], marker=r"$\rightarrow$", color="tab:red", linestyle="none", markersize=12, label="camera heading, each second"),
    ]
    figure.legend(handles=handles, loc="outside lower center", ncols=3, fontsize=9)
    return _save(figure, path, title=f"{command}\ntop-down paths over {duration_s:.1f} s, world frame")


def memory_figure(history: CoverageHistory, path: Path, *, command: str) -> Path:
    """ppa-complete's memory over the flight: each side of the actor's lack against time (red: never seen, green:
    well seen), and the drone's direction around the actor over it, so one sees it go round to what it lacked."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(9.0, 5.0), layout="constrained")
    seconds = (history.stamp_ns - history.stamp_ns[0]) / 1e9
    step = 360.0 / len(history.azimuth_rad)
    degrees = np.degrees(np.remainder(history.azimuth_rad + np.pi, 2 * np.pi) - np.pi)  # sector centres in [-180, 180)
    order = np.argsort(degrees)
    order = np.append(order, order[0])  # the first sector again one turn up, so the strip wraps over the +-180 seam
    centres = np.append(degrees[order[:-1]], degrees[order[0]] + 360.0)
    edges_t = np.concatenate([seconds, [seconds[-1] + (seconds[-1] - seconds[-2] if len(seconds) > 1 else 0.1)]])
    edges_a = np.append(centres - step / 2, centres[-1] + step / 2)
    mesh = axis.pcolormesh(edges_t, edges_a, history.lack[:, order].T, cmap="RdYlGn_r", vmin=0.0, vmax=1.0, shading="flat")
    camera = np.degrees(history.camera_azimuth_rad)
    jumps = np.flatnonzero(np.abs(np.diff(camera)) > 180.0) + 1  # no line across the +-180 seam
    for part_t, part_a in zip(np.split(seconds, jumps), np.split(camera, jumps), strict=True):
        axis.plot(part_t, part_a, color="black", linewidth=1.8)
    axis.plot([], [], color="black", linewidth=1.8, label="the drone's direction from the actor")
    axis.set_xlabel("time since the first plan [s]")
    axis.set_ylabel("direction from the actor's heading [deg]")
    axis.set_yticks([-180, -90, 0, 90, 180], ["-180 back", "-90 right", "0 front", "90 left", "180 back"])
    axis.set_ylim(-180, 180)
    figure.colorbar(mesh, ax=axis, label="lack: exp(-observed / saturation), mean over the bands")
    figure.legend(loc="outside lower center", fontsize=9)
    return _save(figure, path, title=f"{command}\nppa-complete's memory: what each side of the actor still lacked, and where the drone was")


def eval_flight_figures(
    scores: Sequence[ViewScore],
    paths: FlightPaths,
    out: Path,
    *,
    flight: Path,
    recon: Path | None = None,
    body: BodyScores | None = None,
    memory: CoverageHistory | None = None,
) -> list[Path]:
    """``ppacap eval flight``'s figures in ``out``, titled with the files' names: flight_coverage.png,
    flight_trajectory.png, for a whole-body model flight_body_distance.png (its four sides
    coloured by each vertex's mean distance to the true surface), and for a ppa-complete flight flight_memory.png."""
    command = f"ppacap eval flight {flight.name}" + ("" if recon is None else f" {recon.name}")
    figures = [
        coverage_over_time_figure(scores, out / "flight_coverage.png", command=command),
        trajectory_figure(paths, out / "flight_trajectory.png", command=command),
    ]
    if body is not None:
        from ppacap.bodyfit.canonical import four_view_figure

        instants = len({s.stamp_ns for s in body.scores})
        figures.append(
            four_view_figure(
                body.rest_vertices_m,
                body.triangles,
                out / "flight_body_distance.png",
                values=body.distance_mm,
                value_label="mean distance to the true surface [mm]",
                title=f"{command}\nthe whole-body model, by its distance to the true actor over {instants} instants",
            )
        )
    if memory is not None:
        figures.append(memory_figure(memory, out / "flight_memory.png", command=command))
    return figures


def correlation_figure(rows: list[dict], correlations: list[dict], variant: str, path: Path, *, command: str) -> Path:
    """The paper's correlation figure for one PPA variant: coverage and points per triangle against the
    mesh PPA (top), and the cuboid PPA against the mesh PPA (bottom); each panel gives its Spearman
    correlations (rows of ``spearman_table``)."""
    plt = _pyplot()
    name = variant.replace("_", "-")
    rho = {c["model"]: c for c in correlations if c["ppa"] == name}
    mesh = np.array([r[f"ppa_mesh_{variant}"] for r in rows])
    cuboid = np.array([r[f"ppa_cuboid_{variant}"] for r in rows])
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 8.5), sharex=True, layout="constrained")
    top.scatter(mesh, [r["pixels_per_triangle"] for r in rows], s=12, color="tab:blue", label="points per covered triangle (left axis)")
    top.set_ylabel("points per covered triangle", color="tab:blue")
    twin = top.twinx()
    twin.scatter(mesh, [100 * r["coverage"] for r in rows], s=12, marker="^", color="tab:red", label="coverage (right axis)")
    twin.set_ylabel("coverage [%]", color="tab:red")

    def spearman(model: str) -> str:
        c = rho[model]
        return rf"Spearman $\rho$: {c['spearman_coverage']:.2f} with coverage, {c['spearman_pixels_per_triangle']:.2f} with points/triangle"

    top.set_title(f"the view's quality against its PPA on the mesh\n{spearman('mesh')}", fontsize=10)
    span = [float(mesh.min()), float(mesh.max())] if len(mesh) else [0.0, 1.0]
    bottom.plot(span, span, "--", color="gray", linewidth=1.0, label="PPA on the mesh (y = x)")
    bottom.scatter(mesh, cuboid, s=12, color="tab:green", label="PPA on the cuboid faces")
    for x, y in zip(mesh, cuboid, strict=True):
        bottom.plot([x, x], [x, y], color="tab:green", alpha=0.25, linewidth=0.7)
    bottom.set_title(f"PPA on the cuboid against PPA on the mesh\ncuboid PPA's {spearman('cuboid')}", fontsize=10)
    bottom.set_xlabel("PPA on the mesh triangles")
    bottom.set_ylabel("PPA")
    for axis in (top, bottom):
        axis.grid(alpha=0.3)
    handles = [h for axis in (top, twin, bottom) for h in axis.get_legend_handles_labels()[0]]
    figure.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=9)
    return _save(figure, path, title=f"{command}\nPPA ({name}) and reconstruction quality, {len(rows)} views")


def correlation_figures(rows: list[dict], correlations: list[dict], out: Path, *, command: str) -> list[Path]:
    """The correlation figure of every objective variant, as ``correlation_<variant>.png`` in ``out``."""
    variants = [objective.value.replace("-", "_") for objective in Objective]
    return [correlation_figure(rows, correlations, variant, out / f"correlation_{variant}.png", command=command) for variant in variants]


_PLANNER_METRICS = (("coverage_pct", "coverage [%]", "higher is better"), ("cd_mm", "Chamfer distance [mm]", "lower is better"))


def planners_figure(rows: list[dict], path: Path, *, command: str, seed: int = 0) -> Path:
    """Table I as a figure: per planner, the mean coverage and Chamfer distance of its cells (rows of
    ``run_cells``) with their seeded 95 % bootstrap intervals, without and with the preset's noise."""
    from ppacap.evaluation.experiments import PRESETS, Preset

    plt = _pyplot()
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    spec = PRESETS[Preset(rows[0]["preset"])]
    noise = f"with N(0, {spec.noise_sigma}) noise on the {spec.noise.value} {'pose' if spec.noise.value == 'actor' else 'position'}"
    figure, axes = plt.subplots(1, 2, figsize=(11.0, 5.0), layout="constrained")
    for axis, (metric, label, better) in zip(axes, _PLANNER_METRICS, strict=True):
        for offset, noisy, color, marker, setting in (
            (-0.13, False, "tab:blue", "o", "without noise"),
            (0.13, True, "tab:orange", "s", noise),
        ):
            found = []
            for index, planner in enumerate(planners):
                values = np.array([r[metric] for r in rows if r["planner"] == planner and r["noise"] == noisy], dtype=float)
                if np.isfinite(values).any():
                    found.append((index + offset, *bootstrap_mean_ci(values[np.isfinite(values)], seed=seed)))
            if found:
                x, mean, low, high = np.array(found).T
                axis.errorbar(x, mean, yerr=[mean - low, high - mean], fmt=marker, color=color, capsize=4, markersize=6, label=setting)
        axis.set_xticks(range(len(planners)), planners, rotation=25, ha="right")
        axis.set_xlim(-0.6, len(planners) - 0.4)
        axis.set_ylabel(label)
        axis.set_title(f"{label}, {better}", fontsize=10)
        axis.grid(axis="y", alpha=0.3)
    figure.legend(handles=axes[0].get_legend_handles_labels()[0], loc="outside lower center", ncols=2, fontsize=9)
    starts = len({(r["view"], r["seed"], r["body"]) for r in rows})
    cells = f"{starts} start{'s' if starts != 1 else ''} (views x seeds x bodies)"
    return _save(figure, path, title=f"{command}\nafter one planning step from {cells}: each mean with its 95 % bootstrap interval")


def flights_box_figure(rows: list[dict], metric: str, label: str, path: Path, *, command: str) -> Path:
    """The closed-loop study's box plot of one per-flight metric: one panel per scenario, one box per planner."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    planners = list(dict.fromkeys(r["label"] for r in rows))
    figure, axes = plt.subplots(
        1, len(scenarios), figsize=(max(6.5, 1.2 + max(1.9, 0.5 * len(planners)) * len(scenarios)), 5.5), sharey=True, squeeze=False,
        layout="constrained",
    )  # fmt: skip
    for axis, scenario in zip(axes[0], scenarios, strict=True):
        values = [[r[metric] for r in rows if r["scenario"] == scenario and r["label"] == p and math.isfinite(r[metric])] for p in planners]
        axis.boxplot(values, showmeans=True)
        axis.set_xticks(range(1, len(planners) + 1), planners, rotation=60, ha="right", fontsize=8)
        axis.set_title(scenario, fontsize=10)
        axis.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel(label)
    figure.supxlabel("planner, a panel per scenario; box: quartiles, line: median, triangle: mean, whiskers: 1.5 x IQR", fontsize=9)
    bodies, seeds = (len({r.get(key) for r in rows}) for key in ("body", "seed"))
    each = f"{bodies} {'body' if bodies == 1 else 'bodies'} x {seeds} {'seed' if seeds == 1 else 'seeds'}"
    return _save(figure, path, title=f"{command}\n{label}, {len(rows)} flights ({each} a box)")


OUTLIER_FACTOR = 4.0
"""A difference further from zero than this many times the panel's median is drawn at the panel's
edge with its value written, so that one far-off planner (``none`` off the actor) does not
squeeze the others into a few pixels."""


def difference_reach(differences: Sequence[tuple[float, float, float]]) -> float:
    """Half the x-range of a panel of (mean, low, high) differences: 1.1 times the furthest interval
    end among the differences within OUTLIER_FACTOR times the median distance from zero (1 when all are 0)."""
    typical = float(np.median([abs(mean) for mean, _, _ in differences]))
    inside = [d for d in differences if abs(d[0]) <= OUTLIER_FACTOR * typical] or list(differences)
    return 1.1 * max(max(abs(low), abs(high)) for _, low, high in inside) or 1.0


def flights_difference_figure(
    summaries: list[dict], metric: str, label: str, baselines: Sequence[str], path: Path, *, command: str
) -> Path:
    """The closed-loop study's paired differences of one metric (``summary_rows``): a panel per scenario
    and all together, a row per planner, and per baseline flown its mean difference (planner minus
    baseline over the same flights) with the bootstrap 95 % interval: what the table says, at a glance."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(s["scenario"] for s in summaries))
    planners = list(dict.fromkeys(s["label"] for s in summaries))
    flown = [b for b in baselines if any(s.get(f"{metric}_vs_{b}_pairs", 0) for s in summaries)]
    by_cell = {(s["scenario"], s["label"]): s for s in summaries}
    offsets = np.linspace(-0.2, 0.2, len(flown)) if len(flown) > 1 else np.zeros(1)
    figure, axes = plt.subplots(
        1, len(scenarios), figsize=(max(6.5, 1.8 + 2.4 * len(scenarios)), 1.8 + 0.32 * len(planners) * max(1, len(flown)) ** 0.5),
        sharey=True, squeeze=False, layout="constrained",
    )  # fmt: skip
    legend: dict[str, object] = {}
    for axis, scenario in zip(axes[0], scenarios, strict=True):
        # (row, mean, low, high, colour) of every planner-baseline pair with a difference
        entries = [
            (row + offset, *(by_cell[(scenario, name)][f"{metric}_vs_{baseline}{end}"] for end in ("", "_low", "_high")), colour)
            for colour, (baseline, offset) in enumerate(zip(flown, offsets, strict=True))
            for row, name in enumerate(planners)
            if name != baseline and (scenario, name) in by_cell and math.isfinite(by_cell[(scenario, name)][f"{metric}_vs_{baseline}"])
        ]
        if not entries:
            continue
        reach = difference_reach([e[1:4] for e in entries])
        for row, mean, low, high, colour in entries:
            name = f"minus {flown[colour]}"
            if abs(mean) <= reach:
                low, high = max(low, -reach), min(high, reach)
                bars = axis.errorbar(
                    [mean], [row], xerr=[[mean - low], [high - mean]], fmt="o", color=f"C{colour}", markersize=4, capsize=3
                )
                legend.setdefault(name, bars)
            else:
                edge = math.copysign(reach, mean)
                axis.plot([edge], [row], marker=">" if mean > 0 else "<", color=f"C{colour}", markersize=6)
                axis.annotate(f"{mean:+.1f}", (edge, row), xytext=(-4 if mean > 0 else 4, 0), textcoords="offset points",
                              ha="right" if mean > 0 else "left", va="center", fontsize=7, color=f"C{colour}")  # fmt: skip
        axis.set_xlim(-reach, reach)
        axis.axvline(0.0, color="0.4", linewidth=0.8)
        axis.set_title(scenario, fontsize=10)
        axis.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(range(len(planners)), planners, fontsize=8)
    axes[0][0].invert_yaxis()
    if legend:
        figure.legend(list(legend.values()), list(legend), loc="outside lower center", ncols=len(legend), fontsize=9)
    flights = max((s["flights"] for s in summaries if s["scenario"] == scenarios[-1]), default=0)
    explained = "planner minus baseline over the same flights (dot: mean, bar: bootstrap 95 % interval, arrow: off the panel"
    return _save(figure, path, title=f"{command}\n{label}, {explained}; up to {flights} pairs a dot)")
