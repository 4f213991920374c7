"""Scoring recorded simulated flights and their reconstructions against the ground truth.

Every score comes from ``ppacap.metrics`` (the same code the planners' upper bounds use): the
coverage of the true mesh's triangles by the points (prism test) and the Chamfer distance to
points sampled on the true surface, at the instant the points show the actor.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ppacap import topics
from ppacap.artifact import ArtifactReader
from ppacap.errors import PpacapError
from ppacap.frames import FrameGrouper, world_from_camera
from ppacap.images import decode_depth, decode_mask
from ppacap.messages.foxglove import CameraCalibration, CompressedImage, RawImage
from ppacap.messages.ppacap import ActorTruth
from ppacap.metrics import PrismIndex, chamfer_parts_mm, surface_samples
from ppacap.pointcloud import backproject
from ppacap.reconstruct import decode_cloud
from ppacap.stage import Envelope

ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class ViewScore:
    """How well one set of points (a frame's view or a fused window) captures the true actor."""

    source: str
    """``frame`` (one recorded view) or ``window`` (a reconstruction window)."""
    stamp_ns: int
    points: int
    coverage: float
    chamfer_mm: float
    chamfer_forward_mm: float
    chamfer_backward_mm: float

    def as_row(self) -> dict:
        return asdict(self)


class TruthScorer:
    """Regenerates the true mesh at a recorded instant and scores points against it."""

    def __init__(self, truths: dict[int, ActorTruth], *, samples: int = 20000, seed: int = 0) -> None:
        self._truths = truths
        self._samples = samples
        self._seed = seed

    @classmethod
    def from_flight(cls, flight: str | os.PathLike[str], **kwargs) -> TruthScorer:
        truths = {raw.log_time_ns: raw.decode() for raw in ArtifactReader(flight).messages([topics.ACTOR_TRUTH])}
        if not truths:
            raise PpacapError(f"{flight}: no {topics.ACTOR_TRUTH} messages: only simulated flights can be scored")
        return cls(truths, **kwargs)

    def score(self, source: str, stamp_ns: int, points_m: np.ndarray) -> ViewScore:
        from ppacap.sim.actor import regenerate

        truth = self._truths.get(stamp_ns)
        if truth is None:
            raise PpacapError(f"no {topics.ACTOR_TRUTH} at {stamp_ns} ns to score the {source} against")
        vertices, triangles = regenerate(truth)
        covered = (PrismIndex(vertices, triangles).counts(points_m) > 0).mean()
        forward, backward = chamfer_parts_mm(points_m, surface_samples(vertices, triangles, self._samples, seed=self._seed))
        return ViewScore(source, stamp_ns, len(points_m), float(covered), 0.5 * (forward + backward), forward, backward)


def score_frames(flight: str | os.PathLike[str], scorer: TruthScorer, *, every_n: int = 1, on_progress: ProgressCallback | None = None) -> list[ViewScore]:
    """Scores of the actor points of every ``every_n``-th recorded frame (depth + mask + pose)."""
    reader = ArtifactReader(flight)
    wanted = [topics.DEPTH, topics.MASK, topics.CALIBRATION, topics.TF, topics.DRONE_STATE]
    grouper = FrameGrouper()
    scores: list[ViewScore] = []
    index = 0

    def score(frame) -> None:
        nonlocal index
        depth = frame.get(topics.DEPTH, RawImage)
        mask = frame.get(topics.MASK, CompressedImage)
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        pose = world_from_camera(frame)
        if depth is None or mask is None or calibration is None or pose is None:
            return
        index += 1
        if (index - 1) % every_n:
            return
        k = np.asarray(calibration.K, dtype=float).reshape(3, 3)
        points = backproject(np.nan_to_num(decode_depth(depth)), k, pose, mask=decode_mask(mask))
        scores.append(scorer.score("frame", frame.stamp_ns, points))

    for raw in reader.messages(wanted):
        done = grouper.add(Envelope.from_raw(raw))
        if done is not None:
            score(done)
            if on_progress is not None:
                on_progress(reader.position, reader.report.size_bytes)
    last = grouper.flush()
    if last is not None:
        score(last)
    return scores


def score_windows(recon: str | os.PathLike[str], scorer: TruthScorer, *, on_progress: ProgressCallback | None = None) -> list[ViewScore]:
    """Scores of every fused window cloud of a reconstruction."""
    reader = ArtifactReader(recon)
    scores = []
    for raw in reader.messages([topics.RECON_CLOUD]):
        points, _ = decode_cloud(raw.decode())
        scores.append(scorer.score("window", raw.log_time_ns, points))
        if on_progress is not None:
            on_progress(reader.position, reader.report.size_bytes)
    if not scores:
        raise PpacapError(f"{recon}: no {topics.RECON_CLOUD} messages (is it the output of `ppacap reconstruct`?)")
    return scores
