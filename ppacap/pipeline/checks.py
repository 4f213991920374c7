"""A command's inputs and outputs, checked before any long work: one clear error in the first second.

An input file must exist and be MCAP; the topics a command reads must carry the schemas ppacap
writes on them (``TOPICS``) and the topics it needs must hold messages. All of it comes from
each file's summary section (``ArtifactReader.topics``), not from reading the messages. A missing
topic's error says what the file given is and which file to add, from what writes each topic.
An output must not be a directory, and its directory must exist unless ``MissingDirs.CREATE``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from ppacap import topics
from ppacap.artifacts import ArtifactError
from ppacap.artifacts.container import ArtifactReader, TopicInfo
from ppacap.errors import PpacapError
from ppacap.messages import MESSAGE_TYPES
from ppacap.messages.foxglove import (
    CameraCalibration,
    CompressedImage,
    FrameTransforms,
    ImageAnnotations,
    Log,
    PointCloud,
    PosesInFrame,
    RawImage,
    SceneUpdate,
)
from ppacap.messages.ppacap import (
    ActorObservation,
    ActorTrack,
    ActorTruth,
    BodyModel,
    CoverageState,
    Detection,
    DroneState,
    LoopStep,
    ReconWindow,
    ViewPlan,
)
from ppacap.pipeline.stage import Params, Stage

FLIGHT = "a flight recording (`ppacap fly`)"
SIMULATED_FLIGHT = "a simulated flight recording (`ppacap fly` with the simulator's camera)"
RECONSTRUCTION = "a reconstruction (`ppacap reconstruct`)"


def _output_of(command: str) -> str:
    return f"the output of `ppacap {command}`"


@dataclass(frozen=True)
class TopicSpec:
    """What a known topic carries and what writes it."""

    schemas: tuple[str, ...]
    source: str
    """A file that holds the topic, said as the file to add (``FLIGHT``, ``RECONSTRUCTION``, ...)."""


TOPICS: dict[str, TopicSpec] = {
    topics.COLOR: TopicSpec((CompressedImage.schema_name,), FLIGHT),
    topics.DEPTH: TopicSpec((CompressedImage.schema_name, RawImage.schema_name), FLIGHT),  # PNG or raw 16UC1
    topics.MASK: TopicSpec((CompressedImage.schema_name,), SIMULATED_FLIGHT),
    topics.CALIBRATION: TopicSpec((CameraCalibration.schema_name,), FLIGHT),
    topics.TF: TopicSpec((FrameTransforms.schema_name,), FLIGHT),
    topics.DRONE_STATE: TopicSpec((DroneState.schema_name,), FLIGHT),
    topics.DRONE_PATH: TopicSpec((PosesInFrame.schema_name,), _output_of("drone-path")),
    topics.ACTOR_TRUTH: TopicSpec((ActorTruth.schema_name,), SIMULATED_FLIGHT),
    topics.ACTOR_MESH: TopicSpec((SceneUpdate.schema_name,), SIMULATED_FLIGHT),
    topics.DETECTION: TopicSpec((Detection.schema_name,), _output_of("detect")),
    topics.DETECTION_OVERLAY: TopicSpec((ImageAnnotations.schema_name,), _output_of("detect")),
    topics.ACTOR_OBSERVATION: TopicSpec((ActorObservation.schema_name,), _output_of("localize")),
    topics.ACTOR_TRACK: TopicSpec((ActorTrack.schema_name,), _output_of("track")),
    topics.VIEW_PLAN: TopicSpec((ViewPlan.schema_name,), _output_of("plan")),
    topics.PLAN_SCENE: TopicSpec((SceneUpdate.schema_name,), _output_of("plan")),
    topics.PLAN_COVERAGE: TopicSpec((CoverageState.schema_name,), _output_of("plan")),
    topics.RECON_CLOUD: TopicSpec((PointCloud.schema_name,), RECONSTRUCTION),
    topics.RECON_POSES: TopicSpec((PosesInFrame.schema_name,), RECONSTRUCTION),
    topics.RECON_WINDOW: TopicSpec((ReconWindow.schema_name,), RECONSTRUCTION),
    topics.RECON_BODY: TopicSpec((SceneUpdate.schema_name,), RECONSTRUCTION),
    topics.RECON_BODY_MODEL: TopicSpec((BodyModel.schema_name,), RECONSTRUCTION),
    topics.RECON_BODY_MESH: TopicSpec((SceneUpdate.schema_name,), RECONSTRUCTION),
    topics.LOOP_STEP: TopicSpec((LoopStep.schema_name,), FLIGHT),
    topics.LOG: TopicSpec((Log.schema_name,), FLIGHT),
}
"""Every topic ppacap writes (``ppacap.topics``): its schemas and the file that holds it."""


@dataclass(frozen=True)
class InputFile:
    """An input file that opened as MCAP, with its topics from the summary."""

    path: Path
    topics: dict[str, TopicInfo]

    def has(self, topic: str) -> bool:
        info = self.topics.get(topic)
        return info is not None and info.messages > 0

    def holds(self) -> str:
        """What the file is, by the topics it has: ``a flight recording (`ppacap fly`)``, ``the output of `ppacap detect```."""
        present = [topic for topic in self.topics if self.has(topic)]
        if not present:
            return "no messages"
        sources = [TOPICS[t].source for t in present if t in TOPICS and t != topics.LOG]
        if any(source in (FLIGHT, SIMULATED_FLIGHT) for source in sources):
            return FLIGHT
        return " and ".join(dict.fromkeys(sources)) or f"only {', '.join(sorted(present))}"


def open_input(path: str | os.PathLike[str]) -> InputFile:
    """The file's topics from its summary; ArtifactError for a missing, empty or non-MCAP file."""
    return InputFile(Path(path), ArtifactReader(path).topics())


def check_schemas(file: InputFile, read: Iterable[str]) -> None:
    """Refuse a topic the command reads that carries another of ppacap's schemas than the one
    ppacap writes there; a schema ppacap does not know is left to the stage, which names it in a warning."""
    for topic in read:
        info, spec = file.topics.get(topic), TOPICS.get(topic)
        if info is None or spec is None:
            continue
        wrong = [name for name in info.schema_names if name in MESSAGE_TYPES and name not in spec.schemas]
        if wrong:
            raise ArtifactError(f"{file.path}: topic {topic} carries {', '.join(wrong)}, expected {' or '.join(spec.schemas)}")


def _sources(missing: Sequence[str]) -> str:
    """The files that hold the ``missing`` topics (a simulated flight counting as the flight)."""
    sources = dict.fromkeys(TOPICS[t].source if t in TOPICS else f"a file with {t}" for t in missing)
    if SIMULATED_FLIGHT in sources:
        sources.pop(FLIGHT, None)
    return " and ".join(sources)


def check_stage_inputs(stage: Stage, params: Params, files: Sequence[InputFile]) -> None:
    """The stage's topics carry the right schemas and the topics it needs for ``params`` hold
    messages in one input or another (the error says which file to add)."""
    if not files:
        raise PpacapError(f"stage {stage.name}: no input files")
    for file in files:
        check_schemas(file, stage.input_topics)
    missing = [topic for topic in stage.required(params) if not any(file.has(topic) for file in files)]
    if missing:
        names = ", ".join(str(file.path) for file in files)
        held = (
            f", which holds {files[0].holds()}"
            if len(files) == 1
            else " (" + "; ".join(f"{file.path} holds {file.holds()}" for file in files) + ")"
        )
        raise ArtifactError(
            f"stage {stage.name}: no messages on {', '.join(missing)} in {names}{held}: add {_sources(missing)} to the inputs"
        )


def planned_output(stage: Stage, path: Path, inputs: Sequence[InputFile]) -> InputFile:
    """What a stage's output will hold, for checking a pipeline before it runs: the declared
    output topics, or for a stage that passes its input through, the inputs' topics."""
    if stage.output_topics is None:
        found = {topic: info for file in inputs for topic, info in file.topics.items()}
    else:
        found = {topic: TopicInfo(topic, (schema,), 1) for topic, schema in stage.output_topics.items()}
    return InputFile(path, found)


@dataclass(frozen=True)
class InputSpec:
    """One input file of a command: what it is given as, the topics it must hold and those read besides."""

    role: str
    required: tuple[str, ...]
    read: tuple[str, ...] = ()


def check_input(path: str | os.PathLike[str], spec: InputSpec) -> InputFile:
    """``path`` opens as MCAP and holds what ``spec`` asks; the error says what it holds instead."""
    file = open_input(path)
    check_schemas(file, (*spec.required, *spec.read))
    missing = [topic for topic in spec.required if not file.has(topic)]
    if missing:
        raise ArtifactError(
            f"{file.path}, the {spec.role}: no messages on {', '.join(missing)}; it holds {file.holds()}, not {_sources(missing)}"
        )
    return file


class MissingDirs(str, Enum):
    """What to do about an output's directory that does not exist."""

    REFUSE = "refuse"
    """A user error: a mistyped path should not silently become a new directory tree."""
    CREATE = "create"
    """Create it (``--mkdir``; declared pipelines, whose outputs are checked against their workdir)."""


class OutputKind(str, Enum):
    FILE = "file"
    DIRECTORY = "directory"


def check_output(path: str | os.PathLike[str], *, dirs: MissingDirs = MissingDirs.REFUSE, kind: OutputKind = OutputKind.FILE) -> Path:
    """Refuse an output that cannot be written, before any work: a directory where a file goes (or
    a file where a directory goes), a missing directory (unless ``dirs`` creates it, which the writer
    does), or one that is not writable. Nothing is created here."""
    path = Path(path)
    if kind is OutputKind.FILE and path.is_dir():
        raise PpacapError(f"{path}: is a directory, not an output file")
    if kind is OutputKind.DIRECTORY and path.exists() and not path.is_dir():
        raise PpacapError(f"{path}: is a file, not an output directory")
    parent = path.parent
    if not parent.exists():
        if dirs is MissingDirs.REFUSE:
            raise PpacapError(f"{parent}: no such directory for {path} (create it, or pass --mkdir)")
        while not parent.exists():
            parent = parent.parent
    if not parent.is_dir():
        raise PpacapError(f"{parent}: is not a directory, so {path} cannot be written")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PpacapError(f"{path}: cannot write: permission denied in {parent}")
    return path
