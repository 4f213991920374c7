"""Recording cost and size of RGB-D frames: 640x480 JPEG color + 16-bit depth, each depth codec
and chunk compression, beside today's raw depth in the same run.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, each the median of
--repeats runs. Frame rates are frames per CPU second, so they say what recording costs a core
whatever else the machine runs; the share of one core at 15 Hz is what ``ppacap fly`` needs of
its recorder thread. The baseline is raw depth (foxglove.RawImage 16UC1) without chunk
compression, what ``ppacap fly`` wrote before depth was PNG-encoded; JPEG encoding alone is the
part no depth codec or container can avoid.

The depth is the simulator's D435 stereo noise (``StereoDepthNoise``: correlated between
neighbouring pixels, sigma growing with z^2, 1/32 px disparity steps) over a ground plane from
2.5 to 11 m and a person at 4 m, with the sky (no reading) above the horizon: 56% of the pixels
hold a reading, as in ``ppacap fly``'s frames.

    python benchmarks/artifact_io.py [--frames 60] [--repeats 5]
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import zstandard

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader, Compression, RecordingWriter
from ppacap.geometry.camera import CameraPreset
from ppacap.messages.foxglove import CompressedImage
from ppacap.messages.images import (
    DepthCodec,
    DepthImage,
    color_message,
    decode_color,
    decode_depth,
    depth_message,
    depth_millimetres,
    png_16bit,
    stored_depth,
)

SPEC = CameraPreset.D435.spec()
WIDTH, HEIGHT, RATE_HZ = SPEC.width_px, SPEC.height_px, SPEC.rate_hz
RECORDINGS = [(codec, compression) for codec in (DepthCodec.RAW, DepthCodec.PNG) for compression in Compression]
PNG_STRATEGIES = {"default": cv2.IMWRITE_PNG_STRATEGY_DEFAULT, "rle": cv2.IMWRITE_PNG_STRATEGY_RLE}
PNG_FILTERS = {"none": cv2.IMWRITE_PNG_FILTER_NONE, "sub": cv2.IMWRITE_PNG_FILTER_SUB}


def synthetic_frames(count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Textured color and the simulator's noisy depth (metres, 0 = no reading), frame by frame."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    horizon = int(0.44 * HEIGHT)
    below = np.clip((v - horizon) / (HEIGHT - horizon), 0, 1)
    ground_m = np.where(v >= horizon, 1.0 / (1 / 11.0 + below * (1 / 2.5 - 1 / 11.0)), 0.0)  # 1/z is linear in v
    frames = []
    for i in range(count):
        base = np.stack([(u + 3 * i) % 256, (v + 2 * i) % 256, ((u + v) // 2) % 256], -1)
        rgb = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
        person = ((u - 300 - 2 * i) / 60.0) ** 2 + ((v - 260) / 170.0) ** 2 < 1
        depth_m = np.where(person, 4.0 + 0.1 * np.cos((u - 300) / 40.0), ground_m)
        frames.append((rgb, SPEC.noise.sample(depth_m, SPEC.focal_px, rng) if SPEC.noise else depth_m))
    return frames


def record(path: Path, frames, codec: DepthCodec, compression: Compression) -> float:
    """CPU seconds to encode and write every frame (JPEG color, depth as ``codec`` stores it)."""
    cpu = time.process_time()
    with RecordingWriter(path, compression=compression) as writer:
        for i, (rgb, depth_m) in enumerate(frames):
            stamp_ns = int(i * 1e9 / RATE_HZ)
            writer.write(topics.COLOR, color_message(rgb, stamp_ns=stamp_ns, frame_id="camera"))
            writer.write(topics.DEPTH, stored_depth(depth_message(depth_m, stamp_ns=stamp_ns, frame_id="camera"), codec))
    return time.process_time() - cpu


def read_back(path: Path, frames) -> float:
    """Seconds to read and decode every frame; checks that the depth came back bit for bit."""
    wall = time.perf_counter()
    depths = []
    for message in ArtifactReader(path):
        decoded = message.decode()
        if message.topic == topics.COLOR and isinstance(decoded, CompressedImage):
            decode_color(decoded)
        elif isinstance(decoded, DepthImage):
            decode_depth(decoded)
            depths.append(decoded)
    seconds = time.perf_counter() - wall
    for decoded, (_, depth_m) in zip(depths, frames, strict=True):
        expected = depth_millimetres(depth_message(depth_m, stamp_ns=0, frame_id="camera"))
        if not np.array_equal(depth_millimetres(decoded), expected):
            raise SystemExit(f"{path}: depth did not come back bit for bit")
    return seconds


def cpu_per_frame(encode, items) -> tuple[float, float]:
    """(CPU seconds per item, median bytes per item) of ``encode`` over ``items``."""
    cpu = time.process_time()
    sizes = [len(encode(item)) for item in items]
    return (time.process_time() - cpu) / len(items), float(np.median(sizes))


def opencv_png(millimetres: np.ndarray, *, flags: list[int]) -> bytes:
    return cv2.imencode(".png", millimetres, flags)[1].tobytes()


def zstd_raw(millimetres: np.ndarray, *, compressor: zstandard.ZstdCompressor) -> bytes:
    return compressor.compress(millimetres.tobytes())


def depth_codec_figures(frames, repeats: int) -> list[tuple[str, float, str]]:
    """Depth encoding alone: OpenCV's PNG at each cheap setting, ppacap's (zlib-ng), and zstd over the raw bytes for scale."""
    millimetres = [depth_millimetres(depth_message(d, stamp_ns=0, frame_id="camera")) for _, d in frames]
    encoders: dict[str, Callable[[np.ndarray], bytes]] = {}
    for level in range(4):
        for strategy, strategy_flag in PNG_STRATEGIES.items():
            for name, filter_flag in PNG_FILTERS.items():
                flags = [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, strategy_flag, cv2.IMWRITE_PNG_FILTER, filter_flag]
                encoders[f"png_l{level}_{strategy}_{name}"] = functools.partial(opencv_png, flags=flags)
    encoders["png_ppacap_zlibng_l2_sub"] = png_16bit
    for level in (1, 3):
        encoders[f"zstd{level}_raw_bytes"] = functools.partial(zstd_raw, compressor=zstandard.ZstdCompressor(level=level))
    figures = []
    for name, encode in encoders.items():
        runs = [cpu_per_frame(encode, millimetres) for _ in range(repeats)]
        figures += [
            (f"artifact_io.depth.{name}.encode_ms_per_frame", 1e3 * statistics.median(r[0] for r in runs), "ms"),
            (f"artifact_io.depth.{name}.kb_per_frame", runs[0][1] / 1e3, "kB"),
        ]
    figures.append(("artifact_io.depth.raw.kb_per_frame", millimetres[0].nbytes / 1e3, "kB"))
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    frames = synthetic_frames(args.frames)
    median = statistics.median
    figures = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        for codec, compression in RECORDINGS:
            fps, megabytes, read_fps = [], [], []
            for _ in range(args.repeats):
                fps.append(args.frames / record(path, frames, codec, compression))
                megabytes.append(path.stat().st_size / args.frames / 1e6)
                read_fps.append(args.frames / read_back(path, frames))
            name = f"artifact_io.depth_{codec.value}.chunks_{compression.value}"
            figures += [
                (f"{name}.encode_write_ms_per_frame", 1e3 / median(fps), "ms"),
                (f"{name}.record_15hz_core_fraction", RATE_HZ / median(fps), "fraction of one core"),
                (f"{name}.file_size_per_frame", median(megabytes), "MB"),
                (f"{name}.file_mb_per_s_at_15hz", RATE_HZ * median(megabytes), "MB/s"),
                (f"{name}.read_decode_frames_per_s", median(read_fps), "frames/s"),
            ]
    figures += depth_codec_figures(frames, args.repeats)
    jpeg = median(cpu_per_frame(lambda f: color_message(f[0], stamp_ns=0, frame_id="camera").data, frames)[0] for _ in range(args.repeats))
    figures.append(("artifact_io.baseline_jpeg_encode_ms_per_frame", 1e3 * jpeg, "ms"))
    for name, value, unit in figures:
        print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}))


if __name__ == "__main__":
    main()
