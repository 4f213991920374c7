"""Foxglove's well-known message types, field for field, so recordings open in Foxglove with no plugin.

Layouts follow the official JSON Schemas of ``@foxglove/schemas`` (copies under tests/data/foxglove).
Every field Foxglove requires has a default here, so a message always serializes complete.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Self

from pydantic import Field, model_validator

from ppacap.messages.base import Base64Bytes, Message, Struct

NS_PER_S = 1_000_000_000
MAX_IMAGE_SIDE_PX = 16384
"""Largest width or height of an image or calibration that readers accept (checked on decode)."""

BYTES_PER_PIXEL = {"16UC1": 2, "mono16": 2, "32FC1": 4, "mono8": 1, "8UC1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
"""Bytes per pixel of the RawImage encodings whose size is known; others need at least one byte."""


def _check_image_size(kind: str, width: int, height: int) -> None:
    if width > MAX_IMAGE_SIDE_PX or height > MAX_IMAGE_SIDE_PX:
        raise ValueError(f"{kind} of {width}x{height} pixels exceeds {MAX_IMAGE_SIDE_PX}x{MAX_IMAGE_SIDE_PX}")


class Time(Struct):
    """A timestamp as seconds and nanoseconds since the epoch of the recording's clock."""

    sec: int = Field(0, ge=0, description="Whole seconds")
    nsec: int = Field(0, ge=0, le=NS_PER_S - 1, description="Nanoseconds past sec")

    @classmethod
    def from_ns(cls, stamp_ns: int) -> Time:
        sec, nsec = divmod(int(stamp_ns), NS_PER_S)
        return cls(sec=sec, nsec=nsec)

    def to_ns(self) -> int:
        return self.sec * NS_PER_S + self.nsec


class Duration(Struct):
    """A signed duration; nsec is always the non-negative remainder."""

    sec: int = Field(0, description="Whole seconds (may be negative)")
    nsec: int = Field(0, ge=0, le=NS_PER_S - 1, description="Nanoseconds added to sec")

    @classmethod
    def from_ns(cls, duration_ns: int) -> Duration:
        sec, nsec = divmod(int(duration_ns), NS_PER_S)
        return cls(sec=sec, nsec=nsec)


class Vector3(Struct):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class Point3(Struct):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class Quaternion(Struct):
    """Rotation quaternion in (x, y, z, w) order, w the scalar part; identity by default."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0

    @model_validator(mode="after")
    def _nonzero(self) -> Self:
        """A rotation needs a quaternion that can be normalized: a zero norm is no rotation at all."""
        norm = math.hypot(self.x, self.y, self.z, self.w)
        if not 1e-9 < norm < math.inf:
            raise ValueError(f"quaternion ({self.x}, {self.y}, {self.z}, {self.w}) has norm {norm}: not a rotation")
        return self


class Pose(Struct):
    """Position and orientation of a child frame in its parent frame (parent_from_child)."""

    position: Vector3 = Field(default_factory=Vector3)
    orientation: Quaternion = Field(default_factory=Quaternion)


class Color(Struct):
    """RGBA color, each channel in [0, 1]."""

    r: float = 1.0
    g: float = 1.0
    b: float = 1.0
    a: float = 1.0


class KeyValuePair(Struct):
    key: str
    value: str


class CompressedImage(Message):
    """An encoded image (JPEG or PNG) in a camera's optical frame."""

    schema_name = "foxglove.CompressedImage"
    timestamp: Time = Field(default_factory=Time)
    frame_id: str = ""
    data: Base64Bytes = b""
    format: str = Field("jpeg", description="jpeg, png, webp or avif")


class RawImage(Message):
    """An uncompressed image; ppacap writes depth as 16UC1 (millimetres) or 32FC1 (metres)."""

    schema_name = "foxglove.RawImage"
    timestamp: Time = Field(default_factory=Time)
    frame_id: str = ""
    width: int = Field(0, ge=0)
    height: int = Field(0, ge=0)
    encoding: str = Field("16UC1", description="Pixel encoding: 16UC1, 32FC1, rgb8, mono8, ...")
    step: int = Field(0, ge=0, description="Bytes per row")
    data: Base64Bytes = b""

    @model_validator(mode="after")
    def _sizes(self) -> Self:
        """Width, height, step and data must agree, so no reader sizes memory by an unchecked field."""
        _check_image_size("image", self.width, self.height)
        row_bytes = self.width * BYTES_PER_PIXEL.get(self.encoding, 1)
        if self.width and self.step < row_bytes:
            raise ValueError(f"step {self.step} is less than a row of {self.width} {self.encoding} pixels ({row_bytes} bytes)")
        if len(self.data) < self.step * self.height:
            raise ValueError(f"{len(self.data)} bytes of data is less than step {self.step} x height {self.height}")
        return self


class CameraCalibration(Message):
    """Pinhole intrinsics of one camera (row-major K 3x3, R 3x3, P 3x4)."""

    schema_name = "foxglove.CameraCalibration"
    timestamp: Time = Field(default_factory=Time)
    frame_id: str = ""
    width: int = Field(0, ge=0)
    height: int = Field(0, ge=0)
    distortion_model: str = "plumb_bob"
    D: list[float] = Field(default_factory=list)
    K: list[float] = Field(default_factory=lambda: [0.0] * 9)
    R: list[float] = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    P: list[float] = Field(default_factory=lambda: [0.0] * 12)

    @model_validator(mode="after")
    def _matrices(self) -> Self:
        """K and R are 3x3 and P is 3x4 (row-major); a K with values has positive focal lengths."""
        _check_image_size("calibration", self.width, self.height)
        for name, size in (("K", 9), ("R", 9), ("P", 12)):
            if len(getattr(self, name)) != size:
                raise ValueError(f"{name} has {len(getattr(self, name))} values, expected {size}")
        if any(self.K) and not (self.K[0] > 0 and self.K[4] > 0):
            raise ValueError(f"K has focal lengths fx={self.K[0]}, fy={self.K[4]}: both must be positive")
        return self


class FrameTransform(Message):
    """parent_from_child: the pose of child_frame_id expressed in parent_frame_id."""

    schema_name = "foxglove.FrameTransform"
    timestamp: Time = Field(default_factory=Time)
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3 = Field(default_factory=Vector3)
    rotation: Quaternion = Field(default_factory=Quaternion)


class FrameTransforms(Message):
    schema_name = "foxglove.FrameTransforms"
    transforms: list[FrameTransform] = Field(default_factory=list)


class NumericType(IntEnum):
    UNKNOWN = 0
    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    FLOAT32 = 7
    FLOAT64 = 8


NUMERIC_TYPE_BYTES = {
    NumericType.UINT8: 1, NumericType.INT8: 1, NumericType.UINT16: 2, NumericType.INT16: 2,
    NumericType.UINT32: 4, NumericType.INT32: 4, NumericType.FLOAT32: 4, NumericType.FLOAT64: 8,
}  # fmt: skip


class PackedElementField(Struct):
    name: str
    offset: int = Field(0, ge=0)
    type: NumericType = NumericType.FLOAT32


class PointCloud(Message):
    """Points packed as little-endian records of point_stride bytes each."""

    schema_name = "foxglove.PointCloud"
    timestamp: Time = Field(default_factory=Time)
    frame_id: str = ""
    pose: Pose = Field(default_factory=Pose)
    point_stride: int = Field(0, ge=0)
    fields: list[PackedElementField] = Field(default_factory=list)
    data: Base64Bytes = b""

    @model_validator(mode="after")
    def _layout(self) -> Self:
        """Every field lies inside a point, and the data is a whole number of points."""
        if not self.data:
            return self
        if self.point_stride <= 0 or len(self.data) % self.point_stride:
            raise ValueError(f"{len(self.data)} bytes of data is not a whole number of {self.point_stride}-byte points")
        for element in self.fields:
            end = element.offset + NUMERIC_TYPE_BYTES.get(element.type, 1)
            if end > self.point_stride:
                raise ValueError(f"field {element.name!r} ends at byte {end}, beyond the {self.point_stride}-byte point")
        return self


class PosesInFrame(Message):
    schema_name = "foxglove.PosesInFrame"
    timestamp: Time = Field(default_factory=Time)
    frame_id: str = ""
    poses: list[Pose] = Field(default_factory=list)


class LogLevel(IntEnum):
    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


class Log(Message):
    schema_name = "foxglove.Log"
    timestamp: Time = Field(default_factory=Time)
    level: LogLevel = LogLevel.INFO
    message: str = ""
    name: str = Field("ppacap", description="Process or stage name")
    file: str = ""
    line: int = Field(0, ge=0)


class ArrowPrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    shaft_length: float = 1.0
    shaft_diameter: float = 0.05
    head_length: float = 0.2
    head_diameter: float = 0.1
    color: Color = Field(default_factory=Color)


class CubePrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    size: Vector3 = Field(default_factory=lambda: Vector3(x=1.0, y=1.0, z=1.0))
    color: Color = Field(default_factory=Color)


class SpherePrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    size: Vector3 = Field(default_factory=lambda: Vector3(x=1.0, y=1.0, z=1.0))
    color: Color = Field(default_factory=Color)


class CylinderPrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    size: Vector3 = Field(default_factory=lambda: Vector3(x=1.0, y=1.0, z=1.0))
    bottom_scale: float = 1.0
    top_scale: float = 1.0
    color: Color = Field(default_factory=Color)


class LineType(IntEnum):
    LINE_STRIP = 0
    LINE_LOOP = 1
    LINE_LIST = 2


class LinePrimitive(Struct):
    type: LineType = LineType.LINE_STRIP
    pose: Pose = Field(default_factory=Pose)
    thickness: float = 0.05
    scale_invariant: bool = False
    points: list[Point3] = Field(default_factory=list)
    color: Color = Field(default_factory=Color)
    colors: list[Color] = Field(default_factory=list)
    indices: list[int] = Field(default_factory=list)


class TriangleListPrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    points: list[Point3] = Field(default_factory=list)
    color: Color = Field(default_factory=Color)
    colors: list[Color] = Field(default_factory=list)
    indices: list[int] = Field(default_factory=list)


class TextPrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    billboard: bool = True
    font_size: float = 12.0
    scale_invariant: bool = True
    color: Color = Field(default_factory=Color)
    text: str = ""


class ModelPrimitive(Struct):
    pose: Pose = Field(default_factory=Pose)
    scale: Vector3 = Field(default_factory=lambda: Vector3(x=1.0, y=1.0, z=1.0))
    color: Color = Field(default_factory=Color)
    override_color: bool = False
    url: str = ""
    media_type: str = ""
    data: Base64Bytes = b""


class SceneEntity(Struct):
    timestamp: Time = Field(default_factory=Time)
    frame_id: str = ""
    id: str = ""
    lifetime: Duration = Field(default_factory=Duration, description="Zero: until replaced")
    frame_locked: bool = False
    metadata: list[KeyValuePair] = Field(default_factory=list)
    arrows: list[ArrowPrimitive] = Field(default_factory=list)
    cubes: list[CubePrimitive] = Field(default_factory=list)
    spheres: list[SpherePrimitive] = Field(default_factory=list)
    cylinders: list[CylinderPrimitive] = Field(default_factory=list)
    lines: list[LinePrimitive] = Field(default_factory=list)
    triangles: list[TriangleListPrimitive] = Field(default_factory=list)
    texts: list[TextPrimitive] = Field(default_factory=list)
    models: list[ModelPrimitive] = Field(default_factory=list)


class SceneEntityDeletionType(IntEnum):
    MATCHING_ID = 0
    ALL = 1


class SceneEntityDeletion(Struct):
    timestamp: Time = Field(default_factory=Time)
    type: SceneEntityDeletionType = SceneEntityDeletionType.MATCHING_ID
    id: str = ""


class SceneUpdate(Message):
    """3D primitives (actor cuboids, patches, planned views) for Foxglove's 3D panel."""

    schema_name = "foxglove.SceneUpdate"
    deletions: list[SceneEntityDeletion] = Field(default_factory=list)
    entities: list[SceneEntity] = Field(default_factory=list)


class Point2(Struct):
    """A point in image pixel coordinates (pixel centres at integer + 0.5, docs/conventions.md)."""

    x: float = 0.0
    y: float = 0.0


class CircleAnnotation(Struct):
    timestamp: Time = Field(default_factory=Time)
    position: Point2 = Field(default_factory=Point2)
    diameter: float = 1.0
    thickness: float = 1.0
    fill_color: Color = Field(default_factory=Color)
    outline_color: Color = Field(default_factory=Color)
    metadata: list[KeyValuePair] = Field(default_factory=list)


class PointsAnnotationType(IntEnum):
    UNKNOWN = 0
    POINTS = 1
    LINE_LOOP = 2
    LINE_STRIP = 3
    LINE_LIST = 4


class PointsAnnotation(Struct):
    timestamp: Time = Field(default_factory=Time)
    type: PointsAnnotationType = PointsAnnotationType.POINTS
    points: list[Point2] = Field(default_factory=list)
    outline_color: Color = Field(default_factory=Color)
    outline_colors: list[Color] = Field(default_factory=list)
    fill_color: Color = Field(default_factory=lambda: Color(a=0.0))
    thickness: float = 1.0
    metadata: list[KeyValuePair] = Field(default_factory=list)


class TextAnnotation(Struct):
    timestamp: Time = Field(default_factory=Time)
    position: Point2 = Field(default_factory=Point2)
    text: str = ""
    font_size: float = 12.0
    text_color: Color = Field(default_factory=Color)
    background_color: Color = Field(default_factory=lambda: Color(a=0.0))
    metadata: list[KeyValuePair] = Field(default_factory=list)


class ImageAnnotations(Message):
    """2D overlays on an image (detection box and skeleton) for Foxglove's Image panel."""

    schema_name = "foxglove.ImageAnnotations"
    circles: list[CircleAnnotation] = Field(default_factory=list)
    points: list[PointsAnnotation] = Field(default_factory=list)
    texts: list[TextAnnotation] = Field(default_factory=list)
    metadata: list[KeyValuePair] = Field(default_factory=list)
