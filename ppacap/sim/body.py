"""The simulated actor's body: the anny parametric human model, posed by the gait, in the actor frame.

anny (NAVER LABS, Apache-2.0) ships its mesh (13,718 vertices, 27,420 triangles), a 104-bone rig
and a COCO keypoint regressor. Its first use on a machine builds a cache (minutes); after that
the model loads in seconds. ppacap loads it once per process (``anny_model``).

Frames: anny's rest frame has x to the actor's left, y backwards, z up, origin at the pelvis.
The actor frame (docs/conventions.md) has x forward, y left, z up, origin on the ground below the
pelvis: ``actor_from_anny`` is a yaw of +90 degrees plus the rest pelvis height.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.metadata
import io
import os
import sys
import warnings
import zipfile
from dataclasses import dataclass, field

import numpy as np

from ppacap.messages.ppacap import COCO_KEYPOINTS, NamedValue
from ppacap.pipeline.cache import default_cache_dir
from ppacap.sim.gait import DRIVEN_BONES

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
ACTOR_FROM_ANNY_ROTATION = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
POSE_BATCH = 8
"""Poses per model evaluation: batching makes anny about 4x cheaper per pose than one at a time."""


@contextlib.contextmanager
def _native_stderr_silenced():
    """Discard what native code writes to file descriptor 2 (Python exceptions still propagate)."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, io.UnsupportedOperation):
        yield
        return
    saved, devnull = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


@functools.cache
def _anny():
    """The anny package, imported quietly: its skinning library (warp) initializes on import and
    prints a banner (and, on machines without a GPU, a CUDA-driver notice from native code when
    the model is built)."""
    import warp

    warp.config.log_level = warp.LOG_ERROR
    with warnings.catch_warnings(), _native_stderr_silenced():
        warnings.simplefilter("ignore")
        import anny
    return anny


@functools.cache
def anny_model():
    """The anny model (float64, local-ref pose parameters), loaded once per process."""
    import torch

    anny = _anny()
    with _anny_cache_lock(), warnings.catch_warnings(), _native_stderr_silenced():  # warp probes for CUDA here
        warnings.simplefilter("ignore")
        model = anny.Anny()
    model.requires_grad_(False)
    torch.set_grad_enabled(False)
    return model


def anny_cache_ready() -> bool:
    """Whether anny's cache exists on this machine (without it, the first load takes minutes)."""
    root = _anny().paths.get_anny_cache_path()
    return root.is_dir() and any(path.is_file() for path in root.rglob("*"))


@contextlib.contextmanager
def _anny_cache_lock():
    """Held while anny loads: exclusive while it builds its cache, shared once the cache exists.

    Processes that start at once on a new machine (parallel tests, two flights) then build the
    cache once, and none reads a cache that another is still writing."""
    root = _anny().paths.get_anny_cache_path()
    mode = fcntl.LOCK_SH if anny_cache_ready() else fcntl.LOCK_EX
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        handle = open(root.with_name(root.name + ".lock"), "a")  # noqa: SIM115 (closed below)
    except OSError:  # a read-only cache directory: nobody builds a cache there
        yield
        return
    with handle:
        fcntl.flock(handle, mode)
        yield


@functools.cache
def anny_version() -> str:
    return importlib.metadata.version("anny")


@dataclass(frozen=True)
class BodyShape:
    """anny phenotype parameters, each in [0, 1] (0.5 is the model's average)."""

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5

    def __post_init__(self) -> None:
        for name in PHENOTYPES:
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"body shape {name}={value} is outside [0, 1]")

    def as_named_values(self) -> list[NamedValue]:
        return [NamedValue(name=name, value=getattr(self, name)) for name in PHENOTYPES]

    @classmethod
    def from_named_values(cls, values: list[NamedValue]) -> BodyShape:
        return cls(**{v.name: v.value for v in values})


# Garment of each bone's skin (by bone-name prefix), for vertex colors.
_SKIN, _SHIRT, _TROUSERS, _SHOES, _HAIR = (225, 180, 150), (40, 90, 170), (55, 55, 65), (30, 25, 20), (60, 40, 25)
_GARMENTS = (
    (("toe", "foot"), _SHOES),
    (("pelvis", "upperleg", "lowerleg"), _TROUSERS),
    (("spine", "clavicle", "shoulder", "upperarm", "breast", "root"), _SHIRT),
    (("head", "eye", "neck", "lowerarm", "wrist", "finger", "metacarpal"), _SKIN),
)


@dataclass
class BodyModel:
    """anny for one body shape: posed meshes, keypoints and vertex colors in the actor frame."""

    shape: BodyShape = field(default_factory=BodyShape)
    color_seed: int = 0

    def __post_init__(self) -> None:
        import torch

        model = anny_model()
        self._model = model
        self._torch = torch
        self._bone_index = [model.bone_labels.index(name) for name in DRIVEN_BONES]
        self._phenotypes = {name: torch.tensor([getattr(self.shape, name)], dtype=model.dtype) for name in PHENOTYPES}
        self.triangles = model.get_triangular_faces().numpy().astype(np.int64)
        self._keypoints = _anny().KeypointsRegressor.coco(model, labels=list(COCO_KEYPOINTS))
        rest = model(phenotype_kwargs=self._phenotypes)
        rest_vertices = rest["vertices"][0].numpy()
        heads = rest["bone_poses"][0, :, :3, 3].numpy()
        labels = model.bone_labels
        self.ground_offset_m = float(-rest_vertices[:, 2].min())
        """Height of anny's origin (the pelvis) above the ground when standing."""
        hip, ankle = heads[labels.index("upperleg01.L")], heads[labels.index("foot.L")]
        self.leg_length_m = float(np.hypot(hip[1] - ankle[1], hip[2] - ankle[2]))
        """Hip-to-ankle distance in the sagittal plane, the gait's pendulum length."""
        self.height_m = float(rest_vertices[:, 2].max() + self.ground_offset_m)
        self.vertex_colors = self._colors(rest_vertices)
        self.preview_vertex_index, self.preview_triangles = self._preview(rest_vertices)

    def _preview(self, rest_vertices: np.ndarray, triangles: int = 3000) -> tuple[np.ndarray, np.ndarray]:
        """A decimated copy of the mesh for viewing, as indices into the full mesh's vertices.

        Decimating once at rest and reusing the topology makes a posed preview a plain gather.
        Decimating takes half a second, so the result is kept in ppacap's cache directory, by
        the rest mesh's bytes and open3d's version (``_decimated`` is what it holds).
        """
        digest = hashlib.sha256(rest_vertices.tobytes() + self.triangles.tobytes())
        digest.update(f"{triangles} open3d {importlib.metadata.version('open3d')}".encode())
        path = default_cache_dir() / "body-preview" / f"{digest.hexdigest()}.npz"
        with contextlib.suppress(OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile), np.load(path) as cached:
            return cached["vertex_index"], cached["triangles"]
        vertex_index, small_triangles = self._decimated(rest_vertices, triangles)
        with contextlib.suppress(OSError):  # a read-only cache: decimate again next time
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name(f"{path.stem}.{os.getpid()}.partial.npz")
            np.savez(partial, vertex_index=vertex_index, triangles=small_triangles)
            os.replace(partial, path)
        return vertex_index, small_triangles

    def _decimated(self, rest_vertices: np.ndarray, triangles: int) -> tuple[np.ndarray, np.ndarray]:
        """open3d's quadric decimation of the rest mesh to ``triangles``, its vertices as the nearest full-mesh ones."""
        from ppacap.geometry.o3d import open3d

        o3d = open3d()
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(rest_vertices), o3d.utility.Vector3iVector(self.triangles.astype(np.int32))
        )
        small = mesh.simplify_quadric_decimation(triangles)
        tree = o3d.geometry.KDTreeFlann(mesh)
        nearest = np.array([tree.search_knn_vector_3d(point, 1)[1][0] for point in np.asarray(small.vertices)])
        return nearest.astype(np.int64), np.asarray(small.triangles).astype(np.int64)

    def _colors(self, rest_vertices: np.ndarray) -> np.ndarray:
        """(V, 3) uint8: garment by dominant bone, with stripes and seeded noise as texture."""
        model = self._model
        dominant = model.vertex_bone_indices.numpy()[np.arange(len(rest_vertices)), model.vertex_bone_weights.numpy().argmax(1)]
        labels = model.bone_labels
        palette = np.array([_SKIN] * len(labels), dtype=np.float64)
        for index, label in enumerate(labels):
            for prefixes, color in _GARMENTS:
                if label.startswith(prefixes):
                    palette[index] = color
                    break
        colors = palette[dominant]
        z = rest_vertices[:, 2]
        shirt = np.all(colors == _SHIRT, axis=1)
        colors[shirt] = np.where((np.floor(z[shirt] / 0.05) % 2)[:, None] > 0, colors[shirt], [220, 220, 225])
        top = z > rest_vertices[:, 2].max() - 0.09
        back_of_head = top & (rest_vertices[:, 1] > -0.05)
        colors[back_of_head] = _HAIR
        rng = np.random.default_rng(self.color_seed)
        colors += rng.normal(0.0, 10.0, colors.shape)
        return np.clip(colors, 0, 255).astype(np.uint8)

    def _anny_vertices(self, rotvecs: np.ndarray) -> tuple:
        torch = self._torch
        model = self._model
        batch = len(rotvecs)
        import roma

        transforms = torch.eye(4, dtype=model.dtype).repeat(batch, model.bone_count, 1, 1)
        transforms[:, self._bone_index, :3, :3] = roma.rotvec_to_rotmat(torch.from_numpy(rotvecs))
        phenotypes = {k: v.expand(batch) for k, v in self._phenotypes.items()}
        output = model(pose_parameters=transforms, phenotype_kwargs=phenotypes)
        return output["vertices"].numpy(), self._keypoints(output).numpy()

    def pose(self, rotvecs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actor-frame vertices (B, V, 3) and COCO keypoints (B, 17, 3) for rotation vectors (B, J, 3).

        The model always runs on batches of exactly POSE_BATCH poses (padded), because its
        results change in the last bits with the batch size; this way a pose gives the same
        mesh bit for bit whether it was posed alone (``regenerate``) or with others.
        """
        rotvecs = np.asarray(rotvecs, dtype=np.float64).reshape(-1, len(DRIVEN_BONES), 3)
        parts = []
        for start in range(0, len(rotvecs), POSE_BATCH):
            batch = rotvecs[start : start + POSE_BATCH]
            padded = np.concatenate([batch, np.repeat(batch[-1:], POSE_BATCH - len(batch), axis=0)])
            vertices, keypoints = self._anny_vertices(padded)
            parts.append((vertices[: len(batch)], keypoints[: len(batch)]))
        vertices = np.concatenate([p[0] for p in parts])
        keypoints = np.concatenate([p[1] for p in parts])
        offset = np.array([0.0, 0.0, self.ground_offset_m])
        return vertices @ ACTOR_FROM_ANNY_ROTATION.T + offset, keypoints @ ACTOR_FROM_ANNY_ROTATION.T + offset


NAMED_SHAPES: dict[str, BodyShape] = {
    "average": BodyShape(),
    "tall-male": BodyShape(gender=1.0, height=0.9, muscle=0.7),
    "short-female": BodyShape(gender=0.0, height=0.15, weight=0.3),
}
"""The body shapes the evaluation commands sweep over, by name."""


@functools.lru_cache(maxsize=8)
def body_model(shape: BodyShape = BodyShape(), color_seed: int = 0) -> BodyModel:
    """A shared BodyModel per (shape, color seed): building one takes about a second."""
    return BodyModel(shape, color_seed=color_seed)


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit outward normals (F, 3) of a mesh's triangles (counter-clockwise winding)."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-15)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (..., V, 3) of meshes (..., V, 3) sharing ``triangles`` (F, 3)."""
    meshes = np.asarray(vertices, dtype=np.float64).reshape(-1, *np.shape(vertices)[-2:])
    count, size = meshes.shape[:2]
    a, b, c = (meshes[:, triangles[:, i]] for i in range(3))
    face = np.cross(b - a, c - a)  # (B, F, 3), twice the area along the normal
    corner = (np.arange(count)[:, None, None] * size + triangles[None]).reshape(-1)  # each face's three corners
    summed = np.stack(
        [np.bincount(corner, np.repeat(face[..., k], 3, axis=1).reshape(-1), minlength=count * size) for k in range(3)], axis=-1
    ).reshape(meshes.shape)
    return (summed / np.maximum(np.linalg.norm(summed, axis=-1, keepdims=True), 1e-15)).reshape(np.shape(vertices))
