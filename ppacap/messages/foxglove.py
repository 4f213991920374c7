"""Foxglove's well-known message types, field for field, so recordings open in Foxglove with no plugin.

Layouts follow the official JSON Schemas of ``@foxglove/schemas`` (copies under tests/data/foxglove).
Every field Foxglove requires has a default here, so a message always serializes complete.
"""

from __future__ import annotations

from enum import IntEnum

from pydantic import Field

from ppacap.messages.base import Base64Bytes, Message, Struct

NS_PER_S = 1_000_000_000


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
