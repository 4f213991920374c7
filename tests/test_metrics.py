"""Coverage and Chamfer distance: the fast grid index against brute force, and known values."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppacap.geometry.metrics import (
    PRISM_HEIGHT_M,
    PrismIndex,
    chamfer_mm,
    coverage,
    prism_counts,
    prism_counts_brute_force,
    surface_samples,
)


def grid_mesh(rng: np.random.Generator, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A bumpy n x n sheet of 2 (n-1)^2 triangles, 2 cm cells: neighbours meet at varying angles."""
    x, y = np.meshgrid(np.arange(n) * 0.02, np.arange(n) * 0.02)
    z = rng.normal(scale=0.006, size=x.shape)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), height=st.sampled_from([0.002, PRISM_HEIGHT_M, 0.02]))
def test_grid_index_counts_exactly_what_brute_force_counts(seed, height):
    rng = np.random.default_rng(seed)
    vertices, triangles = grid_mesh(rng)
    # Points near the sheet, on shared edges (in two prisms) and at shared vertices (in up to six).
    near = rng.uniform([-0.01, -0.01, -0.03], [0.11, 0.11, 0.03], size=(300, 3))
    edges = triangles[rng.integers(0, len(triangles), 100)]
    edge_t = rng.random((100, 1))
    on_edges = vertices[edges[:, 1]] * edge_t + vertices[edges[:, 2]] * (1 - edge_t)
    at_vertices = vertices[rng.integers(0, len(vertices), 50)] + rng.normal(scale=1e-7, size=(50, 3))
    points = np.concatenate([near, on_edges, at_vertices])
    fast = prism_counts(vertices, triangles, points, prism_height_m=height)
    assert np.array_equal(fast, prism_counts_brute_force(vertices, triangles, points, prism_height_m=height))
    assert fast.sum() > len(points) // 4, "the test points must land in prisms, several per point on edges"


def test_a_point_on_a_shared_edge_covers_both_triangles():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    triangles = np.array([[0, 1, 2], [1, 3, 2]])
    counts = PrismIndex(vertices, triangles).counts(np.array([[0.5, 0.5, 0.005], [0.2, 0.2, -0.009], [0.2, 0.2, 0.011]]))
    assert counts.tolist() == [2, 1]
    assert coverage(vertices, triangles, np.array([[0.9, 0.9, 0.0]])) == 0.5
    assert coverage(vertices, triangles, np.zeros((0, 3))) == 0.0


def test_chamfer_distance_in_millimetres():
    rng = np.random.default_rng(0)
    points = rng.random((500, 3))
    assert chamfer_mm(points, points) == 0.0
    single = np.zeros((1, 3))
    assert chamfer_mm(single, np.array([[0.0, 0.0, 0.01]])) == pytest.approx(10.0)
    assert chamfer_mm(np.zeros((0, 3)), points) == np.inf


def test_surface_samples_are_seeded_and_on_the_surface():
    rng = np.random.default_rng(1)
    vertices, triangles = grid_mesh(rng)
    first = surface_samples(vertices, triangles, 1000, seed=3)
    assert np.array_equal(first, surface_samples(vertices, triangles, 1000, seed=3))
    assert not np.array_equal(first, surface_samples(vertices, triangles, 1000, seed=4))
    counts = prism_counts(vertices, triangles, first, prism_height_m=1e-9)
    assert counts.sum() >= 1000
