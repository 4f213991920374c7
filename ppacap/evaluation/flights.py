"""``ppacap eval flights``: the closed-loop planner study (issue 15).

Whole simulated flights of every live planner (``ppacap.live.config.FlyPlanner``, each PPA objective
separately) over scenarios, body shapes and seeds. A cell is one flight, a pure function of its
parameters; its scores are cached on disk as one JSON file named by a hash of the cell and
``STUDY_VERSION`` (and, for a cell that builds the whole-body model, ``BODY_VERSION``), so a rerun
or an extended study flies only the cells it has not seen. Planners are compared by paired
differences over the same (scenario, body, seed) cells, with seeded bootstrap confidence intervals.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from enum import Enum
from pathlib import Path

import numpy as np
from pydantic import Field, NonNegativeInt, field_validator

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.bodyfit.wholebody import BodyOutput
from ppacap.evaluation.cells import map_cells
from ppacap.evaluation.experiments import check_scheduler_address
from ppacap.evaluation.scoring import FlightEvalParams, TruthScorer, check_body_names, score_frames, score_whole_body, score_windows
from ppacap.evaluation.statistics import bootstrap_mean_ci
from ppacap.geometry.camera import CameraPreset
from ppacap.live.config import BodyParams, FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.messages.ppacap import LoopStep
from ppacap.pipeline.cache import default_cache_dir
from ppacap.pipeline.stage import Params
from ppacap.planning.planners import PLANNERS, Planner
from ppacap.planning.ppa import PAPER_OBJECTIVE, Objective
from ppacap.progress import ProgressCallback, report_progress
from ppacap.sim.body import NAMED_SHAPES
from ppacap.sim.path import Scenario

STUDY_VERSION = 6
"""Part of every cell's cache key: bump it when what a cell computes changes, so old results are not reused."""
BODY_VERSION = 9
"""Part of the cache key of the cells that build the whole-body model (only theirs): bump it when the
body fit or the fusion changes, so a study without the model keeps its cells. 2: three more pose rounds;
3: poses pooled by gait phase;
4: the pose prior over each joint's walking range; 5: and the soles' level; 6: the body fills its silhouette; 7: from either side of its edge;
8: hidden model vertices take no points or edge; 9: the root path smoothed by a local line or quadratic, by their estimated risk."""


class FlightsPreset(str, Enum):
    FULL = "full"
    """The issue's study: 30 s flights with the D435 at 640x480, 4 scenarios x 3 bodies x 3 seeds."""
    QUICK = "quick"
    """A few minutes: 3 s flights at 424x240, 2 scenarios x 1 body x 2 seeds, no whole-body model."""


@dataclass(frozen=True)
class FlightsPresetSpec:
    duration_s: float
    camera: CameraPreset
    scenarios: tuple[Scenario, ...]
    bodies: tuple[str, ...]
    seeds: tuple[int, ...]
    whole_body: BodyOutput
    """Whether each flight's reconstruction builds (and the study scores) the whole-body model."""


FLIGHTS_PRESETS = {
    FlightsPreset.FULL: FlightsPresetSpec(30.0, CameraPreset.D435, tuple(Scenario), tuple(NAMED_SHAPES), (0, 1, 2), BodyOutput.FUSED),
    FlightsPreset.QUICK: FlightsPresetSpec(
        3.0, CameraPreset.D435_424, (Scenario.LINE, Scenario.CIRCLE), ("average",), (0, 1), BodyOutput.NONE
    ),  # no whole-body model: its fit and scoring would take the preset past its 10 minutes
}


def uses_objective(planner: FlyPlanner) -> bool:
    """Whether the live planner reads the PPA objective (so each objective is its own planner in the study)."""
    spec = next((PLANNERS[p] for p in Planner if p.value == planner.value), None)
    return spec is not None and "objective" in spec.params


def planner_labels() -> list[str]:
    """What ``--planner`` takes: every live planner's name, and NAME/OBJECTIVE for those with an objective."""
    names = [planner.value for planner in FlyPlanner]
    return names + [f"{planner.value}/{objective.value}" for planner in FlyPlanner if uses_objective(planner) for objective in Objective]


class FlightsParams(Params):
    """The flights ``ppacap eval flights`` flies and scores, where its cells run and where their results are cached."""

    preset: FlightsPreset = Field(FlightsPreset.QUICK, description="full (30 s, d435, 4 scenarios x 3 bodies x 3 seeds) or quick.")
    planners: list[str] = Field(
        [],
        description="Live planners to fly (repeat): NAME (one with an objective, each --objective) or NAME/OBJECTIVE "
        "(that one only, e.g. ppa-observed/front-cos); default: every one ppacap fly knows.",
    )
    objectives: list[Objective] = Field(
        list(Objective), min_length=1, description="PPA objectives, each flown as its own planner (repeat)."
    )
    scenarios: list[Scenario] = Field([], description="Actor paths (repeat; default: the preset's).")
    bodies: list[str] = Field([], description="Body shapes: average, tall-male, short-female (repeat; default: the preset's).")
    seeds: list[NonNegativeInt] = Field([], description="Flight seeds (repeat; default: the preset's).")
    duration_s: float | None = Field(None, gt=0.0, le=600.0, description="Seconds per flight (default: the preset's).")
    whole_body: BodyOutput | None = Field(
        None,
        description="Build and score the whole-body model of each flight: fused or none (default: the preset's, full fused, quick none).",
    )
    bootstrap_seed: int = Field(0, ge=0, description="Seed of the bootstrap confidence intervals.")
    workers: int = Field(2, ge=1, description="Local worker processes.")
    scheduler: str | None = Field(
        None,
        description="Run the cells on this Dask cluster (tcp://HOST:PORT or tls://HOST:PORT) instead; "
        "it must be a trusted cluster: Dask unpickles what it receives, so a scheduler can run any code here.",
    )
    cache_dir: Path | None = Field(None, description="Cell results go under DIR/flights (default: ppacap's cache directory).")

    @field_validator("planners")
    @classmethod
    def _planner_labels(cls, values: list[str]) -> list[str]:
        known = planner_labels()
        unknown = [value for value in values if value not in known]
        if unknown:
            raise ValueError(f"unknown planner {unknown[0]!r}: one of {', '.join(known)}")
        return values

    @field_validator("scheduler")
    @classmethod
    def _scheduler_address(cls, value: str | None) -> str | None:
        return None if value is None else check_scheduler_address(value)


@dataclass(frozen=True)
class FlightCell:
    """One flight of the study: everything its scores depend on."""

    planner: str
    objective: str
    """The PPA objective, or empty for a planner that has none."""
    scenario: str
    body: str
    seed: int
    duration_s: float
    camera: str
    whole_body: str
    """``BodyOutput``: whether the reconstruction builds the whole-body model."""

    @property
    def label(self) -> str:
        """The planner as the study names it: ``ppa-cuboid/front-cos`` for a planner with an objective."""
        return f"{self.planner}/{self.objective}" if self.objective else self.planner

    def flight_params(self) -> FlightParams:
        """The simulated flight this cell flies (no mesh preview: the study does not look at it)."""
        plan = LivePlanParams(planner=FlyPlanner(self.planner))
        if self.objective:
            plan = plan.model_copy(update={"objective": Objective(self.objective)})
        camera = SimCameraConfig(
            duration_s=self.duration_s, scenario=Scenario(self.scenario), mesh_rate_hz=0.0, body=BodyParams.of(NAMED_SHAPES[self.body])
        )
        return FlightParams(camera=camera, seed=self.seed, camera_preset=CameraPreset(self.camera), plan=plan)

    @property
    def versions(self) -> dict[str, int]:
        """The code versions the cell's scores depend on: the study's, and the whole-body model's where it is built."""
        body = {} if self.whole_body == BodyOutput.NONE.value else {"body_version": BODY_VERSION}
        return {"study_version": STUDY_VERSION, **body}

    @property
    def key(self) -> str:
        text = json.dumps({**self.versions, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:32]


def study_cells(params: FlightsParams) -> list[FlightCell]:
    """Every cell of the study, scenario by scenario, body by body, seed by seed, planner by planner."""
    spec = FLIGHTS_PRESETS[params.preset]
    objectives = [objective.value for objective in params.objectives]
    labels: dict[tuple[str, str], None] = {}  # in the order asked, each once
    for name in params.planners or [planner.value for planner in FlyPlanner]:
        planner, _, objective = name.partition("/")
        chosen = [objective] if objective else objectives if uses_objective(FlyPlanner(planner)) else [""]
        labels.update(dict.fromkeys((planner, each) for each in chosen))
    duration_s = params.duration_s if params.duration_s is not None else spec.duration_s
    whole_body = params.whole_body if params.whole_body is not None else spec.whole_body
    return [
        FlightCell(planner, objective, scenario.value, body, seed, duration_s, spec.camera.value, whole_body.value)
        for scenario in params.scenarios or spec.scenarios
        for body in check_body_names(params.bodies or spec.bodies)
        for seed in params.seeds or spec.seeds
        for planner, objective in labels
    ]


def flight_cell(cell: FlightCell) -> dict:
    """Fly the cell, reconstruct it and score it against the truth (a pure function of the cell)."""
    from ppacap.bodyfit.wholebody import read_whole_body
    from ppacap.live.flight import run_flight
    from ppacap.pipeline.cache import CacheStore
    from ppacap.pipeline.runner import run_stage
    from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructStageParams

    with tempfile.TemporaryDirectory(prefix="ppacap-flights-") as directory:
        work = Path(directory)
        flight, recon = work / "flight.mcap", work / "recon.mcap"
        summary = run_flight(cell.flight_params(), flight)
        scorer = TruthScorer.from_flight(flight)
        views = score_frames(flight, scorer)
        params = ReconstructStageParams(body={"model": cell.whole_body})
        run_stage(RECONSTRUCT, params, [flight], recon, cache=CacheStore(work / "cache"))
        has_windows = any(True for _ in ArtifactReader(recon).messages([topics.RECON_CLOUD]))
        windows = score_windows(recon, scorer) if has_windows else []
        whole = read_whole_body(recon)
        body = [] if whole is None else score_whole_body(whole, scorer, instants=FlightEvalParams().body_instants).scores
        fused, plain = ([s for s in body if s.source == source] for source in ("body", "body-fit"))
        holds = sum(raw.decode_as(LoopStep).action == "hold" for raw in ArtifactReader(flight).messages([topics.LOOP_STEP]))
    return {
        **asdict(cell),
        "label": cell.label,
        "frames": summary.frames,
        "view_coverage_pct": 100.0 * _mean([v.coverage for v in views]),
        "cumulative_coverage_pct": 100.0 * scorer.cumulative_coverage,
        "view_cd_mm": _mean([v.chamfer_mm for v in views]),
        "windows": len(windows),
        "window_coverage_pct": 100.0 * _mean([w.coverage for w in windows]),
        "window_cd_mm": _mean([w.chamfer_mm for w in windows]),
        "body_coverage_pct": 100.0 * _mean([b.coverage for b in fused]),
        "body_cd_mm": _mean([b.chamfer_mm for b in fused]),
        "body_fit_cd_mm": _mean([b.chamfer_mm for b in plain]),
        "actor_in_view_pct": 100.0 * summary.actor_in_view,
        "closest_approach_m": summary.min_range_m,
        "holds": int(holds),
    }


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def _timed_cell(cell: FlightCell) -> tuple[dict, float]:
    """A cell's row and the seconds it took to compute (kept beside the row in the cache, not in it)."""
    start = time.perf_counter()
    row = flight_cell(cell)
    return row, time.perf_counter() - start


def _cache_path(cache_dir: Path, cell: FlightCell) -> Path:
    return cache_dir / "flights" / f"{cell.key}.json"


BODY_FIELDS = ("body_coverage_pct", "body_cd_mm", "body_fit_cd_mm")
"""The row's fields that only a cell with the whole-body model fills."""


def _cached(cache_dir: Path, cell: FlightCell) -> dict | None:
    """The cached entry of a cell, or None when there is none (or an unreadable one, computed again).

    A cell without the whole-body model reuses the same cell with it, less its body fields: the flight,
    its frames and its windows do not depend on whether the model is built.
    """
    entry = _read_entry(cache_dir, cell)
    if entry is None and cell.whole_body == BodyOutput.NONE.value:
        fused = _read_entry(cache_dir, replace(cell, whole_body=BodyOutput.FUSED.value))
        if fused is not None:
            entry = {**fused, "row": {**fused["row"], "whole_body": cell.whole_body, **dict.fromkeys(BODY_FIELDS, math.nan)}}
    return entry


def _read_entry(cache_dir: Path, cell: FlightCell) -> dict | None:
    """The entry stored under the cell's own key, if it is readable and of this study's (and body model's) version."""
    try:
        entry = json.loads(_cache_path(cache_dir, cell).read_text())
    except (OSError, ValueError):
        return None
    current = entry.get("cell") == asdict(cell) and all(entry.get(name) == value for name, value in cell.versions.items())
    return entry if current else None


def _store(cache_dir: Path, cell: FlightCell, row: dict, compute_s: float) -> None:
    """Write a cell's entry atomically (a temporary file renamed into place), so readers never see half of one."""
    path = _cache_path(cache_dir, cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    entry = {**cell.versions, "cell": asdict(cell), "row": row, "compute_s": compute_s}
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".json")
    with os.fdopen(handle, "w") as out:
        json.dump(entry, out)
    os.replace(temporary, path)


@dataclass(frozen=True)
class StudyRun:
    """The study's rows in cell order, how many came from the cache, and the compute seconds of the cells."""

    rows: list[dict]
    reused: int
    computed_s: float
    """Seconds the newly computed cells took, summed over the workers."""
    cached_s: float
    """Seconds the reused cells took when they were computed."""


def run_study(params: FlightsParams, *, on_progress: ProgressCallback | None = None) -> StudyRun:
    """Every cell's row: from the cache where present, else flown on a process pool or the Dask cluster and cached."""
    cells = study_cells(params)
    cache_dir = params.cache_dir if params.cache_dir is not None else default_cache_dir()
    rows: dict[int, dict] = {}
    computed_s = cached_s = 0.0
    todo: list[int] = []
    for index, cell in enumerate(cells):
        entry = _cached(cache_dir, cell)
        if entry is None:
            todo.append(index)
        else:
            rows[index] = entry["row"]
            cached_s += entry["compute_s"]
    reused = len(rows)
    report_progress(on_progress, len(rows), len(cells), "cells")

    def finished(index: int, row: dict, compute_s: float) -> None:
        nonlocal computed_s
        _store(cache_dir, cells[index], row, compute_s)
        rows[index] = row
        computed_s += compute_s
        report_progress(on_progress, len(rows), len(cells), "cells")

    map_cells(
        _timed_cell, [cells[i] for i in todo], on_result=lambda position, result: finished(todo[position], *result),
        scheduler=params.scheduler, workers=params.workers,
    )  # fmt: skip
    return StudyRun([rows[index] for index in range(len(cells))], reused, computed_s, cached_s)


METRICS = {
    "cumulative_coverage_pct": "cumulative coverage [%]",
    "view_coverage_pct": "mean per-view coverage [%]",
    "window_coverage_pct": "window coverage [%]",
    "window_cd_mm": "window Chamfer distance [mm]",
    "body_coverage_pct": "whole-body model coverage [%]",
    "body_cd_mm": "whole-body model Chamfer distance [mm]",
    "actor_in_view_pct": "actor in view [%]",
    "closest_approach_m": "closest approach, camera to actor ground point [m]",
}
"""The per-flight metrics the figures show, with their axis labels."""
TABLE_METRICS = ("cumulative_coverage_pct", "window_cd_mm")
BODY_METRICS = ("body_coverage_pct", "body_cd_mm")
"""The whole-body model's, in a table of their own when a cell built it."""
BASELINES = ("greedy", "follow", f"ppa-cuboid/{PAPER_OBJECTIVE.value}")
"""What every planner is compared with, where the study flew it: the simple baselines and the paper's method."""
ALL_SCENARIOS = "all"


def paired_difference(rows: list[dict], label: str, baseline: str, metric: str, *, seed: int) -> tuple[float, float, float, int]:
    """Mean of ``label`` minus ``baseline`` over the cells both flew (same scenario, body, seed) where both
    have a finite value, its bootstrap 95 % interval, and the number of pairs (nan and 0 pairs when none)."""
    by_cell = {(r["scenario"], r["body"], r["seed"], r["label"]): r.get(metric, math.nan) for r in rows}
    pairs = [
        value - by_cell[(s, b, seed_, baseline)]
        for (s, b, seed_, name), value in by_cell.items()
        if name == label and (s, b, seed_, baseline) in by_cell and math.isfinite(value) and math.isfinite(by_cell[(s, b, seed_, baseline)])
    ]
    if not pairs:
        return math.nan, math.nan, math.nan, 0
    return (*bootstrap_mean_ci(np.array(pairs), seed=seed), len(pairs))


def summary_rows(rows: list[dict], *, seed: int) -> list[dict]:
    """Per (planner, scenario, and all scenarios together): flights, the mean of each table metric, and its
    paired difference to each baseline with the bootstrap interval."""
    labels = list(dict.fromkeys(r["label"] for r in rows))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    out = []
    for scenario in [*scenarios, ALL_SCENARIOS] if len(scenarios) > 1 else scenarios:
        chosen = [r for r in rows if scenario in (ALL_SCENARIOS, r["scenario"])]
        for label in labels:
            mine = [r for r in chosen if r["label"] == label]
            summary: dict = {"label": label, "scenario": scenario, "flights": len(mine)}
            for metric in (*TABLE_METRICS, *BODY_METRICS):
                summary[metric] = _mean([r[metric] for r in mine if math.isfinite(r.get(metric, math.nan))])
                for baseline in BASELINES:
                    mean, low, high, pairs = paired_difference(chosen, label, baseline, metric, seed=seed)
                    summary |= {f"{metric}_vs_{baseline}": mean, f"{metric}_vs_{baseline}_low": low, f"{metric}_vs_{baseline}_high": high}
                    summary[f"{metric}_vs_{baseline}_pairs"] = pairs
            out.append(summary)
    return out


def _difference_text(summary: dict, metric: str, baseline: str) -> str:
    """``+1.23 [+0.50, +2.00]``: the paired difference and its interval; empty for the baseline itself or without pairs."""
    key = f"{metric}_vs_{baseline}"
    if summary["label"] == baseline or not math.isfinite(summary[key]):
        return ""
    return f"{summary[key]:+.2f} [{summary[key + '_low']:+.2f}, {summary[key + '_high']:+.2f}]"


TABLE_NAMES = {
    "cumulative_coverage_pct": ("cum. coverage [%]", "Δ cum. coverage [pp]"),
    "window_cd_mm": ("window CD [mm]", "Δ window CD [mm]"),
    "body_coverage_pct": ("body coverage [%]", "Δ body coverage [pp]"),
    "body_cd_mm": ("body CD [mm]", "Δ body CD [mm]"),
}
"""Each table metric's column names: its mean's and its paired difference's."""


def markdown_table(summaries: list[dict]) -> str:
    """Planner x scenario: cumulative coverage and window CD, with the paired differences to each baseline the
    study flew; then the same for the whole-body model's coverage and Chamfer distance, where cells built it."""
    tables = [_metric_table(summaries, TABLE_METRICS)]
    if any(math.isfinite(s[metric]) for s in summaries for metric in BODY_METRICS):
        tables.append(_metric_table([s for s in summaries if math.isfinite(s[BODY_METRICS[0]])], BODY_METRICS))
    return "\n".join(tables)


def _metric_table(summaries: list[dict], metrics: tuple[str, ...]) -> str:
    baselines = [b for b in BASELINES if any(s[f"{metrics[0]}_vs_{b}_pairs"] for s in summaries)]
    header = ["planner", "scenario", "flights", *(TABLE_NAMES[m][0] for m in metrics)]
    header += [f"{TABLE_NAMES[m][1]} vs {baseline}" for baseline in baselines for m in metrics]
    lines = ["| " + " | ".join(header) + " |", "| --- | --- |" + " ---: |" * (len(header) - 2)]
    for s in summaries:
        cells = [s["label"], s["scenario"], str(s["flights"]), *(f"{s[m]:.2f}" for m in metrics)]
        cells += [_difference_text(s, metric, baseline) for baseline in baselines for metric in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
