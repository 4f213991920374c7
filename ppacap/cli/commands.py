"""Command definitions. Each parses its arguments and calls into the library."""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from ppacap.artifacts.info import FileSummary, summarize
from ppacap.cli import app
from ppacap.cli.params import INPUTS, MKDIR, OUT, build_params, params_signature, with_signature
from ppacap.errors import PpacapError
from ppacap.evaluation.experiments import CorrelationParams, PlannersParams
from ppacap.evaluation.flights import FlightsParams
from ppacap.evaluation.scoring import FLIGHT_INPUT, RECON_INPUT, FlightEvalParams, TrackingEvalParams, TrackingScore
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.checks import MissingDirs, OutputKind, check_input, check_output
from ppacap.pipeline.graph import OutputScope, load_pipeline, run_pipeline
from ppacap.pipeline.runner import CachePolicy, RunOutcome, run_stage
from ppacap.pipeline.stage import Stage
from ppacap.progress import Progress, ProgressCallback
from ppacap.stages import STAGES

if TYPE_CHECKING:
    from rich.console import Console, JustifyMethod

    from ppacap.viewer.view import ViewOutcome


@functools.cache
def _stderr() -> Console:
    """The console of progress bars and notices (rich is imported on first use, as is everything heavy)."""
    from rich.console import Console

    return Console(stderr=True)


CacheDir = Annotated[
    Path | None,
    typer.Option("--cache-dir", help="Stage cache location (default: $PPACAP_CACHE_DIR or the user cache directory)."),
]
Force = Annotated[bool, typer.Option("--force", help="Recompute even when a cached result is up to date.")]
Verbose = Annotated[bool, typer.Option("--verbose", "-v", help="List every warning, not only the run's summary of them.")]


PLAIN_EVERY_S = 5.0
"""Without a terminal, a progress line this often (the first one this long after the start)."""


def _amount(progress: Progress) -> str:
    """``12/50 windows`` (``12/? windows`` when the total is not known; bytes as MB)."""
    if progress.unit == "bytes":
        total = "?" if progress.total is None else f"{progress.total / 1e6:.1f}"
        return f"{progress.done / 1e6:.1f}/{total} MB"
    return f"{progress.done}/{'?' if progress.total is None else progress.total} {progress.unit}"


def _clock(seconds: float) -> str:
    minutes, second = divmod(round(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{second:02d}" if minutes >= 60 else f"{minutes}:{second:02d}"


class _PlainProgress:
    """What a plain progress line says: the latest report, with the time its step has taken and,
    at the rate so far, is still to take (counting from the step's first report, so work that
    started part done, a study resumed from its cache, is not credited with what it found done)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self._lock = threading.Lock()
        self._latest: Progress | None = None
        self._step_start_s = 0.0
        self._step_start_done = 0

    def update(self, progress: Progress, now_s: float) -> bool:
        """Keep the latest report; True when it starts a new step (another phase or unit)."""
        with self._lock:
            new_step = self._latest is None or (progress.phase, progress.unit) != (self._latest.phase, self._latest.unit)
            if new_step:
                self._step_start_s, self._step_start_done = now_s, progress.done
            self._latest = progress
            return new_step

    def title(self, progress: Progress) -> str:
        return f"{self.label} ({progress.phase})" if progress.phase else self.label

    def line(self, now_s: float) -> str | None:
        """``label: 12/50 windows, 0:24 elapsed, about 1:16 left``; None before the first report."""
        with self._lock:
            progress, elapsed_s, start_done = self._latest, now_s - self._step_start_s, self._step_start_done
        if progress is None:
            return None
        line = f"{self.title(progress)}: {_amount(progress)}, {_clock(elapsed_s)} elapsed"
        if progress.total is not None and start_done < progress.done < progress.total and elapsed_s >= 1.0:
            line += f", about {_clock(elapsed_s * (progress.total - progress.done) / (progress.done - start_done))} left"
        return line


@contextlib.contextmanager
def _progress(label: str, *, plain_every_s: float | None = None) -> Iterator[ProgressCallback]:
    """Progress of long work on stderr, in the work's own units (``ppacap.progress.Progress``).

    On a terminal: a bar with the count and an ETA. Elsewhere (a log, CI, nohup) a plain line
    (``_PlainProgress``) every ``plain_every_s`` (default PLAIN_EVERY_S), the first that long after
    the start, whether or not the count moved: long work shows that it is alive, and a command
    that ends (or fails) sooner prints only what it has to say.
    """
    every_s = PLAIN_EVERY_S if plain_every_s is None else plain_every_s
    plain = _PlainProgress(label)
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(every_s):
            line = plain.line(time.monotonic())
            if line is not None:
                typer.echo(line, err=True)

    from rich.progress import BarColumn, TaskID, TextColumn, TimeRemainingColumn
    from rich.progress import Progress as Bar

    ticker = threading.Thread(target=tick, name="progress-lines", daemon=True)
    stderr = _stderr()
    with Bar(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[amount]}"), TimeRemainingColumn(),
        console=stderr, transient=True, disable=not stderr.is_terminal,
    ) as bar:  # fmt: skip
        task = TaskID(-1)

        def update(progress: Progress) -> None:
            nonlocal task
            if plain.update(progress, time.monotonic()):  # a new step: its own bar, its own ETA
                if task != TaskID(-1):
                    bar.remove_task(task)
                task = bar.add_task(plain.title(progress), total=progress.total, amount="")
            bar.update(task, completed=progress.done, total=progress.total, amount=_amount(progress))

        if not stderr.is_terminal:
            ticker.start()
        try:
            yield update
        finally:
            stop.set()
            if ticker.is_alive():
                ticker.join()


def _report(outcome: RunOutcome, *, verbose: bool) -> None:
    """The run's line, then its warnings: the summary, or with ``verbose`` every one whole."""
    typer.echo(outcome.describe())
    lines = outcome.warnings if verbose else outcome.summary
    for line in lines:
        typer.echo(f"warning: {line}", err=True)
    if not verbose and len(outcome.warnings) > len(outcome.summary):
        typer.echo(f"({len(outcome.warnings)} warnings in all: --verbose lists them)", err=True)


def _policy(force: bool) -> CachePolicy:
    return CachePolicy.FORCE if force else CachePolicy.USE


def _dirs(values: dict[str, Any]) -> MissingDirs:
    return MissingDirs.CREATE if values["mkdir"] else MissingDirs.REFUSE


def _add_stage_command(
    stage: Stage,
    *,
    default_out: Path | None = None,
    extra: Sequence[inspect.Parameter] = (),
    before: Callable[[dict[str, Any]], None] | None = None,
    after: Callable[[dict[str, Any], RunOutcome], None] | None = None,
) -> None:
    """Register ``ppacap <stage>``: inputs, --out, the stage's parameters, --mkdir, --force, --cache-dir, --verbose.

    ``extra`` options are the command's own (not stage parameters, so not in the cache key);
    ``before`` checks them before the stage runs, ``after`` runs once the stage's output is in
    place, with the parsed values.
    """

    def command(**values: Any) -> None:
        params = build_params(stage.params_model, values)
        if before is not None:
            before(values)
        with _progress(stage.name) as on_progress:
            outcome = run_stage(
                stage,
                params,
                values["inputs"],
                values["out"],
                cache=CacheStore(values["cache_dir"]),
                policy=_policy(values["force"]),
                dirs=_dirs(values),
                on_progress=on_progress,
            )
        _report(outcome, verbose=values["verbose"])
        if after is not None:
            after(values, outcome)

    out = OUT if default_out is None else OUT.replace(default=default_out)
    options = [
        *extra,
        MKDIR,
        inspect.Parameter("force", inspect.Parameter.KEYWORD_ONLY, annotation=Force, default=False),
        inspect.Parameter("cache_dir", inspect.Parameter.KEYWORD_ONLY, annotation=CacheDir, default=None),
        inspect.Parameter("verbose", inspect.Parameter.KEYWORD_ONLY, annotation=Verbose, default=False),
    ]
    with_signature(command, [INPUTS, out, *params_signature(stage.params_model), *options])
    command.__doc__ = f"{stage.summary}\n\nStage '{stage.name}' version {stage.version}; cached by params and input contents."
    app.command(stage.name)(command)


def _check_ply(values: dict[str, Any]) -> None:
    if values["ply"] is not None:
        check_output(values["ply"], dirs=_dirs(values), kind=OutputKind.DIRECTORY)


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


def _check_recon_outputs(values: dict[str, Any]) -> None:
    _check_ply(values)
    mesh = values["mesh"]
    if mesh is not None:
        from ppacap.bodyfit.canonical import MESH_SUFFIXES

        if mesh.suffix.lower() not in MESH_SUFFIXES:
            raise PpacapError(f"{mesh}: --mesh writes {' or '.join(MESH_SUFFIXES)} files")
        check_output(mesh, dirs=_dirs(values))


def _export_recon(values: dict[str, Any], outcome: RunOutcome) -> None:
    _export_ply(values, outcome)
    if values["mesh"] is None:
        return
    from ppacap.bodyfit.wholebody import export_whole_body

    try:
        paths = export_whole_body(outcome.output, values["mesh"])
    except PpacapError as exc:
        typer.echo(f"warning: no mesh written: {exc}", err=True)
        return
    typer.echo(f"wrote the whole-body model to {paths[0]} and its four views to {paths[1]}")


_MESH = inspect.Parameter(
    "mesh",
    inspect.Parameter.KEYWORD_ONLY,
    annotation=Annotated[
        Path | None,
        typer.Option(
            "--mesh", help="Also write the whole-body model as a coloured mesh (.ply or .glb), and a PNG of it from four sides beside it."
        ),
    ],
    default=None,
)


class InfoFormat(str, Enum):
    TABLE = "table"
    JSON = "json"


def _print_summary(summary: FileSummary) -> None:
    from rich.console import Console
    from rich.table import Table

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
    last complete chunk; damaged chunks are reported and skipped. Every readable file is
    summarized; then the unreadable ones are named (exit code 2).
    """
    summaries, unreadable = [], []
    for path in files:
        try:
            with _progress(str(path)) as on_progress:
                summaries.append(summarize(path, on_progress=on_progress))
        except PpacapError as exc:
            unreadable.append(str(exc))
    if format is InfoFormat.JSON:
        typer.echo(json.dumps([s.as_json() for s in summaries], indent=2))
    else:
        for summary in summaries:
            _print_summary(summary)
    if unreadable:
        raise PpacapError(
            unreadable[0] if len(files) == 1 else f"{len(unreadable)} of {len(files)} files unreadable: {'; '.join(unreadable)}"
        )


@app.command()
def view(
    files: Annotated[
        list[Path], typer.Argument(help="Flights, reconstructions (MCAP) and `ppacap eval flight` outputs (its directory or CSV).")
    ],
    web: Annotated[
        bool, typer.Option("--web", help="Serve the web viewer on 127.0.0.1 and print its address (the default without a display).")
    ] = False,
    save: Annotated[
        Path | None, typer.Option("--save", help="Write the recording to this .rrd file instead (open it with `rerun FILE`).")
    ] = None,
    web_port: Annotated[
        int | None, typer.Option("--web-port", help="HTTP port of the web viewer (default: a free one).", min=1, max=65535)
    ] = None,
    grpc_port: Annotated[
        int | None, typer.Option("--grpc-port", help="gRPC port its data is served on (default: a free one).", min=1, max=65535)
    ] = None,
    mkdir: Annotated[bool, typer.Option("--mkdir", help="Create the --save file's missing directories.")] = False,
) -> None:
    """Show flights, their reconstructions and evaluation scores in Rerun, on one timeline.

    The colour image with the detection box and skeleton, the depth, the camera frustum, the
    drone's trail, the actor mesh preview, the planner's cuboid and view, the reconstruction's
    window clouds, and the track, latency and scores as plots. With a display it opens Rerun's
    native viewer; --web serves the web viewer on 127.0.0.1 until Ctrl-C; --save writes an .rrd.
    """
    from ppacap.viewer.view import ViewTarget, check_view_inputs, has_display, open_view

    if web and save is not None:
        raise PpacapError("--web and --save: give one (the web viewer serves what it is given; --save writes it)")
    target = ViewTarget.RRD if save is not None else ViewTarget.WEB if web else ViewTarget.NATIVE
    if save is not None:
        check_output(save, dirs=MissingDirs.CREATE if mkdir else MissingDirs.REFUSE)
    inputs = check_view_inputs(files)
    if target is ViewTarget.NATIVE and not has_display():
        typer.echo("no display ($DISPLAY, $WAYLAND_DISPLAY): serving the web viewer instead (--web)", err=True)
        target = ViewTarget.WEB
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
    with _progress("view", plain_every_s=1.0) as on_progress:
        outcome = open_view(inputs, target=target, rrd=save, web_port=web_port, grpc_port=grpc_port, on_progress=on_progress)
    for what, count in outcome.skipped.items():
        typer.echo(f"warning: not shown: {count} messages on {what}", err=True)
    logged = f"{outcome.messages} messages" + (f" and {outcome.scores} scores" if outcome.scores else "")
    if target is ViewTarget.RRD:
        typer.echo(f"wrote {save}: {logged}, ready in {outcome.ready_s:.1f} s")
    elif target is ViewTarget.NATIVE:
        typer.echo(f"sent {logged} to the Rerun viewer in {outcome.ready_s:.1f} s")
    else:
        typer.echo(f"serving {logged} at {outcome.address} (ready in {outcome.ready_s:.1f} s; Ctrl-C stops it)")
        _serve_until_stopped(outcome)


def _serve_until_stopped(outcome: ViewOutcome) -> None:
    """Wait while the web viewer serves; Ctrl-C or SIGTERM stops its server and removes its files."""
    import signal

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        while outcome.server is not None and outcome.server.poll() is None:
            time.sleep(0.2)
    except KeyboardInterrupt:
        typer.echo("stopped the web viewer", err=True)
        return
    finally:
        outcome.stop()
        signal.signal(signal.SIGTERM, previous)
    raise PpacapError(f"the web viewer's server stopped by itself (exit code {outcome.server.returncode if outcome.server else '?'})")


@app.command()
def run(
    pipeline: Annotated[Path, typer.Argument(help="Pipeline file, e.g. stages/example.toml.")],
    force: Force = False,
    cache_dir: CacheDir = None,
    output_scope: Annotated[
        OutputScope,
        typer.Option(
            help="workdir: outputs only inside the pipeline's workdir (given relative to the file); anywhere: absolute paths too."
        ),
    ] = OutputScope.WORKDIR,
    verbose: Verbose = False,
) -> None:
    """Run a declared pipeline of stages, skipping the ones whose cached result is up to date."""
    loaded = load_pipeline(pipeline, stages=STAGES, outputs=output_scope)
    progress_stack = contextlib.ExitStack()

    def on_start(node):
        progress_stack.close()
        return progress_stack.enter_context(_progress(node.name))

    def on_done(outcome: RunOutcome) -> None:
        progress_stack.close()
        _report(outcome, verbose=verbose)

    try:
        run_pipeline(loaded, cache=CacheStore(cache_dir), policy=_policy(force), on_start=on_start, on_done=on_done)
    finally:
        progress_stack.close()


for _stage in STAGES.values():
    if _stage.name == "reconstruct":
        _add_stage_command(_stage, default_out=Path("recon.mcap"), extra=[_PLY, _MESH], before=_check_recon_outputs, after=_export_recon)
    else:
        _add_stage_command(_stage)


_FLY_ALIASES = {
    "camera.duration_s": "--duration", "camera.scenario": "--scenario", "camera.speed_mps": "--speed-mps",
    "camera.mesh_rate_hz": "--mesh-rate-hz", "camera.bag": "--realsense-bag", "camera.serial": "--realsense-serial",
    **{f"camera.body.{name}": f"--body-{name}" for name in ("gender", "age", "muscle", "weight", "height", "proportions")},
    "camera.body.surface_detail_m": "--surface-detail-m",
    "drone.localization_noise_m": "--localization-noise-m", "drone.connect": "--connect", "drone.signing_key": "--signing-key",
    "drone.engage": "--engage", "drone.link_timeout_s": "--link-timeout-s", "drone.heartbeat_timeout_s": "--heartbeat-timeout-s",
    "drone.vehicle_sysid": "--vehicle-sysid",
    "plan.planner": "--planner", "plan.objective": "--objective", "plan.actor_height_m": "--actor-height-m",
    "plan.coverage.completeness": "--completeness",
    "safety.safe_radius_m": "--safe-radius-m", "safety.max_step_m": "--max-step-m", "safety.geofence_m": "--geofence-m",
    "safety.min_altitude_m": "--min-altitude-m", "safety.max_altitude_m": "--max-altitude-m",
    "safety.max_speed_mps": "--max-speed-mps", "safety.frame_timeout_s": "--frame-timeout-s",
    "detector.backend": "--detector", "detector.model": "--detector-model",
    "follow.distance_m": "--follow-distance-m", "follow.height_m": "--follow-height-m", "follow.orbit_rate_radps": "--orbit-rate-radps",
    "acquire.mode": "--acquire",
}  # fmt: skip
"""Flat names for grouped settings: the options ``ppacap fly`` had before they were grouped (each still works), ``--acquire``
and ``--surface-detail-m``."""


def fly(**values: Any) -> None:
    import signal

    from ppacap.cli import started_s
    from ppacap.live.config import FlightParams
    from ppacap.live.flight import run_flight

    params = build_params(FlightParams, values, aliases=_FLY_ALIASES)
    out: Path = values["out"]
    with _progress("flying", plain_every_s=1.0) as on_progress:
        summary = run_flight(
            params, out, realtime=values["realtime"], on_progress=on_progress, on_notice=_stderr().print, dirs=_dirs(values),
            started_s=started_s,
        )  # fmt: skip
    line = (
        f"wrote {summary.path}: {summary.frames} frames, {summary.flight_s:.1f} s of flight in {summary.wall_s:.1f} s "
        f"({summary.realtime_factor:.1f}x real time) after {summary.startup_s:.1f} s of start-up"
    )
    if not math.isnan(summary.actor_in_view):
        line += (
            f"; actor in view in {summary.actor_in_view:.0%} of frames, closest approach {summary.min_range_m:.2f} m "
            f"(R_safe {params.safety.safe_radius_m:g} m; {summary.min_distance_m:.2f} m on the ground)"
        )
    typer.echo(line)
    if params.plan.planner.value != "follow":
        typer.echo(
            f"live loop ({params.plan.planner.value}): frame to setpoint p50 {summary.latency_p50_ms:.1f} ms, p99 {summary.latency_p99_ms:.1f} ms"
        )
    if summary.stopped_by:
        typer.echo(f"stopped by {summary.stopped_by}: the drone was told to hold and the recording is closed", err=True)
        raise typer.Exit(128 + signal.Signals[summary.stopped_by].value)


def _fly_parameters() -> list[inspect.Parameter]:
    from ppacap.live.config import FlightParams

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
    return [out, MKDIR, *params_signature(FlightParams, aliases=_FLY_ALIASES), realtime]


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


def _eval_out(directory: str, help_text: str) -> inspect.Parameter:
    """An eval command's --out/-o: the directory its files are written to."""
    option = typer.Option("--out", "-o", help=help_text)
    return inspect.Parameter("out", inspect.Parameter.KEYWORD_ONLY, annotation=Annotated[Path, option], default=Path(directory))


def _print_table(columns: Sequence[str], rows: Iterable[Sequence[str]], *, left: Sequence[str]) -> None:
    """A borderless table on stdout; the ``left`` columns are left-aligned, the others right-aligned."""
    from rich.console import Console
    from rich.table import Table

    table = Table(box=None, pad_edge=False)
    for column in columns:
        table.add_column(column, justify="left" if column in left else "right")
    for row in rows:
        table.add_row(*row)
    Console(width=120).print(table)


def eval_flight(**values: Any) -> None:
    """Coverage and Chamfer distance of each recorded view, and of each reconstruction window.

    A view's points are its depth pixels on the actor mask, placed by the recorded camera pose;
    a window's are its fused cloud. Both are scored against the true mesh at their time:
    coverage of its triangles (prism test, 1 cm) and the Chamfer distance (mean of the forward
    and backward mean nearest distances, mm) to points sampled on its surface.
    """
    from ppacap.evaluation import scoring
    from ppacap.evaluation.plots import eval_flight_figures

    params = build_params(FlightEvalParams, values)
    flight: Path = values["flight"]
    out = check_output(values["out"], dirs=_dirs(values), kind=OutputKind.DIRECTORY)
    check_input(flight, FLIGHT_INPUT)
    whole = None
    if values["recon"] is not None:
        from ppacap.bodyfit.wholebody import read_whole_body

        check_input(values["recon"], RECON_INPUT)
        whole = read_whole_body(values["recon"])
    scorer = scoring.TruthScorer.from_flight(flight, samples=params.samples, seed=params.seed)
    with _progress("scoring views") as on_progress:
        scores = scoring.score_frames(flight, scorer, every_n=params.every_n, on_progress=on_progress)
    body = None
    if values["recon"] is not None:
        with _progress("scoring windows") as on_progress:
            scores += scoring.score_windows(values["recon"], scorer, on_progress=on_progress)
    if whole is not None:
        with _progress("scoring the whole-body model") as on_progress:
            body = scoring.score_whole_body(whole, scorer, instants=params.body_instants, on_progress=on_progress)
        scores += body.scores
    if not scores:
        raise PpacapError(f"{flight}: no frame with depth, mask, calibration and camera pose to score")
    path = scoring.write_csv(out / "flight_scores.csv", [score.as_row() for score in scores])
    paths, memory = scoring.trajectories(flight), scoring.coverage_history(flight)
    figures = eval_flight_figures(scores, paths, out, flight=flight, recon=values["recon"], body=body, memory=memory)
    _print_table(
        ("source", "count", "points", "coverage %", "CD mm", "forward mm", "backward mm"),
        [
            (s.label, str(s.count), f"{s.points:.0f}", f"{100 * s.coverage:.2f}", f"{s.chamfer_mm:.1f}",
             f"{s.chamfer_forward_mm:.1f}", f"{s.chamfer_backward_mm:.1f}")
            for s in scoring.summarize_scores(scores)
        ],
        left=("source",),
    )  # fmt: skip
    typer.echo(f"wrote {path} ({len(scores)} rows), {', '.join(f.name for f in figures)}")


_FLIGHT_ARGUMENTS = [
    inspect.Parameter(
        "flight",
        inspect.Parameter.POSITIONAL_OR_KEYWORD,
        annotation=Annotated[Path, typer.Argument(help="A simulated flight (it must carry /actor/truth).")],
    ),
    inspect.Parameter(
        "recon",
        inspect.Parameter.POSITIONAL_OR_KEYWORD,
        annotation=Annotated[Path | None, typer.Argument(help="Its reconstruction by `ppacap reconstruct`, to score too.")],
        default=None,
    ),
]
eval_app.command("flight")(
    with_signature(
        eval_flight,
        [
            *_FLIGHT_ARGUMENTS,
            _eval_out(
                "eval-flight",
                "Directory for flight_scores.csv, flight_coverage.png, flight_trajectory.png (and flight_body_distance.png, flight_memory.png).",
            ),
            MKDIR,
            *params_signature(FlightEvalParams),
        ],
    )
)


def eval_correlation(**values: Any) -> None:
    """How well PPA predicts reconstruction quality (the paper's Sec. VI-A and its correlation figure).

    For each view of a standing actor: PPA averaged over the visible mesh triangles and over the
    cuboid's faces, for each objective variant, and the view's coverage and average points per
    covered triangle (exact depth render). Prints the Spearman correlations; writes
    correlation.csv (one row per view), correlation_spearman.csv and a scatter PNG per variant.
    """
    from ppacap.evaluation.experiments import PRESETS, correlation_rows, sample_views, spearman_table
    from ppacap.evaluation.plots import correlation_figures
    from ppacap.evaluation.scoring import write_csv

    params = build_params(CorrelationParams, values)
    out = check_output(values["out"], dirs=_dirs(values), kind=OutputKind.DIRECTORY)
    spec = PRESETS[params.preset]
    with _progress("rendering views") as on_progress:
        rows = correlation_rows(
            sample_views(params.views, seed=params.seed, range_m=spec.range_m), camera=spec.camera,
            on_progress=on_progress,
        )  # fmt: skip
    write_csv(out / "correlation.csv", rows)
    correlations = spearman_table(rows)
    command = f"ppacap eval correlation --preset {params.preset.value} --views {params.views} --seed {params.seed}"
    figures = correlation_figures(rows, correlations, out, command=command)
    write_csv(out / "correlation_spearman.csv", correlations)
    _print_table(
        ("PPA", "on", "Spearman vs coverage", "Spearman vs points/triangle"),
        [(c["ppa"], c["model"], f"{c['spearman_coverage']:.3f}", f"{c['spearman_pixels_per_triangle']:.3f}") for c in correlations],
        left=("PPA", "on"),
    )
    typer.echo(f"wrote {out}/correlation.csv ({len(rows)} views), correlation_spearman.csv and {len(figures)} PNGs")


eval_app.command("correlation")(
    with_signature(
        eval_correlation,
        [
            _eval_out("eval-correlation", "Directory for correlation.csv and the scatter PNGs."),
            MKDIR,
            *params_signature(CorrelationParams),
        ],
    )
)

_PLANNERS_NAMES = {"seeds": "--seed", "bodies": "--body"}


def eval_planners(**values: Any) -> None:
    """The paper's Table I: coverage and Chamfer distance after one planning step, per planner.

    From each start view (sampled, or the released preset's fixed grid of 48; for each body
    shape and seed) every planner (none, greedy, ppa-cuboid, ppa-mesh, enum-coverage, enum-cd)
    takes one step, without and with noise on what it is given: the actor pose (N(0, 0.5) on x, y
    in m and yaw in rad; paper, d435, quick) or the camera position (N(0, 0.6) on x, y, z in m;
    released). The planned view is rendered and scored against the true actor. Cells run on a
    local process pool, or on a Dask cluster with --scheduler; either way the results are the
    same. Writes planners.csv (means), planner_cells.csv, planners.md (the table, its Kendall
    tau against the paper's Table I and ppa-cuboid - greedy with a bootstrap 95 % interval) and
    planners.png (each planner's means with bootstrap 95 % intervals).
    """
    from ppacap.evaluation.experiments import run_cells, summarize_planners, sweep_cells, table_i_markdown
    from ppacap.evaluation.plots import planners_figure
    from ppacap.evaluation.scoring import write_csv

    params = build_params(PlannersParams, values, names=_PLANNERS_NAMES)
    out = check_output(values["out"], dirs=_dirs(values), kind=OutputKind.DIRECTORY)
    cells = sweep_cells(params)
    with _progress("planning and scoring") as on_progress:
        rows = run_cells(cells, scheduler=params.scheduler, workers=params.workers, on_progress=on_progress)
    summary = summarize_planners(rows)
    write_csv(out / "planner_cells.csv", rows)
    write_csv(out / "planners.csv", summary)
    table = table_i_markdown(rows)
    views = len({c.view for c in cells})
    (out / "planners.md").write_text(
        f"# Planners, preset {params.preset.value}, {views} views, seeds {params.seeds}, bodies {sorted({c.body for c in cells})}\n\n{table}"
    )
    planners_figure(rows, out / "planners.png", command=f"ppacap eval planners --preset {params.preset.value}")
    typer.echo(table, nl=False)
    typer.echo(f"wrote {out}/planners.csv, planner_cells.csv ({len(rows)} cells), planners.md and planners.png")


eval_app.command("planners")(
    with_signature(
        eval_planners,
        [
            _eval_out("eval-planners", "Directory for planners.csv, planner_cells.csv, planners.md and planners.png."),
            MKDIR,
            *params_signature(PlannersParams, names=_PLANNERS_NAMES),
        ],
    )
)

_TRACKING_NAMES = {"scenarios": "--scenario", "bodies": "--body", "duration_s": "--duration", "detectors": "--detector"}


def eval_tracking(**values: Any) -> None:
    """Position RMSE and heading error of the per-frame observations and of the track.

    Simulates each walk (scenario x body shape) with the d435 camera, runs detect -> localize ->
    heading -> track with each --detector (truth: keypoints with pixel noise, dropout and
    occlusion; pose: BlazePose on the rendered images), and compares against the simulation's
    ActorTruth: the detection rate and keypoint error too. Prints a table; writes tracking.csv.
    """
    from ppacap.evaluation.scoring import evaluate_tracking, tracking_totals, write_csv

    params = build_params(TrackingEvalParams, values, names=_TRACKING_NAMES)
    out = check_output(values["out"], dirs=_dirs(values), kind=OutputKind.DIRECTORY)
    with _progress("simulating and tracking") as on_progress:
        scores = evaluate_tracking(params, on_progress=on_progress)
    path = write_csv(out / "tracking.csv", [s.as_row() for s in scores])
    _print_table(
        ("scenario", "body", "detector", "source", "frames", "position RMSE m", "yaw MAE deg", "detected", "keypoint px"),
        [_tracking_row(s) for s in [*scores, *tracking_totals(scores)]],
        left=("scenario", "body", "detector", "source"),
    )
    typer.echo(f"wrote {path} ({len(scores)} rows)")


def _tracking_row(s: TrackingScore) -> tuple[str, ...]:
    return (
        s.scenario, s.body, s.detector, s.source, str(s.frames), f"{s.position_rmse_m:.3f}", f"{s.yaw_mae_deg:.1f}",
        f"{s.detection_rate:.1%}", f"{s.keypoint_error_px:.1f}",
    )  # fmt: skip


eval_app.command("tracking")(
    with_signature(
        eval_tracking,
        [
            _eval_out("eval-tracking", "Directory for tracking.csv."),
            MKDIR,
            *params_signature(TrackingEvalParams, names=_TRACKING_NAMES),
        ],
    )
)


_FLIGHTS_NAMES = {
    "planners": "--planner", "objectives": "--objective", "scenarios": "--scenario", "bodies": "--body", "seeds": "--seed",
    "duration_s": "--duration", "cache_dir": "--cache-dir",
}  # fmt: skip


def eval_flights(**values: Any) -> None:
    """The closed-loop study: whole flights of every live planner, scored against the truth.

    Each cell (planner and PPA objective, scenario, body, seed) flies the simulator with the live
    loop, reconstructs the flight and scores it: mean per-view and cumulative coverage, window
    coverage and Chamfer distance, actor in view, closest approach, holds. Cells are cached by
    their parameters, so a rerun flies only new ones. Writes flights.csv (one row per flight),
    flights_summary.csv and flights.md (paired differences to greedy, follow and the paper's
    ppa-cuboid/front-cos where flown, bootstrap 95 % intervals; the whole-body model's in a second
    table), a box plot PNG per metric that has values and a PNG of the paired differences per
    table metric.
    """
    from ppacap.evaluation.flights import (
        BASELINES,
        BODY_METRICS,
        METRICS,
        TABLE_METRICS,
        TABLE_NAMES,
        markdown_table,
        run_study,
        summary_rows,
    )
    from ppacap.evaluation.plots import flights_box_figure, flights_difference_figure
    from ppacap.evaluation.scoring import write_csv

    params = build_params(FlightsParams, values, names=_FLIGHTS_NAMES)
    out = check_output(values["out"], dirs=_dirs(values), kind=OutputKind.DIRECTORY)
    start_s = time.perf_counter()
    with _progress("flying and scoring") as on_progress:
        study = run_study(params, on_progress=on_progress)
    wall_s = time.perf_counter() - start_s
    summaries = summary_rows(study.rows, seed=params.bootstrap_seed)
    write_csv(out / "flights.csv", study.rows)
    write_csv(out / "flights_summary.csv", summaries)
    command = f"ppacap eval flights --preset {params.preset.value}"
    figures = [
        flights_box_figure(study.rows, metric, label, out / f"flights_{metric}.png", command=command)
        for metric, label in METRICS.items()
        if any(math.isfinite(row[metric]) for row in study.rows)  # no empty plots of a model the cells did not build
    ]
    figures += [
        flights_difference_figure(
            summaries, metric, TABLE_NAMES[metric][1], BASELINES, out / f"flights_{metric}_differences.png", command=command
        )
        for metric in (*TABLE_METRICS, *BODY_METRICS)
        if any(s[f"{metric}_vs_{baseline}_pairs"] for s in summaries for baseline in BASELINES if s["label"] != baseline)
    ]
    table = markdown_table(summaries)
    computed = len(study.rows) - study.reused
    timing = (
        f"{len(study.rows)} flights ({study.reused} reused from the cache, {computed} flown) in {wall_s:.0f} s; "
        f"{study.computed_s + study.cached_s:.0f} cell-seconds in all"
    )
    (out / "flights.md").write_text(f"# Closed-loop flights, preset {params.preset.value}\n\n{timing}\n\n{table}")
    typer.echo(table, nl=False)
    typer.echo(f"{timing}\nwrote {out}/flights.csv, flights_summary.csv, flights.md and {len(figures)} PNGs")


eval_app.command("flights")(
    with_signature(
        eval_flights,
        [
            _eval_out("eval-flights", "Directory for flights.csv, flights_summary.csv, flights.md and the box plots."),
            MKDIR,
            *params_signature(FlightsParams, names=_FLIGHTS_NAMES),
        ],
    )
)


def train_heading(**values: Any) -> None:
    from ppacap.perception.heading import TrainHeadingParams
    from ppacap.perception.heading import train_heading as train

    params = build_params(TrainHeadingParams, values)
    out = check_output(values["out"], dirs=_dirs(values))
    with _progress("train-heading") as on_progress:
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

Random body shapes, gait phases and viewpoints; keypoint noise relative to the actor's size
and dropped keypoints, as a real detector makes them (left/right swaps optional); every
keypoint inside the image is an input, occluded or not. Seeded and reproducible. Writes the weights (.npz, loaded by `ppacap heading --model`) and a report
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
    return [out, MKDIR, *params_signature(TrainHeadingParams)]


app.command("train-heading")(with_signature(train_heading, _train_parameters()))
