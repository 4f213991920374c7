"""Write and read throughput of RGB-D recording: 640x480 JPEG color + 16-bit depth per frame.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. Each figure is the
median of --repeats runs, for each chunk compression (none is what a live recorder uses; zstd
level 1 is the default for files written offline). Frame rates are frames per CPU second, so
they say what recording costs a core whatever else the machine runs. The baseline, measured in
the same run, is JPEG encoding alone: the part of recording no container format can avoid.

    python benchmarks/artifact_io.py [--frames 150] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader, Compression, RecordingWriter
from ppacap.messages.foxglove import CompressedImage, RawImage
from ppacap.messages.images import color_message, decode_color, decode_depth, depth_message

WIDTH, HEIGHT, RATE_HZ = 640, 480, 15.0


def synthetic_frames(count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Textured color and smooth noisy depth, so JPEG and zstd see realistic content."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    frames = []
    for i in range(count):
        base = np.stack([(u + 3 * i) % 256, (v + 2 * i) % 256, ((u + v) // 2) % 256], -1)
        rgb = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
        depth_m = 2.0 + 3.0 * v / HEIGHT + 0.3 * np.sin(u / 40.0 + i / 10) + rng.normal(0, 0.005, (HEIGHT, WIDTH))
        depth_m[rng.random((HEIGHT, WIDTH)) < 0.02] = 0.0  # dropout
        frames.append((rgb, depth_m))
    return frames


def record(path: Path, frames, compression: Compression) -> float:
    """CPU seconds to encode and write every frame."""
    cpu = time.process_time()
    with RecordingWriter(path, compression=compression) as writer:
        for i, (rgb, depth_m) in enumerate(frames):
            stamp_ns = int(i * 1e9 / RATE_HZ)
            writer.write(topics.COLOR, color_message(rgb, stamp_ns=stamp_ns, frame_id="camera"))
            writer.write(topics.DEPTH, depth_message(depth_m, stamp_ns=stamp_ns, frame_id="camera"))
    return time.process_time() - cpu


def jpeg_only(frames) -> float:
    cpu = time.process_time()
    for rgb, _ in frames:
        cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return time.process_time() - cpu


def read_back(path: Path) -> float:
    wall = time.perf_counter()
    for message in ArtifactReader(path):
        if message.topic == topics.COLOR:
            decode_color(message.decode_as(CompressedImage))
        else:
            decode_depth(message.decode_as(RawImage))
    return time.perf_counter() - wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    frames = synthetic_frames(args.frames)
    median = statistics.median
    figures = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        for compression in (Compression.NONE, Compression.ZSTD, Compression.LZ4):
            fps, megabytes, read_fps = [], [], []
            for _ in range(args.repeats):
                fps.append(args.frames / record(path, frames, compression))
                megabytes.append(path.stat().st_size / args.frames / 1e6)
                read_fps.append(args.frames / read_back(path))
            name = f"artifact_io.{compression.value}"
            figures += [
                (f"{name}.write_frames_per_cpu_s", median(fps), "frames/s"),
                (f"{name}.record_15hz_core_fraction", RATE_HZ / median(fps), "fraction of one core"),
                (f"{name}.read_decode_frames_per_s", median(read_fps), "frames/s"),
                (f"{name}.file_size_per_frame", median(megabytes), "MB"),
            ]
        baseline = median(args.frames / jpeg_only(frames) for _ in range(args.repeats))
        figures.append(("artifact_io.baseline_jpeg_encode_per_cpu_s", baseline, "frames/s"))
    for name, value, unit in figures:
        print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}))


if __name__ == "__main__":
    main()
