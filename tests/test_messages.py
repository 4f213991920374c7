"""Message types: flat schemas, Foxglove compatibility, schema files, round trips, growth."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import jsonschema
import pytest
from pydantic import ValidationError

from ppacap.artifacts.container import ArtifactReader, RecordingWriter
from ppacap.geometry.transforms import Transform, make_transform, matrix_from_quat, pose_from_transform
from ppacap.messages import MESSAGE_TYPES, flat_json_schema, schema_bytes, write_schema_files
from ppacap.messages import foxglove as fg
from ppacap.messages.ppacap import (
    ActorObservation,
    ActorTrack,
    ActorTruth,
    BodyModel,
    BodyPose,
    BoundingBox,
    Constraint,
    CoverageState,
    Detection,
    DroneState,
    Keypoint2D,
    LoopStep,
    NamedValue,
    PlanStatus,
    ReconWindow,
    TrackStatus,
    ViewPlan,
)

REPO = Path(__file__).resolve().parents[1]
FOXGLOVE_SCHEMAS = REPO / "tests" / "data" / "foxglove"

POSE = pose_from_transform(make_transform(matrix_from_quat([0.1, 0.2, 0.3, 0.9]), [1.0, -2.0, 3.0]))
T = fg.Time(sec=12, nsec=345)


def populated_examples() -> dict[str, fg.Message]:
    """One message per type with every list non-empty, so nested layouts are exercised."""
    color = fg.Color(r=0.1, g=0.2, b=0.3, a=0.4)
    entity = fg.SceneEntity(
        timestamp=T,
        frame_id="world",
        id="actor",
        lifetime=fg.Duration.from_ns(-1),
        metadata=[fg.KeyValuePair(key="k", value="v")],
        arrows=[fg.ArrowPrimitive(pose=POSE, color=color)],
        cubes=[fg.CubePrimitive(pose=POSE, size=fg.Vector3(x=0.5, y=0.3, z=1.7), color=color)],
        spheres=[fg.SpherePrimitive(pose=POSE)],
        cylinders=[fg.CylinderPrimitive(pose=POSE, top_scale=0.5)],
        lines=[fg.LinePrimitive(points=[fg.Point3(x=1), fg.Point3(y=2)], colors=[color, color], indices=[0, 1])],
        triangles=[fg.TriangleListPrimitive(points=[fg.Point3(), fg.Point3(x=1), fg.Point3(y=1)], indices=[0, 1, 2])],
        texts=[fg.TextPrimitive(text="hello")],
        models=[fg.ModelPrimitive(url="mesh.glb", media_type="model/gltf-binary", data=b"\x00\xff")],
    )
    transform = Transform(make_transform(matrix_from_quat([0, 0, 1, 1]), [1, 2, 3]), dst="world", src="drone")
    keypoints = [Keypoint2D(x_px=i, y_px=2 * i, score=0.5, visible=i % 2 == 0) for i in range(17)]
    messages = [
        fg.CompressedImage(timestamp=T, frame_id="camera", data=b"\xff\xd8\xfb\xff", format="jpeg"),
        fg.RawImage(timestamp=T, frame_id="camera", width=2, height=1, encoding="16UC1", step=4, data=b"\x01\x02\x03\xfb"),
        fg.CameraCalibration(timestamp=T, frame_id="camera", width=640, height=480, D=[0.0] * 5, K=[1.0] * 9, P=[1.0] * 12),
        transform.to_message(5),
        fg.FrameTransforms(transforms=[transform.to_message(5), transform.inverse().to_message(5)]),
        fg.PointCloud(
            timestamp=T,
            frame_id="world",
            pose=POSE,
            point_stride=12,
            fields=[fg.PackedElementField(name=n, offset=4 * i, type=fg.NumericType.FLOAT32) for i, n in enumerate("xyz")],
            data=bytes(range(24)),
        ),
        fg.SceneUpdate(deletions=[fg.SceneEntityDeletion(timestamp=T, type=fg.SceneEntityDeletionType.ALL)], entities=[entity]),
        fg.PosesInFrame(timestamp=T, frame_id="world", poses=[POSE, POSE]),
        fg.Log(timestamp=T, level=fg.LogLevel.WARNING, message="careful", file="x.py", line=3),
        Detection(
            stamp_ns=5,
            frame_id="camera",
            bbox=BoundingBox(x_min_px=1, y_min_px=2, x_max_px=30, y_max_px=80),
            score=0.9,
            keypoints=keypoints,
            backend="truth",
        ),
        ActorObservation(stamp_ns=5, x_m=1.0, y_m=2.0, covariance_xy_m2=[1, 0, 0, 1], yaw_rad=0.5),
        ActorTrack(stamp_ns=5, state_names=["x_m", "y_m"], state=[1.0, 2.0], covariance=[1, 0, 0, 1], status=TrackStatus.COASTING),
        ViewPlan(
            stamp_ns=5,
            planner="greedy",
            target_pose=POSE,
            active_constraints=[Constraint.SAFETY, Constraint.STEP],
            status=PlanStatus.RECOVERY,
            reason="inside the safety radius: moving out",
            objective="front-cos",
        ),
        DroneState(stamp_ns=5, pose=POSE, velocity_mps=fg.Vector3(x=1.0)),
        ActorTruth(
            stamp_ns=5,
            model="anny",
            shape=[NamedValue(name="height", value=0.5)],
            world_from_actor=POSE,
            gait_phase=0.25,
            pose_params=[0.1],
        ),
        fg.ImageAnnotations(
            circles=[fg.CircleAnnotation(timestamp=fg.Time(sec=1), position=fg.Point2(x=3.5, y=4.5), diameter=5.0)],
            points=[fg.PointsAnnotation(type=fg.PointsAnnotationType.LINE_LOOP, points=[fg.Point2(x=1.0, y=2.0), fg.Point2(x=3.0, y=2.0)])],
            texts=[fg.TextAnnotation(position=fg.Point2(x=1.0, y=1.0), text="actor")],
        ),
        LoopStep(stamp_ns=5, latency_ms=12.5, action="fly", verdict="clamped", reasons=["step limit"], setpoint=fg.Vector3(x=1.0)),
        ReconWindow(stamp_ns=5, frame_stamps_ns=[1, 5, 9], points=100, fitness=[0.9, 0.8], rmse_m=[0.01, 0.01], accepted=[True, False]),
        BodyModel(
            stamp_ns=5,
            model="anny",
            shape=[NamedValue(name="height", value=0.5)],
            poses=[BodyPose(stamp_ns=5, world_from_actor=POSE, pose_params=[0.1, 0.2, 0.3], fitted=False)],
            vertex_offsets_m=[0.01, -0.02],
            vertex_weights=[3.0, 0.0],
            vertex_colors=[10, 20, 30, 40, 50, 60],
            terms=[NamedValue(name="points", value=1e-4)],
        ),
        CoverageState(
            stamp_ns=5, sectors=2, bands=1, observed_s=[0.5, 0.0, 1.0], lack=[0.78, 1.0, 0.61], saturation_s=2.0, completeness=0.9
        ),
    ]
    return {type(m).schema_name: m for m in messages}


def test_every_registered_type_has_an_example():
    assert set(populated_examples()) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_schemas_are_flat(name):
    text = json.dumps(flat_json_schema(MESSAGE_TYPES[name]))
    for construct in ('"$ref"', '"$defs"', '"anyOf"', '"oneOf"', '"allOf"', '"format": "binary"'):
        assert construct not in text, f"{name} schema contains {construct}"
    jsonschema.Draft202012Validator.check_schema(flat_json_schema(MESSAGE_TYPES[name]))


def foxglove_parse(schema: dict, path: str = "") -> None:
    """The rules of Foxglove's JSON-schema parser (mcap-support parseJsonSchema): raise where it would.

    Objects need ``properties``; a field is boolean, number, integer, string (plain or base64),
    an object, an array of those (no base64 items, no nested arrays), or a oneOf of number consts.
    """
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        raise ValueError(f"{path or 'root'}: Foxglove needs type object with properties")
    for name, field in schema["properties"].items():
        where = f"{path}.{name}".strip(".")
        if "oneOf" in field:
            if not all(isinstance(alt.get("const"), (int, float)) for alt in field["oneOf"]):
                raise ValueError(f"{where}: oneOf alternatives must be number consts")
            continue
        kind = field.get("type")
        if kind == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                raise ValueError(f"{where}: contentEncoding {field['contentEncoding']}")
        elif kind == "object":
            foxglove_parse(field, where)
        elif kind == "array":
            item = field.get("items", {})
            if item.get("type") == "object":
                foxglove_parse(item, where + "[]")
            elif item.get("type") not in ("boolean", "number", "integer", "string") or "contentEncoding" in item:
                raise ValueError(f"{where}: unsupported array item {item}")
        elif kind not in ("boolean", "number", "integer"):
            raise ValueError(f"{where}: unsupported type {kind!r}")


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_foxglove_can_parse_every_schema(name):
    foxglove_parse(flat_json_schema(MESSAGE_TYPES[name]))


@pytest.mark.parametrize("path", sorted(FOXGLOVE_SCHEMAS.glob("*.json")), ids=lambda p: p.stem)
def test_foxglove_parse_rules_accept_foxglove_own_schemas(path):
    foxglove_parse(json.loads(path.read_text()))


def test_foxglove_parse_rules_reject_what_foxglove_rejects():
    with pytest.raises(ValueError, match="properties"):
        foxglove_parse({"type": "object", "properties": {"m": {"type": "object", "additionalProperties": {}}}})
    with pytest.raises(ValueError, match="unsupported type"):
        foxglove_parse({"type": "object", "properties": {"o": {"anyOf": [{"type": "number"}, {"type": "null"}]}}})


def test_bytes_are_standard_base64_strings_in_schema_and_data():
    schema = flat_json_schema(fg.CompressedImage)
    assert schema["properties"]["data"]["type"] == "string"
    assert schema["properties"]["data"]["contentEncoding"] == "base64"
    encoded = json.loads(fg.CompressedImage(data=b"\xfb\xff\xfe").to_json_bytes())["data"]
    assert encoded == base64.standard_b64encode(b"\xfb\xff\xfe").decode() == "+//+"


@pytest.mark.parametrize("name", sorted(n for n in MESSAGE_TYPES if n.startswith("foxglove.")))
def test_foxglove_messages_validate_against_official_schemas(name):
    official = json.loads((FOXGLOVE_SCHEMAS / f"{name}.json").read_text())
    model = MESSAGE_TYPES[name]
    minimal = model(parent_frame_id="a", child_frame_id="b") if model is fg.FrameTransform else model()
    for message in (minimal, populated_examples()[name]):
        jsonschema.validate(json.loads(message.to_json_bytes()), official)


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_messages_validate_against_own_flat_schema_and_round_trip(name):
    message = populated_examples()[name]
    data = message.to_json_bytes()
    jsonschema.validate(json.loads(data), flat_json_schema(type(message)))
    assert type(message).from_json_bytes(data) == message


def test_schema_files_are_current(tmp_path):
    """schemas/ is generated from the models: regenerate with `python -m ppacap.messages schemas`."""
    fresh = {p.name: p.read_text() for p in write_schema_files(tmp_path)}
    committed = {p.name: p.read_text() for p in (REPO / "schemas").glob("*.json")}
    assert committed == fresh, "schemas/ is stale: run `python -m ppacap.messages schemas`"


def test_schema_written_into_mcap_is_the_flat_schema(tmp_path):
    path = tmp_path / "one.mcap"
    with RecordingWriter(path) as writer:
        writer.write("/det", populated_examples()["ppacap.Detection"])
    (message,) = list(ArtifactReader(path))
    assert message.schema_encoding == "jsonschema"
    assert message.schema_data == schema_bytes(Detection)
    assert json.loads(message.schema_data)["title"] == "ppacap.Detection"


def test_readers_ignore_fields_appended_by_newer_writers():
    data = json.loads(populated_examples()["ppacap.DroneState"].to_json_bytes())
    data["battery_v"] = 15.2
    assert DroneState.model_validate_json(json.dumps(data)).pose == POSE


def test_nan_is_refused_at_construction():
    with pytest.raises(ValidationError):
        ActorObservation(stamp_ns=0, x_m=math.nan, y_m=0.0, covariance_xy_m2=[1, 0, 0, 1])


def test_detection_needs_exactly_17_keypoints():
    with pytest.raises(ValidationError):
        Detection(stamp_ns=0, frame_id="c", bbox=BoundingBox(x_min_px=0, y_min_px=0, x_max_px=1, y_max_px=1), score=1, keypoints=[])


def test_time_round_trip():
    for stamp_ns in (0, 1, 999_999_999, 1_000_000_000, 1_734_000_000_123_456_789):
        assert fg.Time.from_ns(stamp_ns).to_ns() == stamp_ns
