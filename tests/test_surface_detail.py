"""The simulated actor's surface detail: clothing and hair that no anny shape can express, regenerated exactly."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.messages.ppacap import ActorTruth
from ppacap.sim import actor
from ppacap.sim.actor import Actor, regenerate, regenerate_many
from ppacap.sim.body import PHENOTYPES, BodyModel, BodyShape, SurfaceDetail, anny_model, body_model, surface_detail, vertex_normals
from ppacap.sim.gait import standing_pose
from ppacap.sim.path import ActorPath, Scenario

DETAIL = SurfaceDetail(amplitude_m=0.03, seed=0)


@pytest.fixture(scope="module")
def dressed():
    """The average body in the default clothing and hair."""
    return body_model(BodyShape(), detail=DETAIL)


def edges(triangles: np.ndarray) -> np.ndarray:
    return np.unique(np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)


def vertex_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    corners = vertices[triangles]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return np.bincount(triangles.ravel(), np.repeat(area / 3, 3), minlength=len(vertices))


def test_the_detail_is_seeded_and_as_large_as_asked(body, dressed):
    offsets = dressed.vertex_offsets_m
    assert offsets.shape == (13718,)
    again = BodyModel(BodyShape(), detail=DETAIL).vertex_offsets_m
    assert np.array_equal(offsets, again), "the same seed gives the same clothing"
    other = SurfaceDetail(0.03, seed=1).offsets(body.rest_vertices, triangles=body.triangles, dominant_bones=body.dominant_bones)
    assert np.abs(other - offsets).max() > 0.01, "another seed gives other clothing"
    assert np.abs(offsets).max() == pytest.approx(0.03, rel=1e-12)
    small = SurfaceDetail(0.01, seed=1).offsets(body.rest_vertices, triangles=body.triangles, dominant_bones=body.dominant_bones)
    assert np.abs(small).max() == pytest.approx(0.01, rel=1e-12)
    assert (offsets < -1e-3).any() and (offsets > 1e-3).any(), "signed"
    assert surface_detail(0.0, seed=3) is None and surface_detail(0.02, seed=3) == SurfaceDetail(0.02, 3)
    for amplitude_m in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="not positive"):
            SurfaceDetail(amplitude_m)
    with pytest.raises(ValueError, match="not positive"):
        surface_detail(-0.01, seed=3)


def test_the_detail_is_smooth_clothing_and_hair(dressed):
    """Offsets change little across any mesh edge; the shirt, trousers and hair stand off, skin and shoes do not."""
    offsets, rest = dressed.vertex_offsets_m, dressed.rest_vertices
    pairs = edges(dressed.triangles)
    step = np.abs(offsets[pairs[:, 0]] - offsets[pairs[:, 1]])
    length = np.linalg.norm(rest[pairs[:, 0]] - rest[pairs[:, 1]], axis=1)
    assert (step / length).max() < 0.5, "the detailed surface never leans more than 27 degrees off anny's"
    assert np.quantile(step, 0.99) < 0.15 * DETAIL.amplitude_m
    bare = np.array([bone.startswith(("finger", "metacarpal", "wrist", "eye", "toe", "foot")) for bone in dressed.dominant_bones])
    assert bare.sum() > 4000 and np.all(offsets[bare] == 0.0), "hands, eyes and shoes stay bare"
    clothed = np.array([bone.startswith(("spine", "upperleg", "lowerleg01")) for bone in dressed.dominant_bones])
    assert offsets[clothed].mean() > 0.005, "loose clothing"
    crown = rest[:, 2] > rest[:, 2].max() - 0.03
    assert offsets[crown].min() > 0.015, "hair on top of the head"
    assert dressed.height_m > body_model().height_m + 0.015


def test_the_dressed_body_stands_on_its_soles(dressed):
    vertices, keypoints = dressed.pose(standing_pose().rotvecs[None])
    assert vertices[0, :, 2].min() == pytest.approx(0.0, abs=1e-9), "touches the ground, nothing below it"
    bare_vertices, bare_keypoints = body_model().pose(standing_pose().rotvecs[None])
    assert np.array_equal(keypoints, bare_keypoints), "the detail leaves the keypoints alone"
    moved = np.linalg.norm(vertices - bare_vertices, axis=-1)[0]
    assert moved.max() == pytest.approx(0.03, abs=1e-9), "each vertex moves by its offset, along its posed normal"


def test_the_detailed_mesh_is_regenerated_bit_for_bit(monkeypatch):
    """regenerate(truth) rebuilds the posed (rendered) detailed mesh from the recorded truth, not from a cache."""
    walker = BodyModel(BodyShape(weight=0.7), color_seed=5, detail=SurfaceDetail(0.025, seed=9))
    path = ActorPath.build(Scenario.CIRCLE, duration_s=1.0, leg_length_m=walker.leg_length_m)
    frames = Actor(path, walker).frames([0, 100_000_000, 466_666_667])
    monkeypatch.setattr(actor, "_RECENT", OrderedDict())
    truths = [ActorTruth.from_json_bytes(frame.truth(walker).to_json_bytes()) for frame in frames]
    assert truths[0].surface_detail_m == 0.025 and truths[0].surface_detail_seed == 9
    for frame, rebuilt in zip(frames, regenerate_many(truths), strict=True):
        assert np.array_equal(rebuilt.vertices_m, frame.vertices_m)
        assert np.array_equal(rebuilt.keypoints_m, frame.keypoints_m)


def test_an_old_truth_without_detail_regenerates_the_bare_body(body, monkeypatch):
    frame = Actor(ActorPath.build(Scenario.LINE, duration_s=1.0, leg_length_m=body.leg_length_m), body).frames([0])[0]
    recorded = frame.truth(body_model(detail=DETAIL)).model_dump(mode="json")
    del recorded["surface_detail_m"], recorded["surface_detail_seed"]  # written before the fields existed
    monkeypatch.setattr(actor, "_RECENT", OrderedDict())
    vertices, _ = regenerate(ActorTruth.model_validate(recorded))
    assert np.array_equal(vertices, frame.vertices_m)


def test_no_anny_shape_expresses_the_detail(dressed):
    """The best phenotype fit of the dressed rest mesh (Gauss-Newton on the six phenotypes and a shift, area
    weighted) leaves most of the detail: anny cannot fit it away."""
    import torch

    model = anny_model()
    rest, triangles = dressed.rest_vertices, dressed.triangles
    target = rest + dressed.vertex_offsets_m[:, None] * vertex_normals(rest, triangles)
    weight = np.repeat(np.sqrt(vertex_areas(rest, triangles) / vertex_areas(rest, triangles).sum()), 3)

    def meshes(phenotypes: np.ndarray) -> np.ndarray:
        kwargs = {name: torch.tensor(phenotypes[:, i], dtype=model.dtype) for i, name in enumerate(PHENOTYPES)}
        return model(phenotype_kwargs=kwargs)["vertices"].numpy()

    def area_rms_m(difference: np.ndarray) -> float:
        return float(np.sqrt(np.sum((difference.ravel() * weight) ** 2)))

    phenotypes, h = np.full(6, 0.5), 1e-3
    for _ in range(3):
        batch = meshes(np.vstack([phenotypes, phenotypes + h * np.eye(6)]))
        jacobian = np.hstack([((batch[1:] - batch[0]) / h).reshape(6, -1).T, np.tile(np.eye(3), (len(rest), 1))])
        step = np.linalg.lstsq(jacobian * weight[:, None], (target - batch[0]).ravel() * weight, rcond=None)[0]
        phenotypes = np.clip(phenotypes + step[:6], 0.0, 1.0)
        residual = target - meshes(phenotypes[None])[0] - step[6:]
    assert area_rms_m(target - rest) > 0.008
    assert area_rms_m(residual) > 0.006, "well above anny's reach: the fit leaves over 6 mm RMS"


def test_simulated_flights_wear_the_detail_by_default(short_flight):
    path, params, _ = short_flight
    assert params.camera.body.surface_detail_m == 0.03
    truths = [raw.decode() for raw in ArtifactReader(path).messages([topics.ACTOR_TRUTH])][:2]
    assert truths[0].surface_detail_m == 0.03 and truths[0].surface_detail_seed == params.seed
    dressed_vertices = regenerate_many(truths)[0].vertices_m
    bare_vertices, _ = regenerate(truths[0].model_copy(update={"surface_detail_m": 0.0}))
    assert np.linalg.norm(dressed_vertices - bare_vertices, axis=1).max() == pytest.approx(0.03, abs=1e-9)
