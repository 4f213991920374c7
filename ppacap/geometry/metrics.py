"""Reconstruction quality against a ground-truth mesh: prism coverage and Chamfer distance.

The one implementation used by the planners' upper bounds (enum-coverage, enum-cd) and every
evaluation command. Definitions follow the paper (Sec. VI) and its released code: a point lies
in a triangle's prism when its projection onto the triangle's plane falls inside the triangle
(barycentric coordinates within [-tol, 1 + tol]) and it is at most ``prism_height_m`` from the
plane, on either side; a triangle is covered when its prism holds at least one point.
"""

from __future__ import annotations

import numpy as np

PRISM_HEIGHT_M = 0.01
"""Distance from the triangle's plane (either side) within which a point counts, as in the paper."""
BARYCENTRIC_TOLERANCE = 1e-5
"""Slack on the barycentric coordinates, so a point on a shared edge counts for both triangles."""
_PAIR_CHUNK = 1 << 20
"""Pairs per vectorized batch of the brute-force reference."""


class _Triangles:
    """Per-triangle quantities of the prism test, computed once per mesh."""

    def __init__(self, vertices_m: np.ndarray, triangles: np.ndarray) -> None:
        vertices = np.asarray(vertices_m, dtype=np.float64)
        self.a = vertices[triangles[:, 0]]
        self.u = vertices[triangles[:, 1]] - self.a
        self.v = vertices[triangles[:, 2]] - self.a
        self.n = np.cross(self.u, self.v)
        self.nn = np.einsum("ij,ij->i", self.n, self.n)
        self.nn_safe = np.where(self.nn > 0, self.nn, 1.0)
        self.count = len(triangles)

    def contains(self, points: np.ndarray, index: np.ndarray, height_m: float) -> np.ndarray:
        """Whether points (M, 3) lie in the prisms of triangles ``index`` (M,), pair by pair."""
        w = points - self.a[index]
        n, nn = self.n[index], self.nn_safe[index]
        gamma = np.einsum("ij,ij->i", np.cross(self.u[index], w), n) / nn
        beta = np.einsum("ij,ij->i", np.cross(w, self.v[index]), n) / nn
        alpha = 1.0 - gamma - beta
        low, high = -BARYCENTRIC_TOLERANCE, 1.0 + BARYCENTRIC_TOLERANCE
        inside = (alpha >= low) & (alpha <= high) & (beta >= low) & (beta <= high) & (gamma >= low) & (gamma <= high)
        distance2 = np.einsum("ij,ij->i", w, n) ** 2 / nn
        return inside & (distance2 <= height_m * height_m) & (self.nn[index] > 0)


class PrismIndex:
    """A mesh's triangles filed in a uniform grid, for counting points in their prisms fast.

    Each triangle is filed under every grid cell its prism's bounding box touches; a point is
    tested, exactly, against the triangles of its own cell only. Build once per mesh and count
    many views (the enumeration planners score dozens of candidate views of one mesh).
    """

    def __init__(self, vertices_m: np.ndarray, triangles: np.ndarray, *, prism_height_m: float = PRISM_HEIGHT_M) -> None:
        self.mesh = _Triangles(vertices_m, triangles)
        self.prism_height_m = prism_height_m
        mesh = self.mesh
        if mesh.count == 0:
            return
        corners = np.stack([mesh.a, mesh.a + mesh.u, mesh.a + mesh.v])
        margin = prism_height_m + 1e-6
        low = corners.min(axis=0) - margin
        high = corners.max(axis=0) + margin
        self._cell_m = max(float(np.median((high - low).max(axis=1))), 1e-6)
        self._origin = low.min(axis=0)
        first = np.floor((low - self._origin) / self._cell_m).astype(np.int64)
        last = np.floor((high - self._origin) / self._cell_m).astype(np.int64)
        span = last - first + 1
        self._dims = last.max(axis=0) + 1
        per_triangle = span.prod(axis=1)
        triangle = np.repeat(np.arange(mesh.count), per_triangle)
        offset = np.arange(len(triangle)) - np.repeat(np.cumsum(per_triangle) - per_triangle, per_triangle)
        sy, sz = span[triangle, 1], span[triangle, 2]
        cell = first[triangle] + np.stack([offset // (sy * sz), (offset // sz) % sy, offset % sz], axis=1)
        keys = self._keys(cell)
        order = np.argsort(keys, kind="stable")
        self._cell_keys, self._cell_triangles = keys[order], triangle[order]

    def _keys(self, cell: np.ndarray) -> np.ndarray:
        return (cell[:, 0] * self._dims[1] + cell[:, 1]) * self._dims[2] + cell[:, 2]

    def counts(self, points_m: np.ndarray) -> np.ndarray:
        """Number of points (N, 3) inside each triangle's prism (F,)."""
        from ppacap.geometry.metrics_kernels import count_candidates

        mesh = self.mesh
        counts = np.zeros(mesh.count, dtype=np.int64)
        points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
        if mesh.count == 0 or len(points) == 0:
            return counts
        cell = np.floor((points - self._origin) / self._cell_m).astype(np.int64)
        in_grid = np.all((cell >= 0) & (cell < self._dims), axis=1)
        keys = np.where(in_grid, self._keys(cell), -1)
        start = np.searchsorted(self._cell_keys, keys, side="left")
        stop = np.where(in_grid, np.searchsorted(self._cell_keys, keys, side="right"), start)
        count_candidates(
            points, start, stop, self._cell_triangles, mesh.a, mesh.u, mesh.n, mesh.v, mesh.nn,
            self.prism_height_m, BARYCENTRIC_TOLERANCE, counts,
        )  # fmt: skip
        return counts


def prism_counts(
    vertices_m: np.ndarray, triangles: np.ndarray, points_m: np.ndarray, *, prism_height_m: float = PRISM_HEIGHT_M
) -> np.ndarray:
    """Number of points (N, 3) inside each triangle's prism (F,), through a PrismIndex."""
    return PrismIndex(vertices_m, triangles, prism_height_m=prism_height_m).counts(points_m)


def prism_counts_brute_force(
    vertices_m: np.ndarray, triangles: np.ndarray, points_m: np.ndarray, *, prism_height_m: float = PRISM_HEIGHT_M
) -> np.ndarray:
    """The same counts by testing every (point, triangle) pair: the reference for tests and benchmarks."""
    mesh = _Triangles(vertices_m, triangles)
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    counts = np.zeros(mesh.count, dtype=np.int64)
    rows = max(1, _PAIR_CHUNK // max(1, len(points)))
    for lo in range(0, mesh.count, rows):
        index = np.arange(lo, min(lo + rows, mesh.count))
        pair_triangle = np.repeat(index, len(points))
        hit = mesh.contains(np.tile(points, (len(index), 1)), pair_triangle, prism_height_m)
        counts += np.bincount(pair_triangle[hit], minlength=mesh.count)
    return counts


def coverage(vertices_m: np.ndarray, triangles: np.ndarray, points_m: np.ndarray, *, prism_height_m: float = PRISM_HEIGHT_M) -> float:
    """Fraction of the mesh's triangles whose prism holds at least one observed point."""
    counts = prism_counts(vertices_m, triangles, points_m, prism_height_m=prism_height_m)
    return float((counts > 0).mean()) if len(counts) else 0.0


def surface_samples(vertices_m: np.ndarray, triangles: np.ndarray, count: int, *, seed: int) -> np.ndarray:
    """``count`` points (count, 3) uniformly distributed over the mesh's area (seeded)."""
    rng = np.random.default_rng(seed)
    a = vertices_m[triangles[:, 0]]
    u = vertices_m[triangles[:, 1]] - a
    v = vertices_m[triangles[:, 2]] - a
    area = 0.5 * np.linalg.norm(np.cross(u, v), axis=1)
    chosen = rng.choice(len(triangles), size=count, p=area / area.sum())
    s, t = rng.random(count), rng.random(count)
    flip = s + t > 1
    s, t = np.where(flip, 1 - s, s), np.where(flip, 1 - t, t)
    return a[chosen] + s[:, None] * u[chosen] + t[:, None] * v[chosen]


def chamfer_parts_mm(points_m: np.ndarray, reference_m: np.ndarray) -> tuple[float, float]:
    """Forward (points to reference: accuracy) and backward (reference to points: how much of
    the reference is covered) mean nearest distances, in mm; inf when either set is empty."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    reference = np.asarray(reference_m, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or len(reference) == 0:
        return float("inf"), float("inf")
    from scipy.spatial import cKDTree

    forward, _ = cKDTree(reference).query(points, workers=-1)
    backward, _ = cKDTree(points).query(reference, workers=-1)
    return float(1000.0 * forward.mean()), float(1000.0 * backward.mean())


def chamfer_mm(points_m: np.ndarray, reference_m: np.ndarray) -> float:
    """Chamfer distance: the mean of the forward and backward mean nearest distances, in mm
    (the paper's definition); inf when either set is empty."""
    forward, backward = chamfer_parts_mm(points_m, reference_m)
    return 0.5 * (forward + backward)


MESH_SAMPLE_AREA_M2 = 5e-6
"""Surface per sample when a mesh is scored (5 mm^2: about 310,000 samples on a body)."""


def mesh_samples(
    vertices_m: np.ndarray, triangles: np.ndarray, *, seed: int, area_per_sample_m2: float = MESH_SAMPLE_AREA_M2
) -> np.ndarray:
    """Points (N, 3) standing for a mesh's surface when it is scored as a reconstruction: one per
    ``area_per_sample_m2`` of its area, uniformly (seeded), plus every triangle's centroid.

    Uniform samples alone miss small triangles (anny's face and fingers have triangles of
    0.05 mm^2): at one per 5 mm^2 a body's own mesh covers only 83 % of itself; with the
    centroids, 100 %. Chamfer distances between two meshes so sampled carry a floor of about
    0.5 sqrt(5 mm^2) = 1.1 mm (the mean distance to the nearest sample of a perfect surface).
    """
    a = vertices_m[triangles[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(vertices_m[triangles[:, 1]] - a, vertices_m[triangles[:, 2]] - a), axis=1).sum()
    uniform = surface_samples(vertices_m, triangles, max(int(np.ceil(area / area_per_sample_m2)), 1), seed=seed)
    return np.concatenate([uniform, vertices_m[triangles].mean(axis=1)])


def surface_distances_m(points_m: np.ndarray, vertices_m: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Each point's exact distance (N,) to the nearest point of a triangle mesh (open3d's BVH, in single precision)."""
    from ppacap.geometry.o3d import open3d

    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices_m, dtype=np.float32)), o3d.core.Tensor(np.asarray(triangles, dtype=np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points_m, dtype=np.float32).reshape(-1, 3))).numpy().astype(np.float64)


def mesh_chamfer_parts_mm(
    vertices_m: np.ndarray, triangles: np.ndarray, reference_vertices_m: np.ndarray, reference_triangles: np.ndarray, *, seed: int
) -> tuple[float, float]:
    """Forward (mesh to reference) and backward (reference to mesh) mean distances, in mm, of two
    meshes: from uniform samples of one (one per 2 ``MESH_SAMPLE_AREA_M2``) to the other's surface
    itself, so that, unlike point sets, a perfect mesh scores 0."""

    def samples(vertices: np.ndarray, faces: np.ndarray, offset: int) -> np.ndarray:
        a = vertices[faces[:, 0]]
        area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - a, vertices[faces[:, 2]] - a), axis=1).sum()
        return surface_samples(vertices, faces, max(int(np.ceil(area / (2 * MESH_SAMPLE_AREA_M2))), 1), seed=seed + offset)

    forward = surface_distances_m(samples(vertices_m, triangles, 0), reference_vertices_m, reference_triangles)
    backward = surface_distances_m(samples(reference_vertices_m, reference_triangles, 1), vertices_m, triangles)
    return float(1000.0 * forward.mean()), float(1000.0 * backward.mean())
