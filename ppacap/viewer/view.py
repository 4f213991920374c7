"""``ppacap view``: flights, reconstructions and evaluation scores in Rerun, on one timeline.

Every input is checked before a viewer starts. The recordings are logged into one Rerun
recording with a blueprint (``blueprint``) that opens on the colour image with its detection,
the depth, the 3D scene and the plots; it goes to the native viewer the rerun-sdk wheel ships,
to an .rrd file, or to the web viewer served on 127.0.0.1 (``rerun --serve-web --bind``: the
SDK's own web server listens on every interface).
"""

from __future__ import annotations

import contextlib
import csv
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ppacap.artifacts.container import ArtifactReader, merged
from ppacap.errors import PpacapError
from ppacap.pipeline.checks import InputFile, check_schemas, open_input
from ppacap.progress import ProgressCallback, report_progress
from ppacap.viewer.scene import (
    COLOR_ENTITY,
    DEPTH_ENTITY,
    EPOCH_AFTER_NS,
    EVAL_PLOTS,
    LATENCY_PLOT,
    OBJECTIVE_PLOTS,
    POSITION_PLOTS,
    RECON_PLOTS,
    TIMELINE,
    TRACK_ENTITY,
    WORLD,
    EvalScore,
    SceneLogger,
)

if TYPE_CHECKING:
    import rerun.blueprint as rrb

APPLICATION_ID = "ppacap"
SCORES_FILE = "flight_scores.csv"
"""What ``ppacap eval flight`` writes into its directory: the scores ``view`` plots."""
SCORE_COLUMNS = ("source", "stamp_ns", "coverage", "chamfer_mm")
HOST = "127.0.0.1"
SERVER_MEMORY_LIMIT = "75%"
"""What the web viewer's gRPC server may hold: a whole recording, so no late viewer misses its start."""
SERVE_TIMEOUT_S = 30.0
ACTOR_MID_HEIGHT_M = 0.9
EYE_BEHIND_DRONE = 1.5
"""The 3D view's first eye: this many times the drone's distance from the actor, behind the drone, and raised."""
EYE_RAISE_M = 2.0


class ViewTarget(str, Enum):
    """Where the recording goes."""

    NATIVE = "native"
    """The native Rerun viewer, spawned (needs a display)."""
    WEB = "web"
    """The web viewer and its data served over HTTP and gRPC on 127.0.0.1, for a browser."""
    RRD = "rrd"
    """An .rrd file, for ``rerun FILE`` elsewhere."""


@dataclass(frozen=True)
class ViewInputs:
    """The checked inputs: recordings (MCAP) with the topics that will be drawn, and evaluation scores."""

    recordings: list[InputFile]
    scores: list[tuple[Path, list[EvalScore]]]


def _shown_topics(file: InputFile) -> list[str]:
    return [t for t, info in file.topics.items() if info.messages and any(SceneLogger.shows(s) for s in info.schema_names)]


def _read_scores(path: Path) -> list[EvalScore]:
    """The rows of an ``eval flight`` scores CSV; a file of another shape is refused."""
    try:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in SCORE_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise PpacapError(f"{path}: not a {SCORES_FILE} of `ppacap eval flight` (no column {', '.join(missing)})")
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    rows.append(EvalScore(row["source"], int(row["stamp_ns"]), float(row["coverage"]), float(row["chamfer_mm"])))
                except (TypeError, ValueError):
                    raise PpacapError(f"{path}, line {line}: stamp_ns, coverage and chamfer_mm must be numbers") from None
    except UnicodeDecodeError:
        raise PpacapError(f"{path}: not a text CSV file") from None
    if not rows:
        raise PpacapError(f"{path}: no scores")
    return rows


def check_view_inputs(paths: Sequence[str | os.PathLike[str]]) -> ViewInputs:
    """Open every input: MCAP recordings, ``eval flight`` CSVs or their directories. Refused with
    one error: an unreadable file, a topic with the wrong schema, a recording with nothing to show."""
    if not paths:
        raise PpacapError("no input files")
    recordings, scores = [], []
    for given in paths:
        path = Path(given)
        if path.is_dir() and (path / SCORES_FILE).is_file():
            scores.append((path / SCORES_FILE, _read_scores(path / SCORES_FILE)))
            continue
        if path.suffix.lower() == ".csv" and path.is_file():
            scores.append((path, _read_scores(path)))
            continue
        file = open_input(path)
        check_schemas(file, file.topics)
        if not _shown_topics(file):
            held = ", ".join(f"{t} ({'/'.join(i.schema_names)})" for t, i in sorted(file.topics.items()) if i.messages)
            raise PpacapError(f"{path}: no topic that ppacap view shows; it holds {held or 'no messages'}")
        recordings.append(file)
    return ViewInputs(recordings, scores)


def blueprint(inputs: ViewInputs, look: FirstLook) -> rrb.Blueprint:
    """The first look: colour image with the detection and the depth on the left, the 3D scene in the
    middle (frustum, drone trail, actor mesh, planned view, reconstruction) seen from behind the
    drone's start and following the track, the plots on the right."""
    import numpy as np
    import rerun.blueprint as rrb

    present = {topic for file in inputs.recordings for topic in _shown_topics(file)}
    camera = f"{WORLD}/drone/camera"
    plots: list[Any] = [rrb.TimeSeriesView(origin=POSITION_PLOTS, name="actor x, y (m): truth, observation, track")]
    if "/loop/step" in present:
        plots.append(rrb.TimeSeriesView(origin=LATENCY_PLOT, name="live loop: frame to setpoint (ms)"))
    if "/plan/view" in present:
        plots.append(rrb.TimeSeriesView(origin=OBJECTIVE_PLOTS, name="planner objective"))
    if "/recon/window" in present:
        plots.append(rrb.TimeSeriesView(origin=RECON_PLOTS, name="reconstruction: mean ICP fitness per window"))
    if inputs.scores:
        plots.append(rrb.TimeSeriesView(origin=f"{EVAL_PLOTS}/coverage_pct", name="coverage (%)"))
        plots.append(rrb.TimeSeriesView(origin=f"{EVAL_PLOTS}/chamfer_mm", name="Chamfer distance (mm)"))
    eye = None
    if look.drone_m is not None and look.actor_m is not None:
        actor, drone = np.array(look.actor_m), np.array(look.drone_m)
        position = actor + EYE_BEHIND_DRONE * (drone - actor) + [0.0, 0.0, EYE_RAISE_M]
        tracking = TRACK_ENTITY if "/actor/track" in present else None
        eye = rrb.EyeControls3D(position=position.tolist(), look_target=actor.tolist(), tracking_entity=tracking)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=camera, contents=[f"$origin/{COLOR_ENTITY}/**"], name="colour and detection"),
                rrb.Spatial2DView(origin=camera, contents=[f"$origin/{DEPTH_ENTITY}"], name="depth"),
            ),
            rrb.Spatial3DView(
                origin=WORLD,
                contents=["$origin/**", f"- {camera}/{DEPTH_ENTITY}"],
                name="scene",
                eye_controls=eye,
            ),
            rrb.Vertical(*plots),
            column_shares=[1.0, 2.0, 1.2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


@dataclass(frozen=True)
class FirstLook:
    """What the recordings start with, read before logging so the blueprint can use it."""

    frames: dict[str, str]
    """Frame id -> entity path, from the first ``/tf`` message of each recording."""
    drone_m: tuple[float, float, float] | None = None
    actor_m: tuple[float, float, float] | None = None
    """The actor's first tracked (else true) position, at half its height."""


def first_look(readers: Sequence[ArtifactReader]) -> FirstLook:
    """The frame tree and where the drone and the actor start, from the first message of a few topics."""
    from ppacap import topics
    from ppacap.messages.foxglove import FrameTransforms
    from ppacap.messages.ppacap import ActorTrack, ActorTruth, DroneState

    def first(topic: str) -> Any:
        return next((m.decode() for r in readers for m in [next(iter(r.messages([topic])), None)] if m is not None), None)

    frames = {WORLD: WORLD}
    for reader in readers:
        head = next(iter(reader.messages([topics.TF])), None)
        pending = list(head.decode_as(FrameTransforms).transforms) if head is not None else []
        while pending:  # parents first, whatever order the message lists them in
            placed = [t for t in pending if t.parent_frame_id in frames]
            if not placed:
                break
            for transform in placed:
                frames.setdefault(transform.child_frame_id, f"{frames[transform.parent_frame_id]}/{transform.child_frame_id}")
            pending = [t for t in pending if t not in placed]
    drone, track, truth = first(topics.DRONE_STATE), first(topics.ACTOR_TRACK), first(topics.ACTOR_TRUTH)
    drone_m = (drone.pose.position.x, drone.pose.position.y, drone.pose.position.z) if isinstance(drone, DroneState) else None
    actor_m = None
    if isinstance(track, ActorTrack) and {"x_m", "y_m"} <= set(track.state_names):
        state = dict(zip(track.state_names, track.state, strict=True))
        actor_m = (state["x_m"], state["y_m"], ACTOR_MID_HEIGHT_M)
    elif isinstance(truth, ActorTruth):
        actor_m = (truth.world_from_actor.position.x, truth.world_from_actor.position.y, ACTOR_MID_HEIGHT_M)
    return FirstLook(frames, drone_m, actor_m)


@dataclass
class ViewOutcome:
    """What was logged and where it went."""

    messages: int
    scores: int
    ready_s: float
    """From the start of ``open_view`` to the .rrd written or the viewer serving."""
    skipped: dict[str, int] = field(default_factory=dict)
    rrd: Path | None = None
    address: str | None = None
    server: subprocess.Popen[bytes] | None = None
    """The web viewer's server process (``ViewTarget.WEB``): it serves until stopped."""
    workdir: Path | None = None
    """Where the served .rrd and the server's log lie; removed by ``stop``."""

    def stop(self) -> None:
        """Stop the web viewer's server, if any, and remove its files."""
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait()
        if self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)


def has_display() -> bool:
    """Whether a native window can open: on Linux, an X11 or Wayland display is set."""
    return not sys.platform.startswith("linux") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        return int(probe.getsockname()[1])


def _log_all(stream: Any, inputs: ViewInputs, look: FirstLook, on_progress: ProgressCallback | None) -> tuple[SceneLogger, int]:
    """Every message of the recordings, merged by log time, then the scores; returns the logger and the message count."""
    readers = [ArtifactReader(file.path) for file in inputs.recordings]
    total = sum(info.messages for file in inputs.recordings for info in file.topics.values())
    first_ns = min((m.log_time_ns for r in readers for m in [next(iter(r.messages()), None)] if m is not None), default=0)
    logger = SceneLogger(stream, frames=look.frames, wall_clock=first_ns >= EPOCH_AFTER_NS)
    done = 0
    report_progress(on_progress, 0, total, "messages")
    for done, raw in enumerate(merged(readers), start=1):
        logger.log(raw)
        if done % 200 == 0:
            report_progress(on_progress, done, total, "messages")
    for _, scores in inputs.scores:
        logger.log_scores(scores)
    logger.finish()
    report_progress(on_progress, done, total, "messages")
    return logger, done


def open_view(
    inputs: ViewInputs,
    *,
    target: ViewTarget,
    rrd: Path | None = None,
    web_port: int | None = None,
    grpc_port: int | None = None,
    on_progress: ProgressCallback | None = None,
) -> ViewOutcome:
    """Log ``inputs`` into one Rerun recording and send it to ``target``: the native viewer, the
    .rrd ``rrd``, or the web viewer served on 127.0.0.1 (ports free at run time unless given)."""
    with _sdk_log_off():
        import rerun as rr

    start_s = time.perf_counter()
    stream = rr.RecordingStream(APPLICATION_ID)
    look = first_look([ArtifactReader(file.path) for file in inputs.recordings])
    layout = blueprint(inputs, look)
    workdir = None
    viewer: _Viewer | None = None
    if target is ViewTarget.NATIVE:
        viewer = _spawn_native()
        stream.connect_grpc(viewer.address, default_blueprint=layout)
    else:
        if rrd is None:
            workdir = Path(tempfile.mkdtemp(prefix="ppacap-view-"))
            rrd = workdir / "view.rrd"
        stream.save(rrd, default_blueprint=layout)
    try:
        logger, messages = _log_all(stream, inputs, look, on_progress)
        try:
            stream.flush()
        except RuntimeError as exc:  # the native viewer went away before it had everything
            if viewer is not None:
                viewer.check_alive()  # it listened, then could not open its window
            raise PpacapError(f"the Rerun viewer stopped taking data: {str(exc).splitlines()[0]}") from None
        stream.disconnect()
        if viewer is not None:
            viewer.check_alive()
        outcome = ViewOutcome(
            messages=messages, scores=sum(len(s) for _, s in inputs.scores), ready_s=0.0, skipped=logger.skipped,
            rrd=rrd if target is ViewTarget.RRD else None, workdir=workdir,
        )  # fmt: skip
        if target is ViewTarget.WEB and rrd is not None:
            outcome.server, outcome.address = _serve_web(rrd, web_port=web_port or free_port(), grpc_port=grpc_port or free_port())
    except BaseException:
        if workdir is not None:
            shutil.rmtree(workdir, ignore_errors=True)
        raise
    outcome.ready_s = time.perf_counter() - start_s
    return outcome


@contextlib.contextmanager
def _sdk_log_off() -> Iterator[None]:
    """While the Rerun SDK loads, RUST_LOG=off (unless the user set it): its own log lines (a
    viewer that went away, at shutdown) would follow ppacap's one error line. The viewer
    processes started later inherit the user's setting, not this one."""
    if "RUST_LOG" in os.environ:
        yield
        return
    os.environ["RUST_LOG"] = "off"
    try:
        yield
    finally:
        del os.environ["RUST_LOG"]


@dataclass
class _Viewer:
    """The native viewer ppacap started: its address, its process and its log."""

    address: str
    process: subprocess.Popen[bytes]
    log: Path

    def check_alive(self, *, grace_s: float = 1.0) -> None:
        """An error with its last log line if it has ended or ends within ``grace_s`` (it may listen
        before it finds that it cannot open a window); the log is removed either way."""
        try:
            self.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            return
        finally:
            detail = self.log.read_text(errors="replace").strip().splitlines() if self.log.exists() else []
            self.log.unlink(missing_ok=True)
        raise PpacapError(f"the Rerun viewer did not start: {detail[-1] if detail else f'exit code {self.process.returncode}'}")


def _spawn_native() -> _Viewer:
    """Start the native viewer on a free port on 127.0.0.1, detached (it stays open after ppacap
    ends), and return it once it listens; one error if it cannot open its window."""
    port = free_port()
    command = [str(_rerun_binary()), "--bind", HOST, "--port", str(port), "--expect-data-soon", "--memory-limit", "75%"]
    with tempfile.NamedTemporaryFile(prefix="ppacap-viewer-", suffix=".log", delete=False) as log:
        viewer = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_listening(viewer, Path(log.name), [port], what="the Rerun viewer")
    except BaseException:
        Path(log.name).unlink(missing_ok=True)
        raise
    return _Viewer(f"rerun+http://{HOST}:{port}/proxy", viewer, Path(log.name))


def _wait_listening(process: subprocess.Popen[bytes], log: Path, ports: Sequence[int], *, what: str) -> None:
    """Return once ``process`` listens on every port; an error with its last log line if it ends or
    does not listen within SERVE_TIMEOUT_S (then it is stopped)."""
    deadline = time.monotonic() + SERVE_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            detail = log.read_text(errors="replace").strip().splitlines()
            raise PpacapError(f"{what} did not start: {detail[-1] if detail else f'exit code {process.returncode}'}")
        if all(_answers(port) for port in ports):
            return
        time.sleep(0.1)
    process.kill()
    process.wait()
    raise PpacapError(f"{what} did not listen on {HOST}:{', '.join(map(str, ports))} within {SERVE_TIMEOUT_S:.0f} s")


def _serve_web(rrd: Path, *, web_port: int, grpc_port: int) -> tuple[subprocess.Popen[bytes], str]:
    """``rerun --serve-web`` of the .rrd, bound to 127.0.0.1; returns once its web viewer answers."""
    command = [
        str(_rerun_binary()), "--serve-web", "--bind", HOST, "--web-viewer-port", str(web_port), "--port", str(grpc_port),
        "--server-memory-limit", SERVER_MEMORY_LIMIT, str(rrd),
    ]  # fmt: skip
    log_path = rrd.with_suffix(".log")
    with log_path.open("wb") as log:
        server = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    _wait_listening(server, log_path, [web_port, grpc_port], what="the web viewer")
    return server, f"http://{HOST}:{web_port}/?url=rerun%2Bhttp://{HOST}:{grpc_port}/proxy"


def _rerun_binary() -> Path:
    """The viewer binary inside the rerun-sdk wheel, run directly: ``python -m rerun`` would put a
    Python process between, whose end would leave the server running."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    folder = Path(spec.origin).parent if spec is not None and spec.origin else None
    if folder is None:
        raise PpacapError("the rerun-sdk package has no viewer binary (rerun_cli): reinstall it with `pip install rerun-sdk`")
    for candidate in (folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun", folder / "rerun.exe", folder / "rerun"):
        if candidate.is_file():
            return candidate
    raise PpacapError(f"no rerun viewer binary in {folder}: reinstall it with `pip install rerun-sdk`")


def _answers(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.5):
            return True
    except OSError:
        return False


__all__ = ["TIMELINE", "ViewInputs", "ViewOutcome", "ViewTarget", "blueprint", "check_view_inputs", "free_port", "has_display", "open_view"]
