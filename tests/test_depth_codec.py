"""Depth as 16-bit PNG: lossless bit for bit, read wherever raw depth is read, converted by trim."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from conftest import EXAMPLE, windows_only
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader, Compression, RecordingWriter
from ppacap.errors import PpacapError
from ppacap.messages.foxglove import CompressedImage, Log, RawImage, Time
from ppacap.messages.images import (
    DepthCodec,
    DepthEncoding,
    decode_depth,
    depth_message,
    depth_millimetres,
    png_16bit,
    stored_depth,
)
from ppacap.pipeline.frames import Frame
from ppacap.pipeline.runner import run_stage
from ppacap.stages.reconstruct import RECONSTRUCT
from ppacap.stages.trim import TRIM, DepthConversion, TrimParams


def raw_millimetres(pixels: np.ndarray, stamp_ns: int = 0) -> RawImage:
    height, width = pixels.shape
    return RawImage(
        timestamp=Time.from_ns(stamp_ns), frame_id="camera", width=width, height=height, encoding="16UC1", step=2 * width,
        data=pixels.astype("<u2").tobytes(),
    )  # fmt: skip


def every_value_image(seed: int = 0) -> np.ndarray:
    """37x23 millimetres holding 0, 1, 255, 256 and 65535 and random values over the whole range."""
    pixels = np.random.default_rng(seed).integers(0, 65536, (23, 37), dtype=np.uint16)
    pixels[0, :5] = [0, 1, 255, 256, 65535]
    return pixels


def test_png_depth_decodes_to_the_recorded_depth_bit_for_bit(tmp_path):
    """Written to a recording and read back, PNG depth holds the same 16UC1 millimetres as the
    raw image it came from, and decodes to the same metres, NaN where there is no reading."""
    frames = [every_value_image(seed) for seed in range(3)]
    path = tmp_path / "depth.mcap"
    with RecordingWriter(path) as writer:
        for i, pixels in enumerate(frames):
            writer.write(topics.DEPTH, stored_depth(raw_millimetres(pixels, stamp_ns=i), DepthCodec.PNG))
    stored = [raw.decode() for raw in ArtifactReader(path)]
    assert all(isinstance(m, CompressedImage) and m.format == "png" for m in stored)
    for pixels, message in zip(frames, stored, strict=True):
        assert np.array_equal(depth_millimetres(message), pixels)
        assert np.array_equal(decode_depth(message), decode_depth(raw_millimetres(pixels)), equal_nan=True)


def test_depth_from_metres_is_the_same_whichever_codec_stores_it():
    rng = np.random.default_rng(1)
    depth_m = rng.uniform(0.2, 70.0, (48, 64))
    depth_m[rng.random(depth_m.shape) < 0.3] = np.nan
    raw = depth_message(depth_m, stamp_ns=5, frame_id="camera")
    png = stored_depth(raw, DepthCodec.PNG)
    assert np.array_equal(depth_millimetres(png), depth_millimetres(raw))
    assert np.array_equal(decode_depth(png), decode_depth(raw), equal_nan=True)
    back = stored_depth(png, DepthCodec.RAW)
    assert isinstance(back, RawImage) and back.data == raw.data and back.timestamp == raw.timestamp


def test_the_png_is_a_standard_16_bit_greyscale_png():
    """Another decoder (Pillow's) reads the same pixels: any PNG reader, Foxglove's included, can open it."""
    pixels = every_value_image()
    image = Image.open(io.BytesIO(png_16bit(pixels)))
    assert image.mode == "I;16" and np.array_equal(np.array(image), pixels)


def test_32fc1_depth_stays_raw_under_the_png_codec():
    metres = depth_message(np.full((4, 6), 2.5), stamp_ns=0, frame_id="camera", encoding=DepthEncoding.M_32FC1)
    assert stored_depth(metres, DepthCodec.PNG) is metres


def png_claiming(width: int, height: int, *, bit_depth: int = 16, color_type: int = 0) -> bytes:
    """A real PNG whose header is rewritten to claim another size or pixel format."""
    data = bytearray(png_16bit(np.zeros((2, 3), np.uint16)))
    data[16:26] = struct.pack(">IIBB", width, height, bit_depth, color_type)
    return bytes(data)


@pytest.mark.parametrize(
    ("data", "fmt", "fragment"),
    [
        (png_claiming(100_000, 100_000), "png", "outside 1 to"),
        (png_claiming(3, 2, bit_depth=8), "png", "8-bit pixels"),
        (png_claiming(3, 2, color_type=2), "png", "colour type 2"),
        (png_claiming(3, 5), "png", "does not decode"),
        (b"\xff\xd8\xff\xe0 not a png", "jpeg", "not a 16-bit PNG"),
    ],
)
def test_a_depth_png_that_is_not_what_it_must_be_is_refused_before_it_is_decoded(data, fmt, fragment):
    with pytest.raises(PpacapError, match=fragment):
        decode_depth(CompressedImage(data=data, format=fmt))


def test_a_frame_gives_its_depth_raw_or_png():
    raw = raw_millimetres(every_value_image())
    png = stored_depth(raw, DepthCodec.PNG)
    assert Frame(0, {topics.DEPTH: raw}).depth() is raw
    assert Frame(0, {topics.DEPTH: png}).depth() is png
    assert Frame(0, {topics.DEPTH: Log()}).depth() is None


def converted_example(path, codec: DepthCodec):
    """The example flight with its depth stored as ``codec`` says and every other message as it is."""
    with RecordingWriter(path) as writer:
        for raw in ArtifactReader(EXAMPLE):
            if raw.topic == topics.DEPTH:
                writer.write(raw.topic, stored_depth(raw.decode(), codec))
            else:
                writer.copy(raw)
    return path


def test_reconstruct_reads_an_old_raw_depth_flight_as_it_reads_a_png_one(tmp_path):
    """Old recordings (RawImage depth) and new ones (PNG) give the same reconstruction."""
    clouds = []
    for codec in DepthCodec:
        flight = converted_example(tmp_path / f"{codec.value}.mcap", codec)
        schema = "foxglove.RawImage" if codec is DepthCodec.RAW else "foxglove.CompressedImage"
        assert {raw.schema_name for raw in ArtifactReader(flight).messages([topics.DEPTH])} == {schema}
        run_stage(RECONSTRUCT, windows_only(), [flight], tmp_path / f"recon-{codec.value}.mcap")
        clouds.append([(raw.topic, raw.log_time_ns, raw.data) for raw in ArtifactReader(tmp_path / f"recon-{codec.value}.mcap")])
    assert clouds[0] and clouds[0] == clouds[1]


def chunk_compressions(path) -> set[str]:
    with open(path, "rb") as stream:
        return {index.compression for index in make_reader(stream).get_summary().chunk_indexes}


@pytest.mark.parametrize(("compression", "stored"), [(Compression.NONE, ""), (Compression.LZ4, "lz4"), (Compression.ZSTD, "zstd")])
def test_trim_compresses_its_output_as_asked_and_copies_every_message(tmp_path, compression, stored):
    out = tmp_path / "out.mcap"
    run_stage(TRIM, TrimParams(compression=compression), [EXAMPLE], out)
    assert chunk_compressions(out) == {stored}
    assert [(m.topic, m.log_time_ns, m.data) for m in ArtifactReader(out)] == [
        (m.topic, m.log_time_ns, m.data) for m in ArtifactReader(EXAMPLE)
    ]


def test_trim_stores_old_raw_depth_as_png_losslessly_and_leaves_the_rest(tmp_path):
    old = converted_example(tmp_path / "old.mcap", DepthCodec.RAW)
    out = tmp_path / "png.mcap"
    run_stage(TRIM, TrimParams(depth=DepthConversion.PNG), [old], out)
    before, after = list(ArtifactReader(old)), list(ArtifactReader(out))
    assert [(m.topic, m.log_time_ns) for m in after] == [(m.topic, m.log_time_ns) for m in before]
    depth_pairs = [(a, b) for a, b in zip(before, after, strict=True) if a.topic == topics.DEPTH]
    assert depth_pairs and all(b.schema_name == "foxglove.CompressedImage" for _, b in depth_pairs)
    assert all(np.array_equal(depth_millimetres(b.decode()), depth_millimetres(a.decode())) for a, b in depth_pairs)
    assert all(a.data == b.data for a, b in zip(before, after, strict=True) if a.topic != topics.DEPTH)
    assert out.stat().st_size < old.stat().st_size
