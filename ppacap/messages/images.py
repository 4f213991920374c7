"""Color and depth images to and from their Foxglove messages.

Color: RGB uint8 (H, W, 3) <-> foxglove.CompressedImage (JPEG or PNG).
Depth: metres float (H, W), 0 or NaN for no reading <-> foxglove.RawImage 16UC1 (millimetres,
0 = no reading, the RealSense convention; beyond 65.535 m is no reading) or 32FC1 (metres,
NaN = no reading), or foxglove.CompressedImage "png" holding the same 16UC1 millimetres as a
16-bit single-channel PNG (lossless). ``decode_depth`` reads every one of them.
"""

from __future__ import annotations

import struct
from enum import Enum

import numpy as np
from zlib_ng import zlib_ng

from ppacap.errors import PpacapError
from ppacap.messages.foxglove import MAX_IMAGE_SIDE_PX, CompressedImage, RawImage, Time

MAX_DEPTH_16UC1_M = 65.535


class DepthEncoding(str, Enum):
    MM_16UC1 = "16UC1"
    M_32FC1 = "32FC1"


class DepthCodec(str, Enum):
    """How a recording stores its depth (16UC1 millimetres) on /camera/depth; measured by benchmarks/artifact_io.py."""

    PNG = "png"
    """foxglove.CompressedImage holding a 16-bit single-channel PNG: lossless, about 6x smaller than raw on D435 depth."""
    RAW = "raw"
    """foxglove.RawImage 16UC1, as ppacap wrote before: no encoding cost, but 614 kB for a 640x480 frame."""


DepthImage = RawImage | CompressedImage
"""The message types /camera/depth carries: ``decode_depth`` reads both."""

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MILLIMETRE_ENCODINGS = ("16UC1", "mono16")
"""RawImage encodings of 16-bit depth in millimetres."""


def color_message(rgb: np.ndarray, *, stamp_ns: int, frame_id: str, jpeg_quality: int = 90) -> CompressedImage:
    """JPEG-encode an RGB uint8 image (H, W, 3)."""
    import cv2

    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.dtype} {rgb.shape}")
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return CompressedImage(timestamp=Time.from_ns(stamp_ns), frame_id=frame_id, data=encoded.tobytes(), format="jpeg")


def decode_color(message: CompressedImage) -> np.ndarray:
    """RGB uint8 (H, W, 3) from a CompressedImage."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise PpacapError(f"image in frame {message.frame_id!r} is not a decodable {message.format}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_mask(message: CompressedImage) -> np.ndarray:
    """Boolean (H, W) from a mono8 mask image (255 on, 0 off)."""
    import cv2

    image = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise PpacapError(f"mask in frame {message.frame_id!r} is not a decodable {message.format}")
    return image > 127


def depth_message(depth_m: np.ndarray, *, stamp_ns: int, frame_id: str, encoding: DepthEncoding = DepthEncoding.MM_16UC1) -> RawImage:
    """Depth in metres (H, W) as a RawImage; non-finite or non-positive values mean no reading."""
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"expected an (H, W) depth image, got shape {depth_m.shape}")
    if encoding is DepthEncoding.MM_16UC1:
        millimetres = np.multiply(depth_m, 1000.0, dtype=np.float32)
        millimetres[~((millimetres > 0) & (millimetres <= MAX_DEPTH_16UC1_M * 1000))] = 0  # NaN compares false
        pixels = np.rint(millimetres, out=millimetres).astype("<u2")
    else:
        pixels = np.asarray(depth_m, dtype="<f4").copy()
        pixels[~(pixels > 0)] = np.nan
    height, width = pixels.shape
    return RawImage(
        timestamp=Time.from_ns(stamp_ns),
        frame_id=frame_id,
        width=width,
        height=height,
        encoding=encoding.value,
        step=width * pixels.itemsize,
        data=pixels.tobytes(),
    )


def stored_depth(message: DepthImage, codec: DepthCodec) -> DepthImage:
    """The depth image as ``codec`` stores it, converted losslessly (16UC1 RawImage <-> 16-bit PNG).

    32FC1 metres, which a PNG cannot hold exactly, stay a RawImage.
    """
    if codec is DepthCodec.PNG and isinstance(message, RawImage) and message.encoding in MILLIMETRE_ENCODINGS:
        data = png_16bit(_raw_pixels(message, "<u2"))
        return CompressedImage(timestamp=message.timestamp, frame_id=message.frame_id, data=data, format="png")
    if codec is DepthCodec.RAW and isinstance(message, CompressedImage):
        pixels = _png_depth(message)
        height, width = pixels.shape
        return RawImage(
            timestamp=message.timestamp, frame_id=message.frame_id, width=width, height=height,
            encoding=DepthEncoding.MM_16UC1.value, step=2 * width, data=pixels.astype("<u2").tobytes(),
        )  # fmt: skip
    return message


def png_16bit(pixels: np.ndarray) -> bytes:
    """A 16-bit greyscale PNG of ``pixels`` (H, W) uint16: each row Sub-filtered (every byte less
    the same byte of the pixel to its left, PNG filter type 1), deflated by zlib-ng at level 2.
    Stereo depth changes little from a pixel to the next, so the filtered bytes are mostly small;
    benchmarks/artifact_io.py measures this against OpenCV's encoder and the other settings."""
    height, width = pixels.shape
    data = pixels.astype(">u2").view(np.uint8).reshape(height, 2 * width)
    rows = np.empty((height, 1 + 2 * width), np.uint8)  # each row: its filter type, then the filtered big-endian pixels
    rows[:, 0] = _PNG_FILTER_SUB
    rows[:, 1:3] = data[:, :2]
    np.subtract(data[:, 2:], data[:, :-2], out=rows[:, 3:])
    deflate = zlib_ng.compressobj(2, zlib_ng.DEFLATED, 15, 9, zlib_ng.Z_DEFAULT_STRATEGY)
    header = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"".join(
        (
            PNG_SIGNATURE,
            _png_chunk(b"IHDR", header),
            _png_chunk(b"IDAT", deflate.compress(rows) + deflate.flush()),
            _png_chunk(b"IEND", b""),
        )
    )


_PNG_FILTER_SUB = 1


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib_ng.crc32(data, zlib_ng.crc32(kind)))


def depth_millimetres(message: DepthImage) -> np.ndarray:
    """The 16UC1 millimetres (H, W) uint16 a depth message stores, bit for bit (0 = no reading)."""
    if isinstance(message, RawImage):
        if message.encoding not in MILLIMETRE_ENCODINGS:
            raise PpacapError(f"depth encoding {message.encoding!r} holds no millimetres")
        return _raw_pixels(message, "<u2")
    return _png_depth(message)


def _png_depth(message: CompressedImage) -> np.ndarray:
    """A 16-bit single-channel PNG's pixels, its size checked in the header before anything is decoded."""
    import cv2

    data = message.data
    if message.format.lower() != "png" or len(data) < 33 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise PpacapError(f"depth in frame {message.frame_id!r} is a {message.format!r} image, not a 16-bit PNG")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    bit_depth, color_type = data[24], data[25]
    if bit_depth != 16 or color_type != 0:
        raise PpacapError(
            f"depth PNG in frame {message.frame_id!r} has {bit_depth}-bit pixels of PNG colour type {color_type}, not 16-bit grey"
        )
    if not 0 < width <= MAX_IMAGE_SIDE_PX or not 0 < height <= MAX_IMAGE_SIDE_PX:
        raise PpacapError(f"depth PNG of {width}x{height} pixels is outside 1 to {MAX_IMAGE_SIDE_PX} a side")
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if pixels is None or pixels.dtype != np.uint16 or pixels.shape != (height, width):
        raise PpacapError(f"depth PNG in frame {message.frame_id!r} does not decode")
    return pixels


def _raw_pixels(message: RawImage, dtype: str) -> np.ndarray:
    """A RawImage's pixels (H, W) of ``dtype``, rows past their width (step padding) dropped."""
    itemsize = np.dtype(dtype).itemsize
    if message.step < message.width * itemsize or len(message.data) < message.step * message.height:
        raise PpacapError(f"depth image {message.width}x{message.height} step {message.step}: {len(message.data)} bytes is too short")
    rows = np.frombuffer(message.data, np.uint8, count=message.step * message.height).reshape(message.height, message.step)
    return rows[:, : message.width * itemsize].copy().view(dtype).reshape(message.height, message.width)


def decode_depth(message: DepthImage) -> np.ndarray:
    """Depth in metres, float32 (H, W), NaN where there is no reading, from any depth message ppacap reads."""
    if isinstance(message, CompressedImage):
        return _metres_from_millimetres(_png_depth(message))
    dtypes = {"16UC1": "<u2", "mono16": "<u2", "32FC1": "<f4"}
    dtype = dtypes.get(message.encoding)
    if dtype is None:
        raise PpacapError(f"depth encoding {message.encoding!r} is not one of {sorted(dtypes)}")
    pixels = _raw_pixels(message, dtype)
    if dtype == "<u2":
        return _metres_from_millimetres(pixels)
    depth = pixels.astype(np.float32)
    depth[~(depth > 0)] = np.nan
    return depth


def _metres_from_millimetres(pixels: np.ndarray) -> np.ndarray:
    depth = pixels.astype(np.float32) / 1000.0
    depth[pixels == 0] = np.nan
    return depth


def decode_depth_and_mask(depth: DepthImage, mask: CompressedImage) -> tuple[np.ndarray, np.ndarray]:
    """Depth in metres and the boolean actor mask of one frame; refused when their sizes differ."""
    depth_m, mask_px = decode_depth(depth), decode_mask(mask)
    if mask_px.shape != depth_m.shape:
        raise PpacapError(f"mask {mask_px.shape} and depth {depth_m.shape} differ in size")
    return depth_m, mask_px
