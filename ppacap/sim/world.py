"""The simulated world as a camera: the walking anny actor, rendered from wherever the drone is.

``SimCamera`` is the ``sim`` camera backend of ``ppacap fly``. Its frames come on a fixed grid
of ``rate_hz`` (paced to the wall clock when asked, as with a real vehicle); each is ray cast
from the pose the drone reports, with the actor's true mesh, mask and pose alongside for the
truth detector and the evaluation.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from ppacap import topics
from ppacap.artifacts.container import RecordingWriter
from ppacap.backends.camera import ActorGround, CameraEnded, Capture
from ppacap.geometry.camera import CameraSpec
from ppacap.geometry.transforms import ns_from_seconds
from ppacap.messages.foxglove import CompressedImage, RawImage, SceneEntity, SceneUpdate, Time, TriangleListPrimitive
from ppacap.messages.images import DepthCodec, color_message, depth_message, stored_depth
from ppacap.sim.actor import Actor, ActorFrame
from ppacap.sim.body import POSE_BATCH, BodyModel, BodyShape, SurfaceDetail, body_model
from ppacap.sim.path import ActorPath, Scenario
from ppacap.sim.render import NoiseSampler, RenderOutput, compose, render_actor


def mask_message(mask: np.ndarray, stamp_ns: int) -> CompressedImage:
    """A boolean (H, W) mask as a mono8 PNG."""
    import cv2

    ok, png = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return CompressedImage(timestamp=Time.from_ns(stamp_ns), frame_id="camera", data=png.tobytes(), format="png")


def _mesh_message(frame: ActorFrame, body: BodyModel) -> SceneUpdate:
    """The preview mesh, validated from plain lists and dicts in one pass: 2.4x faster than a model
    per point, on the loop's thread (9 ms instead of 21 for 1,508 points under load)."""
    vertices = frame.vertices_m[body.preview_vertex_index]
    colors = body.vertex_colors[body.preview_vertex_index] / 255.0
    primitive = TriangleListPrimitive.model_validate(
        {
            "points": [{"x": x, "y": y, "z": z} for x, y, z in vertices.tolist()],
            "colors": [{"r": r, "g": g, "b": b, "a": 1.0} for r, g, b in colors.tolist()],
            "indices": body.preview_triangles.ravel().tolist(),
        }
    )
    entity = SceneEntity(timestamp=Time.from_ns(frame.stamp_ns), frame_id="world", id="actor", triangles=[primitive])
    return SceneUpdate(entities=[entity])


class SimCamera:
    """The ``sim`` camera backend: frames i / rate_hz for i = 0 .. duration_s * rate_hz."""

    def __init__(
        self,
        spec: CameraSpec,
        *,
        scenario: Scenario,
        duration_s: float,
        speed_mps: float,
        shape: BodyShape,
        detail: SurfaceDetail | None,
        seed: int,
        mesh_rate_hz: float = 1.0,
        realtime: bool = False,
    ) -> None:
        self.spec = spec
        self.rate_hz = spec.rate_hz
        self.body = body_model(shape, color_seed=seed, detail=detail)
        path = ActorPath.build(scenario, duration_s=duration_s, speed_mps=speed_mps, seed=seed, leg_length_m=self.body.leg_length_m)
        self._actor = Actor(path, self.body)
        self.frame_count = math.floor(duration_s * spec.rate_hz) + 1
        self._stamps = [ns_from_seconds(i / spec.rate_hz) for i in range(self.frame_count)]
        self._noise = None if spec.noise is None else NoiseSampler(spec.noise, (spec.height_px, spec.width_px), seed)
        self._rays = spec.rays_camera()
        self._mesh_period = round(spec.rate_hz / mesh_rate_hz) if mesh_rate_hz > 0 else 0
        self._realtime = realtime
        self._wall_start: float | None = None
        self._batch: list[ActorFrame] = []
        self._batch_start = -1
        self.index = -1

    @property
    def actor_frame(self) -> ActorFrame:
        """The true actor at the frame ``wait`` announced."""
        start = self.index - self.index % POSE_BATCH
        if start != self._batch_start:  # pose POSE_BATCH frames at once: much cheaper per frame
            self._batch, self._batch_start = self._actor.frames(self._stamps[start : start + POSE_BATCH]), start
        return self._batch[self.index - start]

    def actor_truth(self) -> ActorGround:
        state = self.actor_frame.state if self.index >= 0 else self._actor.frames(self._stamps[:1])[0].state
        return ActorGround(state.xy_m, state.yaw_rad)

    def wait(self, timeout_s: float) -> int | None:
        if self.index + 1 >= self.frame_count:
            raise CameraEnded("the simulated flight is over")
        self.index += 1
        if self._realtime:
            if self._wall_start is None:
                self._wall_start = time.perf_counter()
            delay = self._wall_start + self.index / self.rate_hz - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        return self._stamps[self.index]

    def capture(self, world_from_camera: np.ndarray) -> Capture:
        frame = self.actor_frame
        stamp_ns = frame.stamp_ns
        spec = self.spec
        layer = render_actor(
            spec, world_from_camera, frame.vertices_m, self.body.triangles, self.body.vertex_colors, rays_camera=self._rays
        )
        mask = np.zeros((spec.height_px, spec.width_px), dtype=bool)
        mask[layer.rows, layer.cols] = layer.seen
        messages = [
            (topics.CALIBRATION, spec.calibration(stamp_ns)),
            (topics.MASK, mask_message(mask, stamp_ns)),
            (topics.ACTOR_TRUTH, frame.truth(self.body)),
        ]
        if self._mesh_period and self.index % self._mesh_period == 0:
            messages.append((topics.ACTOR_MESH, _mesh_message(frame, self.body)))

        @functools.cache
        def composed() -> tuple[RenderOutput, RawImage]:
            """Compose the view, add sensor noise and encode the depth, once: on the loop thread when
            the loop plans on depth (every frame, so the noise is drawn in frame order), else on the recorder's."""
            view = compose(spec, world_from_camera, layer, rays_camera=self._rays)
            depth = view.depth_m if self._noise is None else self._noise.apply(view.depth_m, spec.focal_px)
            return view, depth_message(depth, stamp_ns=stamp_ns, frame_id="camera")

        @functools.cache
        def color() -> CompressedImage:
            """The JPEG colour image, encoded once: for a loop that detects in it, and for the recording."""
            return color_message(composed()[0].color, stamp_ns=stamp_ns, frame_id="camera")

        def record(writer: RecordingWriter, codec: DepthCodec) -> None:
            """Write colour and depth (recorder thread; the loop reads the raw depth, the recording stores it as ``codec`` says)."""
            writer.write(topics.COLOR, color())
            writer.write(topics.DEPTH, stored_depth(composed()[1], codec))

        return Capture(
            stamp_ns,
            messages,
            record,
            actor_fraction=layer.pixels / (spec.width_px * spec.height_px),
            actor_xy_m=frame.state.xy_m,
            world_from_actor=frame.world_from_actor,
            depth=lambda: composed()[1],
            color=color,
        )

    def close(self) -> None:
        """Nothing to release."""
