"""Command definitions. Each parses its arguments and calls into the library."""

from __future__ import annotations

import contextlib
import inspect
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console, JustifyMethod
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from ppacap.artifacts.info import FileSummary, summarize
from ppacap.cli import app
from ppacap.cli.params import INPUTS, OUT, build_params, params_signature, with_signature
from ppacap.errors import PpacapError
from ppacap.evaluation.experiments import Preset
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.graph import load_pipeline, run_pipeline
from ppacap.pipeline.runner import CachePolicy, RunOutcome, run_stage
from ppacap.pipeline.stage import Stage
from ppacap.sim.path import Scenario
from ppacap.stages import STAGES

stderr = Console(stderr=True)

CacheDir = Annotated[
    Path | None,
    typer.Option("--cache-dir", help="Stage cache location (default: $PPACAP_CACHE_DIR or the user cache directory)."),
]
Force = Annotated[bool, typer.Option("--force", help="Recompute even when a cached result is up to date.")]


@contextlib.contextmanager
def _progress(label: str) -> Iterator[Any]:
    """A byte-based progress bar with an ETA on stderr; the callback takes (done, total)."""
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        DownloadColumn(),
        TimeRemainingColumn(),
        console=stderr,
        transient=True,
        disable=not stderr.is_terminal,
    ) as progress:
        task = progress.add_task(label, total=None)
        yield lambda done, total: progress.update(task, completed=done, total=total)


@contextlib.contextmanager
def _count_progress(label: str, unit: str, *, plain_every_s: float | None = None) -> Iterator[Any]:
    """A counting progress bar with an ETA on stderr; the callback takes (done, total).

    Where stderr is no terminal (a log, a service), ``plain_every_s`` prints a plain line at
    most that often instead, so a long flight shows that it is alive.
    """
    with Progress(
        TextColumn(label), BarColumn(), TextColumn(f"{{task.completed}}/{{task.total}} {unit}"), TimeRemainingColumn(),
        console=stderr, transient=True, disable=not stderr.is_terminal,
    ) as progress:  # fmt: skip
        task = progress.add_task(label, total=None)
        last_line_s = -math.inf

        def update(done: int, total: int | None) -> None:
            nonlocal last_line_s
            progress.update(task, completed=done, total=total)
            if plain_every_s is not None and not stderr.is_terminal and time.monotonic() - last_line_s >= plain_every_s:
                last_line_s = time.monotonic()
                typer.echo(f"{label}: {done}{'' if total is None else f'/{total}'} {unit}", err=True)

        yield update


def _report(outcome: RunOutcome) -> None:
    typer.echo(outcome.describe())
    for warning in outcome.warnings:
        typer.echo(f"warning: {warning}", err=True)


def _policy(force: bool) -> CachePolicy:
    return CachePolicy.FORCE if force else CachePolicy.USE


def _add_stage_command(
    stage: Stage,
    *,
    default_out: Path | None = None,
    extra: Sequence[inspect.Parameter] = (),
    after: Callable[[dict[str, Any], RunOutcome], None] | None = None,
) -> None:
    """Register ``ppacap <stage>``: inputs, --out, the stage's parameters, --force, --cache-dir.

    ``extra`` options are the command's own (not stage parameters, so not in the cache key);
    ``after`` runs once the stage's output is in place, with the parsed values.
    """

    def command(**values: Any) -> None:
        params = build_params(stage.params_model, values)
        with _progress(stage.name) as on_progress:
            outcome = run_stage(
                stage,
                params,
                values["inputs"],
                values["out"],
                cache=CacheStore(values["cache_dir"]),
                policy=_policy(values["force"]),
                on_progress=on_progress,
            )
        _report(outcome)
        if after is not None:
            after(values, outcome)

    out = OUT if default_out is None else OUT.replace(default=default_out)
    options = [
        *extra,
        inspect.Parameter("force", inspect.Parameter.KEYWORD_ONLY, annotation=Force, default=False),
        inspect.Parameter("cache_dir", inspect.Parameter.KEYWORD_ONLY, annotation=CacheDir, default=None),
    ]
    with_signature(command, [INPUTS, out, *params_signature(stage.params_model), *options])
    command.__doc__ = f"{stage.summary}\n\nStage '{stage.name}' version {stage.version}; cached by params and input contents."
    app.command(stage.name)(command)


def _export_ply(values: dict[str, Any], outcome: RunOutcome) -> None:
    if values["ply"] is None:
        return
    from ppacap.reconstruction.export import export_ply

    paths = export_ply(outcome.output, values["ply"])
    typer.echo(f"wrote {len(paths)} PLY files to {values['ply']}")


_PLY = inspect.Parameter(
    "ply",
    inspect.Parameter.KEYWORD_ONLY,
    annotation=Annotated[Path | None, typer.Option("--ply", help="Also write one PLY file per window into this directory.")],
    default=None,
)


class InfoFormat(str, Enum):
    TABLE = "table"
    JSON = "json"


def _print_summary(summary: FileSummary) -> None:
    state = "complete" if summary.complete else f"recovered from truncation at byte {summary.truncated_at}"
    typer.echo(f"{summary.path}: {summary.messages} messages, {summary.duration_s:.3f} s, {summary.size_bytes / 1e6:.2f} MB, {state}")
    for skipped in summary.skipped_chunks:
        typer.echo(f"  skipped {skipped}")
    for problem in summary.problems:
        typer.echo(f"  problem: {problem}")
    table = Table(box=None, pad_edge=False)
    columns: tuple[tuple[str, JustifyMethod], ...] = (("topic", "left"), ("schema", "left"), ("messages", "right"), ("rate Hz", "right"))
    for column, justify in columns:
        table.add_column(column, justify=justify)
    for topic in summary.topics:
        table.add_row(topic.topic, topic.schema_name, str(topic.messages), f"{topic.rate_hz:.2f}")
    Console(width=120).print(table)


@app.command()
def info(
    files: Annotated[list[Path], typer.Argument(help="MCAP files to summarize.")],
    format: Annotated[InfoFormat, typer.Option("--format", help="Output format.")] = InfoFormat.TABLE,
) -> None:
    """Topics, schemas, message counts, time span and rates of recordings.

    Reads each file linearly, so a recording whose writer was killed is summarized up to its
    last complete chunk; damaged chunks are reported and skipped.
    """
    summaries = []
    for path in files:
        with _progress(str(path)) as on_progress:
            summaries.append(summarize(path, on_progress=on_progress))
    if format is InfoFormat.JSON:
        typer.echo(json.dumps([s.as_json() for s in summaries], indent=2))
        return
    for summary in summaries:
        _print_summary(summary)


@app.command()
def run(
    pipeline: Annotated[Path, typer.Argument(help="Pipeline file, e.g. stages/example.toml.")],
    force: Force = False,
    cache_dir: CacheDir = None,
) -> None:
    """Run a declared pipeline of stages, skipping the ones whose cached result is up to date."""
    loaded = load_pipeline(pipeline, stages=STAGES)
    progress_stack = contextlib.ExitStack()

    def on_start(node):
        progress_stack.close()
        return progress_stack.enter_context(_progress(node.name))

    def on_done(outcome: RunOutcome) -> None:
        progress_stack.close()
        _report(outcome)

    try:
        run_pipeline(loaded, cache=CacheStore(cache_dir), policy=_policy(force), on_start=on_start, on_done=on_done)
    finally:
        progress_stack.close()


for _stage in STAGES.values():
    if _stage.name == "reconstruct":
        _add_stage_command(_stage, default_out=Path("recon.mcap"), extra=[_PLY], after=_export_ply)
    else:
        _add_stage_command(_stage)


_FLY_NAMES = {"duration_s": "--duration"}


def fly(**values: Any) -> None:
    import signal

    from ppacap.live.flight import FlightParams, run_flight

    params = build_params(FlightParams, values, names=_FLY_NAMES)
    out: Path = values["out"]
    with _count_progress("flying", "frames", plain_every_s=1.0) as on_progress:
        summary = run_flight(params, out, realtime=values["realtime"], on_progress=on_progress, on_notice=stderr.print)
    line = f"wrote {summary.path}: {summary.frames} frames, {summary.flight_s:.1f} s of flight in {summary.wall_s:.1f} s ({summary.realtime_factor:.1f}x real time)"
    if not math.isnan(summary.actor_in_view):
        line += f"; actor in view in {summary.actor_in_view:.0%} of frames, closest approach {summary.min_distance_m:.2f} m"
    typer.echo(line)
    if params.planner.value != "follow":
        typer.echo(
            f"live loop ({params.planner.value}): frame to setpoint p50 {summary.latency_p50_ms:.1f} ms, p99 {summary.latency_p99_ms:.1f} ms"
        )
    if summary.stopped_by:
        typer.echo(f"stopped by {summary.stopped_by}: the drone was told to hold and the recording is closed", err=True)
        raise typer.Exit(128 + signal.Signals[summary.stopped_by].value)


def _fly_parameters() -> list[inspect.Parameter]:
    from ppacap.live.flight import FlightParams

    out = inspect.Parameter(
        "out",
        inspect.Parameter.KEYWORD_ONLY,
        annotation=Annotated[Path, typer.Option("--out", "-o", help="Recording to write.")],
        default=Path("flight.mcap"),
    )
    realtime = inspect.Parameter(
        "realtime",
        inspect.Parameter.KEYWORD_ONLY,
        annotation=Annotated[bool, typer.Option("--realtime", help="Pace the simulation to the wall clock.")],
        default=False,
    )
    return [out, *params_signature(FlightParams, names=_FLY_NAMES), realtime]


fly.__doc__ = """Fly a drone around a walking actor with the live loop and record flight.mcap.

Each camera frame runs detect -> localize -> heading -> track -> plan -> safety and sends the
checked setpoint to the drone. The built-in simulator is the default (an anny body walking a
scenario path, a kinematic drone, a ray-cast RGB-D camera); --drone mavlink flies a PX4 or
ArduPilot vehicle at --connect, --camera realsense films with an Intel RealSense. Every frame
is recorded (images, calibration, transforms, drone state, the loop's outputs and timing, and
in simulation the ground truth) and opens in Foxglove. Ctrl-C or SIGTERM: the drone holds and
the recording is closed."""
app.command("fly")(with_signature(fly, _fly_parameters()))


eval_app = typer.Typer(
    help="Evaluate coverage and Chamfer distance against the simulation's ground truth; reproduce the paper's experiments.",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(eval_app, name="eval")


@eval_app.command("flight")
def eval_flight(
    flight: Annotated[Path, typer.Argument(help="A simulated flight (it must carry /actor/truth).")],
    recon: Annotated[Path | None, typer.Argument(help="Its reconstruction by `ppacap reconstruct`, to score too.")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for flight_scores.csv.")] = Path("eval-flight"),
    every_n: Annotated[int, typer.Option("--every-n", min=1, help="Score every n-th recorded frame.")] = 1,
    samples: Annotated[
        int, typer.Option("--samples", min=100, help="Points sampled on the true surface for the Chamfer distance.")
    ] = 20000,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the surface samples.")] = 0,
) -> None:
    """Coverage and Chamfer distance of each recorded view, and of each reconstruction window.

    A view's points are its depth pixels on the actor mask, placed by the recorded camera pose;
    a window's are its fused cloud. Both are scored against the true mesh at their time:
    coverage of its triangles (prism test, 1 cm) and the Chamfer distance (mean of the forward
    and backward mean nearest distances, mm) to points sampled on its surface.
    """
    from ppacap.evaluation.plots import coverage_over_time_figure, trajectory_figure
    from ppacap.evaluation.scoring import TruthScorer, score_frames, score_windows, trajectories, write_csv

    scorer = TruthScorer.from_flight(flight, samples=samples, seed=seed)
    with _progress("scoring views") as on_progress:
        scores = score_frames(flight, scorer, every_n=every_n, on_progress=on_progress)
    if recon is not None:
        with _progress("scoring windows") as on_progress:
            scores += score_windows(recon, scorer, on_progress=on_progress)
    if not scores:
        raise PpacapError(f"{flight}: no frame with depth, mask, calibration and camera pose to score")
    path = write_csv(out / "flight_scores.csv", [score.as_row() for score in scores])
    coverage_over_time_figure(scores, out / "flight_coverage.png")
    trajectory_figure(*trajectories(flight), out / "flight_trajectory.png")
    table = Table(box=None, pad_edge=False)
    for column in ("source", "count", "points", "coverage %", "CD mm", "forward mm", "backward mm"):
        table.add_column(column, justify="left" if column == "source" else "right")

    def mean(values: list[float]) -> float:
        return sum(values) / len(values)

    for source in ("frame", "window"):
        chosen = [s for s in scores if s.source == source]
        if not chosen:
            continue
        table.add_row(
            "recorded views" if source == "frame" else "reconstruction windows",
            str(len(chosen)),
            f"{mean([s.points for s in chosen]):.0f}",
            f"{100 * mean([s.coverage for s in chosen]):.2f}",
            f"{mean([s.chamfer_mm for s in chosen]):.1f}",
            f"{mean([s.chamfer_forward_mm for s in chosen]):.1f}",
            f"{mean([s.chamfer_backward_mm for s in chosen]):.1f}",
        )
    Console(width=120).print(table)
    typer.echo(f"wrote {path} ({len(scores)} rows), flight_coverage.png and flight_trajectory.png")


@eval_app.command("correlation")
def eval_correlation(
    views: Annotated[int, typer.Option("--views", min=3, help="Views sampled uniformly in range, azimuth and elevation.")] = 100,
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for correlation.csv and the scatter PNGs.")] = Path(
        "eval-correlation"
    ),
    preset: Annotated[Preset, typer.Option("--preset", help="Camera and view ranges: paper, d435 or quick.")] = Preset.D435,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the sampled views.")] = 0,
) -> None:
    """How well PPA predicts reconstruction quality (the paper's Sec. VI-A and its correlation figure).

    For each view of a standing actor: PPA averaged over the visible mesh triangles and over the
    cuboid's faces, for each objective variant, and the view's coverage and average points per
    covered triangle (exact depth render). Prints the Spearman correlations; writes
    correlation.csv (one row per view), correlation_spearman.csv and a scatter PNG per variant.
    """
    from scipy.stats import spearmanr

    from ppacap.evaluation.experiments import PRESETS, correlation_rows, sample_views
    from ppacap.evaluation.plots import correlation_figure
    from ppacap.evaluation.scoring import write_csv
    from ppacap.planning.ppa import Objective

    spec = PRESETS[preset]
    with _count_progress("rendering views", "") as on_progress:
        rows = correlation_rows(
            sample_views(views, seed=seed, range_m=spec.range_m), camera=spec.camera,
            on_progress=on_progress,
        )  # fmt: skip
    write_csv(out / "correlation.csv", rows)
    correlations = []
    table = Table(box=None, pad_edge=False)
    for column in ("PPA", "on", "Spearman vs coverage", "Spearman vs points/triangle"):
        table.add_column(column, justify="left" if column in ("PPA", "on") else "right")
    for objective in Objective:
        variant = objective.value.replace("-", "_")
        for model in ("mesh", "cuboid"):
            values = [r[f"ppa_{model}_{variant}"] for r in rows]
            coverage = float(spearmanr(values, [r["coverage"] for r in rows]).statistic)
            density = float(spearmanr(values, [r["pixels_per_triangle"] for r in rows]).statistic)
            correlations.append(
                {"ppa": objective.value, "model": model, "spearman_coverage": coverage, "spearman_pixels_per_triangle": density}
            )
            table.add_row(objective.value, model, f"{coverage:.3f}", f"{density:.3f}")
        correlation_figure(rows, variant, out / f"correlation_{variant}.png")
    write_csv(out / "correlation_spearman.csv", correlations)
    Console(width=120).print(table)
    typer.echo(f"wrote {out}/correlation.csv ({len(rows)} views), correlation_spearman.csv and {len(Objective)} PNGs")


@eval_app.command("planners")
def eval_planners(
    views: Annotated[int, typer.Option("--views", min=1, help="Initial views sampled around the actor.")] = 50,
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for planners.csv, planner_cells.csv and planners.md.")] = Path(
        "eval-planners"
    ),
    preset: Annotated[
        Preset, typer.Option("--preset", help="paper (R_safe 8 m, 90 degree 1920x1080), d435 (R_safe 4 m) or quick.")
    ] = Preset.D435,
    seed: Annotated[
        list[int] | None, typer.Option("--seed", min=0, help="Seeds of the views and the actor-pose noise (repeat for a sweep; default 0).")
    ] = None,
    body: Annotated[
        list[str] | None,
        typer.Option("--body", help="Body shapes: average, tall-male, short-female (repeat for a sweep; default average)."),
    ] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")] = 2,
    scheduler: Annotated[
        str | None, typer.Option("--scheduler", help="Run the cells on this Dask cluster (tcp://HOST:PORT) instead.")
    ] = None,
) -> None:
    """The paper's Table I: coverage and Chamfer distance after one planning step, per planner.

    From each sampled view (for each body shape and seed) every planner (none, greedy,
    ppa-cuboid, ppa-mesh, enum-coverage, enum-cd) takes one step, without and with noise on the actor pose it is given (N(0, 0.5) on
    x, y in m and yaw in rad); the planned view is rendered and scored against the true actor.
    Cells run on a local process pool, or on a Dask cluster with --scheduler; either way the
    results are the same. Writes planners.csv (means), planner_cells.csv and planners.md.
    """
    from ppacap.evaluation.experiments import markdown_table, planner_cells, run_cells, summarize_planners
    from ppacap.evaluation.scoring import write_csv

    seeds = seed or [0]
    cells = [c for s in seeds for b in _body_names(body, default=["average"]) for c in planner_cells(preset, views, seed=s, body=b)]
    with _count_progress("planning and scoring", "cells") as on_progress:
        rows = run_cells(cells, scheduler=scheduler, workers=workers, on_progress=on_progress)
    summary = summarize_planners(rows)
    write_csv(out / "planner_cells.csv", rows)
    write_csv(out / "planners.csv", summary)
    table = markdown_table(summary)
    (out / "planners.md").write_text(
        f"# Planners, preset {preset.value}, {views} views, seeds {seeds}, bodies {sorted({c.body for c in cells})}\n\n{table}"
    )
    typer.echo(table, nl=False)
    typer.echo(f"wrote {out}/planners.csv, planner_cells.csv ({len(rows)} cells) and planners.md")


def _body_names(names: list[str] | None, *, default: list[str]) -> list[str]:
    from ppacap.sim.body import NAMED_SHAPES

    chosen = names or default
    unknown = [b for b in chosen if b not in NAMED_SHAPES]
    if unknown:
        raise PpacapError(f"unknown body shape {', '.join(unknown)}: choose from {', '.join(NAMED_SHAPES)}")
    return chosen


@eval_app.command("tracking")
def eval_tracking(
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for tracking.csv.")] = Path("eval-tracking"),
    scenario: Annotated[
        list[Scenario] | None, typer.Option("--scenario", help="Walks to simulate (repeat the option; default: line, circle, waypoints).")
    ] = None,
    body: Annotated[
        list[str] | None, typer.Option("--body", help="Body shapes: average, tall-male, short-female (repeat; default: all).")
    ] = None,
    duration_s: Annotated[float, typer.Option("--duration", min=1.0, help="Seconds simulated per walk.")] = 20.0,
    noise_px: Annotated[float, typer.Option("--noise-px", min=0.0, help="Keypoint pixel noise of the truth detector.")] = 2.0,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the walks and the detector noise.")] = 0,
) -> None:
    """Position RMSE and heading error of the per-frame observations and of the track.

    Simulates each walk (scenario x body shape) with the d435 camera, runs detect (truth
    backend: keypoints with pixel noise, dropout and occlusion) -> localize -> heading -> track,
    and compares against the simulation's ActorTruth. Prints a table; writes tracking.csv.
    """
    from ppacap.evaluation.scoring import evaluate_tracking, write_csv
    from ppacap.sim.body import NAMED_SHAPES

    scenarios = [s.value for s in (scenario or [Scenario.LINE, Scenario.CIRCLE, Scenario.WAYPOINTS])]
    bodies = _body_names(body, default=list(NAMED_SHAPES))
    with _count_progress("simulating and tracking", "walks") as on_progress:
        scores = evaluate_tracking(
            scenarios, bodies, duration_s=duration_s, seed=seed, noise_px=noise_px,
            on_progress=on_progress,
        )  # fmt: skip
    path = write_csv(out / "tracking.csv", [s.as_row() for s in scores])
    table = Table(box=None, pad_edge=False)
    for column in ("scenario", "body", "source", "frames", "position RMSE m", "yaw MAE deg"):
        table.add_column(column, justify="right" if column in ("frames", "position RMSE m", "yaw MAE deg") else "left")
    for s in scores:
        table.add_row(s.scenario, s.body, s.source, str(s.frames), f"{s.position_rmse_m:.3f}", f"{s.yaw_mae_deg:.1f}")
    for source in ("observation", "track"):
        chosen = [s for s in scores if s.source == source]
        rmse = (sum(s.position_rmse_m**2 * s.frames for s in chosen) / sum(s.frames for s in chosen)) ** 0.5
        mae = sum(s.yaw_mae_deg * s.yaw_frames for s in chosen) / max(sum(s.yaw_frames for s in chosen), 1)
        table.add_row("all", "all", source, str(sum(s.frames for s in chosen)), f"{rmse:.3f}", f"{mae:.1f}")
    Console(width=120).print(table)
    typer.echo(f"wrote {path} ({len(scores)} rows)")


def train_heading(**values: Any) -> None:
    from ppacap.perception.heading import TrainHeadingParams
    from ppacap.perception.heading import train_heading as train

    params = build_params(TrainHeadingParams, values)
    out: Path = values["out"]
    with _count_progress("generating examples", "body shapes") as on_progress:
        model = train(params, on_progress=on_progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    report = out.with_suffix(".json")
    report.write_text(json.dumps(model.report, indent=2) + "\n")
    typer.echo(
        f"wrote {out} and {report}: held-out heading error {model.report['held_out_mean_abs_error_deg']:.1f} deg mean, "
        f"{model.report['held_out_median_abs_error_deg']:.1f} deg median over {model.report['held_out']} examples"
    )


train_heading.__doc__ = """Train the heading MLP on keypoints generated by the simulator.

Random body shapes, gait phases, viewpoints, keypoint noise and dropout, self-occlusion; seeded
and reproducible. Writes the weights (.npz, loaded by `ppacap heading --model`) and a report
(.json) with the held-out error. The weights shipped with ppacap were made by this command
with its defaults (docs/perception.md)."""


def _train_parameters() -> list[inspect.Parameter]:
    from ppacap.perception.heading import TrainHeadingParams

    out = inspect.Parameter(
        "out",
        inspect.Parameter.KEYWORD_ONLY,
        annotation=Annotated[Path, typer.Option("--out", "-o", help="Weights file to write (.npz); the report goes beside it (.json).")],
        default=Path("heading_mlp.npz"),
    )
    return [out, *params_signature(TrainHeadingParams)]


app.command("train-heading")(with_signature(train_heading, _train_parameters()))
